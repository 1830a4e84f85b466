"""MuJoCo Warp rollout (warp_physics) against MJX and MuJoCo C, on warp's CPU device.

MuJoCo Warp runs on warp's CPU device too (its kernels compile with warp's bundled LLVM: about
95 s the first time on two cores, then from warp's kernel cache), and warp's JAX FFI serves JAX's
CPU backend, so the whole JAX entry is tested here: copies in, the steps (run directly: CUDA
graphs exist on CUDA devices only), copies out. The `test` extra installs warp-lang 1.20.0 (the
version mujoco-mjx 4.2's "warp" extra pins), so CI runs them; they skip where warp is absent.

The scene: a cube, a cube turned 0.3 rad and a long block resting apart on the table, the other
slots parked; world 0 pushes the first cube 3 cm along +x with the closed fingers 3 mm above the
table (so that it slides rather than tips: a push at 1.5 cm sits on the tipping limit of a 4 cm
cube at friction 0.8), at 0.15 m/s, then lifts and waits; world 1 has that cube parked too, so
its gripper sweeps empty space.
"""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from conftest import with_warp
from mujoco import mjx

from mjx_clutter import primitives as prim
from mjx_clutter import scene
from mjx_clutter import warp_physics as wpx
from mjx_clutter.config import SceneConfig

N_STEPS = 160  # one decision at the default 5 ms step
NEEDS_WARP = pytest.mark.skipif(
    not wpx.importable(), reason="warp is not installed (pip install warp-lang==1.20.0)"
)
OBJECTS = [
    {"size": "cube", "x": -0.05, "y": 0.0, "yaw": 0.0},
    {"size": "cube", "x": 0.06, "y": 0.06, "yaw": 0.3},
    {"size": "long", "x": 0.03, "y": -0.07, "yaw": 0.0},
]
PUSHED = 0  # block slot of the pushed cube


def test_capacities_from_the_scene():
    m = scene.build_model(SceneConfig())
    assert wpx.scene_max_contacts(m) == 64
    # 64 contacts x 4 pyramidal rows (condim 3), 2 finger slides x 2 limit rows, 1 equality.
    assert wpx.constraint_rows(m, 64) == 4 * 64 + 2 * 2 + 1
    m48 = scene.build_model(SceneConfig(max_contact_points=48))
    assert wpx.scene_max_contacts(m48) == 48
    assert wpx.constraint_rows(m48, 48) == 4 * 48 + 5


def test_import_adds_no_warp():
    """Importing the module imports no warp beyond what mujoco.mjx itself does."""
    code = (
        "import sys; import mujoco.mjx; a = 'warp' in sys.modules; "
        "import mjx_clutter.warp_physics; print(a, 'warp' in sys.modules)"
    )
    env = with_warp(dict(os.environ))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    before, after = out.stdout.split()[-2:]
    assert before == after


def _start(m, lay):
    """(qpos f64[nq] of the three blocks settled in MuJoCo C with the gripper parked, parked
    bool[2, n_blocks] of the two worlds)."""
    cfg = SceneConfig()
    bq = scene.arrangement_qpos(OBJECTS, lay, cfg)
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    for i in range(lay.n_blocks):
        d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = bq[i]
    d.ctrl[:] = scene.GRIPPER_PARK[:5]
    active = bq[:, 2] < cfg.park_height / 2
    for _ in range(100):  # the 0.1 mm drop onto the table
        mujoco.mj_step(m, d)
        _hold(d, lay, ~active)
    d.qvel[:] = 0.0
    parked = np.stack([~active, ~active])
    parked[1, PUSHED] = True
    return d.qpos.copy(), parked


def _schedule():
    """The push of world 0 (prim.Schedule): 6 cm of gripper travel, the leading finger's face
    from 1 cm behind the cube to 3 cm past where it started, over 45% of the decision."""
    v = lambda x, z: [x, 0.0, z, 0.0, 0.0]  # noqa: E731
    return prim.Schedule(
        jnp.array([0.0, 0.1, 0.15, 0.6, 0.7, 1.0]),
        jnp.array(
            [v(-0.11, 0.05), v(-0.11, 0.003), v(-0.11, 0.003), v(-0.05, 0.003)]
            + [v(-0.05, 0.05), v(-0.05, 0.05)],
            jnp.float32,
        ),
    )


def _hold(d, lay, parked):
    """primitives.hold_parked on a MuJoCo C MjData: parked (bool[n_blocks]) slots at rest."""
    for i in np.flatnonzero(parked):
        d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = lay.park_qpos[i]
        d.qvel[lay.block_vadr[i] : lay.block_vadr[i] + scene.BLOCK_NV] = 0.0


def _c_rollout(m, lay, qpos, parked, ctrl, first):
    """MuJoCo C (float64) stepped as primitives.rollout steps a world: the gripper at rest at
    the first waypoint f[5], then ctrl f[n_steps, 2, 5], parked blocks held after every step.
    Returns qpos f64[2, nq] (before the gripper is parked)."""
    out = []
    d = mujoco.MjData(m)
    for w in range(parked.shape[0]):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos
        d.qpos[: scene.GRIPPER_NQ] = np.concatenate([first, first[4:5]])
        _hold(d, lay, parked[w])
        for k in range(ctrl.shape[0]):
            d.ctrl[:] = ctrl[k, w]
            mujoco.mj_step(m, d)
            _hold(d, lay, parked[w])
        out.append(d.qpos.copy())
    return np.stack(out)


@pytest.fixture(scope="module")
def runs():
    """The two worlds' decision under MJX (JAX), MuJoCo Warp (batched_rollout and the vmapped
    world_rollout) and MuJoCo C."""
    cfg = SceneConfig()
    m = scene.build_model(cfg)
    lay = scene.layout(m, cfg)
    qpos, parked = _start(m, lay)
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    two = lambda x: jnp.stack([x, x])  # noqa: E731
    data = jax.tree.map(two, mjx.put_data(m, d))
    sched = jax.tree.map(two, _schedule())
    pk = jnp.asarray(parked)
    mx = mjx.put_model(m)
    by_jax = jax.jit(jax.vmap(lambda d, s, p: prim.rollout(mx, d, s, p, lay, N_STEPS)[0]))
    wr = wpx.WarpRollout(m, 2, N_STEPS, lay, device="cpu")
    by_warp = jax.jit(lambda d, s, p: wpx.batched_rollout(wr, mx, d, s, p, lay, N_STEPS))
    by_vmap = jax.jit(jax.vmap(wpx.world_rollout(wr, mx, lay, N_STEPS)))
    ctrl = np.asarray(jax.jit(lambda s: wpx.setpoints(s, N_STEPS))(sched))
    return {
        "m": m,
        "lay": lay,
        "wr": wr,
        "start": np.asarray(data.qpos),
        "parked": parked,
        "jax": by_jax(data, sched, pk),
        "warp": by_warp(data, sched, pk),
        "vmap": by_vmap(data, sched, pk),
        "c": _c_rollout(m, lay, qpos, parked, ctrl, np.asarray(_schedule().values[0])),
    }


def _blocks(qpos, lay):
    """Block centres f[..., n_blocks, 3] (m) of qpos f[..., nq]."""
    return qpos[..., np.asarray(lay.block_qadr)[:, None] + np.arange(3)]


@NEEDS_WARP
def test_warp_push_matches_mujoco_c(runs):
    """MuJoCo Warp ports MuJoCo C's collision and solver: the pushed cube ends within 1 mm of
    where float64 C leaves it (0.05 mm measured: float32 rounding through 160 steps), the
    resting blocks within 0.1 mm of where they started, nothing overflows."""
    lay = runs["lay"]
    data, over = runs["warp"]
    q = np.asarray(data.qpos)
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(np.asarray(data.qvel)))
    assert not np.any(np.asarray(over))
    pos, ref, start = _blocks(q, lay), _blocks(runs["c"], lay), _blocks(runs["start"], lay)
    moved = np.linalg.norm(pos[0, PUSHED] - start[0, PUSHED])
    assert 0.02 < moved < 0.04  # a 3 cm push (the finger's travel past the cube's face)
    assert np.abs(pos[0, PUSHED] - ref[0, PUSHED]).max() < 1e-3
    rest = ~runs["parked"]
    rest[0, PUSHED] = False
    assert np.abs(pos[rest] - start[rest]).max() < 1e-4
    assert np.abs(pos[rest] - ref[rest]).max() < 1e-4
    # The gripper is parked out of view after the decision, as primitives.rollout leaves it.
    np.testing.assert_allclose(q[:, : scene.GRIPPER_NQ], np.tile(scene.GRIPPER_PARK, (2, 1)))


@NEEDS_WARP
def test_warp_push_against_mjx(runs):
    """MJX's own engine pushes the cube 6 mm further than MuJoCo C and MuJoCo Warp do (35 mm
    against 29 mm measured, 6.0 mm apart; its box-box contacts are its own): they agree within
    1 cm on the pushed cube and 0.1 mm on the resting blocks."""
    lay = runs["lay"]
    pos = _blocks(np.asarray(runs["warp"][0].qpos), lay)
    ref = _blocks(np.asarray(runs["jax"].qpos), lay)
    assert np.abs(pos[0, PUSHED] - ref[0, PUSHED]).max() < 1e-2
    rest = ~runs["parked"]
    rest[0, PUSHED] = False
    assert np.abs(pos[rest] - ref[rest]).max() < 1e-4
    # What the camera sees: the kinematics were recomputed from the final qpos.
    far = np.abs(np.asarray(runs["warp"][0].geom_xpos) - np.asarray(runs["jax"].geom_xpos))
    assert far.max() < 1e-2


@NEEDS_WARP
def test_parked_blocks_held(runs):
    """Parked blocks end exactly at their parked pose at rest, in world 1 the pushed slot too."""
    lay = runs["lay"]
    data, _ = runs["warp"]
    q, v = np.asarray(data.qpos), np.asarray(data.qvel)
    for w, i in zip(*np.nonzero(runs["parked"]), strict=True):
        a, b = lay.block_qadr[i], lay.block_vadr[i]
        np.testing.assert_array_equal(q[w, a : a + scene.BLOCK_NQ], lay.park_qpos[i])
        np.testing.assert_array_equal(v[w, b : b + scene.BLOCK_NV], 0.0)


@NEEDS_WARP
def test_world_rollout_vmap_is_the_batched_call(runs):
    """jax.vmap of the one-world form runs the same batched rollout."""
    (a, oa), (b, ob) = runs["warp"], runs["vmap"]
    for f in ("qpos", "qvel", "qacc_warmstart", "geom_xpos", "time"):
        np.testing.assert_array_equal(np.asarray(getattr(a, f)), np.asarray(getattr(b, f)))
    np.testing.assert_array_equal(np.asarray(oa), np.asarray(ob))


@NEEDS_WARP
def test_overflow_is_flagged(runs):
    """Too few constraint rows flag the world that needs them, too few contacts every world."""
    m, lay, wr = runs["m"], runs["lay"], runs["wr"]
    n = 2
    q = np.tile(runs["start"][0], (n, 1)).astype(np.float32)
    parked = np.array(runs["parked"])
    parked[1] = True  # world 1: every block parked, no contact at all
    ctrl = np.tile(np.array(scene.GRIPPER_PARK[:5], np.float32), (4, n, 1))
    zeros = np.zeros((n, m.nv), np.float32)
    # World 0 rests 3 blocks on the table: 12 contacts, 48 rows; world 1 has 3 (equality, limits).
    small_rows = wpx.WarpRollout(m, n, 4, lay, njmax=16, device="cpu")
    out = jax.jit(small_rows.rollout)(q, zeros, ctrl, parked)
    np.testing.assert_array_equal(np.asarray(out.overflow), [True, False])
    small_contacts = wpx.WarpRollout(m, n, 4, lay, naconmax=4, device="cpu")
    out = jax.jit(small_contacts.rollout)(q, zeros, ctrl, parked)
    np.testing.assert_array_equal(np.asarray(out.overflow), [True, True])
    # The capacities the scene derives hold this scene; the flags are cleared per rollout.
    out = jax.jit(wr.rollout)(q, zeros, np.tile(ctrl[:1], (N_STEPS, 1, 1)), parked)
    assert not np.any(np.asarray(out.overflow))
    with pytest.raises(ValueError, match="ctrl_seq has shape"):
        wr.rollout(q, zeros, ctrl, parked)
