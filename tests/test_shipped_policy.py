"""The trained depth policies shipped in the package (`depth`, trained on random drops at
160-step decisions; `depth_packs80`, on half random packs at 80-step decisions;
`depth_p40_zone1`, with patch critics and the edge guard, push starts over the whole table,
its critics kept beside the actor; `depth_p40_zone1_seed1`, its second seed, which `eval.py
--ensemble` scores pushes with beside it; `depth_p40_zone1_h100`, the same recipe trained for
150 s on an H100):
each loads from its directory alone, is small, and acts on a rendered image on the CPU, and the
critics, where shipped, pick pushes (docs/RESULTS.md says how each was trained and how well it
clears tables; eval.py reads them through the same checkpoint.restore_policy)."""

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
SHIPPED = [
    ("depth", False, 0.6),
    ("depth_packs80", False, 0.6),
    ("depth_p40_zone1", True, 1.0),
    ("depth_p40_zone1_seed1", True, 1.0),
    ("depth_p40_zone1_h100", True, 1.0),
]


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


def test_shipped_seeds_score_pushes_as_one_ensemble():
    """The two whole-table seeds as `eval.py --ensemble` uses them (`checkpoint.ensemble_select`):
    on Test 1 and Test 2 images each pick, noise-free, is one of the 16 d4 proposals of the two
    actors (no random candidates), the same on a second call; with the default noise a3 stays."""
    pols = [
        ckpt.restore_policy(str(POLICIES / n)) for n in ("depth_p40_zone1", "depth_p40_zone1_seed1")
    ]
    env = ClutterEnv(
        from_dict(
            EnvConfig, json.loads((POLICIES / "depth_p40_zone1" / ckpt.ENV_CONFIG_FILE).read_text())
        )
    )
    render = jax.jit(env.renderer.height_map, static_argnums=1)
    obs = jnp.stack([_image(env, "test1", render), _image(env, "test2", render)])
    sel = ckpt.ensemble_select(pols, "d4")
    key = jax.random.PRNGKey(3)
    a = np.asarray(sel(obs, key, 0, 0.0))
    np.testing.assert_array_equal(a, sel(obs, key, 0, 0.0))
    from mjx_clutter import symmetry

    props = []
    for p in pols:
        turned = jnp.stack(
            [p.act(t, key, noise_std=0.0) for t in symmetry.turned_images(obs, "d4")]
        )
        props.append(np.swapaxes(np.asarray(symmetry.untransform_actions(turned, "d4")), 0, 1))
    props = np.concatenate(props, axis=1)  # [2, 16, 4]
    for b in range(2):
        assert np.abs(props[b] - a[b]).max(axis=1).min() < 1e-5, b
    noisy = np.asarray(sel(obs, key, 0))
    np.testing.assert_array_equal(noisy[:, 2], a[:, 2])
    with pytest.raises(ValueError, match="critics"):
        ckpt.ensemble_select([ckpt.restore_policy(str(POLICIES / "depth"))])


def test_chooser_hint_names_the_trained_candidates():
    """eval.py's note for an actor trained to propose for its critics: given where such a
    policy would act alone, with the candidate count it trained with; not otherwise."""
    pol = ckpt.restore_policy(str(POLICIES / "depth_p40_zone1_h100"))
    hint = ckpt.chooser_hint(pol, 0, None)
    assert hint is not None and "--select 64" in hint and pol.cfg.candidates == 64
    assert ckpt.chooser_hint(pol, 64, None) is None
    assert ckpt.chooser_hint(pol, 0, "d4") is None
    assert ckpt.chooser_hint(pol, 0, None, ensemble=lambda obs, r, n: obs) is None
    # The paper's actor, trained without candidates or critics kept: no note.
    assert ckpt.chooser_hint(ckpt.restore_policy(str(POLICIES / "depth")), 0, None) is None
