"""Top-down orthographic height maps (and RGB) of the table, by ray casting in JAX.

Frames (the contract): the world origin is the centre of the table top, z up. Pixel (row i,
column j) of an H x W map has its centre at table x = -L/2 + (j + 0.5) L / W and
y = +L/2 - (i + 0.5) L / H, L the table side: image up is table +y. In continuous pixel
coordinates (x = column, y = row, as OpenCV writes points) the centre of pixel (i, j) is (j, i).
"""

from __future__ import annotations

import jax.numpy as jnp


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
