"""Scene construction, arrangements, and stability of the contact caps under MJX physics."""

import json

import jax
import mujoco
import numpy as np
import pytest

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
        (SceneConfig, {"n_blocks": 9}, "n_blocks"),
        (SceneConfig, {"table_size": 0.0}, "table_size"),
        (SceneConfig, {"cube_size": (0.04, -0.04, 0.04)}, "cube_size"),
        (RenderConfig, {"grasp_res": 0}, "grasp_res"),
        (RenderConfig, {"policy_res": -84}, "policy_res"),
        (EnvConfig, {"max_blocks": 12}, "max_blocks"),
        (EnvConfig, {"input": "lidar"}, "input"),
        (EnvConfig, {"drop_region_min": 0.3}, "drop_region_min"),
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
    # A range of drop squares: each drop keeps to its own square, some tight, some wide.
    dense = EnvConfig(min_blocks=8, max_blocks=8, drop_region_min=0.04)
    q, _ = jax.jit(jax.vmap(lambda r: scene.random_drop(r, lay, dense)))(
        jax.random.split(jax.random.PRNGKey(2), 64)
    )
    spread = np.abs(np.asarray(q)[:, :, :2]).max(axis=(1, 2))  # half the side, at most
    assert spread.max() <= 0.12 and spread.min() < 0.03 and spread.max() > 0.1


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
