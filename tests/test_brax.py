"""brax's own agents on ClutterEnv (mjx_clutter.brax_wrappers): observation forms, resets, and
brax's PPO running a few updates in a tiny configuration."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.base import Env, State
from brax.envs.wrappers.training import AutoResetWrapper, EpisodeWrapper, VmapWrapper
from brax.training.agents.ppo import networks as ppo_networks
from flax import struct

from mjx_clutter import brax_wrappers as bw
from mjx_clutter.config import EnvConfig, RenderConfig
from mjx_clutter.env import INFO_KEY

ROOT = Path(__file__).resolve().parent.parent


# Tiny worlds: 16x16 policy images, 64x64 grasp maps, 8 physics steps a decision.
TINY = dict(decision_steps=8, max_blocks=2, max_decisions=4, max_pushes=3)
RES = dict(grasp_res=64, policy_res=16)


@pytest.fixture(scope="module")
def clutter():
    from mjx_clutter.env import ClutterEnv

    return ClutterEnv(EnvConfig(render=RenderConfig(**RES), **TINY))


def test_wrapped_observations_are_what_brax_networks_take(clutter):
    """ClutterEnv's image f32[16, 16, 1] as a vector (observation_size an int) or as a
    {"pixels/view": image} dict, in one world and under VmapWrapper; brax's MLP policy then
    gives one world one action's distribution f32[2 * 4], where on the raw image it gave
    every pixel row one (the error of primitives._footprint_max)."""
    assert clutter.observation_size == (16, 16, 1)
    flat = bw.FlatObservation(bw.ResetInStep(clutter))
    pix = bw.PixelsObservation(bw.ResetInStep(clutter))
    assert flat.observation_size == 256 and isinstance(flat.observation_size, int)
    assert pix.observation_size == {"pixels/view": (16, 16, 1)}
    key = jax.random.PRNGKey(0)
    assert jax.eval_shape(flat.reset, key).obs.shape == (256,)
    assert jax.eval_shape(pix.reset, key).obs["pixels/view"].shape == (16, 16, 1)
    keys = jax.random.split(key, 3)
    assert jax.eval_shape(VmapWrapper(flat).reset, keys).obs.shape == (3, 256)
    batched = jax.eval_shape(bw.FlatObservation(VmapWrapper(bw.ResetInStep(clutter))).reset, keys)
    assert batched.obs.shape == (3, 256)

    def policy_out(obs_size, obs):
        net = ppo_networks.make_ppo_networks(
            obs_size, 4, policy_hidden_layer_sizes=(8,), value_hidden_layer_sizes=(8,)
        )
        params = net.policy_network.init(key)
        return net.policy_network.apply(None, params, obs).shape

    assert policy_out(flat.observation_size, jnp.zeros(256)) == (8,)
    assert policy_out(clutter.observation_size, jnp.zeros((16, 16, 1)))[-1] == 8
    assert policy_out(clutter.observation_size, jnp.zeros((16, 16, 1))) != (8,)
    with pytest.raises(ValueError, match="pixels/"):
        bw.PixelsObservation(clutter, key="view")
    with pytest.raises(TypeError, match="image observation"):
        bw.FlatObservation(flat)


@struct.dataclass
class _Count:
    needs_reset: jax.Array
    episode: jax.Array
    t: jax.Array


class _Counting(Env):
    """A self-resetting env like ClutterEnv: its world info's needs_reset makes its next step
    start episode `episode` + 1 at t = 0; its own episodes end at t = 5; obs is t."""

    def reset(self, rng):
        z = jnp.zeros((), jnp.int32)
        info = {INFO_KEY: _Count(jnp.ones((), bool), z - 1, z)}
        return State(jnp.zeros(()), jnp.zeros((1, 1, 1)), jnp.zeros(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        w = state.info[INFO_KEY]
        t = jnp.where(w.needs_reset, 0, w.t + 1)
        episode = w.episode + w.needs_reset
        done = t >= 5
        info = {**state.info, INFO_KEY: _Count(done, episode, t)}
        obs = jnp.full((1, 1, 1), t, jnp.float32)
        return state.replace(obs=obs, done=done.astype(jnp.float32), info=info)

    @property
    def observation_size(self):
        return (1, 1, 1)

    @property
    def action_size(self):
        return 4

    @property
    def backend(self):
        return "none"


def _run(env, n):
    state = env.reset(jax.random.split(jax.random.PRNGKey(0), 1))
    step = jax.jit(env.step)
    seen = []
    for _ in range(n):
        state = step(state, jnp.zeros((1, 4)))
        i, w = state.info, state.info[INFO_KEY]
        seen.append((int(w.episode[0]), int(w.t[0]), int(state.obs[0, 0]), int(i["steps"][0])))
    return seen


def test_time_limit_ends_the_env_episode_too():
    """Under wrap_for_training a world cut at episode_length (3) starts its own next episode
    (t = 0, the obs its own), and its step count starts again; brax's AutoResetWrapper instead
    puts the first observation back while the env's episode goes on (t = 3, 4)."""
    ours = _run(bw.wrap_for_training(bw.FlatObservation(_Counting()), episode_length=3), 8)
    # (episode, t, obs, EpisodeWrapper's steps): the first step is the env's reset step.
    assert ours == [
        (0, 0, 0, 1),
        (0, 1, 1, 2),
        (0, 2, 2, 3),  # cut here: done, truncation
        (1, 0, 0, 1),
        (1, 1, 1, 2),
        (1, 2, 2, 3),
        (2, 0, 0, 1),
        (2, 1, 1, 2),
    ]
    theirs = AutoResetWrapper(EpisodeWrapper(VmapWrapper(bw.FlatObservation(_Counting())), 3, 1))
    seen = _run(theirs, 5)
    assert [s[:2] for s in seen[3:]] == [(0, 3), (0, 4)]  # the env's episode did not restart


def test_jax_compat_gives_device_put_replicated_for_the_call_only():
    had = hasattr(jax, "device_put_replicated")
    with bw.jax_compat():
        tree = jax.device_put_replicated({"a": jnp.arange(3.0)}, jax.local_devices()[:1])
    assert tree["a"].shape == (1, 3)
    np.testing.assert_array_equal(np.asarray(tree["a"])[0], [0.0, 1.0, 2.0])
    assert hasattr(jax, "device_put_replicated") == had


# brax's PPO in a child process: its XLA CPU backend compiles at optimisation level 0 (the
# compile of one decision, physics, renders and grasp detector, takes half the time, and the
# test checks that PPO runs, not how fast the program is); the flag must be set before jax
# starts, which it has in this process.
PPO_CODE = """
import functools, json, sys, time
import mjx_clutter
import jax
import jax.numpy as jnp
from brax.training.agents.ppo import networks as ppo_networks
from brax.training.agents.ppo import networks_vision
from mjx_clutter import brax_wrappers as bw
from mjx_clutter.config import EnvConfig, RenderConfig
from mjx_clutter.env import INFO_KEY
from mjx_clutter.env import ClutterEnv
sys.path.insert(0, "tests")
from test_brax import RES, TINY

kind = sys.argv[1]
env = bw.ResetInStep(ClutterEnv(EnvConfig(render=RenderConfig(**RES), **TINY)))
small = dict(policy_hidden_layer_sizes=(8,), value_hidden_layer_sizes=(8,))
if kind == "flat":
    env = bw.FlatObservation(env)
    net = functools.partial(ppo_networks.make_ppo_networks, **small)
else:
    env = bw.PixelsObservation(env)
    net = functools.partial(
        networks_vision.make_ppo_networks_vision, **small,
        cnn_output_channels=(4,), cnn_kernel_size=(3,), cnn_stride=(2,),
    )
progress = []

def show(step, metrics):
    m = {k.split("/")[-1]: round(float(v), 5) for k, v in metrics.items()}
    progress.append((step, m))
    print("ppo step", step, " ".join(f"{k}={v}" for k, v in sorted(m.items())), flush=True)

t = time.time()
# 2 worlds, 2-step unrolls, one minibatch of 2: 4 env steps an update, 2 updates for 8 steps.
make_policy, params, metrics = bw.ppo_train(
    env, num_timesteps=8, episode_length=6, num_envs=2, batch_size=2, num_minibatches=1,
    unroll_length=2, num_updates_per_batch=1, num_evals=2, run_evals=False, seed=0,
    network_factory=net, progress_fn=show,
)
seconds = time.time() - t
if kind == "flat":
    obs = jnp.zeros(env.observation_size)
else:
    obs = {k: jnp.zeros(shape) for k, shape in env.observation_size.items()}
action, _ = make_policy(params, deterministic=True)(obs, jax.random.PRNGKey(1))
print("RESULT", json.dumps({
    "progress": progress, "seconds": seconds, "action": [float(a) for a in action],
}))
"""


def _ppo(kind: str) -> dict:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} --xla_backend_optimization_level=0".strip()
    out = subprocess.run(
        [sys.executable, "-c", PPO_CODE, kind],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=540,
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    print(out.stdout)  # brax's progress, shown by pytest -s or on failure
    lines = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT ")]
    assert len(lines) == 1, out.stdout
    return json.loads(lines[0][len("RESULT ") :])


def _check(res: dict):
    # One progress report after the epoch: at least the 8 env steps asked for, finite losses.
    (step, m), *more = res["progress"]
    assert not more and step >= 8
    for k in ("policy_loss", "v_loss", "entropy_loss", "total_loss"):
        assert np.isfinite(m[k]), (k, m)
    assert m["v_loss"] > 0  # the value function was fitted to something
    # The trained policy's action for one world's observation: one push, f32[4] in [-1, 1].
    assert len(res["action"]) == 4 and all(-1 <= a <= 1 for a in res["action"])


def test_brax_ppo_trains_on_clutter_env():
    """brax's PPO (MLP networks) on FlatObservation(ClutterEnv), 2 worlds, two updates."""
    _check(_ppo("flat"))


@pytest.mark.slow
def test_brax_vision_ppo_trains_on_pixels():
    """brax's vision PPO (`make_ppo_networks_vision`, a one-layer CNN) on
    PixelsObservation(ClutterEnv): the image reaches the CNN as "pixels/view"."""
    _check(_ppo("vision"))
