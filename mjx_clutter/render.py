"""Top-down orthographic height maps (and RGB) of the table, by ray casting in JAX.

Frames (the contract): the world origin is the centre of the table top, z up. Pixel (row i,
column j) of an H x W map has its centre at table x = -L/2 + (j + 0.5) L / W and
y = +L/2 - (i + 0.5) L / H, L the table side: image up is table +y. In continuous pixel
coordinates (x = column, y = row, as OpenCV writes points) the centre of pixel (i, j) is (j, i).

Rendering: pixel (i, j) casts the ray from (x_j, y_i, ray_origin_z) straight down; its height is
ray_origin_z minus the distance to the first geom of groups 0 (table) and 1 (blocks), the gripper
(group 3) never shows. `height_map` / `render` (contract, one world, vmap over worlds) build a
`Renderer` from the model's static fields; build one yourself to resolve ids once. Three
implementations give the same images (tests check them against C `mj_ray` pixel by pixel):
  - `Renderer.height_map` / `.render`: the fast form. Each box is ray-cast (exact slab test) only
    in a fixed square window around its centre, sized from its bounding radius, and merged into the
    image by max (a scatter-max; a `lax.scan` of dynamic_update_slice when ids are wanted).
  - `.render_reference`: every pixel against every box.
  - `.render_mjx_ray`: `jax.vmap(mjx.ray)` over pixels, the baseline.
Measured on one H200, 4096 worlds (bench, 2026-12): 84x84 0.62 ms a batch (mjx.ray 10.4 ms),
288x288 2.5 ms (0.4 GB temporaries; mjx.ray needs 15 GB for 1024 worlds).
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jax import lax
from mujoco import mjx

from mjx_clutter.config import RenderConfig


def pixel_to_table(px: jnp.ndarray, res: int, table_size: float) -> jnp.ndarray:
    """Continuous pixel coordinates to table coordinates.

    Args:
      px: f32[..., 2], (x = column, y = row) in pixels; integer values are pixel centres.
      res: side of the square map (pixels).
      table_size: side of the table (m).
    Returns:
      f32[..., 2], table (x, y) in metres.
    """
    s = table_size / res
    x = -table_size / 2 + (px[..., 0] + 0.5) * s
    y = table_size / 2 - (px[..., 1] + 0.5) * s
    return jnp.stack([x, y], axis=-1)


def table_to_pixel(xy: jnp.ndarray, res: int, table_size: float) -> jnp.ndarray:
    """Table coordinates to continuous pixel coordinates; the inverse of `pixel_to_table`.

    Args:
      xy: f32[..., 2], table (x, y) in metres.
      res: side of the square map (pixels).
      table_size: side of the table (m).
    Returns:
      f32[..., 2], (x = column, y = row) in pixels.
    """
    s = table_size / res
    col = (xy[..., 0] + table_size / 2) / s - 0.5
    row = (table_size / 2 - xy[..., 1]) / s - 0.5
    return jnp.stack([col, row], axis=-1)


def pixel_angle_to_yaw(angle: jnp.ndarray) -> jnp.ndarray:
    """A direction angle in pixel coordinates (x right, y down; radians) to a table yaw (radians,
    counter-clockwise from +x): image y points along table -y, so the angle flips sign."""
    return -angle


# ---------------------------------------------------------------------------------------------
# Ray casting.
#
# Every ray is vertical: pixel (i, j) starts at (x_j, y_i, ray_origin_z) and points along -z. Along
# such a ray distance t and height z are tied by z = ray_origin_z - t, so the first hit is the
# highest surface and occlusion is a running max of heights: each geom can be drawn on its own and
# merged by max, in any order. A box is cast only inside a small window around its centre.

VISIBLE_GROUPS = (0, 1)
"""Geom groups the camera sees: 0 the table, 1 the blocks (the gripper, group 3, is never seen)."""

_DIR_EPS = 1e-20  # a local ray direction component below this counts as parallel to the slab


class Render(NamedTuple):
    """One top-down image of a world.

    Attributes:
      height: f32[res, res] metres above the table (ray_origin_z - hit distance); 0 where no
        visible geom is hit.
      rgb: f32[res, res, 3] in [0, 1], the colour of the hit geom (the table's where none is hit).
      geom_id: int32[res, res] id of the hit geom, -1 where none is hit.
    """

    height: jnp.ndarray
    rgb: jnp.ndarray
    geom_id: jnp.ndarray


def _mujoco_rgb(rgba: np.ndarray, matid: np.ndarray, mat_rgba: np.ndarray) -> np.ndarray:
    """f32[ngeom, 3] colour of each geom as MuJoCo's renderer picks it: the geom's own rgba if it
    differs from the default (0.5, 0.5, 0.5, 1) or the geom has no material, else the material's
    (the table here is coloured by its material, its geom rgba is the default grey)."""
    default = np.all(rgba == np.array([0.5, 0.5, 0.5, 1.0], np.float32), axis=-1)
    use_mat = default & (matid >= 0)
    out = rgba[:, :3].copy()
    out[use_mat] = mat_rgba[matid[use_mat], :3]
    return out


def _concrete(x, name: str) -> np.ndarray:
    if isinstance(x, jax.core.Tracer):
        raise TypeError(
            f"render: model.{name} is traced; build the Renderer outside jit, or close over the "
            "mjx.Model rather than pass it as a jit argument (window sizes must be static)."
        )
    return np.asarray(x)


@dataclasses.dataclass(frozen=True, eq=False)
class Renderer:
    """Static tables of the ray caster, resolved once with numpy from a model.

    Build it with `Renderer.from_model` outside jit and close over it; its methods are per world
    (vmap them over worlds) and jittable.

    Attributes:
      cfg: the camera.
      plane_geoms: int32[np] ids of visible plane geoms (the table).
      plane_half: f32[np, 2] half sizes of those planes (m); <= 0 means infinite along that axis.
      box_geoms: int32[nb] ids of visible box geoms (the blocks).
      box_half: f32[nb, 3] half extents of those boxes (m).
      box_radius: f64[nb] |half extents| (m): no point of a box is farther than this from its
        centre, so its xy footprint lies in a disc of this radius whatever its orientation.
      colors: f32[ngeom + 1, 3] colour in [0, 1] of each geom as MuJoCo renders it; the last row is
        the background (the table's colour) for rays that hit nothing.
    """

    cfg: RenderConfig
    plane_geoms: np.ndarray
    plane_half: np.ndarray
    box_geoms: np.ndarray
    box_half: np.ndarray
    box_radius: np.ndarray
    colors: np.ndarray

    @classmethod
    def from_model(
        cls,
        model: mujoco.MjModel | mjx.Model,
        cfg: RenderConfig | None = None,
        groups: tuple[int, ...] = VISIBLE_GROUPS,
    ) -> Renderer:
        """Resolve the visible geoms of `model` (a mujoco.MjModel, or an mjx.Model with concrete
        arrays) in geom `groups`, skipping fully transparent ones as `mj_ray` does."""
        cfg = cfg or RenderConfig()
        gtype = _concrete(model.geom_type, "geom_type")
        group = _concrete(model.geom_group, "geom_group")
        size = _concrete(model.geom_size, "geom_size").astype(np.float32)
        rgba = _concrete(model.geom_rgba, "geom_rgba").astype(np.float32)
        matid = _concrete(model.geom_matid, "geom_matid").astype(np.int64)
        mat_rgba = _concrete(model.mat_rgba, "mat_rgba").astype(np.float32).reshape(-1, 4)
        mat_rgba = np.concatenate([mat_rgba, np.ones((1, 4), np.float32)])  # row -1: unused
        alpha = np.where(matid >= 0, mat_rgba[matid, 3], rgba[:, 3])
        visible = np.isin(group, groups) & (alpha != 0)
        plane = visible & (gtype == int(mujoco.mjtGeom.mjGEOM_PLANE))
        box = visible & (gtype == int(mujoco.mjtGeom.mjGEOM_BOX))
        other = np.nonzero(visible & ~plane & ~box)[0]
        if other.size:
            raise NotImplementedError(
                f"render: visible geoms {other.tolist()} are not planes/boxes"
            )
        plane_geoms = np.nonzero(plane)[0].astype(np.int32)
        box_geoms = np.nonzero(box)[0].astype(np.int32)
        rgb = _mujoco_rgb(rgba, matid, mat_rgba)
        background = rgb[plane_geoms[0]] if plane_geoms.size else np.zeros(3, np.float32)
        return cls(
            cfg=cfg,
            plane_geoms=plane_geoms,
            plane_half=size[plane_geoms, :2],
            box_geoms=box_geoms,
            box_half=size[box_geoms],
            box_radius=np.linalg.norm(size[box_geoms].astype(np.float64), axis=-1),
            colors=np.concatenate([rgb, background[None]]).astype(np.float32),
        )

    @property
    def geomgroup(self) -> tuple[int, ...]:
        """The `geomgroup` mask of `mj_ray` / `mjx.ray` that sees VISIBLE_GROUPS."""
        return tuple(int(g in VISIBLE_GROUPS) for g in range(mujoco.mjNGROUP))

    def window(self, res: int) -> np.ndarray:
        """int[nb] side (pixels) of the square window each box is cast in, at `res` x `res`.

        Exact: a pixel centre farther than r = |half extents| (in xy) from the box centre cannot
        hit the box. Along one image axis the pixel centres within r of the centre's continuous
        coordinate c are the integers in [c - r/s, c + r/s] (s the pixel size): starting at
        floor(c - r/s), a side of ceil(2 r/s) + 1 covers them; one pixel more absorbs float32
        rounding of c. A window that sticks out of the image is shifted back inside, which still
        covers every in-image pixel of the footprint.
        """
        s = self.cfg.table_size / res
        return np.minimum(np.ceil(2 * self.box_radius / s).astype(np.int64) + 2, res)

    # -- per-world functions (vmap them over worlds) --------------------------------------------

    def _pixels(self, res: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        """f32[res] table x of every column and f32[res] table y of every row (m)."""
        idx = jnp.arange(res, dtype=jnp.float32)
        xy = pixel_to_table(jnp.stack([idx, idx], -1), res, self.cfg.table_size)
        return xy[:, 0], xy[:, 1]

    def _planes(self, data: mjx.Data, res: int) -> tuple[jnp.ndarray, jnp.ndarray]:
        """First plane hit of every pixel: heights f32[res, res] (m, 0 where missed) and geom ids
        int32[res, res] (-1 where missed). As MuJoCo's ray-plane test: the front face only,
        inside the plane's half sizes where those are positive.

        Misses start at 0 here rather than at the end, which saves a pass over the image; the one
        difference it makes is that a box seen below z = 0 where no plane is (never the case: the
        table covers the image) would read 0 instead of its negative height.
        """
        xs, ys = self._pixels(res)
        z0 = self.cfg.ray_origin_z
        best_h = jnp.full((res, res), -jnp.inf, jnp.float32)
        best_id = jnp.full((res, res), -1, jnp.int32)
        for g, (sx, sy) in zip(self.plane_geoms, self.plane_half, strict=True):
            pos, mat = data.geom_xpos[g], data.geom_xmat[g]
            lvec = -mat[2]  # local ray direction R^T (0, 0, -1)
            # Local origin R^T (o - pos), o = (x_j, y_i, z0): its rows of R times the offsets.
            dx, dy = (xs - pos[0])[None, :, None], (ys - pos[1])[:, None, None]
            lp = dx * mat[0] + dy * mat[1] + (z0 - pos[2]) * mat[2]
            lz = jnp.where(lvec[2] < 0, jnp.minimum(lvec[2], -_DIR_EPS), _DIR_EPS)
            t = -lp[..., 2] / lz
            ok = (lvec[2] <= -mujoco.mjMINVAL) & (t >= 0)
            if sx > 0:
                ok &= jnp.abs(lp[..., 0] + t * lvec[0]) <= sx
            if sy > 0:
                ok &= jnp.abs(lp[..., 1] + t * lvec[1]) <= sy
            h = jnp.where(ok, z0 - t, -jnp.inf)
            better = h > best_h
            best_h = jnp.where(better, h, best_h)
            best_id = jnp.where(better, jnp.int32(g), best_id)
        return jnp.where(best_id >= 0, best_h, 0.0), best_id

    def _box(self, xs, ys, pos, mat, half) -> jnp.ndarray:
        """Heights f32[len(ys), len(xs)] (m, -inf where missed) where vertical rays from
        (xs[j], ys[i], ray_origin_z) first meet an oriented box (centre pos f32[3], rotation
        mat f32[3, 3] local-to-world, half extents half f32[3]); an exact slab test.

        The ray in box coordinates is p + t l, with l = R^T (0, 0, -1) the same for every pixel
        and p linear in (x, y), so each slab's entry distance is a column term plus a row term.
        """
        z0 = self.cfg.ray_origin_z
        lvec = -mat[2]
        lsafe = jnp.where(jnp.abs(lvec) < _DIR_EPS, jnp.where(lvec < 0, -_DIR_EPS, _DIR_EPS), lvec)
        inv = 1.0 / lsafe  # parallel slabs: huge +-t, so inside = always, outside = never
        dx, dy, dz = xs - pos[0], ys - pos[1], z0 - pos[2]
        tmin = tmax = None
        for k in range(3):
            # t where p_k = -half_k: (-half_k - R[0,k] dx - R[1,k] dy - R[2,k] dz) / l_k.
            col = (-half[k] - mat[2, k] * dz - mat[0, k] * dx) * inv[k]
            row = -mat[1, k] * dy * inv[k]
            t_a = col[None, :] + row[:, None]
            w = 2.0 * half[k] * inv[k]  # to the far side p_k = +half_k
            lo, hi = t_a + jnp.minimum(w, 0.0), t_a + jnp.maximum(w, 0.0)
            tmin = lo if tmin is None else jnp.maximum(tmin, lo)
            tmax = hi if tmax is None else jnp.minimum(tmax, hi)
        # mj_ray returns the nearest face at t >= 0: the entry, or the exit if the origin is inside.
        hit = (tmin <= tmax) & (tmax >= 0)
        t = jnp.where(tmin >= 0, tmin, tmax)
        return jnp.where(hit, z0 - t, -jnp.inf)

    def _box_windows(self, data: mjx.Data, res: int, sel: np.ndarray, side: int):
        """Heights f32[n, side, side] of boxes `sel` (indices into box_geoms) in their windows, and
        the windows' first rows and columns int32[n]."""
        xs, ys = self._pixels(res)
        s = self.cfg.table_size / res
        half_l = self.cfg.table_size / 2
        geoms = self.box_geoms[sel]
        pos, mat = data.geom_xpos[geoms], data.geom_xmat[geoms]
        r = (self.box_radius[sel] / s).astype(np.float32)
        # Continuous pixel coordinates of the centres (table_to_pixel), then the windows' corners.
        col = (pos[:, 0] + half_l) / s - 0.5
        row = (half_l - pos[:, 1]) / s - 0.5
        # int first, then clip: a NaN or far-away centre still gives an in-image window.
        c0 = jnp.clip(jnp.floor(col - r).astype(jnp.int32), 0, res - side)
        r0 = jnp.clip(jnp.floor(row - r).astype(jnp.int32), 0, res - side)

        def one(p, m, h, r0_, c0_):
            wx = lax.dynamic_slice(xs, (c0_,), (side,))
            wy = lax.dynamic_slice(ys, (r0_,), (side,))
            return self._box(wx, wy, p, m, h)

        heights = jax.vmap(one)(pos, mat, jnp.asarray(self.box_half[sel]), r0, c0)
        return heights, r0, c0

    def _groups(self, res: int) -> list[tuple[int, np.ndarray]]:
        """Boxes grouped by window side: [(side, indices into box_geoms)], one batch per side."""
        wins = self.window(res)
        return [(int(w), np.nonzero(wins == w)[0]) for w in np.unique(wins)]

    def height_map(self, data: mjx.Data, res: int | None = None) -> jnp.ndarray:
        """f32[res, res] heights above the table (m), the fast windowed form (res defaults to
        cfg.grasp_res)."""
        res = res or self.cfg.grasp_res
        h, _ = self._planes(data, res)
        for side, sel in self._groups(res):
            hw, r0, c0 = self._box_windows(data, res, sel, side)
            rows = r0[:, None, None] + jnp.arange(side, dtype=jnp.int32)[None, :, None]
            cols = c0[:, None, None] + jnp.arange(side, dtype=jnp.int32)[None, None, :]
            # One scatter-max of all windows; misses carry -inf and change nothing.
            h = h.at[rows, cols].max(hw, mode="promise_in_bounds")
        return h

    def render(self, data: mjx.Data, res: int | None = None) -> Render:
        """Height, RGB and hit geom id of every pixel, the fast windowed form."""
        res = res or self.cfg.grasp_res
        h, ids = self._planes(data, res)
        for side, sel in self._groups(res):
            hw, r0, c0 = self._box_windows(data, res, sel, side)
            gids = jnp.asarray(self.box_geoms[sel])

            def body(carry, x, side=side):
                h, ids = carry
                hb, r, c, g = x
                cur = lax.dynamic_slice(h, (r, c), (side, side))
                cur_id = lax.dynamic_slice(ids, (r, c), (side, side))
                better = hb > cur
                h = lax.dynamic_update_slice(h, jnp.where(better, hb, cur), (r, c))
                ids = lax.dynamic_update_slice(ids, jnp.where(better, g, cur_id), (r, c))
                return (h, ids), None

            (h, ids), _ = lax.scan(body, (h, ids), (hw, r0, c0, gids))
        return self._finish(h, ids)

    def _finish(self, h: jnp.ndarray, ids: jnp.ndarray) -> Render:
        colors = jnp.asarray(self.colors)
        rgb = colors[jnp.where(ids < 0, colors.shape[0] - 1, ids)]
        return Render(h, rgb, ids)

    def render_reference(self, data: mjx.Data, res: int | None = None) -> Render:
        """The simple form: every pixel against every box (a (pixels x boxes) computation)."""
        res = res or self.cfg.grasp_res
        xs, ys = self._pixels(res)
        h, ids = self._planes(data, res)
        for b, g in enumerate(self.box_geoms):
            hb = self._box(xs, ys, data.geom_xpos[g], data.geom_xmat[g], self.box_half[b])
            better = hb > h
            h = jnp.where(better, hb, h)
            ids = jnp.where(better, jnp.int32(g), ids)
        return self._finish(h, ids)

    def height_map_reference(self, data: mjx.Data, res: int | None = None) -> jnp.ndarray:
        """f32[res, res] heights (m) by `render_reference`."""
        return self.render_reference(data, res).height

    def render_mjx_ray(self, model: mjx.Model, data: mjx.Data, res: int | None = None) -> Render:
        """The baseline: `jax.vmap(mjx.ray)` over all pixels, seeing geom groups 0 and 1.
        `model` needs a <material> (mjx.ray fails to trace without one)."""
        res = res or self.cfg.grasp_res
        xs, ys = self._pixels(res)
        z0 = self.cfg.ray_origin_z
        pnt = jnp.stack(jnp.broadcast_arrays(xs[None, :], ys[:, None], jnp.float32(z0)), -1)
        vec = jnp.array([0.0, 0.0, -1.0], jnp.float32)
        ray = jax.vmap(lambda p: mjx.ray(model, data, p, vec, geomgroup=self.geomgroup))
        dist, ids = ray(pnt.reshape(-1, 3))
        h = jnp.where(dist >= 0, z0 - dist, 0.0).reshape(res, res)
        return self._finish(h, ids.reshape(res, res).astype(jnp.int32))


# ---------------------------------------------------------------------------------------------
# The contract functions (one world; vmap over worlds). They build the Renderer at trace time from
# the model's numpy fields and sizes, so the mjx.Model must be concrete (closed over, not traced).


def height_map(
    model: mjx.Model, data: mjx.Data, cfg: RenderConfig | None = None, res: int | None = None
) -> jnp.ndarray:
    """f32[res, res] top-down height map (m above the table, 0 on the table) of one world.

    Pixel (i, j) is the vertical ray from (x_j, y_i, cfg.ray_origin_z) down (the contract's pixel
    centres); its value is ray_origin_z minus the distance to the first table or block geom.
    `res` defaults to cfg.grasp_res; the policy's 84x84 is rendered directly, not resized.
    """
    return Renderer.from_model(model, cfg).height_map(data, res)


def render(
    model: mjx.Model, data: mjx.Data, cfg: RenderConfig | None = None, res: int | None = None
) -> Render:
    """Height f32[res, res] (m), RGB f32[res, res, 3] in [0, 1] and hit geom ids int32[res, res]."""
    return Renderer.from_model(model, cfg).render(data, res)


def height_map_reference(
    model: mjx.Model, data: mjx.Data, cfg: RenderConfig | None = None, res: int | None = None
) -> jnp.ndarray:
    """`height_map` by the simple full-image slab test (every pixel x every box)."""
    return Renderer.from_model(model, cfg).height_map_reference(data, res)


def height_map_mjx_ray(
    model: mjx.Model, data: mjx.Data, cfg: RenderConfig | None = None, res: int | None = None
) -> jnp.ndarray:
    """`height_map` by `jax.vmap(mjx.ray)` over pixels (the baseline the benchmark compares)."""
    return Renderer.from_model(model, cfg).render_mjx_ray(model, data, res).height
