"""The table's symmetries, for replay augmentation and the push chooser: turn or mirror a push
and its images together.

The square table, its centred push zone, the top-down orthographic camera and the blocks are
unchanged by the 8 symmetries of a square (4 quarter turns about the table's centre, each with or
without the mirror x -> -x). A push, turned by one of them, is another push on the turned
clutter with the same outcome: the same reward (a grasp found, the pixels changed) and the same
episode end. So each replayed transition can be trained on in any of the 8 orientations. A
policy whose pushes all went to one side (the paper's a3 picks the side) then still has critics
that have seen every side.

Element g = (k, m) of the group: first the mirror (x, y) -> (-x, y) when m, then k quarter turns
counter-clockwise (x, y) -> (-y, x). On an action (a1, a2, a3, a4) (`primitives.action_to_push`):
(a1, a2) is the start in push-zone units (the zone is a centred square, so it turns as table
points do), the direction theta turns to pi - theta (mirror) and + k pi / 2, and is encoded back
into a side (the sign of a3, |a3| kept) and a4. On an image f32[H, W, C] with rows along -y and
columns along +x (`render`): the same map of pixel centres.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import primitives as prim

GROUPS = {
    "none": ((0, False),),
    "mirror": ((0, False), (0, True)),
    "d4": tuple((k, m) for m in (False, True) for k in range(4)),
}
"""The groups named in `config.SYMMETRY_GROUPS` (replay augmentation, `TD3Config.augment`;
the push chooser, `ChooserConfig.symmetries`) and their elements as (quarter turns, mirror):
none; the mirror x -> -x alone (which swaps the two sides of a3); all 8 symmetries of the
square."""


def check_group(group: str, who: str) -> None:
    """Raise ValueError, naming `who`, unless `group` is one of `GROUPS`."""
    if group not in GROUPS:
        raise ValueError(f"{who}: group must be one of {sorted(GROUPS)}, got {group!r}")


def pixel_permutation(h: int, w: int, k: int, mirror: bool) -> np.ndarray:
    """int[h * w]: for each pixel of the transformed image, the flat index of its source pixel
    (for square images when k is odd). Rows run along -y, columns along +x."""
    if k % 2 and h != w:
        raise ValueError("pixel_permutation: quarter turns need a square image")
    idx = np.arange(h * w).reshape(h, w)
    if mirror:
        idx = idx[:, ::-1]  # x -> -x flips the columns
    # np.rot90 turns the array counter-clockwise as drawn (row 0 on top, +y up): a CCW turn of
    # the table.
    return np.rot90(idx, k).reshape(-1).copy()


def _permutations(h: int, w: int, elements) -> np.ndarray:
    """int[G, h * w]: `pixel_permutation` of each (k, mirror) element, in order."""
    return np.stack([pixel_permutation(h, w, k, m) for k, m in elements])


def transform_action(action: jax.Array, k: jax.Array, mirror: jax.Array) -> jax.Array:
    """One action f32[4] in [-1, 1] under element (k quarter turns, mirror) of the group.

    Returns f32[4]: the start (a1, a2) turned as a table point, the direction theta mirrored
    (pi - theta) then turned by k pi / 2, and re-encoded: a3 keeps its magnitude and takes the
    new side's sign, a4 the angle within that side.
    """
    a = jnp.clip(action, -1.0, 1.0)
    x, y = jnp.where(mirror, -a[0], a[0]), a[1]
    theta = prim.action_direction(a)
    theta = jnp.where(mirror, jnp.pi - theta, theta) + k * jnp.pi / 2
    for j in range(1, 4):  # (x, y) -> (-y, x), k times
        turn = k >= j
        x, y = jnp.where(turn, -y, x), jnp.where(turn, x, y)
    a34 = prim.direction_to_action(theta, jnp.abs(a[2]))
    return jnp.stack([x, y, a34[0], a34[1]]).astype(action.dtype)


def inverse(k: int, mirror: bool) -> tuple[int, bool]:
    """The element undoing (k quarter turns, mirror): a mirror-then-turn is its own inverse
    (R^k M R^k M = 1, as M R M = R^-1); a turn alone is undone by 4 - k turns."""
    return (k, True) if mirror else ((4 - k) % 4, False)


def turned_images(obs: jax.Array, group: str) -> jax.Array:
    """f32[G, B, H, W, C]: the images obs f32[B, H, W, C] turned by each element of `group`
    (`GROUPS`, in its order; the first is the identity)."""
    b, h, w, c = obs.shape
    perms = _permutations(h, w, GROUPS[group])
    flat = obs.reshape(b, h * w, c)
    return jnp.stack([flat[:, p].reshape(b, h, w, c) for p in perms])


def untransform_actions(actions: jax.Array, group: str) -> jax.Array:
    """Actions f32[G, B, 4], row g chosen on images turned by element g of `group`
    (`turned_images`), turned back into the table's own frame: f32[G, B, 4]."""
    inv = [inverse(k, m) for k, m in GROUPS[group]]
    ks = jnp.asarray([k for k, _ in inv], jnp.int32)
    ms = jnp.asarray([m for _, m in inv])
    per_row = jax.vmap(transform_action, in_axes=(0, None, None))
    return jax.vmap(per_row)(actions, ks, ms)


def augment(batch, rng: jax.Array, group: str):
    """A replay minibatch with each row turned by its own random element of `group`.

    Args:
      batch: `replay.Transition` with obs / next_obs f32[B, H, W, C] and action f32[B, 4].
      rng: key of the draw.
      group: "none" (batch returned as is), "mirror" or "d4" (`GROUPS`).
    Returns:
      The Transition, obs, next_obs and action transformed alike; reward and done as they were.
    """
    check_group(group, "augment")
    els = GROUPS[group]
    if len(els) == 1:
        return batch
    b, h, w, c = batch.obs.shape
    perms = jnp.asarray(_permutations(h, w, els))
    ks = jnp.asarray([k for k, _ in els], jnp.int32)
    ms = jnp.asarray([m for _, m in els])
    g = jax.random.randint(rng, (b,), 0, len(els))

    def image(o, p):
        return o.reshape(h * w, c)[p].reshape(h, w, c)

    p = perms[g]
    return batch.replace(
        obs=jax.vmap(image)(batch.obs, p),
        next_obs=jax.vmap(image)(batch.next_obs, p),
        action=jax.vmap(transform_action)(batch.action, ks[g], ms[g]),
    )
