"""Jittable morphology grasp detector: the paper's Algorithm 1 in pure JAX.

Pipeline on one height map (metres above the table), all shapes fixed, no host callbacks:

1. binary = height > threshold;
2. connected-component labelling by label propagation with hooking and pointer jumping under a
   `lax.while_loop` with a static round cap (`label_components`);
3. keep at most `max_regions` regions, the largest by pixel count;
4. per region, the leftmost and rightmost pixel of every row (they contain every hull vertex), the
   convex hull of those points by an exact slope test (on a CPU within 16-row blocks first, then
   among the blocks' vertices, `_chain_vertices`; elsewhere every row against every other,
   `_chain_vertices_pairwise`: `GraspConfig.hull`), and the minimum-area rectangle of the hull
   by rotating calipers over the hull edges (equivalent to
   `cv2.minAreaRect(cv2.convexHull(points))`, points the (column, row) of the region's pixels);
5. the grasp line crosses the rectangle's short side through its centre; validity of the fingertip
   landing patches, then the shortest valid width below delta.

Pixel coordinates are OpenCV's: x = column, y = row, integer values are pixel centres. Angles are
radians in pixel coordinates (x right, y down), wrapped to [-pi/2, pi/2) since the two fingers are
symmetric. The OpenCV reference lives in tests/test_grasp.py only.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from jax import lax

from mjx_clutter.config import GraspConfig
from mjx_clutter.render import pixel_angle_to_yaw, pixel_to_table


@struct.dataclass
class Regions:
    """Per-region results, K = cfg.max_regions slots ordered by pixel count (largest first).

    Empty slots have present False and zeros elsewhere.
    """

    present: jnp.ndarray
    """bool[K]: the slot holds a region."""
    root: jnp.ndarray
    """i32[K]: raster index (row * W + column) of the region's first pixel; -1 if empty."""
    size: jnp.ndarray
    """i32[K]: pixel count."""
    center: jnp.ndarray
    """f32[K, 2]: rectangle centre (x = column, y = row), pixels."""
    angle: jnp.ndarray
    """f32[K]: closing direction (along the short side), radians in [-pi/2, pi/2)."""
    width: jnp.ndarray
    """f32[K]: short side as a pixel extent, OpenCV's centre-to-centre span + 1 (pixels)."""
    length: jnp.ndarray
    """f32[K]: long side, span + 1 (pixels)."""
    hull_ok: jnp.ndarray
    """bool[K]: the hull fitted in cfg.max_hull_vertices (else the rectangle is unreliable)."""
    n_hull: jnp.ndarray
    """i32[K]: hull vertices found (may exceed the cap)."""
    valid: jnp.ndarray
    """bool[K]: the fingertip validity rule holds for the grasp across the short side (computed
    in both modes)."""
    valid_turned: jnp.ndarray
    """bool[K]: a near-square region (length - width <= cfg.square_tol_px) whose grasp turned by
    90 degrees (closing along the other side, width = length) is valid; False otherwise."""
    candidate: jnp.ndarray
    """bool[K]: eligible for the final choice under cfg.mode (set by `choose`)."""
    turned: jnp.ndarray
    """bool[K]: the region's grasp is the turned one (invalid across, valid turned; `choose`)."""


@struct.dataclass
class Grasp:
    """The detector's answer for one height map (batch axes lead when vmapped)."""

    found: jnp.ndarray
    """bool[]: a grasp was chosen."""
    center: jnp.ndarray
    """f32[2]: grasp centre (x = column, y = row), pixels; (0, 0) when not found."""
    angle: jnp.ndarray
    """f32[]: fingers' closing direction, radians in pixel coordinates (x right, y down), in
    [-pi/2, pi/2); 0 when not found."""
    width: jnp.ndarray
    """f32[]: object width between the fingers as a pixel extent (span between the outermost
    pixel centres + 1), pixels; 0 when not found."""
    index: jnp.ndarray
    """i32[]: chosen slot of `regions`, -1 when not found."""
    n_regions: jnp.ndarray
    """i32[]: connected regions in the image before the max_regions cap."""
    converged: jnp.ndarray
    """bool[]: labelling reached its fixed point before cfg.label_iters rounds."""
    regions: Regions
    """Per-region rectangles and flags (for debugging and pictures)."""


# --------------------------------------------------------------------------------------------
# Connected components.


def _neighbour_min(lab: jnp.ndarray, fill: int, connectivity: int) -> jnp.ndarray:
    """Min of each pixel's label and its neighbours' (i32[H, W]); off-image counts as `fill`."""
    h, w = lab.shape
    p = jnp.pad(lab, 1, constant_values=fill)
    if connectivity == 8:
        # Separable 3x3 min: columns then rows.
        r = jnp.minimum(jnp.minimum(p[:, :-2], p[:, 1:-1]), p[:, 2:])
        return jnp.minimum(jnp.minimum(r[:-2], r[1:-1]), r[2:])
    m = jnp.minimum(lab, p[:-2, 1 : w + 1])
    m = jnp.minimum(m, p[2:, 1 : w + 1])
    m = jnp.minimum(m, p[1 : h + 1, :-2])
    return jnp.minimum(m, p[1 : h + 1, 2:])


def _propagate(valid, nbr_min, max_iters):
    """Label propagation over a graph of n nodes (raster indices) given its neighbourhood min.

    Every valid node points at a node of its component (a forest of parent pointers, each never
    larger than its node's index). A round: each node takes the smallest label among itself and
    its neighbours and hooks its parent onto it (scatter-min, so a whole tree moves at once),
    then two pointer jumps flatten the trees. At the fixed point (nothing changed) each component
    has one label, its smallest index, because labels only ever copy labels of connected nodes.
    Rounds grow with the depth of tree merging, not with the image size. At the cap the labels are
    still a refinement of the true partition (never merging two components).

    Args:
      valid: bool[n]; nbr_min: i32[n] -> i32[n], the min over each node and its neighbours (n
        for invalid neighbours); max_iters: static cap.
    Returns:
      labels i32[n] (n on invalid nodes), rounds i32[], converged bool[].
    """
    n = valid.shape[0]
    lab0 = jnp.where(valid, jnp.arange(n, dtype=jnp.int32), n)

    def body(state):
        lab, _, it = state
        m = jnp.where(valid, nbr_min(lab), n)
        par = lab
        grand = jnp.where(valid, lab[jnp.minimum(par, n - 1)], n)
        # Hook only when it lowers the parent's pointer: fewer atomics on the GPU.
        tgt = jnp.where(m < grand, par, n)
        new = lab.at[tgt].min(m, mode="drop")
        new = jnp.minimum(new, m)
        for _ in range(2):
            new = jnp.where(valid, new[jnp.minimum(new, n - 1)], n)
        return new, jnp.any(new != lab), it + 1

    lab, changed, it = lax.while_loop(
        lambda s: s[1] & (s[2] < max_iters), body, (lab0, jnp.asarray(True), jnp.asarray(0))
    )
    return lab, it, ~changed


def _shift(a, di, dj, fill):
    """out[i, j] = a[i + di, j + dj], `fill` off the array."""
    h, w = a.shape
    p = jnp.pad(a, 1, constant_values=fill)
    return p[1 + di : 1 + di + h, 1 + dj : 1 + dj + w]


def _block_ids(binary, max_iters):
    """8-connected labelling on 2 x 2 cells: the foreground pixels of a cell are always
    8-connected to each other, so cells form a graph 4x smaller than the pixels' with the same
    components. Two neighbouring cells are joined when some pixel pair across them is adjacent.

    Returns:
      per-pixel ids i32[H, W] (the region's smallest cell index; hb * wb on background), cell
      grid shape (hb, wb), rounds i32[], converged bool[].
    """
    h, w = binary.shape
    b = jnp.pad(binary, ((0, h % 2), (0, w % 2)))
    p00, p01, p10, p11 = b[0::2, 0::2], b[0::2, 1::2], b[1::2, 0::2], b[1::2, 1::2]
    hb, wb = p00.shape
    nb = hb * wb
    fg = p00 | p01 | p10 | p11
    # Joins to the right, down, down-right and down-left neighbour (the other four by symmetry).
    right = (p01 | p11) & _shift(p00 | p10, 0, 1, False)
    down = (p10 | p11) & _shift(p00 | p01, 1, 0, False)
    down_r = p11 & _shift(p00, 1, 1, False)
    down_l = p10 & _shift(p01, 1, -1, False)
    links = (
        (right, 0, 1),
        (_shift(right, 0, -1, False), 0, -1),
        (down, 1, 0),
        (_shift(down, -1, 0, False), -1, 0),
        (down_r, 1, 1),
        (_shift(down_r, -1, -1, False), -1, -1),
        (down_l, 1, -1),
        (_shift(down_l, -1, 1, False), -1, 1),
    )

    def nbr_min(lab):
        lab = lab.reshape(hb, wb)
        m = lab
        for ok, di, dj in links:
            m = jnp.minimum(m, jnp.where(ok, _shift(lab, di, dj, nb), nb))
        return m.reshape(-1)

    lab, it, conv = _propagate(fg.reshape(-1), nbr_min, max_iters)
    per_pixel = jnp.repeat(jnp.repeat(lab.reshape(hb, wb), 2, axis=0), 2, axis=1)[:h, :w]
    return jnp.where(binary, per_pixel, nb), (hb, wb), it, conv


def _pixel_ids(binary, connectivity, max_iters):
    """Labelling on pixels (any connectivity); ids are the region's smallest raster index."""
    h, w = binary.shape
    n = h * w

    def nbr_min(lab):
        return _neighbour_min(lab.reshape(h, w), n, connectivity).reshape(-1)

    lab, it, conv = _propagate(binary.reshape(-1), nbr_min, max_iters)
    return lab.reshape(h, w), (h, w), it, conv


def _region_ids(binary, connectivity, max_iters):
    """Region ids per pixel: (ids i32[H, W], id count, id grid shape, converged)."""
    if connectivity == 8:
        lab, shape, _, conv = _block_ids(binary, max_iters)
    else:
        lab, shape, _, conv = _pixel_ids(binary, connectivity, max_iters)
    return lab, shape[0] * shape[1], shape, conv


def label_components(
    binary: jnp.ndarray, connectivity: int = 8, max_iters: int = 32
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Connected-component labels of a binary image, exact at convergence.

    Label propagation with hooking and pointer jumping (`_propagate`): on the 2 x 2 cells of the
    image for 8-connectivity (4x fewer nodes, same components), on pixels for 4-connectivity.
    Block scenes converge in about 5 rounds; 1-px mazes with paths of 20k pixels, spirals and
    percolation noise in at most 10. At the cap the labels still never merge two regions (they may
    split one), and `converged` is False.

    Args:
      binary: bool[H, W], foreground pixels.
      connectivity: 4 or 8 (static).
      max_iters: static cap on rounds.
    Returns:
      labels i32[H, W] (equal within a region, distinct across regions, < H * W; H * W on
      background), rounds i32[] (rounds run; the last one changed nothing if converged),
      converged bool[].
    """
    h, w = binary.shape
    if connectivity == 8:
        lab, _, it, conv = _block_ids(binary, max_iters)
    else:
        lab, _, it, conv = _pixel_ids(binary, connectivity, max_iters)
    return jnp.where(binary, lab, h * w), it, conv


# --------------------------------------------------------------------------------------------
# Convex hull and minimum-area rectangle of each region.


# Rows per block of the hull's local pre-filter (16 was fastest of 8, 16, 32 on a CPU).
HULL_BLOCK_ROWS = 16


def _strict_vertices(x: jnp.ndarray, y: jnp.ndarray, ok: jnp.ndarray) -> jnp.ndarray:
    """Strict vertices of the convex minorant of the points (x_i, y_i) where ok (last axis).

    Point r is a vertex iff max_{a<r} s(a, r) < min_{b>r} s(r, b), s(a, b) = (x_b - x_a) /
    (y_b - y_a) the slope dx/dy (a supporting line through it exists and it is not inside a
    straight run); a < b are positions along the axis, where y must increase. Slopes of small
    integers are compared after one correctly rounded division each, so collinear points give
    equal slopes and are not vertices; distinct slopes differ by at least 1 / 287^2 relative.

    Args:
      x, y: f32[..., N] abscissae (pixels) and rows (pixels); ok: bool[..., N].
    Returns:
      bool[..., N].
    """
    n = x.shape[-1]
    i = jnp.arange(n)
    # Both reductions run along the last axis over their own (never materialised) pair terms.
    before = (i[None, :] < i[:, None]) & ok[..., None, :]  # [..., r, a]: a < r
    dy_in = jnp.where(before, y[..., :, None] - y[..., None, :], 1.0)
    incoming = jnp.max(jnp.where(before, (x[..., :, None] - x[..., None, :]) / dy_in, -jnp.inf), -1)
    after = (i[None, :] > i[:, None]) & ok[..., None, :]  # [..., r, b]: b > r
    dy_out = jnp.where(after, y[..., None, :] - y[..., :, None], 1.0)
    outgoing = jnp.min(jnp.where(after, (x[..., None, :] - x[..., :, None]) / dy_out, jnp.inf), -1)
    return ok & (incoming < outgoing)


def _chain_vertices_pairwise(x: jnp.ndarray, ok: jnp.ndarray):
    """Strict vertices of the convex minorant of points (x_r, r) over rows r where ok, every row
    tested against every other (H^2 pair terms a region; `GraspConfig.hull` "pairwise").

    The test of `_strict_vertices` with the slopes as products by 1 / (b - a): equal slopes
    (collinear points) may come out unequal and keep a harmless extra vertex.

    Args:
      x: f32[K, H] chain abscissae (pixels); ok: bool[K, H].
    Returns:
      `_chain_vertices`' tuple over all H rows: x, rows f32[K, H], vertex bool[K, H], and
      n_cand i32[K] zero (nothing is dropped).
    """
    kk, hh = x.shape
    r = jnp.arange(hh)
    d = r[None, :] - r[:, None]
    inv = jnp.where(d > 0, 1.0 / jnp.maximum(d, 1).astype(jnp.float32), 0.0)
    # Both reductions run along the last axis over their own (never materialised) pair terms:
    # one shared [K, H, H] product reduced along two axes would be written to memory.
    before = (r[None, :] < r[:, None])[None] & ok[:, None, :]  # [k, r, a]: a < r
    t_in = (x[:, :, None] - x[:, None, :]) * inv.T[None]  # [k, r, a] = s(a, r)
    incoming = jnp.max(jnp.where(before, t_in, -jnp.inf), axis=2)
    after = (r[None, :] > r[:, None])[None] & ok[:, None, :]  # [k, r, b]: b > r
    t_out = (x[:, None, :] - x[:, :, None]) * inv[None]  # [k, r, b] = s(r, b)
    outgoing = jnp.min(jnp.where(after, t_out, jnp.inf), axis=2)
    rows = jnp.broadcast_to(r.astype(jnp.float32)[None], (kk, hh))
    return x, rows, ok & (incoming < outgoing), jnp.zeros(kk, jnp.int32)


def _chain_vertices(x: jnp.ndarray, ok: jnp.ndarray, cap: int):
    """Strict vertices of the convex minorant of points (x_r, r) over rows r where ok, in two
    stages (`GraspConfig.hull` "blocks").

    Testing every row against every other costs H^2 pair terms a region. A vertex of the whole
    chain is a vertex of the chain cut to its block of HULL_BLOCK_ROWS rows (fewer partners can
    only loosen the test), and the rows that are not lie on or above their block's minorant,
    so the chain's minorant is that of the block vertices alone: those (a few a block for block
    tops) are compacted to `cap` slots in row order and tested against each other.

    Args:
      x: f32[K, H] chain abscissae (pixels); ok: bool[K, H]; cap: static slot count.
    Returns:
      x f32[K, cap], rows f32[K, cap] (compacted block vertices, in row order), vertex
      bool[K, cap], n_cand i32[K] (block vertices found; more than cap loses some, so the caller
      must not trust the chain).
    """
    kk, hh = x.shape
    s = HULL_BLOCK_ROWS
    nb = -(-hh // s)
    pad = nb * s - hh
    rows = jnp.arange(nb * s, dtype=jnp.float32)
    xb = jnp.pad(x, ((0, 0), (0, pad))).reshape(kk, nb, s)
    okb = jnp.pad(ok, ((0, 0), (0, pad))).reshape(kk, nb, s)
    cand = _strict_vertices(xb, rows.reshape(nb, s), okb).reshape(kk, nb * s)[:, :hh]
    n_cand = jnp.sum(cand, axis=1).astype(jnp.int32)
    pos = jnp.where(cand, jnp.cumsum(cand, axis=1) - 1, cap)

    def compact(p, v, fill):
        return jnp.full(cap, fill, v.dtype).at[p].set(v, mode="drop")

    xc = jax.vmap(compact, (0, 0, None))(pos, x, 0.0)
    rc = jax.vmap(compact, (0, None, None))(pos, rows[:hh], 0.0)
    okc = jnp.arange(cap)[None, :] < n_cand[:, None]
    return xc, rc, _strict_vertices(xc, rc, okc), n_cand


def _min_area_rect(verts: jnp.ndarray, nv: jnp.ndarray):
    """Minimum-area bounding rectangle of a convex polygon by rotating calipers (dense form).

    Args:
      verts: f32[K, V, 2] hull vertices in cyclic order (x, y), the first nv[k] of each valid.
      nv: i32[K] vertex counts (clipped to V by the caller).
    Returns:
      centre f32[K, 2]; direction u f32[K, 2] (unit, along an edge); spans along u and along its
      normal, f32[K] each (centre-to-centre pixel spans, as OpenCV's sides).
    """
    v = verts.shape[1]
    i = jnp.arange(v)
    valid_v = i[None, :] < nv[:, None]
    nxt = jnp.where(i[None, :] + 1 < nv[:, None], i[None, :] + 1, 0)
    d = jnp.take_along_axis(verts, nxt[..., None], axis=1) - verts  # edge vectors [K, V, 2]
    ln = jnp.sqrt(jnp.sum(d * d, axis=-1))
    edge_ok = valid_v & (ln > 0.5)  # zero-length edges come from repeated vertices
    u = d / jnp.maximum(ln, 1e-6)[..., None]
    nrm = jnp.stack([-u[..., 1], u[..., 0]], axis=-1)
    # Projections as products of the two components: a contraction of size 2 as a dot would
    # be autotuned by XLA on the GPU (slow to compile) for no gain.
    vx, vy = verts[:, None, :, 0], verts[:, None, :, 1]
    pu = u[..., 0:1] * vx + u[..., 1:2] * vy  # [K, E, V]
    pn = nrm[..., 0:1] * vx + nrm[..., 1:2] * vy
    vv = valid_v[:, None, :]
    umin = jnp.min(jnp.where(vv, pu, jnp.inf), -1)
    umax = jnp.max(jnp.where(vv, pu, -jnp.inf), -1)
    nmin = jnp.min(jnp.where(vv, pn, jnp.inf), -1)
    nmax = jnp.max(jnp.where(vv, pn, -jnp.inf), -1)
    area = jnp.where(edge_ok, (umax - umin) * (nmax - nmin), jnp.inf)
    # Several edges can give the same minimum area (a right triangle: its legs and its
    # hypotenuse); among those within rounding, take the narrowest rectangle, the easier grasp.
    amin = jnp.min(area, axis=1, keepdims=True)
    near = area <= amin * (1.0 + 1e-5) + 1e-3
    short = jnp.minimum(umax - umin, nmax - nmin)
    e = jnp.argmin(jnp.where(near, short, jnp.inf), axis=1)
    any_edge = jnp.any(edge_ok, axis=1)

    def pick(a):
        return jnp.take_along_axis(a, e[:, None], axis=1)[:, 0]

    uu = jnp.take_along_axis(u, e[:, None, None], axis=1)[:, 0]
    uu = jnp.where(any_edge[:, None], uu, jnp.array([1.0, 0.0]))
    nn = jnp.stack([-uu[:, 1], uu[:, 0]], axis=-1)
    su = jnp.where(any_edge, pick(umax) - pick(umin), 0.0)
    sn = jnp.where(any_edge, pick(nmax) - pick(nmin), 0.0)
    cu = jnp.where(any_edge, 0.5 * (pick(umax) + pick(umin)), 0.0)
    cn = jnp.where(any_edge, 0.5 * (pick(nmax) + pick(nmin)), 0.0)
    # A single point (no edge): its own centre.
    cen = jnp.where(any_edge[:, None], cu[:, None] * uu + cn[:, None] * nn, verts[:, 0])
    return cen, uu, su, sn


def _largest(size: jnp.ndarray, k: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The k largest entries of a sparse non-negative i32[H, W] map, ties to the lower raster index.

    Same answer as `lax.top_k(size.ravel(), k)` without a sort of H * W entries (slow on CPU):
    one pass of row maxima, then k picks, each re-reducing only the picked row.

    Returns:
      values i32[k] (descending), raster indices i32[k].
    """
    hh, ww = size.shape
    cols = jnp.arange(ww, dtype=jnp.int32)
    rmax = jnp.max(size, axis=1)
    rarg = jnp.argmax(size, axis=1).astype(jnp.int32)  # first (lowest column) on ties

    def pick(carry, i):
        rmax, rarg, taken = carry
        r = jnp.argmax(rmax).astype(jnp.int32)  # first (lowest row) on ties
        idx = r * ww + rarg[r]
        val = rmax[r]
        taken = taken.at[i].set(idx)
        # Re-reduce row r without the entries taken so far.
        used = jnp.any(taken[:, None] == r * ww + cols[None, :], axis=0)
        row = jnp.where(used, -1, size[r])
        rmax = rmax.at[r].set(jnp.max(row))
        rarg = rarg.at[r].set(jnp.argmax(row).astype(jnp.int32))
        return (rmax, rarg, taken), (val, idx)

    init = (rmax, rarg, jnp.full(k, -1, jnp.int32))
    _, (vals, idxs) = lax.scan(pick, init, jnp.arange(k))
    return vals, idxs


def _wrap_half_pi(a: jnp.ndarray) -> jnp.ndarray:
    """Angle modulo pi into [-pi/2, pi/2)."""
    return jnp.mod(a + 0.5 * jnp.pi, jnp.pi) - 0.5 * jnp.pi


# --------------------------------------------------------------------------------------------
# Fingertip patches and the validity rule.


def _patch_offsets(cfg: GraspConfig) -> jnp.ndarray:
    """Sample offsets f32[S, 2] of a finger patch in its own frame (along, across), pixels.

    A grid spaced at most 1 px covering thickness x width, edges included, so nearest-pixel
    sampling visits every pixel the patch overlaps by more than half a pixel.
    """
    na = max(2, math.ceil(cfg.finger_thickness_px) + 1)
    nc = max(2, math.ceil(cfg.finger_width_px) + 1)
    a = jnp.linspace(-0.5 * cfg.finger_thickness_px, 0.5 * cfg.finger_thickness_px, na)
    c = jnp.linspace(-0.5 * cfg.finger_width_px, 0.5 * cfg.finger_width_px, nc)
    aa, cc = jnp.meshgrid(a, c, indexing="ij")
    return jnp.stack([aa.reshape(-1), cc.reshape(-1)], axis=-1)


def _finger_centres(center, angle, width, cfg: GraspConfig):
    """Patch centres f32[..., 2, 2] (finger k, xy) and closing direction f32[..., 2]."""
    u = jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)
    dist = 0.5 * width + cfg.finger_clearance_px + 0.5 * cfg.finger_thickness_px
    off = dist[..., None] * u
    return jnp.stack([center + off, center - off], axis=-2), u


def _sample(height: jnp.ndarray, pts: jnp.ndarray) -> jnp.ndarray:
    """Nearest-pixel heights at points f32[..., 2] (x, y); points off the image read 0 m."""
    h, w = height.shape
    ix = jnp.floor(pts[..., 0] + 0.5).astype(jnp.int32)
    iy = jnp.floor(pts[..., 1] + 0.5).astype(jnp.int32)
    inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
    val = height[jnp.clip(iy, 0, h - 1), jnp.clip(ix, 0, w - 1)]
    return jnp.where(inside, val, 0.0)


def _patch_points(center, angle, width, cfg: GraspConfig) -> jnp.ndarray:
    """Sample points f32[..., 2, S, 2] of both finger patches, pixels (x, y)."""
    fc, u = _finger_centres(center, angle, width, cfg)
    nrm = jnp.stack([-u[..., 1], u[..., 0]], axis=-1)
    off = _patch_offsets(cfg)  # [S, 2]
    d = off[:, 0:1] * u[..., None, :] + off[:, 1:2] * nrm[..., None, :]  # [..., S, 2]
    return fc[..., :, None, :] + d[..., None, :, :]


# --------------------------------------------------------------------------------------------
# Public API.


def _runs(binary: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """First and last pixel of every horizontal run of foreground, bool[H, W] each."""
    left = jnp.pad(binary, ((0, 0), (1, 0)))[:, :-1]
    right = jnp.pad(binary, ((0, 0), (0, 1)))[:, 1:]
    return binary & ~left, binary & ~right


def _select(lab, n_ids, id_shape, start, end, k):
    """The k largest regions and each pixel's slot.

    Args:
      lab: i32[H, W] region ids (n_ids on background); n_ids: static id count; id_shape: static
        (rows, cols) with rows * cols = n_ids, the ids' raster layout; start, end: run ends.
    Returns:
      slot i32[H, W] (k for background and dropped regions), sizes i32[k], present bool[k],
      n_regions i32[].
    """
    hh, ww = lab.shape
    cols = jnp.broadcast_to(jnp.arange(ww, dtype=jnp.int32)[None, :], (hh, ww))
    # A region's pixel count is the sum over its runs of (end + 1) - start: scattering from run
    # ends alone keeps the atomics few and uncontended.
    contrib = jnp.where(start, -cols, 0) + jnp.where(end, cols + 1, 0)
    tgt = jnp.where(start | end, lab, n_ids).reshape(-1)
    size_at = jnp.zeros(n_ids, jnp.int32).at[tgt].add(contrib.reshape(-1), mode="drop")
    n_regions = jnp.sum(size_at > 0).astype(jnp.int32)
    top_size, top_id = _largest(size_at.reshape(id_shape), k)
    present = top_size > 0
    slot_of = (
        jnp.full(n_ids + 1, k, jnp.int32)
        .at[top_id]
        .set(jnp.where(present, jnp.arange(k, dtype=jnp.int32), k))
    )
    return slot_of[lab], jnp.where(present, top_size, 0), present, n_regions


def _row_extremes(slot, start, end, k):
    """Leftmost and rightmost column of each kept region in each row, i32[k, H] each (W + 1 and
    -1 where the region has no pixel in the row)."""
    hh, ww = slot.shape
    rows = jnp.broadcast_to(jnp.arange(hh, dtype=jnp.int32)[:, None], (hh, ww))
    cols = jnp.broadcast_to(jnp.arange(ww, dtype=jnp.int32)[None, :], (hh, ww))
    # Segment ids slot * H + row; slot k (none) lands out of range and is dropped.
    seg_s = jnp.where(start, slot * hh + rows, k * hh).reshape(-1)
    seg_e = jnp.where(end, slot * hh + rows, k * hh).reshape(-1)
    c = cols.reshape(-1)
    xmin = jnp.full(k * hh, ww + 1, jnp.int32).at[seg_s].min(c, mode="drop")
    xmax = jnp.full(k * hh, -1, jnp.int32).at[seg_e].max(c, mode="drop")
    return xmin.reshape(k, hh), xmax.reshape(k, hh)


def hull_method(cfg: GraspConfig) -> str:
    """The convex-hull method `detect` uses: `cfg.hull`, or for "auto" the one for the backend
    that traces it ("blocks" on the CPU, "pairwise" elsewhere).

    Why: the two-stage "blocks" test is 3.2x faster on a CPU, but XLA's GPU compiler did not
    finish compiling it within 140 s for a batch of 1024 maps (H200, 2026-12-17: a "very slow
    compile" of one reduce fusion), where the pairwise test compiles within the 90 s the
    training runs allow.
    """
    if cfg.hull != "auto":
        return cfg.hull
    return "blocks" if jax.default_backend() == "cpu" else "pairwise"


def _hull(xmin, xmax, vmax, cap, method="blocks"):
    """Convex hull of the row extremes of each region, compacted to vmax vertices.

    The hull's left boundary is the convex minorant of the left ends, its right boundary the
    concave majorant of the right ends (the minorant of -x). `method` "blocks" runs
    `_chain_vertices` (block vertices compacted to `cap` slots), "pairwise"
    `_chain_vertices_pairwise` (every row, `cap` unused).

    Returns:
      verts f32[K, vmax, 2] (x, y) in cyclic order (left chain top to bottom, then right chain
      bottom to top), n_hull i32[K] (vertices found, may exceed vmax: then only the first vmax
      are kept; at least vmax + 1 where a chain had more than `cap` block vertices).
    """
    row_ok = xmin <= xmax
    if method == "pairwise":
        chain = _chain_vertices_pairwise
    else:
        chain = lambda x, ok: _chain_vertices(x, ok, cap)  # noqa: E731
    xl, yl, vl, nl = chain(xmin.astype(jnp.float32), row_ok)
    xr, yr, vr, nr = chain(-xmax.astype(jnp.float32), row_ok)
    px = jnp.concatenate([xl, -xr[:, ::-1]], axis=1)  # [K, 2 cap] (blocks) or [K, 2 H]
    py = jnp.concatenate([yl, yr[:, ::-1]], axis=1)
    flag = jnp.concatenate([vl, vr[:, ::-1]], axis=1)
    pos = jnp.cumsum(flag, axis=1) - 1
    n_hull = jnp.sum(flag, axis=1).astype(jnp.int32)
    # A chain with more block vertices than slots lost some: its hull is not to be trusted.
    n_hull = jnp.where((nl > cap) | (nr > cap), jnp.maximum(n_hull, vmax + 1), n_hull)
    tgt = jnp.where(flag & (pos < vmax), pos, vmax)
    pts = jnp.stack([px, py], axis=-1)
    verts = jax.vmap(lambda t, p: jnp.zeros((vmax, 2), jnp.float32).at[t].set(p, mode="drop"))(
        tgt, pts
    )
    return verts, n_hull


def find_regions(height: jnp.ndarray, cfg: GraspConfig) -> tuple[Regions, jnp.ndarray, jnp.ndarray]:
    """Regions of one height map with their rectangles and validity (see `detect` for the rules).

    Args:
      height: f32[H, W], metres above the table (0 = table).
      cfg: GraspConfig (static).
    Returns:
      Regions (K = cfg.max_regions slots, largest first; candidate all False), n_regions i32[]
      (regions in the image before the cap), converged bool[] (labelling reached its fixed point).
    """
    hh, ww = height.shape
    k = cfg.max_regions
    vmax = cfg.max_hull_vertices
    height = height.astype(jnp.float32)
    binary = height > cfg.height_threshold
    lab, n_ids, id_shape, converged = _region_ids(binary, cfg.connectivity, cfg.label_iters)
    start, end = _runs(binary)
    slot, size, present, n_regions = _select(lab, n_ids, id_shape, start, end, k)
    xmin, xmax = _row_extremes(slot, start, end, k)
    # The region's first pixel in raster order: its top row's left end.
    row_ok = xmin <= xmax
    top = jnp.argmax(row_ok, axis=1)
    root = jnp.where(present, top * ww + jnp.take_along_axis(xmin, top[:, None], 1)[:, 0], -1)

    verts, n_hull = _hull(xmin, xmax, vmax, cfg.max_hull_candidates, hull_method(cfg))
    hull_ok = present & (n_hull <= vmax)
    cen, u, su, sn = _min_area_rect(verts, jnp.minimum(n_hull, vmax))

    # Closing direction along the short side.
    short_u = su <= sn
    close = jnp.where(short_u[:, None], u, jnp.stack([-u[:, 1], u[:, 0]], axis=-1))
    angle = _wrap_half_pi(jnp.arctan2(close[:, 1], close[:, 0]))
    width = jnp.minimum(su, sn) + 1.0
    length = jnp.maximum(su, sn) + 1.0

    # Validity of the fingertip landing patches; for a near square (a cube), the short side is a
    # matter of rounding, so the grasp turned by 90 degrees is checked too.
    # The top at the centre: the max over the 3x3 pixels around it, so a seam between two
    # touching blocks (a sub-pixel gap that shows the table through one pixel) is not read as
    # a hole.
    off = jnp.stack(jnp.meshgrid(jnp.arange(-1.0, 2.0), jnp.arange(-1.0, 2.0)), -1).reshape(-1, 2)
    h_c = jnp.max(_sample(height, cen[:, None, :] + off), axis=-1)

    def rule(ang, wid):
        h_patch = jnp.max(_sample(height, _patch_points(cen, ang, wid, cfg)), axis=-1)  # [K, 2]
        return present & jnp.all(h_c[:, None] - h_patch > cfg.tau, axis=-1)

    valid = rule(angle, width)
    valid_turned = rule(_wrap_half_pi(angle + 0.5 * jnp.pi), length)
    valid_turned = valid_turned & (length - width <= cfg.square_tol_px)

    z = present.astype(jnp.float32)
    regions = Regions(
        present=present,
        root=root.astype(jnp.int32),
        size=size.astype(jnp.int32),
        center=cen * z[:, None],
        angle=angle * z,
        width=width * z,
        length=length * z,
        hull_ok=hull_ok,
        n_hull=jnp.where(present, n_hull, 0),
        valid=valid,
        valid_turned=valid_turned,
        candidate=jnp.zeros_like(present),
        turned=jnp.zeros_like(present),
    )
    return regions, n_regions, converged


def choose(
    regions: Regions, n_regions: jnp.ndarray, converged: jnp.ndarray, cfg: GraspConfig
) -> Grasp:
    """The choice of Algorithm 1 over per-region results (`find_regions`), under cfg.mode.

    Candidates: regions present, with hull_ok, in a converged image; in "optimized" mode also
    valid (or, for a near square, valid turned by 90 degrees, which is then its grasp) and with
    width < cfg.delta_px (pixels). The candidate of the shortest width wins (ties to the lower
    slot, i.e. the larger region).

    Returns:
      Grasp; its regions.candidate and regions.turned say which regions competed, and how.
    """
    candidate = regions.present & regions.hull_ok & converged
    if cfg.mode == "optimized":
        turned = ~regions.valid & regions.valid_turned
        ang = jnp.where(turned, _wrap_half_pi(regions.angle + 0.5 * jnp.pi), regions.angle)
        wid = jnp.where(turned, regions.length, regions.width)
        candidate = candidate & (regions.valid | turned) & (wid < cfg.delta_px)
    else:
        turned = jnp.zeros_like(candidate)
        ang, wid = regions.angle, regions.width
    best = jnp.argmin(jnp.where(candidate, wid, jnp.inf))
    found = jnp.any(candidate)
    zero = jnp.zeros((), jnp.float32)
    return Grasp(
        found=found,
        center=jnp.where(found, regions.center[best], jnp.zeros(2, jnp.float32)),
        angle=jnp.where(found, ang[best], zero),
        width=jnp.where(found, wid[best], zero),
        index=jnp.where(found, best, -1).astype(jnp.int32),
        n_regions=n_regions,
        converged=converged,
        regions=regions.replace(candidate=candidate, turned=turned & candidate),
    )


def detect(height: jnp.ndarray, cfg: GraspConfig) -> Grasp:
    """Grasp detection (Algorithm 1) on one height map: `choose(*find_regions(height, cfg), cfg)`.

    Geometry per region: the minimum-area rectangle of the convex hull of its pixel centres
    (x = column, y = row). The grasp line crosses the rectangle's short side through its centre:
    `center` = rectangle centre, `angle` = direction of the short side (the closing direction),
    `width` = short side as a pixel extent, i.e. OpenCV's centre-to-centre span + 1 px (what the
    fingers must clear; a 28.8 px cube gives about 28-29.8).

    Validity (pixels and metres): finger k in {+1, -1} lands on a patch centred at
    center + k * (width / 2 + finger_clearance_px + finger_thickness_px / 2) * (cos angle,
    sin angle), finger_thickness_px along the closing direction by finger_width_px across it. With
    h the nearest-pixel height (m, 0 off the image), h_c its max over the 3 x 3 pixels around the
    centre (a seam between two touching blocks is no hole) and H_k the max of h over a <= 1 px
    grid of sample points covering patch k, a region is valid when h_c - H_k > tau for both k.
    A near-square region (long - short side <= cfg.square_tol_px, a cube) that is invalid across
    one side may be grasped across the other: the same rule with the angle turned by 90 degrees
    and width = its long side.

    Choice: "optimized" mode takes, among the valid regions with width < delta_px, the one with
    the shortest width; "original" mode takes the shortest width among all regions, with no
    validity rule and no delta. Ties go to the larger region. Regions beyond cfg.max_regions (the
    smallest by pixel count, ties to the later raster index) and regions whose hull exceeds
    cfg.max_hull_vertices are never chosen; an image whose labelling did not converge within
    cfg.label_iters rounds gives found = False.

    Args:
      height: f32[H, W], metres above the table (0 = table).
      cfg: GraspConfig (static: shapes and loop counts come from it).
    Returns:
      Grasp with scalar fields (vmap adds leading batch axes).
    """
    return choose(*find_regions(height, cfg), cfg)


def finger_points(g: Grasp, cfg: GraspConfig) -> jnp.ndarray:
    """Centres of the two fingertip landing patches, f32[..., 2, 2] (finger, (x, y)), pixels.

    Finger 0 sits at center + dist * (cos angle, sin angle), finger 1 at center - dist * (...),
    dist = width / 2 + finger_clearance_px + finger_thickness_px / 2 (pixels).
    """
    return _finger_centres(g.center, g.angle, g.width, cfg)[0]


def finger_corners(g: Grasp, cfg: GraspConfig) -> jnp.ndarray:
    """Corners of the two landing patches, f32[..., 2, 4, 2] (finger, corner, (x, y)), pixels,
    in cyclic order; for drawing."""
    fc, u = _finger_centres(g.center, g.angle, g.width, cfg)
    nrm = jnp.stack([-u[..., 1], u[..., 0]], axis=-1)
    a = 0.5 * cfg.finger_thickness_px
    c = 0.5 * cfg.finger_width_px
    signs = jnp.array([[1.0, 1.0], [1.0, -1.0], [-1.0, -1.0], [-1.0, 1.0]])
    d = (signs[:, 0:1] * a) * u[..., None, :] + (signs[:, 1:2] * c) * nrm[..., None, :]
    return fc[..., :, None, :] + d[..., None, :, :]


def finger_heights(height: jnp.ndarray, g: Grasp, cfg: GraspConfig) -> jnp.ndarray:
    """Highest surface (m) under each landing patch, f32[2] (finger order of `finger_points`).

    The same nearest-pixel samples as the validity rule; off-image samples read 0 m. One map:
    vmap for a batch.
    """
    pts = _patch_points(g.center, g.angle, g.width, cfg)
    return jnp.max(_sample(height, pts), axis=-1)


def grasp_to_table(g: Grasp, res: int, table_size: float):
    """A grasp in table coordinates.

    Args:
      g: Grasp (any leading batch axes).
      res: side of the square height map (pixels).
      table_size: side of the table (m).
    Returns:
      xy f32[..., 2] (m, table frame), yaw f32[...] (rad, counter-clockwise from table +x, the
      closing direction), width_m f32[...] (m).
    """
    xy = pixel_to_table(g.center, res, table_size)
    yaw = pixel_angle_to_yaw(g.angle)
    return xy, yaw, g.width * (table_size / res)
