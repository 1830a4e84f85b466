"""ClutterEnv for brax's own agents: observations in the forms their networks take.

ClutterEnv's observation is an image f32[r, r, c] and its `observation_size` the tuple (r, r, c).
brax's MLP networks take a vector (`observation_size` an int): given the image they treat its
first axes as batch axes and give every world an f32[r, r, 4] action. Its vision networks take a
dict whose image entries have keys that start "pixels/". So:

  FlatObservation(env)    obs f32[r * r * c], observation_size r * r * c (brax's MLP PPO)
  PixelsObservation(env)  obs {"pixels/view": f32[r, r, c]}, observation_size
                          {"pixels/view": (r, r, c)} (brax's vision PPO, `make_ppo_networks_vision`)
  ResetInStep(env)        reset is `init_state` (no physics): brax compiles the physics once

ClutterEnv resets itself: the step after an episode ends draws a fresh arrangement. brax's
AutoResetWrapper would instead put the first state's physics and image back wherever its
EpisodeWrapper ends an episode at `episode_length`, under the counters of the episode that goes
on. `wrap_for_training`, passed to brax's trainers as `wrap_env_fn`, keeps the env's own resets
and makes a time limit end the env's episode too. `ppo_train` runs brax's PPO with both, under
`jax_compat` (brax 0.14.2, the newest release, calls `jax.device_put_replicated`, which jax 0.10
removed).

    env = FlatObservation(ResetInStep(ClutterEnv(cfg)))
    make_policy, params, metrics = ppo_train(env, num_timesteps=..., episode_length=..., ...)
"""

from __future__ import annotations

import contextlib
import math

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State, Wrapper
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from mjx_clutter.env import replace_world, world_info

PIXELS_KEY = "pixels/view"
"""The observation key of `PixelsObservation` (brax's vision networks read keys "pixels/...")."""


def _image_shape(env: Env) -> tuple[int, int, int]:
    shape = env.observation_size
    if not (isinstance(shape, tuple) and len(shape) == 3):
        raise TypeError(f"expected an env with an image observation (r, r, c), got {shape!r}")
    return shape


class FlatObservation(Wrapper):
    """The env with its image observation f32[..., r, r, c] flattened to f32[..., r * r * c]."""

    def __init__(self, env: Env):
        super().__init__(env)
        self._shape = _image_shape(env)

    @property
    def observation_size(self) -> int:
        """r * r * c: the length of the observation vector."""
        return math.prod(self._shape)

    def _flat(self, state: State) -> State:
        obs = state.obs
        return state.replace(obs=obs.reshape(*obs.shape[: obs.ndim - 3], -1))

    def reset(self, rng: jax.Array) -> State:
        """The env's reset, its observation flattened."""
        return self._flat(self.env.reset(rng))

    def step(self, state: State, action: jax.Array) -> State:
        """The env's step (action f32[4] in [-1, 1]), its observation flattened."""
        return self._flat(self.env.step(state, action))


class PixelsObservation(Wrapper):
    """The env with its image observation f32[..., r, r, c] as {PIXELS_KEY: the image}."""

    def __init__(self, env: Env, key: str = PIXELS_KEY):
        super().__init__(env)
        if not key.startswith("pixels/"):
            raise ValueError(f"brax's vision networks read keys 'pixels/...', got {key!r}")
        self._shape = _image_shape(env)
        self._key = key

    @property
    def observation_size(self) -> dict[str, tuple[int, int, int]]:
        """{key: (r, r, c)}."""
        return {self._key: self._shape}

    def reset(self, rng: jax.Array) -> State:
        """The env's reset, its observation in a dict."""
        state = self.env.reset(rng)
        return state.replace(obs={self._key: state.obs})

    def step(self, state: State, action: jax.Array) -> State:
        """The env's step (action f32[4] in [-1, 1]); it is given the image, not the dict."""
        state = self.env.step(state.replace(obs=state.obs[self._key]), action)
        return state.replace(obs={self._key: state.obs})


class ResetInStep(Wrapper):
    """The env (ClutterEnv) with `reset` its `init_state`: no physics, obs all zero, and the
    first `step` is the reset step that drops the first arrangement (reward 0, action unused).
    A trainer that compiles reset and step apart (brax's do) then compiles the physics once."""

    def reset(self, rng: jax.Array) -> State:
        """`init_state(rng)` of the env."""
        return self.env.init_state(rng)


class OwnResetWrapper(Wrapper):
    """brax's AutoResetWrapper for an env that resets itself (ClutterEnv): the step after
    `done` is the env's own reset step, and an episode that EpisodeWrapper ends at its length
    ends the env's episode too (its `WorldInfo.needs_reset`), so that the next step draws afresh
    instead of going on under counters that have started again."""

    def reset(self, rng: jax.Array) -> State:
        """The inner env's reset."""
        return self.env.reset(rng)

    def step(self, state: State, action: jax.Array) -> State:
        """A step; a world that was `done` restarts its step count and its episode."""
        done = state.done.astype(bool)
        info = dict(state.info)
        if "steps" in info:
            info["steps"] = jnp.where(done, jnp.zeros_like(info["steps"]), info["steps"])
        state = state.replace(done=jnp.zeros_like(state.done), info=info)
        state = replace_world(state, needs_reset=world_info(state).needs_reset | done)
        return self.env.step(state, action)


def wrap_for_training(
    env: Env, episode_length: int = 1000, action_repeat: int = 1, randomization_fn=None
) -> Wrapper:
    """brax's training wrappers for ClutterEnv (`wrap_env_fn` of brax's trainers): vmap over
    worlds, EpisodeWrapper's time limit (`episode_length` steps), `OwnResetWrapper`."""
    if randomization_fn is not None:
        raise ValueError("wrap_for_training: ClutterEnv takes no domain randomisation")
    return OwnResetWrapper(EpisodeWrapper(VmapWrapper(env), episode_length, action_repeat))


def _device_put_replicated(x, devices):
    """`jax.device_put_replicated` of jax < 0.10: every leaf stacked once per device along a
    new leading axis, sharded over `devices` (one slice each)."""
    mesh = jax.sharding.Mesh(np.array(devices), ("d",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("d"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)


@contextlib.contextmanager
def jax_compat():
    """Within it, `jax.device_put_replicated` exists where this jax removed it (jax 0.10), as
    brax 0.14.2's trainers call it; a jax that has it is left alone."""
    # jax 0.10 answers the removed name through a module __getattr__ that raises.
    try:
        jax.device_put_replicated  # noqa: B018
    except AttributeError:
        pass
    else:
        yield
        return
    jax.device_put_replicated = _device_put_replicated
    try:
        yield
    finally:
        del jax.device_put_replicated


def ppo_train(environment: Env, **kwargs):
    """brax's PPO (`brax.training.agents.ppo.train.train`, its arguments) on a wrapped
    ClutterEnv, with `wrap_for_training` unless `wrap_env_fn` is given, under `jax_compat`.

    Returns brax's (make_policy, params, metrics).
    """
    from brax.training.agents.ppo import train as ppo

    kwargs.setdefault("wrap_env_fn", wrap_for_training)
    with jax_compat():
        return ppo.train(environment, **kwargs)
