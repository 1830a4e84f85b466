"""Push and grasp as gripper set-point schedules, executed by one physics rollout.

A schedule is K waypoints of the five actuator set-points (gx, gy, gz, gyaw, finger half-opening)
at times given as fractions of the decision's fixed number of physics steps; the set-point at a
step is the piecewise-linear interpolation. A push, a grasp and a reset (gripper parked while a
fresh drop settles) all have the same K and the same step count, so a batch in which some worlds
push and others grasp is one rollout, and choosing a primitive is a `jnp.where` over waypoints.

The gripper starts each decision at its first waypoint (the arm's travel above the scene, out of
the camera's view, is not simulated) and is parked out of view when the decision ends. Blocks out
of play are held at their parked pose every step. Nothing else is moved by hand: a pushed block
moves because a finger collides with it, a lifted block rises because finger friction carries it.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from mjx_clutter import grasp as grasp_lib
from mjx_clutter.config import EnvConfig
from mjx_clutter.render import pixel_to_table
from mjx_clutter.scene import BLOCK_NQ, BLOCK_NV, GRIPPER_NQ, GRIPPER_PARK, Layout

N_WAYPOINTS = 6
# Set-point of the finger actuator that squeezes: below the joint's lower limit (0), so the
# force-limited actuator presses with its full force on whatever is between the fingers.
SQUEEZE = -0.02


@struct.dataclass
class Schedule:
    """Gripper set-points of one decision.

    Attributes:
      times: f32[K] waypoint times, fractions of the decision in [0, 1], increasing.
      values: f32[K, 5] set-points (gx m, gy m, gz m fingertip height, gyaw rad, finger half-opening
        m) at those times.
    """

    times: jax.Array
    values: jax.Array


def action_to_push(action: jax.Array, cfg: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """Map a policy action to a push start point and direction.

    (a1, a2) map linearly onto the centred square of side `push_zone * table_size`: (1, 1) is its
    corner at +x, +y, (0, 0) the table centre. a3 < 0 pushes into the left half-plane (directions
    with a -x component), a3 >= 0 into the right; a4 maps linearly onto the 180 degrees of that
    side:
    right: theta = a4 * 90 deg in [-90, 90); left: theta = 180 + a4 * 90 deg in [90, 270).

    Args:
      action: f32[4] in [-1, 1].
    Returns:
      start: f32[2] table (x, y) in metres; theta: f32[] push direction (rad, from +x, CCW).
    """
    half = cfg.push_zone_half
    a = jnp.clip(action, -1.0, 1.0)
    return a[:2] * half, action_direction(a)


def action_direction(a: jax.Array) -> jax.Array:
    """The push direction f32[...] (rad, from +x, CCW) of actions f32[..., 4] in [-1, 1]:
    a3 picks the side, a4 the angle within it (`action_to_push`)."""
    return jnp.where(a[..., 2] < 0, jnp.pi + a[..., 3] * jnp.pi / 2, a[..., 3] * jnp.pi / 2)


def direction_to_action(theta: jax.Array, a3_mag: jax.Array | float = 1.0) -> jax.Array:
    """(a3, a4) f32[..., 2] of push directions theta f32[...] (rad, from +x, CCW): the
    inverse of `action_direction`. The right side (a3 = a3_mag) takes theta in [-90, 90) deg,
    the left (a3 = -a3_mag, at least 1e-6 in size so that it stays < 0) the rest."""
    th = jnp.remainder(theta + jnp.pi, 2 * jnp.pi) - jnp.pi  # [-pi, pi)
    right = (th >= -jnp.pi / 2) & (th < jnp.pi / 2)
    a4 = jnp.where(right, th, jnp.remainder(th, 2 * jnp.pi) - jnp.pi) / (jnp.pi / 2)
    a3 = jnp.where(right, a3_mag, -jnp.maximum(a3_mag, 1e-6))
    return jnp.stack([a3, jnp.clip(a4, -1.0, 1.0)], axis=-1)


def push_to_action(x: float, y: float, theta: float, cfg: EnvConfig) -> list[float]:
    """The action whose push starts at table point (x, y) (m) along theta (rad): the inverse of
    `action_to_push` (host-side, for hand-placed pushes). The right side (a3 = 0.5) takes theta
    in [-90, 90) deg, the left (a3 = -0.5) the rest.

    Returns:
      [a1, a2, a3, a4], in [-1, 1] where the start lies in the push zone.
    """
    half = cfg.push_zone_half
    th = math.remainder(theta, 2 * math.pi)
    if -math.pi / 2 <= th < math.pi / 2:
        return [x / half, y / half, 0.5, th / (math.pi / 2)]
    return [x / half, y / half, -0.5, (th % (2 * math.pi) - math.pi) / (math.pi / 2)]


GUARD_POOL = 3
"""`push_stroke` reads the height map max-pooled by this factor (288 -> 96 pixels of 4.2 mm):
blocks closer than a pooled pixel count as touching, as a push would move them together."""


def push_stroke(start: jax.Array, theta: jax.Array, height: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Length (f32[], m) of the push stroke from table point `start` (f32[2], m) along `theta`
    (f32[], rad) over the height map (f32[H, W], m): `push_distance`, or with
    `EnvConfig.push_edge_guard` less where what it pushes could leave the table.

    The guard finds the objects the push can move: every object on its path ahead of the
    leading finger's face (a block's width wide, up to the table's edge) and every object
    touching one (connected regions of the map). None of them moves further than the finger
    travels after its first contact, so the stroke is cut where that travel would take one of
    their pixels past the table's edge along theta. A path with no object keeps the full
    stroke.
    """
    if not cfg.push_edge_guard:  # static: the paper's full stroke
        return jnp.float32(cfg.push_distance)
    sc = cfg.scene
    # The line no moved pixel may pass: the table's edge, this far from its centre along x or y.
    half = sc.table_size / 2
    k = GUARD_POOL if height.shape[0] % GUARD_POOL == 0 else 1
    res = height.shape[0] // k
    pooled = height.reshape(res, k, res, k).max(axis=(1, 3))
    binary = pooled > cfg.grasp.height_threshold
    labels, _, _ = grasp_lib.label_components(binary)
    ij = jnp.stack(jnp.meshgrid(jnp.arange(res), jnp.arange(res)), axis=-1)
    p = pixel_to_table(ij.astype(jnp.float32), res, sc.table_size)  # pixel centres [res, res, 2]
    u = jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    d = p - start
    along = d @ u
    across = d @ jnp.stack([-u[1], u[0]])
    pix = sc.table_size / res
    face = sc.finger_thickness  # the leading finger's face, ahead of the gripper's centre
    w = max(sc.finger_width, sc.cube_size[1]) / 2  # a pushed block's face is 4 cm wide
    on_path = binary & (along + pix / 2 > face) & (jnp.abs(across) <= w + pix / 2)
    hit = jnp.zeros(res * res + 1, bool).at[labels.ravel()].max(on_path.ravel())
    moved = binary & hit[labels]
    # Each moved pixel's distance to the edge along u (its far side's, half a pixel on).
    ahead = jnp.where(u >= 0, half - p, half + p) - pix / 2
    to_edge = jnp.min(jnp.where(jnp.abs(u) > 1e-6, ahead / jnp.maximum(jnp.abs(u), 1e-6), 1e9), -1)
    room = jnp.min(jnp.where(moved, to_edge, jnp.inf))
    contact = jnp.min(jnp.where(on_path, along - pix / 2, jnp.inf))  # first contact (m)
    limit = jnp.clip(room + jnp.maximum(contact, face) - face, 0.0, cfg.push_distance)
    return jnp.where(jnp.any(on_path), limit, cfg.push_distance).astype(jnp.float32)


def _footprint_max(height: jax.Array, xy: jax.Array, radius: float, cfg: EnvConfig) -> jax.Array:
    """Max of a height map (f32[H, W], m) over a disc of `radius` (m) around table point xy."""
    res = height.shape[0]
    size = cfg.scene.table_size
    centres = (jnp.arange(res) + 0.5) * size / res - size / 2
    dx = centres[None, :] - xy[0]
    dy = -centres[:, None] - xy[1]  # rows run along -y
    inside = dx**2 + dy**2 <= radius**2
    return jnp.max(jnp.where(inside, height, 0.0))


def push_start_height(action: jax.Array, height: jax.Array, cfg: EnvConfig) -> jax.Array:
    """Highest point (f32[], m above the table) of the height map (f32[H, W], m) under the closed
    fingers' footprint at the push start of `action` (f32[4]): where the push's descent stops."""
    start, _ = action_to_push(action, cfg)
    sc = cfg.scene
    foot = jnp.hypot(sc.finger_thickness, sc.finger_width / 2)  # closed fingers' half-diagonal
    return _footprint_max(height, start, foot, cfg)


def push_schedule(
    action: jax.Array, height: jax.Array, cfg: EnvConfig, stroke: jax.Array | None = None
) -> Schedule:
    """The push for `action` (f32[4]) over the current height map (f32[H, W], m).

    The closed gripper arrives above the start point, goes straight down to 1.5 cm above the table
    or onto whatever lies under its footprint (read from the height map, so the descent stops on
    contact with the top of an object), pushes `push_stroke` (`push_distance`, or less near the
    table's edge) along theta, and lifts. `stroke` (f32[], m): that length where the caller
    already has it.
    """
    start, theta = action_to_push(action, cfg)
    z = jnp.maximum(cfg.push_min_height, push_start_height(action, height, cfg) + 0.001)
    hover = jnp.maximum(cfg.hover_height, z + 0.02)
    if stroke is None:
        stroke = push_stroke(start, theta, height, cfg)
    end = start + stroke * jnp.stack([jnp.cos(theta), jnp.sin(theta)])
    # The closing axis (local x) points along the push: the leading finger's face pushes.
    yaw = theta
    v = lambda p, zz: jnp.stack([p[0], p[1], zz, yaw, 0.0])  # noqa: E731
    values = jnp.stack(
        [v(start, hover), v(start, z), v(start, z), v(end, z), v(end, hover), v(end, hover)]
    )
    times = jnp.array([0.0, 0.15, 0.2, 0.75, 0.88, 1.0])
    return Schedule(times, values)


def grasp_schedule(
    xy: jax.Array, yaw: jax.Array, width: jax.Array, z_tip: jax.Array, cfg: EnvConfig
) -> Schedule:
    """A grasp at table point xy (f32[2], m) with closing direction yaw (rad), object width (m).

    The gripper opens to the width plus 1 cm a side (at most its opening), descends to fingertip
    height z_tip (m), squeezes, lifts to `lift_height` and holds there until the decision ends.
    """
    sc = cfg.scene
    half_open = jnp.minimum(width / 2 + 0.01, sc.max_opening / 2)
    # Fingers are symmetric: a closing direction and its opposite are the same grasp.
    yaw = jnp.mod(yaw + jnp.pi / 2, jnp.pi) - jnp.pi / 2
    hover = jnp.maximum(cfg.hover_height, z_tip + 0.02)
    v = lambda zz, f: jnp.stack([xy[0], xy[1], zz, yaw, f])  # noqa: E731
    values = jnp.stack(
        [
            v(hover, half_open),
            v(z_tip, half_open),
            v(z_tip, half_open),
            v(z_tip, SQUEEZE),
            v(cfg.lift_height, SQUEEZE),
            v(cfg.lift_height, SQUEEZE),
        ]
    )
    times = jnp.array([0.0, 0.15, 0.2, 0.38, 0.7, 1.0])
    return Schedule(times, values)


def park_schedule() -> Schedule:
    """The gripper parked out of view for a whole decision (a fresh arrangement settles)."""
    park = jnp.array(GRIPPER_PARK[:5], jnp.float32)
    return Schedule(jnp.linspace(0.0, 1.0, N_WAYPOINTS), jnp.tile(park, (N_WAYPOINTS, 1)))


def select(pred: jax.Array, a: Schedule, b: Schedule) -> Schedule:
    """Schedule a where pred (bool[]) else b; both are built, no branch is taken."""
    return jax.tree.map(lambda x, y: jnp.where(pred, x, y), a, b)


def setpoint(s: Schedule, frac: jax.Array) -> jax.Array:
    """Set-points f32[5] of schedule s at decision fraction frac in [0, 1]."""
    return jax.vmap(lambda v: jnp.interp(frac, s.times, v), in_axes=1)(s.values)


def hold_parked(data: mjx.Data, parked: jax.Array, lay: Layout) -> mjx.Data:
    """Put parked blocks (bool[n_blocks]) back at their parked pose with zero velocity."""
    qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(BLOCK_NQ)
    vadr = jnp.asarray(lay.block_vadr)[:, None] + jnp.arange(BLOCK_NV)
    q = data.qpos[qadr]
    q = jnp.where(parked[:, None], jnp.asarray(lay.park_qpos), q)
    v = jnp.where(parked[:, None], 0.0, data.qvel[vadr])
    return data.replace(qpos=data.qpos.at[qadr].set(q), qvel=data.qvel.at[vadr].set(v))


def place_gripper(data: mjx.Data, pose: jax.Array) -> mjx.Data:
    """Set the gripper's joints to pose f32[5] (both fingers at pose[4]) at rest."""
    q = jnp.concatenate([pose, pose[4:5]])
    return data.replace(
        qpos=data.qpos.at[:GRIPPER_NQ].set(q), qvel=data.qvel.at[:GRIPPER_NQ].set(0.0)
    )


def rollout(
    model: mjx.Model,
    data: mjx.Data,
    sched: Schedule,
    parked: jax.Array,
    lay: Layout,
    n_steps: int,
) -> tuple[mjx.Data, jax.Array]:
    """Execute one decision: `n_steps` physics steps (static) following `sched` (one world).

    The gripper starts at the schedule's first waypoint and is parked out of view at the end.

    Returns:
      the final mjx.Data (kinematics up to date), and f32[] the deepest contact penetration seen
      over the steps (m, the minimum signed contact distance; 1 when no contact was active).
    """
    data = place_gripper(data, sched.values[0])
    data = hold_parked(data, parked, lay)

    def body(carry, k):
        d, deepest = carry
        ctrl = setpoint(sched, (k + 1.0) / n_steps)
        d = mjx.step(model, d.replace(ctrl=ctrl))
        dist = d._impl.contact.dist
        deepest = jnp.minimum(deepest, jnp.min(jnp.where(dist < 1.0, dist, 1.0)))
        return (hold_parked(d, parked, lay), deepest), None

    steps = jnp.arange(n_steps, dtype=jnp.float32)
    (data, deepest), _ = jax.lax.scan(body, (data, jnp.ones(())), steps)
    park = jnp.array(GRIPPER_PARK[:5], jnp.float32)
    # Kinematics again, so geom poses (what the camera sees) match the final qpos.
    data = mjx.kinematics(model, place_gripper(data, park).replace(ctrl=park))
    return data, deepest


def block_positions(data: mjx.Data, lay: Layout) -> jax.Array:
    """Block centres f32[n_blocks, 3] (m)."""
    qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(3)
    return data.qpos[qadr]
