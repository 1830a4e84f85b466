"""The two policies shipped in the package: `paper` (the paper's method, trained on random
drops at 160-step decisions, its actor alone) and `recommended` (the recommended recipe: patch
critics kept beside the actor, the edge guard, push starts over the whole table, 80-step
decisions, 64 critic-scored candidates): each loads from its directory alone, passes its
manifest, is small, acts on a rendered image on the CPU, and says how it picks its pushes
(chooser.json), as eval.py reads them through checkpoint.restore_policy."""

import json
import os
from pathlib import Path

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from mjx_clutter import checkpoint as ckpt
from mjx_clutter import scene
from mjx_clutter.config import EnvConfig, TD3Config, from_dict
from mjx_clutter.env import ClutterEnv

POLICIES = Path(__file__).resolve().parent.parent / "mjx_clutter" / "policies"


def _image(env: ClutterEnv, layout: str, render) -> jnp.ndarray:
    """f32[84, 84, 1]: the policy's observation of a hand-placed layout (blocks resting), by
    `render`, a jitted `env.renderer.height_map`."""
    m, lay = env.mj_model, env.layout
    q = scene.arrangement_qpos(scene.fixed_arrangement(layout, env.cfg.scene), lay, env.cfg.scene)
    d = mujoco.MjData(m)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    for i in range(lay.n_blocks):
        d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = q[i]
    mujoco.mj_kinematics(m, d)
    return render(mjx.put_data(m, d), env.cfg.render.policy_res)[..., None]


# Each shipped policy, whether its patch critics ship beside the actor, and its push zone.
SHIPPED = [("paper", False, 0.6), ("recommended", True, 1.0)]


def test_at_most_two_policies_and_15_mb():
    names = sorted(p.name for p in POLICIES.iterdir() if p.is_dir())
    assert names == ["paper", "recommended"]
    size = sum(f.stat().st_size for f in POLICIES.rglob("*") if f.is_file())
    assert size < 15e6


@pytest.mark.parametrize("name,critics,zone", SHIPPED)
def test_shipped_policy_loads_and_acts(name, critics, zone):
    policy = POLICIES / name
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(policy) for f in fs)
    # The paper's actor is about 3.2 MB; two patch critics add about 2.5 MB.
    assert size < (6e6 if critics else 4e6), f"shipped policy is {size / 1e6:.1f} MB"
    pol = ckpt.restore_policy(str(policy))
    # The paper's network and input: depth 84x84, trunk (32, 64, 64), 256 hidden units.
    assert pol.obs_shape == (84, 84, 1) and pol.action_dim == 4
    assert pol.cfg.trunk_channels == TD3Config().trunk_channels
    assert pol.cfg.hidden == TD3Config().hidden
    env_cfg = from_dict(EnvConfig, json.loads((policy / ckpt.ENV_CONFIG_FILE).read_text()))
    assert env_cfg.input == "depth"
    # Patch critics place a push's start in the zone they trained with.
    assert env_cfg.push_zone == zone
    assert not critics or pol.cfg.critic_patch_zone == env_cfg.push_zone
    env = ClutterEnv(env_cfg)
    # Jitted, as the env renders: op by op, the renderer's many small ops each compile (seconds).
    render = jax.jit(env.renderer.height_map, static_argnums=1)
    obs = jnp.stack([_image(env, "test1", render), _image(env, "test2", render)])
    assert float(obs.max()) > 0.03  # the blocks are in the image
    key = jax.random.PRNGKey(0)
    a = np.asarray(pol.act(obs, key, noise_std=0.0))
    assert a.shape == (2, 4) and np.all(np.isfinite(a)) and np.all(np.abs(a) <= 1.0)
    np.testing.assert_array_equal(a, pol.act(obs, key, noise_std=0.0))  # deterministic
    assert np.abs(a[0] - a[1]).max() > 1e-3  # it reads the image
    # Evaluation noise (0.1) moves every component but a3, the push side.
    an = np.asarray(pol.act(obs, jax.random.PRNGKey(1)))
    np.testing.assert_array_equal(an[:, 2], a[:, 2])
    assert np.abs(an - a)[:, [0, 1, 3]].min() > 0
    assert (pol.select is not None) == critics and pol.cfg.critic_patch == (40 if critics else 0)
    if critics:  # eval.py --select: the best of the actor's push and 8 random ones, noise-free
        s = np.asarray(pol.select(obs, key, 8, 0.0))
        assert s.shape == (2, 4) and np.all(np.abs(s) <= 1.0)
        np.testing.assert_array_equal(s, pol.select(obs, key, 8, 0.0))


def test_each_policy_says_how_it_acts():
    """The recommended policy picks with its critics among 64 random candidates, as it trained;
    the paper's acts by its actor alone. `push_policy` with no chooser acts as the saved one:
    the same pushes as the explicit chooser, and a critic-scored chooser on an actor-only
    policy is refused naming the flag."""
    from mjx_clutter.config import ChooserConfig

    rec = ckpt.restore_policy(str(POLICIES / "recommended"))
    paper = ckpt.restore_policy(str(POLICIES / "paper"))
    assert rec.chooser == ChooserConfig(select=64) and rec.cfg.candidates == 64
    assert paper.chooser == ChooserConfig()
    obs = jax.random.uniform(jax.random.PRNGKey(0), (3, 84, 84, 1), maxval=0.05)
    key = jax.random.PRNGKey(2)
    np.testing.assert_array_equal(
        ckpt.push_policy(rec)(obs, key), ckpt.push_policy(rec, ChooserConfig(select=64))(obs, key)
    )
    np.testing.assert_array_equal(ckpt.push_policy(paper)(obs, key), paper.act(obs, key))
    with pytest.raises(ValueError, match="--select: the checkpoint holds no critics"):
        ckpt.push_policy(paper, ChooserConfig(select=8))


def test_old_configs_load_past_retired_keys(capsys):
    """A config saved before options were retired holds them at their neutral values: dropped
    with a one-line notice; a config that set one otherwise is refused."""
    raw = json.loads((POLICIES / "recommended" / ckpt.CONFIG_FILE).read_text())
    assert "direction_head" not in raw  # the shipped configs are current
    raw = {**raw, "direction_head": False, "action_octaves": 0, "critic_zone_channel": False}
    cfg = from_dict(TD3Config, raw)
    assert cfg.critic_patch == 40
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "direction_head" in err[0] and err[0].startswith("note: ")
    with pytest.raises(ValueError, match="retired"):
        from_dict(TD3Config, {**raw, "direction_head": True})
    with pytest.raises(ValueError, match="unknown field"):
        from_dict(TD3Config, {**raw, "no_such_field": 1})
