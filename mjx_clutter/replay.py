"""Device-resident replay buffer of push transitions: a pure-functional pytree, jittable.

`ReplayBuffer` is a `flax.struct.dataclass` of fixed-capacity arrays plus an insert position and
a fill count. `insert(buf, batch, mask)` writes only the rows of a batch whose mask is True
(the env's `info["is_push"]`: grasp decisions are not TD3 transitions), in order, at consecutive
slots from the insert position with wraparound (FIFO: the oldest rows are overwritten once full).
Shapes never depend on the mask: each row's slot is the exclusive cumulative sum of the mask,
masked-out rows are sent to an out-of-range slot and dropped by the scatter (`mode="drop"`).
`sample(buf, rng, batch_size)` draws rows uniformly, with replacement, from the filled part.

Compact storage. Observations are stored encoded and decoded on sampling:
- heights (m) as uint16 in units of `HEIGHT_UNIT` = 0.1 mm (range 0-6.5535 m, clipped; error at
  most 0.05 mm, far below the 4.8 mm pixel of the 84x84 map);
- RGB in [0, 1] as uint8 (round(255 x); error at most 1/510);
- any other channel count as float16.
The channel layout is `networks.OBS_LAYOUT` (C=1 height, C=3 RGB, C=4 RGB then height).

Bytes per transition (84x84, action 4 x f32, reward f32, done bool; obs and next obs both
stored, since pushes are not consecutive decisions: grasps happen between them):
- depth (C=1): 2 x 84*84*2 + 16 + 4 + 1 = 28,245 B  -> 80 GB holds about 2.83 M transitions;
- RGB   (C=3): 2 x 84*84*3 + 21        = 42,357 B  -> about 1.89 M;
- RGBD  (C=4): 2 x 84*84*5 + 21        = 70,581 B  -> about 1.13 M.
(`bytes_per_transition` computes these; leave some GB for networks and the env's worlds.) The
default `TD3Config.buffer_size` of 100k depth transitions is 2.8 GB.

Why not brax's `brax.training.replay_buffers.UniformSamplingQueue`:
- it inserts whole batches; we need to store only the rows that were pushes (a data-dependent
  count), and its insert has no mask;
- it flattens every transition with `ravel_pytree` into one array of one dtype, so uint16 /
  uint8 observations beside f32 actions would all be promoted to f32 (2-4x the memory);
- on wraparound it `jnp.roll`s the whole buffer (a copy of every byte, many GB here), where a
  scatter at wrapped indices touches only the new rows;
- its `insert` keeps a Python-side size count (`check_can_insert`), so it is not a pure function
  of its state.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

HEIGHT_UNIT = 1e-4
"""Metres per uint16 step of a stored height (0.1 mm)."""

_U16_MAX = 65535


@struct.dataclass
class Transition:
    """One push (or a batch of them, with a leading axis).

    obs:      f32[..., H, W, C] policy observation before the push.
    action:   f32[..., A] the action taken, in [-1, 1].
    reward:   f32[...] the push's reward.
    next_obs: f32[..., H, W, C] observation returned by the push's env step.
    done:     bool[...] the env's episode end after the push (no bootstrap when True).
    """

    obs: jnp.ndarray
    action: jnp.ndarray
    reward: jnp.ndarray
    next_obs: jnp.ndarray
    done: jnp.ndarray


@struct.dataclass
class ReplayBuffer:
    """Fixed-capacity FIFO of transitions, N = capacity rows.

    obs, next_obs: dict of encoded observation parts, each [N, H, W, c]: "height" uint16,
                   "rgb" uint8, or "raw" float16.
    action: f32[N, A]; reward: f32[N]; done: bool[N].
    pos: i32[] next row to write; size: i32[] rows filled (<= N).
    """

    obs: dict[str, jnp.ndarray]
    next_obs: dict[str, jnp.ndarray]
    action: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    pos: jnp.ndarray
    size: jnp.ndarray

    @property
    def capacity(self) -> int:
        return self.action.shape[0]


def _parts(channels: int) -> list[tuple[str, int, Any]]:
    """(name, channels, dtype) of the encoded parts, in channel order."""
    if channels == 1:
        return [("height", 1, jnp.uint16)]
    if channels == 3:
        return [("rgb", 3, jnp.uint8)]
    if channels == 4:
        return [("rgb", 3, jnp.uint8), ("height", 1, jnp.uint16)]
    return [("raw", channels, jnp.float16)]


def encode_obs(obs: jnp.ndarray) -> dict[str, jnp.ndarray]:
    """f32[..., H, W, C] -> dict of compact parts (see module docstring)."""
    out, start = {}, 0
    for name, c, dtype in _parts(obs.shape[-1]):
        x = obs[..., start : start + c]
        start += c
        if name == "height":
            x = jnp.clip(jnp.round(x / HEIGHT_UNIT), 0, _U16_MAX)
        elif name == "rgb":
            x = jnp.clip(jnp.round(x * 255.0), 0, 255)
        out[name] = x.astype(dtype)
    return out


def decode_obs(parts: dict[str, jnp.ndarray]) -> jnp.ndarray:
    """Inverse of `encode_obs` (within quantisation): dict -> f32[..., H, W, C]."""
    if "raw" in parts:
        return parts["raw"].astype(jnp.float32)
    xs = []
    if "rgb" in parts:
        xs.append(parts["rgb"].astype(jnp.float32) / 255.0)
    if "height" in parts:
        xs.append(parts["height"].astype(jnp.float32) * HEIGHT_UNIT)
    return xs[0] if len(xs) == 1 else jnp.concatenate(xs, axis=-1)


def bytes_per_transition(obs_shape: tuple[int, ...], action_dim: int = 4) -> int:
    """Stored bytes of one transition for observations f32[*obs_shape] (H, W, C)."""
    *hw, c = obs_shape
    pix = int(np.prod(hw))
    obs_b = sum(pix * pc * jnp.dtype(dt).itemsize for _, pc, dt in _parts(c))
    return 2 * obs_b + 4 * action_dim + 4 + 1


def init(capacity: int, obs_shape: tuple[int, ...], action_dim: int = 4) -> ReplayBuffer:
    """An empty buffer of `capacity` rows for observations of shape (H, W, C)."""
    obs_shape = tuple(int(s) for s in obs_shape)
    parts = {
        name: jnp.zeros((capacity, *obs_shape[:-1], c), dt) for name, c, dt in _parts(obs_shape[-1])
    }
    return ReplayBuffer(
        obs=parts,
        next_obs=jax.tree.map(jnp.zeros_like, parts),
        action=jnp.zeros((capacity, action_dim), jnp.float32),
        reward=jnp.zeros((capacity,), jnp.float32),
        done=jnp.zeros((capacity,), bool),
        pos=jnp.zeros((), jnp.int32),
        size=jnp.zeros((), jnp.int32),
    )


def insert(buf: ReplayBuffer, batch: Transition, mask: jnp.ndarray) -> ReplayBuffer:
    """Write the rows of `batch` where `mask` is True; fixed shapes, jittable.

    Args:
      buf: the buffer (capacity N).
      batch: `Transition` with leading axis B (B <= N), observations f32[B, H, W, C].
      mask: bool[B], rows to store (the env's `info["is_push"]`).

    Returns:
      The buffer with the k = sum(mask) rows written, in batch order, at rows
      pos, pos+1, ... (mod N); pos advanced by k (mod N), size = min(size + k, N).
    """
    n = buf.capacity
    b = mask.shape[0]
    if b > n:
        raise ValueError(f"replay.insert: batch of {b} rows exceeds the capacity {n}")
    m = mask.astype(jnp.int32)
    offset = jnp.cumsum(m) - m  # slot of each stored row among this batch's stored rows
    idx = jnp.where(mask, (buf.pos + offset) % n, n)  # n is out of range: dropped

    def put(dst, src):
        return dst.at[idx].set(src.astype(dst.dtype), mode="drop")

    k = m.sum()
    return buf.replace(
        obs=jax.tree.map(put, buf.obs, encode_obs(batch.obs)),
        next_obs=jax.tree.map(put, buf.next_obs, encode_obs(batch.next_obs)),
        action=put(buf.action, batch.action),
        reward=put(buf.reward, batch.reward),
        done=put(buf.done, batch.done),
        pos=((buf.pos + k) % n).astype(jnp.int32),
        size=jnp.minimum(buf.size + k, n).astype(jnp.int32),
    )


def sample(buf: ReplayBuffer, rng: jax.Array, batch_size: int) -> Transition:
    """Uniform sample with replacement of `batch_size` rows from the filled part.

    Returns a `Transition` with decoded f32 observations [batch_size, H, W, C]. On an empty
    buffer it returns row 0 (zeros) repeatedly; callers gate updates on `buf.size`.
    """
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buf.size, 1))
    take = lambda x: jnp.take(x, idx, axis=0)  # noqa: E731
    return Transition(
        obs=decode_obs(jax.tree.map(take, buf.obs)),
        action=take(buf.action),
        reward=take(buf.reward),
        next_obs=decode_obs(jax.tree.map(take, buf.next_obs)),
        done=take(buf.done),
    )
