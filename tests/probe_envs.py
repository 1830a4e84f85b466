"""Probe environment with a known value function for the TD3 tests (rejax-style probe).

A single-world brax `Env`, batched with `VmapWrapper`, that follows the clutter env's contract
(`td3`'s module docstring): `is_push` in the pytree at `info[env.INFO_KEY]`, self-reset on the
step after `done` (that step is not a push and its action is ignored), and `episode_end` /
`episode` per-episode figures beside it.

`ContextBandit`: every episode is one push (done after it), then a reset step.
- The observation shows one 6 cm block: upper-left quadrant (context c = 0) or lower-right
  (c = 1), drawn at random per episode, on 0-2 mm of random height noise.
- The push's reward is r(a, c) = 1 - sum_i w (a_i - a*_i(c))^2 with a*(0) = (0.4, -0.3, 0.5, -0.2)
  and a*(1) = (-0.4, -0.3, 0.5, -0.2): smooth, maximum 1 at a*(c).
So the true Q(s, a) = r(a, c) for every action (done: no bootstrap), and the greedy action is
a*(c): the policy must read the image (a1 flips with the block's side) and set a3 exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from flax import struct

from mjx_clutter.env import INFO_KEY

A_STAR = ((0.4, -0.3, 0.5, -0.2), (-0.4, -0.3, 0.5, -0.2))
W = 0.5
BLOCK = 0.06
NOISE = 0.002


def reward(action: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
    """r(a, c): f32[..., 4], i32[...] -> f32[...]."""
    d = action - jnp.asarray(A_STAR)[context]
    return 1.0 - W * jnp.sum(d**2, axis=-1)


def probe_obs(rng: jax.Array, context: jnp.ndarray, side: int = 84, channels: int = 1):
    """f32[side, side, channels] heights (m): a BLOCK-high square in the context's quadrant."""
    h = NOISE * jax.random.uniform(rng, (side, side, 1))
    block = jnp.zeros((side, side, 1)).at[: side // 2, : side // 2].set(BLOCK)
    h = h + jnp.where(context == 0, block, block[::-1, ::-1])
    return jnp.broadcast_to(h, (side, side, channels)).astype(jnp.float32)


@struct.dataclass
class ProbeInfo:
    """A probe world's info (`info[INFO_KEY]`)."""

    rng: jax.Array
    """The world's key, split at every step."""
    context: jax.Array
    """i32[]: the current episode's context c."""
    is_push: jax.Array
    """bool[]: the last step pushed."""
    episode_end: jax.Array
    """bool[]: the episode ended on the last step (every push ends one)."""
    episode: dict
    """f32[] figures of the ended episode: "return" and "pushes"."""


class ContextBandit(Env):
    """See the module docstring. `step_traces` counts Python traces of `step`."""

    def __init__(self, side: int = 84, channels: int = 1):
        self.side = side
        self.channels = channels
        self.step_traces = 0

    def reward(self, action: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
        return reward(action, context)

    def _fresh(self, rng: jax.Array):
        rng, k_c, k_o = jax.random.split(rng, 3)
        c = jax.random.bernoulli(k_c).astype(jnp.int32)
        return rng, c, probe_obs(k_o, c, self.side, self.channels)

    def reset(self, rng: jax.Array) -> State:
        rng, c, obs = self._fresh(rng)
        f0 = jnp.zeros((), jnp.float32)
        no = jnp.zeros((), bool)
        info = ProbeInfo(rng, c, no, no, {"return": f0, "pushes": f0})
        return State(None, obs, f0, jnp.zeros((), bool), {}, {INFO_KEY: info})

    def step(self, state: State, action: jnp.ndarray) -> State:
        self.step_traces += 1
        was_done = state.done
        w = state.info[INFO_KEY]
        rng, c_new, obs_new = self._fresh(w.rng)
        r = jnp.where(was_done, 0.0, self.reward(action, w.context)).astype(jnp.float32)
        push = ~was_done
        episode = {"return": r, "pushes": push.astype(jnp.float32)}
        info = ProbeInfo(rng, jnp.where(was_done, c_new, w.context), push, push, episode)
        # After the push the image is taken again (a fresh draw; it is never bootstrapped from).
        return State(None, obs_new, r, push, {}, {**state.info, INFO_KEY: info})

    @property
    def observation_size(self):
        return (self.side, self.side, self.channels)

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "probe"


BROAD = (-0.5, -0.5)
NARROW = (0.6, 0.6)
NARROW_RADIUS = 0.45


def two_peak_reward(action: jnp.ndarray) -> jnp.ndarray:
    """f32[..., 4] -> f32[...]: the larger of a broad hill of height 0.5 at (a1, a2) = BROAD and
    a narrow cone of height 1 and radius NARROW_RADIUS at NARROW (about 16% of uniform random
    actions land on it); a3 and a4 do not matter."""
    xy = action[..., :2]
    broad = 0.5 - 0.25 * jnp.sum((xy - jnp.asarray(BROAD)) ** 2, axis=-1)
    d2 = jnp.sum((xy - jnp.asarray(NARROW)) ** 2, axis=-1)
    return jnp.maximum(broad, 1.0 - d2 / NARROW_RADIUS**2)


class TwoPeakBandit(ContextBandit):
    """ContextBandit's episodes and images with `two_peak_reward`, the same in both contexts:
    the true Q is the reward, its maximum 1 anywhere in a3, a4 at (a1, a2) = NARROW. A policy
    that climbs the critic's gradient from the middle of the action square meets the broad
    hill's slope (0.5 at its top) first."""

    def reward(self, action: jnp.ndarray, context: jnp.ndarray) -> jnp.ndarray:
        return two_peak_reward(action)
