"""Scene construction, arrangements, and stability of the contact caps under MJX physics."""

import dataclasses
import json
import pathlib

import jax
import mujoco
import numpy as np
import pytest

from mjx_clutter import config as config_lib
from mjx_clutter import primitives as prim
from mjx_clutter import scene
from mjx_clutter.config import EnvConfig, RenderConfig, SceneConfig


@pytest.fixture(scope="module")
def model():
    return scene.build_model(SceneConfig())


def test_names_materials_and_caps(model):
    assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table") >= 0
    assert model.geom_type[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table")] == (
        mujoco.mjtGeom.mjGEOM_PLANE
    )
    for i in range(8):
        assert mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, f"block{i}") >= 0
    assert model.nmat >= 1
    caps = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_NUMERIC, k): model.numeric_data[
            model.numeric_adr[k]
        ]
        for k in range(model.nnumeric)
    }
    assert caps == {"max_contact_points": 64, "max_geom_pairs": 12}
    assert model.opt.solver == mujoco.mjtSolver.mjSOL_NEWTON


def test_solver_reaches_the_model():
    m = scene.build_model(SceneConfig(solver="CG"))
    assert m.opt.solver == mujoco.mjtSolver.mjSOL_CG


def _can_collide(m, a, b):
    return bool(
        (m.geom_contype[a] & m.geom_conaffinity[b]) or (m.geom_contype[b] & m.geom_conaffinity[a])
    )


def test_collision_filters(model):
    lay = scene.layout(model, SceneConfig())
    fl, fr = lay.finger_geoms
    assert not _can_collide(model, fl, fr), "fingers must not collide with each other"
    assert not _can_collide(model, fl, lay.table_geom), "fingers must not touch the table"
    for g in lay.block_geom:
        assert _can_collide(model, fl, g) and _can_collide(model, g, lay.table_geom)
    palm = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "palm")
    assert not any(_can_collide(model, palm, g) for g in range(model.ngeom) if g != palm)


def test_block_mix(model):
    lay = scene.layout(model, SceneConfig(n_long=3))
    assert lay.block_kind.count("long") == 3
    np.testing.assert_allclose(lay.block_half[0], [0.02, 0.02, 0.02])
    np.testing.assert_allclose(lay.block_half[7], [0.04, 0.02, 0.02])


@pytest.mark.parametrize(
    "cls,kwargs,field",
    [
        (SceneConfig, {"n_blocks": 17}, "n_blocks"),
        (SceneConfig, {"table_size": 0.0}, "table_size"),
        (SceneConfig, {"solver": "PGS"}, "solver"),
        (SceneConfig, {"cube_size": (0.04, -0.04, 0.04)}, "cube_size"),
        (RenderConfig, {"grasp_res": 0}, "grasp_res"),
        (RenderConfig, {"policy_res": -84}, "policy_res"),
        (EnvConfig, {"max_blocks": 12}, "max_blocks"),
        (EnvConfig, {"input": "lidar"}, "input"),
        (EnvConfig, {"pack_fraction": 1.5}, "pack_fraction"),
        (EnvConfig, {"pack_bank": 0}, "pack_bank"),
        (EnvConfig, {"scene": SceneConfig(n_blocks=16, n_long=8), "max_blocks": 9}, "max_blocks"),
        (EnvConfig, {"pack_placement": "edge"}, "pack_placement"),
        (EnvConfig, {"pack_margin": -0.01}, "pack_margin"),
        (EnvConfig, {"pack_edge": 0.6, "pack_corner": 0.6}, "pack_edge"),
    ],
)
def test_bad_config_names_field(cls, kwargs, field):
    with pytest.raises(ValueError, match=field):
        cls(**kwargs)


def test_fixed_arrangements_valid():
    cfg = SceneConfig()
    for name in ("test1", "test2"):
        objs = scene.fixed_arrangement(name, cfg)
        assert len(objs) == 8
    with pytest.raises(ValueError, match="test3"):
        scene.fixed_arrangement("test3", cfg)


def test_arrangement_loader(tmp_path):
    cfg = SceneConfig()
    good = {
        "objects": [
            {"size": "cube", "x": 0.0, "y": 0.0, "yaw": 0.3},
            {"size": "long", "x": 0.1, "y": 0.1},
        ]
    }
    p = tmp_path / "good.json"
    p.write_text(json.dumps(good))
    objs = scene.load_arrangement(p, cfg)
    assert objs[1]["yaw"] == 0.0 and objs[0]["yaw"] == pytest.approx(0.3)
    bad = {
        "off": {"objects": [{"size": "long", "x": 0.17, "y": 0.0, "yaw": 0.0}]},
        "overlap": {
            "objects": [
                {"size": "cube", "x": 0.0, "y": 0.0},
                {"size": "cube", "x": 0.03, "y": 0.01},
            ]
        },
        "size": {"objects": [{"size": "sphere", "x": 0.0, "y": 0.0}]},
        "objects": {"blocks": []},
        "x": {"objects": [{"size": "cube", "y": 0.0}]},
        "cubes": {"objects": [{"size": "cube", "x": -0.15 + 0.05 * k, "y": 0.0} for k in range(5)]},
    }
    for what, data in bad.items():
        q = tmp_path / f"{what}.json"
        q.write_text(json.dumps(data))
        with pytest.raises(ValueError, match="off the table|overlap|size|objects|x, y|slots"):
            scene.load_arrangement(q, cfg)
    broken = tmp_path / "broken.json"
    broken.write_text("{not json")
    with pytest.raises(ValueError, match="not valid JSON"):
        scene.load_arrangement(broken, cfg)
    with pytest.raises(ValueError, match="no such file"):
        scene.load_arrangement(tmp_path / "missing.json", cfg)
    # Touching blocks are allowed (hand-placed layouts are tightly packed).
    touching = [{"size": "cube", "x": 0.0, "y": 0.0}, {"size": "cube", "x": 0.04, "y": 0.0}]
    assert len(scene.validate_arrangement(touching, cfg)) == 2


def test_arrangement_qpos_places_blocks_at_rest(model):
    cfg = SceneConfig()
    lay = scene.layout(model, cfg)
    objs = scene.fixed_arrangement("test1", cfg)
    q = scene.arrangement_qpos(objs, lay, cfg)
    assert np.all(np.abs(q[:, 2] - 0.02) < 1e-3)  # every slot used, all resting


def test_random_drop_counts():
    cfg = EnvConfig(min_blocks=3, max_blocks=5)
    m = scene.build_model(cfg.scene)
    lay = scene.layout(m, cfg.scene)
    f = jax.jit(jax.vmap(lambda r: scene.random_drop(r, lay, cfg)))
    q, active = f(jax.random.split(jax.random.PRNGKey(1), 64))
    k = np.asarray(active.sum(-1))
    assert k.min() >= 3 and k.max() <= 5 and len(set(k.tolist())) == 3
    q = np.asarray(q)
    inplay = np.asarray(active)
    assert np.all(np.abs(q[inplay][:, :2]) <= cfg.drop_region / 2)
    assert np.all(q[~inplay][:, 2] == cfg.scene.park_height)
    # Every drop spreads over the whole square: 8 blocks reach near its edges.
    full = EnvConfig(min_blocks=8, max_blocks=8)
    q, _ = jax.jit(jax.vmap(lambda r: scene.random_drop(r, lay, full)))(
        jax.random.split(jax.random.PRNGKey(2), 64)
    )
    spread = np.abs(np.asarray(q)[:, :, :2]).max(axis=(1, 2))  # half the side, at most
    assert spread.max() <= cfg.drop_region / 2 and spread.min() > 0.06


def test_caps_keep_settled_scene_stable(rollout4):
    """8 dropped blocks settle 2.4 s; over the next 2.4 s they drift < 2 mm, no contact is deeper
    than 2 mm at any step, no block sinks into the table, no NaN."""
    cfg = EnvConfig(min_blocks=8, max_blocks=8)
    lay = rollout4["layout"]
    keys = jax.random.split(jax.random.PRNGKey(0), 4)
    q, active = jax.jit(jax.vmap(lambda k: scene.random_drop(k, lay, cfg)))(keys)
    d = rollout4["stack"]([rollout4["put"](np.asarray(qi)) for qi in q])
    sched = rollout4["stack"]([prim.park_schedule()] * 4)
    parked = ~active
    for _ in range(3):  # settle: 3 decisions of 0.8 s
        d, _ = rollout4["run"](d, sched, parked)
    p0 = np.asarray(jax.vmap(lambda x: prim.block_positions(x, lay))(d))
    deepest = np.ones(4)
    for _ in range(3):  # measure: 2.4 s
        d, dist = rollout4["run"](d, sched, parked)
        deepest = np.minimum(deepest, np.asarray(dist))
    p1 = np.asarray(jax.vmap(lambda x: prim.block_positions(x, lay))(d))
    drift = np.linalg.norm(p1 - p0, axis=-1).max(-1)
    print(f"drift {drift * 1e3} mm, deepest contact {deepest * 1e3} mm")
    assert np.all(np.isfinite(np.asarray(d.qpos))) and np.all(np.isfinite(np.asarray(d.qvel)))
    assert np.all(drift < 2e-3)
    assert np.all(deepest > -2e-3)
    # No block sank into the table: every centre is at least its half height minus 2 mm up.
    assert np.all(p1[np.asarray(active)][:, 2] > 0.02 - 2e-3)


def _rect(o: dict, cfg: SceneConfig, grow: float) -> tuple:
    """An object's footprint as an OpenCV rotated rectangle in mm (OpenCV's tolerances suit
    pixel-sized units), each side grown by `grow` (m)."""
    ext = cfg.long_size if o["size"] == "long" else cfg.cube_size
    w, h = (1e3 * (e + 2 * grow) for e in ext[:2])
    return ((1e3 * o["x"], 1e3 * o["y"]), (w, h), np.degrees(o["yaw"]))


def test_random_packs_are_tight_and_on_the_table():
    """Random packs, checked with OpenCV's rotated-rectangle intersection: no two blocks overlap
    (shrunk by 1 mm they do not meet), every block touches another (grown by 1 mm they meet),
    the touching blocks form one or two packs, two packs are over 2 cm apart, and every corner
    is 3 cm inside the table. The same seed gives the same packs."""
    import cv2

    cfg = EnvConfig()
    sc = cfg.scene
    packs = scene.random_packs(48, cfg, seed=5)
    assert packs == scene.random_packs(48, cfg, seed=5) and packs != scene.random_packs(48, cfg)
    sizes = [len(p) for p in packs]
    assert min(sizes) >= 2 and max(sizes) <= 8 and len(set(sizes)) >= 5

    def meet(a, b) -> bool:
        # A shared area over 1 mm^2: OpenCV reports some near, parallel pairs as "partial"
        # with an empty intersection.
        kind, pts = cv2.rotatedRectangleIntersection(a, b)
        return kind != cv2.INTERSECT_NONE and cv2.contourArea(pts) > 1.0

    n_packs = []
    for objs in packs:
        n = len(objs)
        small = [_rect(o, sc, -1e-3) for o in objs]
        big = [_rect(o, sc, 1e-3) for o in objs]
        far = [_rect(o, sc, 1e-2) for o in objs]
        touch = np.array([[i != j and meet(big[i], big[j]) for j in range(n)] for i in range(n)])
        assert not any(meet(small[i], small[j]) for i in range(n) for j in range(i + 1, n))
        assert touch.any(axis=1).all()
        # Packs: connected groups of touching blocks.
        group = list(range(n))
        for _ in range(n):
            group = [min(group[j] for j in range(n) if j == i or touch[i, j]) for i in range(n)]
            group = [group[g] for g in group]
        ids = sorted(set(group))
        n_packs.append(len(ids))
        if len(ids) == 2:
            a = [i for i in range(n) if group[i] == ids[0]]
            b = [i for i in range(n) if group[i] == ids[1]]
            assert not any(meet(far[i], far[j]) for i in a for j in b)
        corners = np.concatenate([cv2.boxPoints(r) for r in small])
        assert np.abs(corners).max() <= 1e3 * (sc.table_size / 2 - 0.03)
    assert set(n_packs) == {1, 2}


def test_reset_arrangement_mixes_packs_into_drops():
    """pack_fraction of the resets take a bank pack (at rest on the table, as placed); the rest
    are the random drop of the same key, which packs leave unchanged."""
    cfg = EnvConfig(pack_fraction=0.5, pack_bank=16)
    m = scene.build_model(cfg.scene)
    lay = scene.layout(m, cfg.scene)
    bank = scene.pack_bank(lay, cfg)
    assert bank[0].shape == (16, lay.n_blocks, 7) and bank[1].sum(1).min() >= 2
    keys = jax.random.split(jax.random.PRNGKey(4), 200)
    q, active, chosen = jax.jit(jax.vmap(lambda r: scene.reset_arrangement(r, lay, cfg, bank)))(
        keys
    )
    q0, a0 = jax.jit(jax.vmap(lambda r: scene.random_drop(r, lay, cfg)))(keys)
    q, active, q0, a0 = map(np.asarray, (q, active, q0, a0))
    is_pack = np.array([any(np.array_equal(qi, b) for b in bank[0]) for qi in q])
    assert 0.35 < is_pack.mean() < 0.65
    assert np.array_equal(q[~is_pack], q0[~is_pack]) and np.array_equal(
        active[~is_pack], a0[~is_pack]
    )
    half_z = np.asarray(lay.block_half)[:, 2]
    assert np.all(np.abs(q[is_pack][..., 2] - (half_z + 1e-4))[active[is_pack]] < 1e-6)
    assert np.array_equal(np.asarray(chosen), is_pack)  # what the env counts as a pack episode
    none = scene.reset_arrangement(keys[0], lay, cfg, None)
    assert np.array_equal(np.asarray(none[0]), q0[0])
    assert not bool(none[2])


# ---------------------------------------------------------------------------------------------
# Packs anywhere on the table, and scenes of 16 slots (any mix of up to 8 blocks).

MIX = SceneConfig(n_blocks=16, n_long=8)


def _hand_corners(o: dict, sc: SceneConfig) -> np.ndarray:
    """The four footprint corners f[4, 2] (m) of an object, from its half extents turned by yaw."""
    ext = sc.long_size if o["size"] == "long" else sc.cube_size
    hx, hy = ext[0] / 2, ext[1] / 2
    c, s = np.cos(o["yaw"]), np.sin(o["yaw"])
    return np.array(
        [[o["x"] + c * a - s * b, o["y"] + s * a + c * b] for a in (hx, -hx) for b in (hy, -hy)]
    )


def test_centre_packs_unchanged():
    """The "centre" placement (the default) draws the packs it drew before the "table" one was
    added: the first block of seed 0's first layout, as the earlier code placed it."""
    objs = scene.random_packs(1, EnvConfig(), seed=0)[0]
    assert len(objs) == 7
    o = objs[0]
    assert o["size"] == "long"
    np.testing.assert_allclose(
        [o["x"], o["y"], o["yaw"]], [0.03559331721570189, 0.02406605668191543, 0.27410390540137985]
    )


@pytest.mark.parametrize("where", ["edge", "corner"])
def test_table_packs_touch_the_margin(where):
    """Single packs slid against an edge (or into a corner) lie inside the 1 cm margin and touch
    it on one side (two sides), by the corners of their blocks computed by hand."""
    cfg = EnvConfig(
        pack_placement="table",
        max_blocks=3,  # k < 4: one pack
        pack_loose=0.0,
        pack_edge=float(where == "edge"),
        pack_corner=float(where == "corner"),
    )
    e = cfg.scene.table_size / 2 - cfg.pack_margin
    for objs in scene.random_packs(40, cfg, seed=3):
        c = np.concatenate([_hand_corners(o, cfg.scene) for o in objs])
        assert np.abs(c).max() <= e + 1e-9
        touching = [
            np.isclose(c[:, a].max(), e, atol=1e-9) or np.isclose(c[:, a].min(), -e, atol=1e-9)
            for a in (0, 1)
        ]
        assert sum(touching) == (1 if where == "edge" else 2)


def test_pack_shift_by_hand():
    """One cube of corners (+-2 cm) in a 0.4 m table with a 1 cm margin: shifts lie in
    [-0.17, 0.17] on each axis; a corner shift is (+-0.17, +-0.17)."""
    cfg = EnvConfig(pack_placement="table", pack_corner=1.0, pack_edge=0.0)
    corners = np.array([[0.02, 0.02], [-0.02, 0.02], [-0.02, -0.02], [0.02, -0.02]])
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(32):
        shift, how = scene.pack_shift(rng, corners, cfg)
        assert how == "corner"
        np.testing.assert_allclose(np.abs(shift), [0.17, 0.17], atol=1e-12)
        seen.add(tuple(np.sign(shift)))
    assert len(seen) == 4
    free = dataclasses.replace(cfg, pack_corner=0.0)
    s = np.array([scene.pack_shift(rng, corners, free)[0] for _ in range(400)])
    assert np.abs(s).max() <= 0.17 and np.abs(s).max() > 0.15 and np.abs(s.mean(0)).max() < 0.02


def test_table_packs_cover_the_table():
    """The recommended preset's packs on the 16-slot scene: deterministic in the seed, valid,
    with any mix (more than 4 cubes or 4 long blocks in some layouts), centres reaching beyond
    the old 9 cm square and touching the margin in about half the packs; loose blocks in some."""
    cfg = config_lib.Config()
    from mjx_clutter.cli import apply

    cfg = apply(cfg, config_lib.PRESETS["recommended"]).env
    assert cfg.pack_placement == "table"
    cfg = dataclasses.replace(cfg, scene=MIX)
    packs = scene.random_packs(120, cfg, seed=11)
    assert packs == scene.random_packs(120, cfg, seed=11) != scene.random_packs(120, cfg, seed=12)
    e = cfg.scene.table_size / 2 - cfg.pack_margin
    touch, far, mixes = 0, 0, set()
    for objs in packs:
        assert 2 <= len(objs) <= 8
        c = np.concatenate([_hand_corners(o, cfg.scene) for o in objs])
        assert np.abs(c).max() <= e + 1e-9
        touch += np.isclose(np.abs(c).max(), e, atol=1e-9)
        far += max(abs(o["x"]) for o in objs) > 0.12
        cubes = sum(o["size"] == "cube" for o in objs)
        mixes.add((cubes, len(objs) - cubes))
    assert 0.3 < touch / len(packs) < 0.8 and far > 20
    assert max(c for c, _ in mixes) >= 5 and max(n for _, n in mixes) >= 5


def test_eight_long_packs_on_16_slots():
    """Layouts of 8 blocks, 7 or 8 of them long (too many cells for a 4 x 4 pack to hold but as
    an exact tiling), are drawn too, in both placements (a scene of 14 long slots makes them
    common; 8 of 16 slots draw them in 0.5% of layouts)."""
    sc = SceneConfig(n_blocks=16, n_long=14)
    for placement in ("table", "centre"):
        cfg = EnvConfig(scene=sc, pack_placement=placement, min_blocks=8, pack_loose=0.0)
        packs = scene.random_packs(30, cfg, seed=2)
        longs = [sum(o["size"] == "long" for o in objs) for objs in packs]
        assert all(len(objs) == 8 for objs in packs) and sum(n >= 7 for n in longs) >= 10


def test_old_env_config_loads():
    """An env_config.json written before pack placement and 16-slot scenes existed (no such
    keys) loads and means what it meant: centred packs, the paper's 8 slots."""
    old = config_lib.to_dict(EnvConfig(pack_fraction=0.5))
    for k in ("pack_placement", "pack_margin", "pack_edge", "pack_corner", "pack_loose"):
        del old[k]
    cfg = config_lib.from_dict(EnvConfig, json.loads(json.dumps(old)))
    assert cfg.pack_placement == "centre" and cfg.scene.n_blocks == 8
    assert cfg == EnvConfig(pack_fraction=0.5)


def _settle_c(objs: list[dict], sc: SceneConfig, seconds: float = 2.4):
    """Place `objs` on the scene in MuJoCo C, parked slots held each step; block centres
    f[n, 3] after `seconds` and after as long again, and the deepest contact (m) of the second
    half."""
    m = scene.build_model(sc)
    lay = scene.layout(m, sc)
    q = scene.arrangement_qpos(objs, lay, sc)
    parked = q[:, 2] > sc.park_height / 2
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    d.ctrl[:] = scene.GRIPPER_PARK[:5]
    qadr = lay.block_qadr[:, None] + np.arange(7)
    vadr = lay.block_vadr[:, None] + np.arange(6)
    d.qpos[qadr] = q
    steps = int(round(seconds / sc.timestep))
    out, deepest = [], 1.0
    for half in range(2):
        for _ in range(steps):
            mujoco.mj_step(m, d)
            d.qpos[qadr[parked]] = q[parked]
            d.qvel[vadr[parked]] = 0.0
            if half and d.ncon:
                deepest = min(deepest, float(d.contact.dist[: d.ncon].min()))
        out.append(d.qpos[qadr[:, :3]].copy())
    return out[0], out[1], deepest, parked


@pytest.mark.parametrize(
    "objs",
    [
        [{"size": "cube", "x": -0.1 + 0.04 * k, "y": 0.05, "yaw": 0.0} for k in range(5)],
        [
            {"size": "long", "x": -0.04 + 0.08 * (k % 2), "y": -0.06 + 0.04 * (k // 2), "yaw": 0}
            for k in range(8)
        ],
    ],
    ids=["5 cubes", "8 long"],
)
def test_mix_settles_on_16_slots(objs):
    """5 cubes in a row, or 8 long blocks in a 16 x 16 cm slab, validate on the 16-slot scene
    (not on the paper's 8) and stay put in MuJoCo C: over 2.4 s after 2.4 s of settling they
    drift < 2 mm and no contact is deeper than 2 mm; parked slots stay parked."""
    with pytest.raises(ValueError, match="slots"):
        scene.validate_arrangement(objs, SceneConfig())
    objs = scene.validate_arrangement(objs, MIX)
    p0, p1, deepest, parked = _settle_c(objs, MIX)
    drift = np.linalg.norm(p1 - p0, axis=-1)
    print(f"drift {drift.max() * 1e3:.3f} mm, deepest {deepest * 1e3:.3f} mm")
    assert drift.max() < 2e-3 and deepest > -2e-3
    placed = np.array([[o["x"], o["y"]] for o in objs])
    inplay = p1[~parked]
    assert np.abs(inplay[:, 2] - 0.02).max() < 2e-3
    assert np.linalg.norm(inplay[:, :2] - placed, axis=-1).max() < 3e-3
    assert np.all(p1[parked, 2] == MIX.park_height)


def test_16_slots_parked_out_of_contact():
    """Every slot of the 16-slot scene parked: no contact at all (C), parked centres at least
    0.15 m apart (over a long block's 0.089 m diagonal), the first 8 where the 8-slot scene has
    them; at most 8 blocks in play."""
    m = scene.build_model(MIX)
    lay = scene.layout(m, MIX)
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    d.qpos[lay.block_qadr[:, None] + np.arange(7)] = lay.park_qpos
    mujoco.mj_forward(m, d)
    assert d.ncon == 0
    p = lay.park_qpos[:, :3]
    gaps = np.linalg.norm(p[:, None] - p[None], axis=-1) + np.eye(16)
    assert gaps.min() >= 0.15 - 1e-6  # float32 park_qpos
    eight = scene.layout(scene.build_model(SceneConfig()), SceneConfig())
    np.testing.assert_array_equal(lay.park_qpos[:8], eight.park_qpos)
    nine = [{"size": "cube", "x": -0.16 + 0.04 * k, "y": 0.0, "yaw": 0.0} for k in range(9)]
    with pytest.raises(ValueError, match="at most 8"):
        scene.validate_arrangement(nine, MIX)


def test_random_drop_mixes_on_16_slots():
    """Random drops on the 16-slot scene put at most 8 blocks in play, of any mix."""
    cfg = EnvConfig(scene=MIX, min_blocks=8)
    lay = scene.layout(scene.build_model(MIX), MIX)
    _, active = jax.jit(jax.vmap(lambda r: scene.random_drop(r, lay, cfg)))(
        jax.random.split(jax.random.PRNGKey(0), 64)
    )
    active = np.asarray(active)
    assert np.all(active.sum(-1) == 8)
    cubes = active[:, :8].sum(-1)
    assert cubes.max() >= 6 and cubes.min() <= 2


@pytest.mark.parametrize("name", ["centre", "west_edge", "corner"])
def test_bench_pair_layouts_are_two_long_blocks_side_by_side(name):
    """bench/layouts/pair_*.json: two parallel long blocks 0.4 mm apart, wholly on the table
    (validate_arrangement checks the table and the overlap), at the edge gaps RESULTS names."""
    cfg = SceneConfig()
    path = pathlib.Path(__file__).parent.parent / "bench" / "layouts" / f"pair_{name}.json"
    a, b = scene.load_arrangement(path, cfg)
    assert a["size"] == b["size"] == "long" and a["yaw"] == b["yaw"] == 0.0 and a["x"] == b["x"]
    gap = abs(a["y"] - b["y"]) - cfg.long_size[1]
    assert 0 < gap < 0.001
    west = a["x"] - cfg.long_size[0] / 2 + cfg.table_size / 2  # gaps to the edges (m)
    south = min(a["y"], b["y"]) - cfg.long_size[1] / 2 + cfg.table_size / 2
    want = {"centre": (0.16, 0.1599), "west_edge": (0.011, 0.1599), "corner": (0.011, 0.0311)}
    assert (west, south) == pytest.approx(want[name], abs=1e-6)
