"""Push and grasp primitives: the action mapping by hand, and their physics in MJX."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter import primitives as prim
from mjx_clutter import scene
from mjx_clutter.config import EnvConfig

CFG = EnvConfig()


def test_action_mapping_corners_and_centre():
    f = jax.jit(lambda a: prim.action_to_push(a, CFG))
    half = 0.6 * 0.4 / 2  # 0.12 m
    for a1, a2 in [(1, 1), (-1, 1), (1, -1), (-1, -1), (0, 0), (0.5, -0.25)]:
        start, _ = f(jnp.array([a1, a2, 0.0, 0.0]))
        np.testing.assert_allclose(start, [a1 * half, a2 * half], atol=1e-7)


def test_action_mapping_angles():
    f = jax.jit(jax.vmap(lambda a: prim.action_to_push(a, CFG)[1]))
    deg = lambda a3, a4: float(np.degrees(f(jnp.array([[0, 0, a3, a4]], jnp.float32))[0]))  # noqa: E731
    assert deg(0.5, 0.0) == pytest.approx(0.0)  # right side, middle: +x
    assert deg(0.5, 0.5) == pytest.approx(45.0)
    assert deg(0.5, -1.0) == pytest.approx(-90.0)
    assert deg(-0.5, 0.0) == pytest.approx(180.0)  # left side, middle: -x
    assert deg(-0.5, -1.0) == pytest.approx(90.0)
    assert deg(-0.5, 1.0) == pytest.approx(270.0)
    assert deg(0.0, 0.0) == pytest.approx(0.0)  # a3 = 0 belongs to the right side
    # Together the two sides cover 360 degrees with no gap and no overlap.
    a4 = np.linspace(-1, 1, 2001, endpoint=False, dtype=np.float32)
    right = np.degrees(f(jnp.stack([0 * a4, 0 * a4, 0 * a4 + 0.5, a4], 1)))
    left = np.degrees(f(jnp.stack([0 * a4, 0 * a4, 0 * a4 - 0.5, a4], 1)))
    both = np.sort(np.mod(np.concatenate([right, left]), 360.0))
    gaps = np.diff(np.concatenate([both, [both[0] + 360]]))
    np.testing.assert_allclose(gaps, 360.0 / 4002, rtol=1e-3)


def test_push_to_action_by_hand_and_inverse():
    """push_to_action: hand-computed actions (zone half-side 0.12 m), and action_to_push undoes
    it for starts and directions all round."""
    assert prim.push_to_action(-0.014, 0.0605, np.pi, CFG) == pytest.approx(
        [-0.014 / 0.12, 0.0605 / 0.12, -0.5, 0.0]
    )
    assert prim.push_to_action(0.06, -0.03, np.pi / 4, CFG) == pytest.approx([0.5, -0.25, 0.5, 0.5])
    assert prim.push_to_action(0.0, 0.0, -np.pi / 2, CFG) == pytest.approx([0, 0, 0.5, -1.0])
    f = jax.jit(jax.vmap(lambda a: prim.action_to_push(a, CFG)))
    pts = [(0.1, -0.05, th) for th in np.linspace(-np.pi, 3 * np.pi, 17, endpoint=False)]
    start, theta = f(jnp.asarray([prim.push_to_action(*p, CFG) for p in pts], jnp.float32))
    np.testing.assert_allclose(start, [p[:2] for p in pts], atol=1e-6)
    d = np.angle(np.exp(1j * (np.asarray(theta) - [p[2] for p in pts])))
    np.testing.assert_allclose(d, 0.0, atol=1e-5)


def _flat_map(objs, res=288):
    """Hand-drawn height map f32[res, res] (m) of axis-aligned blocks (yaw 0) on the 0.4 m
    table: 4 cm high over each footprint (cube 4 x 4 cm, long 8 cm along x)."""
    c = (np.arange(res) + 0.5) * 0.4 / res - 0.2
    x, y = np.meshgrid(c, -c)  # rows run along -y
    h = np.zeros((res, res), np.float32)
    for o in objs:
        hx = 0.04 if o["size"] == "long" else 0.02
        h[(np.abs(x - o["x"]) < hx) & (np.abs(y - o["y"]) < 0.02)] = 0.04
    return jnp.asarray(h)


GUARD = EnvConfig(push_edge_guard=True)


def _cube(x, y=0.0):
    return {"size": "cube", "x": x, "y": y, "yaw": 0.0}


def test_push_stroke_by_hand():
    """push_stroke with the edge guard, by hand: the room the pushed blocks (those on the path
    and those touching them) have before the table's edge, plus the finger's travel before
    first contact (less the 1 cm finger face), at most 10 cm; the full 10 cm on an empty path,
    beside a block, and without the guard."""
    f = jax.jit(lambda s, th, h: prim.push_stroke(s, th, h, GUARD))
    cases = [  # blocks, start (m), theta, hand-computed stroke (m)
        ([], (-0.12, 0.0), np.pi, 0.1),  # nothing on the path
        ([_cube(-0.155)], (-0.12, 0.0), np.pi, 0.08 - 0.01 - 0.04),
        ([_cube(-0.155), _cube(-0.115)], (-0.08, 0.0), np.pi, 0.12 - 0.01 - 0.08),
        ([_cube(-0.155), _cube(-0.115), _cube(-0.075)], (-0.04, 0.0), np.pi, 0.16 - 0.01 - 0.12),
        ([_cube(-0.155)], (-0.12, 0.05), np.pi, 0.1),  # beside the path: not pushed
        ([_cube(-0.07)], (0.0, 0.0), np.pi, 0.1),  # 0.2 - 0.01 - 0.04 = 0.15: the full stroke
        ([_cube(0.0, 0.16)], (0.0, 0.1), np.pi / 2, 0.1 - 0.01 - 0.04),  # north, along y
        ([{"size": "long", "x": 0.15, "y": 0.0, "yaw": 0.0}], (0.1, 0.0), 0.0, 0.1 - 0.09),
        ([_cube(0.155), _cube(0.115)], (0.04, 0.0), 0.0, 0.16 - 0.01 - 0.08),  # east, 2 cubes
        ([_cube(0.155), _cube(-0.155)], (0.12, 0.0), 0.0, 0.03),  # one behind: not counted
        # A long block off the path touching the cube on it moves with it: its west end
        # (-0.18 m) leaves 2 cm, first contact after 6 cm: 0.02 + 0.06 - 0.01.
        (
            [_cube(-0.08), {"size": "long", "x": -0.14, "y": 0.04, "yaw": 0.0}],
            (0.0, -0.01),
            np.pi,
            0.07,
        ),
        ([{"size": "long", "x": -0.14, "y": 0.045, "yaw": 0.0}], (0.0, -0.01), np.pi, 0.1),  # alone
    ]
    for objs, start, th, want in cases:
        got = f(jnp.asarray(start, jnp.float32), jnp.float32(th), _flat_map(objs))
        # The guard reads a map pooled to 4.2 mm pixels, rounding every block out to whole
        # pooled pixels at both ends: up to two such pixels short, never long.
        assert want - 0.0085 <= float(got) <= want + 0.001, (objs, start, th, float(got))
    h = _flat_map([_cube(-0.155)])
    full = prim.push_stroke(jnp.array([-0.12, 0.0]), jnp.float32(np.pi), h, CFG)
    assert float(full) == pytest.approx(0.1)
    # The push's schedule ends where the stroke does.
    sch = prim.push_schedule(jnp.array([-1.0, 0.0, -0.5, 0.0]), h, GUARD)
    assert -0.15 <= float(sch.values[3, 0]) <= -0.1415


@pytest.fixture(scope="module")
def sim(rollout4):
    lay = rollout4["layout"]

    def make(objs):
        q = scene.arrangement_qpos(objs, lay, CFG.scene)
        return rollout4["put"](q), jnp.asarray(q[:, 2] > 0.5)

    run = lambda d, s, p: rollout4["run"](d, s, p)[0]  # noqa: E731
    return make, run, lay


def _batch(items):
    return jax.tree.map(lambda *x: jnp.stack(x), *items)


def test_push_and_grasp_in_one_rollout(sim):
    """Four worlds, two pushing and two grasping, executed by one batched rollout."""
    make, run, lay = sim
    flat = jnp.zeros((288, 288))
    th = np.pi / 6
    worlds = [
        # push +x: start 4 cm left of a cube at the centre
        (
            [{"size": "cube", "x": 0.0, "y": 0.0, "yaw": 0.0}],
            prim.push_schedule(jnp.array([-0.04 / 0.12, 0.0, 1.0, 0.0]), flat, CFG),
        ),
        # push at 30 degrees toward a long block, from 7 cm before it
        (
            [{"size": "long", "x": 0.0, "y": 0.0, "yaw": th}],
            prim.push_schedule(
                jnp.array([-0.07 / 0.12 * np.cos(th), -0.07 / 0.12 * np.sin(th), 1.0, 1 / 3]),
                flat,
                CFG,
            ),
        ),
        # grasp a rotated cube across its faces
        (
            [{"size": "cube", "x": 0.05, "y": -0.05, "yaw": 0.3}],
            prim.grasp_schedule(
                jnp.array([0.05, -0.05]), jnp.array(0.3), jnp.array(0.04), jnp.array(0.015), CFG
            ),
        ),
        # grasp a long block across its short side
        (
            [{"size": "long", "x": -0.05, "y": 0.06, "yaw": 0.5}],
            prim.grasp_schedule(
                jnp.array([-0.05, 0.06]),
                jnp.array(0.5 + np.pi / 2),
                jnp.array(0.04),
                jnp.array(0.015),
                CFG,
            ),
        ),
    ]
    data, parked = zip(*[make(o) for o, _ in worlds], strict=True)
    out = run(_batch(data), _batch([s for _, s in worlds]), _batch(parked))
    pos = np.asarray(jax.vmap(lambda d: prim.block_positions(d, lay))(out))
    live = ~np.asarray(_batch(parked))
    p = [pos[w][live[w]][0] for w in range(4)]
    assert np.all(np.isfinite(np.asarray(out.qpos)))
    # Push 1: the finger meets the cube after 1 cm (finger face 1 cm ahead of the gripper
    # centre, cube face 2 cm from its centre), so a 10 cm stroke moves it about 9 cm.
    assert 0.07 < p[0][0] < 0.10 and abs(p[0][1]) < 0.01 and p[0][2] < 0.025
    # Push 2: the block moves along the stroke direction (within 15 degrees: pyramidal cones
    # let a slanted push drift off its line), by several centimetres, and stays flat.
    disp = p[1][:2]
    ang = np.degrees(np.arctan2(disp[1], disp[0]))
    assert np.linalg.norm(disp) > 0.05 and abs(ang - 30.0) < 15.0 and p[1][2] < 0.025
    # Grasps: both blocks were lifted with the fingers, far above the success height.
    assert p[2][2] > CFG.lift_success_height and p[3][2] > CFG.lift_success_height
    np.testing.assert_allclose(p[2][:2], [0.05, -0.05], atol=0.01)
    np.testing.assert_allclose(p[3][:2], [-0.05, 0.06], atol=0.01)


@pytest.mark.parametrize(
    "theta_deg,want",
    [
        (0.0, (1.0, 0.0)),  # east: the right side, a4 0
        (45.0, (1.0, 0.5)),
        (-90.0, (1.0, -1.0)),  # [-90, 90) is the right side
        (100.0, (-1.0, -8.0 / 9.0)),  # the left side starts at 90: pi + (-80 / 90) pi / 2
        (180.0, (-1.0, 0.0)),
        (-135.0, (-1.0, 0.5)),  # 225 deg = pi + 0.5 pi / 2
    ],
)
def test_direction_to_action_by_hand(theta_deg, want):
    """direction_to_action against hand-worked (a3, a4), and action_direction undoes it."""
    th = math.radians(theta_deg)
    got = np.asarray(prim.direction_to_action(jnp.float32(th)))
    np.testing.assert_allclose(got, want, atol=1e-6)
    back = float(prim.action_direction(jnp.asarray([0.0, 0.0, *got], jnp.float32)))
    assert math.remainder(back - th, 2 * math.pi) == pytest.approx(0.0, abs=1e-6)


def test_edge_guard_keeps_pushed_blocks_on_the_table(sim):
    """MJX: a cube just outside the push zone's west side, and a row of three touching cubes
    reaching it, pushed west. The full 10 cm stroke pushes the westmost cube off the table
    (centre past -0.2 m, the env's rule for a lost block); with the edge guard, reading the
    same blocks' height map, each cube moves west and stays on it."""
    make, run, lay = sim
    one = [_cube(-0.155)]
    row = [_cube(-0.155), _cube(-0.115), _cube(-0.075)]
    worlds = [
        (one, -1.0, CFG),
        (one, -1.0, GUARD),
        (row, -0.04 / 0.12, CFG),
        (row, -0.04 / 0.12, GUARD),
    ]
    data, parked = zip(*[make(o) for o, _, _ in worlds], strict=True)
    sched = [
        prim.push_schedule(jnp.array([a1, 0.0, -0.5, 0.0]), _flat_map(o), c) for o, a1, c in worlds
    ]
    out = run(_batch(data), _batch(sched), _batch(parked))
    pos = np.asarray(jax.vmap(lambda d: prim.block_positions(d, lay))(out))
    live = ~np.asarray(_batch(parked))
    west = np.array([pos[w][live[w]][:, 0].min() for w in range(4)])
    assert west[0] < -0.2 and west[2] < -0.2  # full stroke: off the table
    assert -0.2 < west[1] < -0.16 and -0.2 < west[3] < -0.16  # guarded: moved, still on it
