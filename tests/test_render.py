"""Height maps and RGB from `mjx_clutter.render` against C MuJoCo's `mj_ray`, pixel by pixel.

Every test world is built and posed in C MuJoCo, then copied into MJX. All renderers (the fast
windowed one, the full-image reference, `jax.vmap(mjx.ray)`) run once per resolution on a batch of
all worlds (module-scoped, compiled once); the tests compare their images.

Float32 inputs: the geom poses reach JAX rounded to float32 (about 1e-8 m), so a ray grazing a
block's edge, or a near-vertical side face of a slightly tilted block, can land on another
surface than the float64 ray of `mj_ray`. Such a pixel passes only if a C ray shifted by at most
`NUDGE` (1e-6 m, 1/1400 of a pixel) sideways agrees; their number is asserted to be tiny.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_clutter import render, scene
from mjx_clutter.config import EnvConfig, RenderConfig, SceneConfig

CFG = RenderConfig()
RESOLUTIONS = (CFG.policy_res, CFG.grasp_res)  # 84, 288
TOL = 1e-4  # m
NUDGE = 1e-6  # m
GEOMGROUP = np.array([1, 1, 0, 0, 0, 0], np.uint8)  # table (0) and blocks (1) only
DOWN = np.array([0.0, 0.0, -1.0])


# ---------------------------------------------------------------------------------------------
# Worlds, posed in C MuJoCo.


def _quat_axis_angle(axis, angle) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def _quat_between(u, v) -> np.ndarray:
    """Unit quaternion rotating direction u onto direction v."""
    u, v = (np.asarray(a, np.float64) / np.linalg.norm(a) for a in (u, v))
    axis = np.cross(u, v)
    return _quat_axis_angle(axis, math.acos(np.clip(u @ v, -1, 1)))


def _set_block(d, lay, i, pos, quat=(1.0, 0.0, 0.0, 0.0)):
    a = lay.block_qadr[i]
    d.qpos[a : a + 3] = pos
    d.qpos[a + 3 : a + 7] = np.asarray(quat) / np.linalg.norm(quat)


def _fresh(m, lay):
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    for i in range(lay.n_blocks):
        _set_block(d, lay, i, lay.park_qpos[i, :3], lay.park_qpos[i, 3:])
    return d


def _settle(m, d, lay, active, steps=300):
    """Step C MuJoCo, holding the inactive slots parked (pose and velocity reset each step)."""
    for _ in range(steps):
        mujoco.mj_step(m, d)
        for i in np.nonzero(~np.asarray(active))[0]:
            _set_block(d, lay, i, lay.park_qpos[i, :3], lay.park_qpos[i, 3:])
            d.qvel[lay.block_vadr[i] : lay.block_vadr[i] + scene.BLOCK_NV] = 0
    mujoco.mj_forward(m, d)
    return d


def _random_world(m, lay, seed):
    d = _fresh(m, lay)
    qpos, active = scene.random_drop(jax.random.PRNGKey(seed), lay, EnvConfig())
    for i in range(lay.n_blocks):
        a = lay.block_qadr[i]
        d.qpos[a : a + scene.BLOCK_NQ] = np.asarray(qpos[i])
    return _settle(m, d, lay, active)


def _tilted_world(m, lay):
    """A long block resting at an angle on a cube, a generally oriented block whose space
    diagonal is horizontal (the widest footprint a box can have: it fills its window), and blocks
    sticking out over the image's border and corner; slot 3 stays parked above the image."""
    d = _fresh(m, lay)
    longs = [i for i in range(lay.n_blocks) if lay.block_kind[i] == "long"]
    cubes = [i for i in range(lay.n_blocks) if lay.block_kind[i] == "cube"]
    active = np.zeros(lay.n_blocks, bool)
    # Physics: a long block leaning on a cube's edge (38.7 degrees), its lower end on the table at
    # x = 0.02; it settles at about 37 degrees.
    _set_block(d, lay, cubes[0], (-0.05, -0.05, 0.0201))
    th = math.atan2(0.04, 0.05)
    com = np.array([0.02 - 0.04 * math.cos(th), 0.04 * math.sin(th)])
    com += 0.02 * np.array([math.sin(th), math.cos(th)])  # bottom face centre -> centre
    _set_block(d, lay, longs[0], (com[0], -0.05, com[1] + 2e-4), _quat_axis_angle((0, 1, 0), th))
    active[[cubes[0], longs[0]]] = True
    _settle(m, d, lay, active)
    tilt = d.geom_xmat[lay.block_geom[longs[0]]].reshape(3, 3)[2, 2]
    assert 0.7 < tilt < 0.9, "the long block should lean at 25-45 degrees"
    # Posed by hand afterwards (kinematics only).
    half = lay.block_half[longs[1]].astype(np.float64)
    q = _quat_between(half, (1.0, 1.0, 0.0))  # local corner diagonal -> horizontal
    _set_block(d, lay, longs[1], (0.08, -0.09, 0.06), q)
    _set_block(d, lay, cubes[1], (0.195, 0.02, 0.02), scene.yaw_quat(np.float64(0.4)))
    _set_block(d, lay, longs[2], (-0.19, 0.188, 0.03), _quat_axis_angle((0.2, 1.0, 0.3), 0.5))
    _set_block(d, lay, cubes[2], (0.05, 0.1, 0.03), _quat_axis_angle((1.0, -0.4, 0.2), 0.8))
    mujoco.mj_forward(m, d)
    assert lay.park_qpos[3, 2] > CFG.ray_origin_z and abs(lay.park_qpos[3, 0]) < 0.2
    return d


def _cube_world(m, lay):
    """One 4 cm cube at table (0.1, 0.05), axis-aligned, resting on the table."""
    d = _fresh(m, lay)
    _set_block(d, lay, 0, (0.1, 0.05, 0.02))
    mujoco.mj_forward(m, d)
    return d


def _gripper_world(m, lay, base):
    """`base`'s blocks, with the gripper lowered into view (fingertips 1 cm above the table)."""
    d = mujoco.MjData(m)
    d.qpos[:] = base.qpos
    d.qpos[: scene.GRIPPER_NQ] = (0.02, -0.03, 0.01, 0.5, 0.025, 0.025)
    mujoco.mj_forward(m, d)
    return d


# ---------------------------------------------------------------------------------------------
# C reference images.


def _pixel_xy(res):
    """f64[res] x of the columns, y of the rows: exactly the float32 values the renderer uses."""
    idx = np.arange(res, dtype=np.float32)
    xy = np.asarray(render.pixel_to_table(jnp.stack([idx, idx], -1), res, CFG.table_size))
    return xy[:, 0].astype(np.float64), xy[:, 1].astype(np.float64)


def _c_ray(m, d, x, y, group=GEOMGROUP):
    gid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, np.array([x, y, CFG.ray_origin_z]), DOWN, group, 1, -1, gid)
    return (CFG.ray_origin_z - dist if dist >= 0 else 0.0), int(gid[0])


def _c_image(m, d, res, group=GEOMGROUP):
    xs, ys = _pixel_xy(res)
    h = np.zeros((res, res))
    ids = np.zeros((res, res), np.int32)
    for i in range(res):
        for j in range(res):
            h[i, j], ids[i, j] = _c_ray(m, d, xs[j], ys[i], group)
    return h, ids


def _nudged(m, d, res, i, j):
    """C heights and ids of rays shifted by NUDGE along +-x, +-y (and the centre)."""
    xs, ys = _pixel_xy(res)
    offs = [(0, 0), (NUDGE, 0), (-NUDGE, 0), (0, NUDGE), (0, -NUDGE)]
    out = [_c_ray(m, d, xs[j] + ox, ys[i] + oy) for ox, oy in offs]
    return np.array([o[0] for o in out]), {o[1] for o in out}


def _expected_rgb(ids, lay):
    """Colour of each C geom id, from scene's colour tables (not from render's)."""
    table = np.array(scene.TABLE_COLOR, np.float32)
    rgb = np.broadcast_to(table, ids.shape + (3,)).copy()
    for k, g in enumerate(lay.block_geom):
        rgb[ids == g] = scene.BLOCK_COLORS[k % len(scene.BLOCK_COLORS)]
    return rgb


# ---------------------------------------------------------------------------------------------
# Fixtures.

_SCENE_CFG = SceneConfig()


@pytest.fixture(scope="module")
def setup():
    m = scene.build_model(_SCENE_CFG)
    lay = scene.layout(m, _SCENE_CFG)
    worlds = {f"random{s}": _random_world(m, lay, s) for s in (0, 1, 2)}
    worlds["tilted"] = _tilted_world(m, lay)
    worlds["cube"] = _cube_world(m, lay)
    worlds["gripper"] = _gripper_world(m, lay, worlds["random0"])
    mx = mjx.put_model(m)
    names = list(worlds)
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(m, worlds[n]) for n in names])
    return {"m": m, "mx": mx, "lay": lay, "worlds": worlds, "names": names, "batch": batch}


@pytest.fixture(scope="module")
def images(setup):
    """Per resolution: JAX images of every world by each renderer, and the C images."""
    m, mx, batch = setup["m"], setup["mx"], setup["batch"]
    r = render.Renderer.from_model(m, CFG)
    out = {}
    for res in RESOLUTIONS:

        def run(fn, res=res):
            return jax.device_get(jax.jit(jax.vmap(fn))(batch))

        jx = {
            "fast": run(lambda d, res=res: r.render(d, res)),
            "height_map": run(lambda d, res=res: render.height_map(mx, d, CFG, res)),
            "reference": run(lambda d, res=res: r.render_reference(d, res)),
            "mjx_ray": run(lambda d, res=res: r.render_mjx_ray(mx, d, res)),
        }
        c = {n: _c_image(m, setup["worlds"][n], res) for n in setup["names"]}
        out[res] = {"jax": jx, "c": c}
    return out


def _heights(img):
    return np.asarray(img.height if isinstance(img, render.Render) else img)


# ---------------------------------------------------------------------------------------------
# Tests.


@pytest.mark.parametrize("res", RESOLUTIONS)
def test_every_pixel_matches_mj_ray(setup, images, res):
    """Every renderer's height (1e-4 m), geom id and colour equal C mj_ray's, pixel by pixel."""
    m, worlds = setup["m"], setup["worlds"]
    worst, nudged = 0.0, 0
    for variant, imgs in images[res]["jax"].items():
        for w, name in enumerate(setup["names"]):
            ch, cid = images[res]["c"][name]
            h = _heights(imgs)[w]
            assert h.shape == (res, res) and h.dtype == np.float32
            err = np.abs(h - ch)
            bad = err > TOL
            if isinstance(imgs, render.Render):
                ids = np.asarray(imgs.geom_id[w])
                bad |= ids != cid
                np.testing.assert_allclose(
                    np.asarray(imgs.rgb[w])[~bad], _expected_rgb(cid, setup["lay"])[~bad], atol=1e-6
                )
            worst = max(worst, float(err[~bad].max()))
            for i, j in np.argwhere(bad):
                hs, gs = _nudged(m, worlds[name], res, i, j)
                ok = hs.min() - TOL <= h[i, j] <= hs.max() + TOL
                if isinstance(imgs, render.Render):
                    ok &= int(imgs.geom_id[w, i, j]) in gs
                assert ok, f"{variant} {name} px {(i, j)}: {h[i, j]} vs mj_ray {ch[i, j]}"
            nudged += int(bad.sum())
            assert bad.sum() <= 3, f"{variant} {name}: {bad.sum()} pixels off mj_ray"
    print(f"res {res}: worst |height - mj_ray| {worst:.2e} m; {nudged} pixels needed a nudge")


@pytest.mark.parametrize("res", RESOLUTIONS)
def test_fast_equals_reference_and_mjx_ray(images, res):
    """The windowed renderer gives the images of the full-image reference and of mjx.ray."""
    jx = images[res]["jax"]
    fast = jx["fast"]
    for other in ("height_map", "reference", "mjx_ray"):
        diff = np.abs(_heights(fast) - _heights(jx[other]))
        same = diff <= 1e-6  # float32 rounding apart
        if isinstance(jx[other], render.Render):
            same &= np.asarray(fast.geom_id) == np.asarray(jx[other].geom_id)
        # Only float32-ambiguous grazing pixels (see the module docstring) may differ more.
        assert (~same).sum() <= 2, (other, (~same).sum())
        assert diff[~same].max(initial=0) < 0.08


@pytest.mark.parametrize("res", RESOLUTIONS)
def test_coordinate_mapping(setup, images, res):
    """A 4 cm cube at table (0.1, 0.05) shows at the rows/columns of the contract: image up is
    table +y, right is +x; 0.04 m high, 0 elsewhere."""
    h = _heights(images[res]["jax"]["fast"])[setup["names"].index("cube")]
    s = CFG.table_size / res
    x = -CFG.table_size / 2 + (np.arange(res) + 0.5) * s  # column centres
    y = CFG.table_size / 2 - (np.arange(res) + 0.5) * s  # row centres
    rows = np.nonzero(np.abs(y - 0.05) < 0.02)[0]
    cols = np.nonzero(np.abs(x - 0.1) < 0.02)[0]
    expect = np.zeros((res, res))
    expect[np.ix_(rows, cols)] = 0.04
    np.testing.assert_allclose(h, expect, atol=1e-6)
    # Upper half (rows < res/2) is +y, right half (cols > res/2) is +x.
    assert rows.max() < res / 2 < cols.min()
    if res == 288:  # rows 94..121, columns 202..229 by hand: (0.2 - 0.07) / s - 0.5 = 93.1
        assert (rows.min(), rows.max(), cols.min(), cols.max()) == (94, 121, 202, 229)
    col, row = np.asarray(render.table_to_pixel(jnp.array([0.1, 0.05]), res, CFG.table_size))
    assert h[int(round(row)), int(round(col))] == pytest.approx(0.04, abs=1e-6)


def test_gripper_not_in_image(setup, images):
    """With the gripper lowered into view, images show no gripper geom and equal those of the
    same blocks with the gripper parked."""
    m, worlds, names = setup["m"], setup["worlds"], setup["names"]
    all_groups = np.ones(6, np.uint8)
    _, cid = _c_image(m, worlds["gripper"], 84, all_groups)
    gripper_geoms = {g for g in range(m.ngeom) if m.geom_group[g] == scene.GRIPPER_GROUP}
    assert set(np.unique(cid)) & gripper_geoms, "the gripper should be in view of a plain ray"
    g, base = names.index("gripper"), names.index("random0")
    for res in RESOLUTIONS:
        for variant, imgs in images[res]["jax"].items():
            np.testing.assert_array_equal(_heights(imgs)[g], _heights(imgs)[base], variant)
            if isinstance(imgs, render.Render):
                assert not set(np.unique(imgs.geom_id[g])) & gripper_geoms


def test_tilted_and_border_world(setup, images):
    """The tilted world really has sloped surfaces, blocks cut by the border, and no parked
    block (slot 3 sits at z = 1 right above the image)."""
    lay, w = setup["lay"], setup["names"].index("tilted")
    img = images[288]["jax"]["fast"]
    h, ids = np.asarray(img.height[w]), np.asarray(img.geom_id[w])
    levels = np.abs(h[..., None] - np.array([0.0, 0.04, 0.08])).min(-1)
    assert (levels > 2e-3).sum() > 2000  # sloped faces, not only flat tops
    assert lay.block_geom[3] not in ids
    assert set(ids[:, -1]) & set(lay.block_geom) and set(ids[0, :]) & set(lay.block_geom)
    assert ids[0, 0] in lay.block_geom  # the corner block covers the top-left pixel
    # The block with a horizontal space diagonal spans the full 2|half| along the image diagonal.
    assert (ids == lay.block_geom[5]).sum() > 0


def test_window_sides_and_contract(setup):
    """Window sides (exact bound: ceil(2 |half| / pixel) + 2) and the contract function's
    defaults: grasp_res, jit and vmap over worlds."""
    m, mx, batch = setup["m"], setup["mx"], setup["batch"]
    r = render.Renderer.from_model(mx, CFG)
    np.testing.assert_array_equal(r.window(288), [52] * 4 + [73] * 4)
    np.testing.assert_array_equal(r.window(84), [17] * 4 + [23] * 4)
    assert r.plane_geoms.tolist() == [scene.layout(m, _SCENE_CFG).table_geom]
    d0 = jax.tree.map(lambda x: x[0], batch)
    h = jax.jit(lambda d: render.height_map(mx, d, CFG))(d0)
    assert h.shape == (288, 288) and h.dtype == jnp.float32
    with pytest.raises(TypeError, match="traced"):
        jax.jit(lambda mx_, d: render.height_map(mx_, d, CFG))(mx, d0)
