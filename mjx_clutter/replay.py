"""Device-resident replay buffer of push transitions: a pure-functional pytree, jittable.

`ReplayBuffer` is a `flax.struct.dataclass` of fixed-capacity arrays plus an insert position and
a fill count. `insert(buf, batch, mask)` writes only the rows of a batch whose mask is True
(the env's `WorldInfo.is_push`: grasp decisions are not TD3 transitions), in order, at consecutive
slots from the insert position with wraparound (FIFO: the oldest rows are overwritten once full).
Shapes never depend on the mask: each row's slot is the exclusive cumulative sum of the mask,
masked-out rows are sent to an out-of-range slot and dropped by the scatter (`mode="drop"`).
`sample(buf, rng, batch_size)` draws rows uniformly, with replacement, from the filled part.

Several devices (`axis_name`, inside `shard_map`): the buffer is one global FIFO whose rows are
split into equal blocks, device d holding rows [d n, (d + 1) n); pos and size are global and
replicated. `insert` writes each stored row on the device that holds its global slot and
`sample` draws the global indices, so the global buffer and the minibatch are the one-device
ones (see their docstrings for the cost).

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

from mjx_clutter import sharding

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


def insert(
    buf: ReplayBuffer, batch: Transition, mask: jnp.ndarray, *, axis_name: str | None = None
) -> ReplayBuffer:
    """Write the rows of `batch` where `mask` is True; fixed shapes, jittable.

    Args:
      buf: the buffer (capacity N).
      batch: `Transition` with leading axis B (B <= N), observations f32[B, H, W, C].
      mask: bool[B], rows to store (the env's `WorldInfo.is_push`).
      axis_name: inside `shard_map` over D devices: `buf` is this device's block of rows
        [d n, (d + 1) n) of one global buffer of N = D n rows (its `pos` and `size` are the
        global ones, equal on every device) and `batch`, `mask` are this device's rows of a
        global batch of D B rows. Every device gathers the whole batch, encoded (2 bytes a
        height pixel), and writes the rows whose global slot falls in its block: the global
        buffer is, row for row, the one that one device would hold.

    Returns:
      The buffer with the k = sum(mask) rows written, in batch order, at rows
      pos, pos+1, ... (mod N); pos advanced by k (mod N), size = min(size + k, N).
    """
    enc = batch.replace(obs=encode_obs(batch.obs), next_obs=encode_obs(batch.next_obs))
    n = buf.capacity  # rows held here
    n_all, row0 = n, 0  # rows of the global buffer, first global row held here
    if axis_name is not None:
        # Bools travel as uint8 (not every collective backend takes them); `put` casts back.
        enc = enc.replace(done=enc.done.astype(jnp.uint8))
        enc, mask = jax.lax.all_gather((enc, mask.astype(jnp.uint8)), axis_name, tiled=True)
        mask = mask.astype(bool)
        n_all = n * sharding.axis_size(axis_name)
        row0 = jax.lax.axis_index(axis_name) * n
    b = mask.shape[0]
    if b > n_all:
        raise ValueError(f"replay.insert: batch of {b} rows exceeds the capacity {n_all}")
    m = mask.astype(jnp.int32)
    offset = jnp.cumsum(m) - m  # slot of each stored row among this batch's stored rows
    local = (buf.pos + offset) % n_all - row0
    # n is out of range: dropped (rows not stored, or stored in another device's block)
    idx = jnp.where(mask & (local >= 0) & (local < n), local, n)

    def put(dst, src):
        return dst.at[idx].set(src.astype(dst.dtype), mode="drop")

    k = m.sum()
    return buf.replace(
        obs=jax.tree.map(put, buf.obs, enc.obs),
        next_obs=jax.tree.map(put, buf.next_obs, enc.next_obs),
        action=put(buf.action, enc.action),
        reward=put(buf.reward, enc.reward),
        done=put(buf.done, enc.done),
        pos=((buf.pos + k) % n_all).astype(jnp.int32),
        size=jnp.minimum(buf.size + k, n_all).astype(jnp.int32),
    )


def _take(buf: ReplayBuffer, idx: jnp.ndarray) -> Transition:
    """Rows `idx` i32[B] of `buf`, observations decoded to f32."""
    take = lambda x: jnp.take(x, idx, axis=0)  # noqa: E731
    return Transition(
        obs=decode_obs(jax.tree.map(take, buf.obs)),
        action=take(buf.action),
        reward=take(buf.reward),
        next_obs=decode_obs(jax.tree.map(take, buf.next_obs)),
        done=take(buf.done),
    )


def sample(
    buf: ReplayBuffer, rng: jax.Array, batch_size: int, *, axis_name: str | None = None
) -> Transition:
    """Uniform sample with replacement of `batch_size` rows from the filled part.

    Returns a `Transition` with decoded f32 observations [batch_size, H, W, C]. On an empty
    buffer it returns row 0 (zeros) repeatedly; callers gate updates on `buf.size`.

    With `axis_name` (inside `shard_map` over D devices, `buf` one block of a global buffer as
    in `insert`): the global row indices are drawn from `rng` exactly as one device draws them;
    each device reads the drawn rows that it holds (zeros elsewhere) and a `psum_scatter`
    leaves device d with minibatch rows [d b, (d + 1) b), b = batch_size / D: together the
    devices hold the one-device minibatch, and what crosses devices is the minibatch (decoded,
    f32), never the buffer.
    """
    idx = jax.random.randint(rng, (batch_size,), 0, jnp.maximum(buf.size, 1))
    if axis_name is None:
        return _take(buf, idx)
    k = sharding.axis_size(axis_name)
    if batch_size % k:
        raise ValueError(f"replay.sample: batch_size {batch_size} does not split over {k}")
    n = buf.capacity
    local = idx - jax.lax.axis_index(axis_name) * n
    own = (local >= 0) & (local < n)
    rows = _take(buf, jnp.where(own, local, 0))
    rows = rows.replace(done=rows.done.astype(jnp.int32))  # summed below: no bool psum

    def mine(x):  # x + 0 is exact, so the sum over devices is the owner's row, bit for bit
        return jnp.where(own.reshape((-1,) + (1,) * (x.ndim - 1)), x, jnp.zeros_like(x))

    rows = jax.tree.map(mine, rows)
    rows = jax.lax.psum_scatter(rows, axis_name, scatter_dimension=0, tiled=True)
    return rows.replace(done=rows.done.astype(bool))
