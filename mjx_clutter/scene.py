"""The MJCF scene (table, blocks, gripper) and the arrangements of blocks on it.

World frame: origin at the centre of the table top, z up. The table is a plane geom named `table`
(a plane is exempt from MJX's box-box pair cap, and the fingers never touch it). Blocks are free
bodies `block0` ... `block{n_blocks - 1}` (8 by default, up to 16, at most 8 in play); the last
`n_long` slots are 4x8x4 cm long blocks, the others 4 cm cubes. The gripper is a floating
parallel-jaw hand: slide joints x, y, z and a yaw hinge carry a palm, two finger slides coupled
by an equality close it; all are driven by position actuators, so friction of moving fingers,
not a kinematic (mocap) body, carries a lifted block.

qpos layout: [gx, gy, gz, gyaw, finger_l, finger_r] then 7 numbers (pos, quat) per block.
gz is the height of the fingertips' lower ends; finger q is the half-opening (m).
Blocks not in play are parked: held `park_height` above the table, far apart, out of every
contact, above the camera's ray origin (the rollout resets their pose and velocity each step).
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
import pathlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_clutter.config import BLOCK_KINDS, CUBE, LONG, MAX_IN_PLAY, EnvConfig, SceneConfig

GRIPPER_NQ = 6
BLOCK_NQ = 7
BLOCK_NV = 6
# Geom groups: the renderer sees groups 0 (table) and 1 (blocks), never the gripper.
TABLE_GROUP, BLOCK_GROUP, GRIPPER_GROUP = 0, 1, 3
# Collision bits: blocks collide with everything; fingers (contype 2) only with blocks.
BLOCK_COLORS = (
    (0.85, 0.20, 0.20),
    (0.20, 0.65, 0.25),
    (0.20, 0.35, 0.85),
    (0.90, 0.75, 0.15),
    (0.65, 0.25, 0.75),
    (0.15, 0.75, 0.80),
    (0.95, 0.50, 0.15),
    (0.55, 0.55, 0.55),
)
TABLE_COLOR = (0.35, 0.25, 0.18)
# Gap (m) between hand-placed blocks: none. A gap wider than a pixel-centre spacing fraction can
# show up as a line of table pixels and split a pack into graspable pieces.
PLACE_GAP = 0.0


def build_xml(cfg: SceneConfig) -> str:
    """MJCF text of the scene for `cfg`."""
    half = cfg.table_size / 2
    t, w, ln = cfg.finger_thickness, cfg.finger_width, cfg.finger_length
    fr = cfg.finger_friction
    solimp = " ".join(str(v) for v in cfg.contact_solimp)
    solimp += '" solref="' + " ".join(str(v) for v in cfg.contact_solref)
    blocks = []
    for i in range(cfg.n_blocks):
        sx, sy, sz = (s / 2 for s in cfg.block_extents(i))
        px, py, pz = park_position(i, cfg)
        r, g, b = BLOCK_COLORS[i % len(BLOCK_COLORS)]
        blocks.append(
            f'    <body name="block{i}" pos="{px} {py} {pz}">\n'
            f'      <freejoint name="block{i}"/>\n'
            f'      <geom name="block{i}" type="box" size="{sx} {sy} {sz}" mass="{cfg.block_mass}"'
            f' rgba="{r} {g} {b} 1" material="block" group="{BLOCK_GROUP}" contype="1"'
            f' conaffinity="3" friction="{cfg.block_friction} 0.005 0.0001" solimp="{solimp}"/>\n'
            f"    </body>"
        )
    palm_z = ln + 0.01
    return f"""<mujoco model="mjx_clutter">
  <compiler autolimits="true"/>
  <option timestep="{cfg.timestep}" iterations="{cfg.iterations}"
          ls_iterations="{cfg.ls_iterations}" cone="{cfg.cone}"
          solver="{cfg.solver}"/>
  <custom>
    <numeric name="max_contact_points" data="{cfg.max_contact_points}"/>
    <numeric name="max_geom_pairs" data="{cfg.max_geom_pairs}"/>
  </custom>
  <asset>
    <material name="table" rgba="{TABLE_COLOR[0]} {TABLE_COLOR[1]} {TABLE_COLOR[2]} 1"/>
    <material name="block" rgba="1 1 1 1"/>
    <material name="gripper" rgba="0.7 0.7 0.75 1"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <camera name="top" pos="0 0 1.2" xyaxes="1 0 0 0 1 0"/>
    <geom name="table" type="plane" size="{half} {half} 0.01" material="table"
          group="{TABLE_GROUP}" contype="1" conaffinity="1"
          friction="{cfg.block_friction} 0.005 0.0001" solimp="{solimp}"/>
    <body name="gripper" gravcomp="1">
      <joint name="gx" type="slide" axis="1 0 0" damping="1"/>
      <joint name="gy" type="slide" axis="0 1 0" damping="1"/>
      <joint name="gz" type="slide" axis="0 0 1" damping="1"/>
      <joint name="gyaw" type="hinge" axis="0 0 1" armature="0.005" damping="0.1"/>
      <geom name="palm" type="box" pos="0 0 {palm_z}" size="{cfg.max_opening / 2 + t} {w / 2} 0.01"
            mass="{cfg.gripper_mass}" material="gripper" group="{GRIPPER_GROUP}"
            contype="0" conaffinity="0"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="-1 0 0" range="0 {cfg.max_opening / 2}"
               armature="0.01" damping="1"/>
        <geom name="finger_l" type="box" pos="{-t / 2} 0 {ln / 2}" size="{t / 2} {w / 2} {ln / 2}"
              mass="0.05" material="gripper" group="{GRIPPER_GROUP}" contype="2" conaffinity="0"
              friction="{fr} 0.005 0.0001"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="1 0 0" range="0 {cfg.max_opening / 2}"
               armature="0.01" damping="1"/>
        <geom name="finger_r" type="box" pos="{t / 2} 0 {ln / 2}" size="{t / 2} {w / 2} {ln / 2}"
              mass="0.05" material="gripper" group="{GRIPPER_GROUP}" contype="2" conaffinity="0"
              friction="{fr} 0.005 0.0001"/>
      </body>
    </body>
{chr(10).join(blocks)}
  </worldbody>
  <equality>
    <joint joint1="finger_r" joint2="finger_l" polycoef="0 1 0 0 0" solref="0.004 1"/>
  </equality>
  <actuator>
    <position name="gx" joint="gx" kp="{cfg.gripper_kp}" dampratio="1"/>
    <position name="gy" joint="gy" kp="{cfg.gripper_kp}" dampratio="1"/>
    <position name="gz" joint="gz" kp="{cfg.gripper_kp}" dampratio="1"/>
    <position name="gyaw" joint="gyaw" kp="{cfg.yaw_kp}" dampratio="1"/>
    <position name="fingers" joint="finger_l" kp="{cfg.finger_kp}" dampratio="1"
              forcerange="{-cfg.finger_force} {cfg.finger_force}"/>
  </actuator>
</mujoco>
"""


def build_model(cfg: SceneConfig | None = None) -> mujoco.MjModel:
    """The scene's compiled MuJoCo model (table geom `table`, bodies `block0`...)."""
    return mujoco.MjModel.from_xml_string(build_xml(cfg or SceneConfig()))


PARK_ROW = 8
"""Parked slots per row: slots 0-7 keep the 8-slot scene's places, slots 8-15 a second row."""
PARK_SPACING = 0.15
"""Distance (m) between parked slots' centres: over a long block's 0.089 m diagonal, so parked
blocks never touch, and MJX's distance-ranked pair cull puts them last."""


def park_position(i: int, cfg: SceneConfig) -> tuple[float, float, float]:
    """Where block slot i waits out of play (m): in the air, `PARK_SPACING` from its neighbours,
    8 to a row along x, rows along +y."""
    row, col = divmod(i, PARK_ROW)
    return ((col - (PARK_ROW - 1) / 2) * PARK_SPACING, row * PARK_SPACING, cfg.park_height)


GRIPPER_PARK = (0.0, 0.0, 0.7, 0.0, 0.0, 0.0)
"""Gripper qpos while out of the camera's view (fingertips 0.7 m up, closed)."""


@dataclasses.dataclass(frozen=True)
class Layout:
    """Ids and static arrays resolved once from the model, with numpy.

    Attributes:
      n_blocks: block slots.
      block_qadr: int[n] qpos address of each block's free joint.
      block_vadr: int[n] qvel address of each block's free joint.
      block_geom: int[n] geom id of each block.
      block_half: f32[n, 3] half extents (m).
      block_kind: tuple of "cube" / "long" per slot.
      park_qpos: f32[n, 7] parked pose of each slot.
      table_geom: geom id of the table.
      finger_geoms: (left, right) geom ids.
    """

    n_blocks: int
    block_qadr: np.ndarray
    block_vadr: np.ndarray
    block_geom: np.ndarray
    block_half: np.ndarray
    block_kind: tuple[str, ...]
    park_qpos: np.ndarray
    table_geom: int
    finger_geoms: tuple[int, int]


def layout(model: mujoco.MjModel, cfg: SceneConfig) -> Layout:
    """Resolve names to ids for `model` built from `cfg`."""
    n = cfg.n_blocks
    jid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, f"block{i}") for i in range(n)]
    gid = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, f"block{i}") for i in range(n)]
    park = np.zeros((n, 7), np.float32)
    for i in range(n):
        park[i, :3] = park_position(i, cfg)
        park[i, 3] = 1.0
    return Layout(
        n_blocks=n,
        block_qadr=np.array([model.jnt_qposadr[j] for j in jid], np.int32),
        block_vadr=np.array([model.jnt_dofadr[j] for j in jid], np.int32),
        block_geom=np.array(gid, np.int32),
        block_half=np.array([model.geom_size[g] for g in gid], np.float32),
        block_kind=tuple(cfg.block_kind(i) for i in range(n)),
        park_qpos=park,
        table_geom=mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "table"),
        finger_geoms=(
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "finger_l"),
            mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "finger_r"),
        ),
    )


def yaw_quat(yaw):
    """Quaternion (w, x, y, z) of a rotation by `yaw` (rad) about z; works on numpy and jax."""
    xp = jnp if isinstance(yaw, jax.Array) else np
    return xp.stack([xp.cos(yaw / 2), 0 * yaw, 0 * yaw, xp.sin(yaw / 2)], axis=-1)


# ---------------------------------------------------------------------------------------------
# Arrangements: lists of {"size": "cube"|"long", "x": m, "y": m, "yaw": rad}.


def _corners(obj: dict, cfg: SceneConfig) -> np.ndarray:
    ext = cfg.long_size if obj["size"] == LONG else cfg.cube_size
    hx, hy = ext[0] / 2, ext[1] / 2
    c, s = math.cos(obj["yaw"]), math.sin(obj["yaw"])
    local = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
    rot = np.array([[c, -s], [s, c]])
    return local @ rot.T + np.array([obj["x"], obj["y"]])


def _overlap(a: np.ndarray, b: np.ndarray, tol: float = 1e-4) -> bool:
    # Separating-axis test of two convex quadrilaterals; touching (within tol) is not overlap.
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]]) / np.linalg.norm(e)
            pa, pb = a @ n, b @ n
            if pa.max() <= pb.min() + tol or pb.max() <= pa.min() + tol:
                return False
    return True


def _shown(v) -> str:
    """`v` as JSON writes it (true, "0.1", null), for messages; repr where JSON cannot."""
    try:
        return json.dumps(v, allow_nan=True)
    except (TypeError, ValueError):
        return repr(v)


def _coordinate(o: dict, k: int, key: str, unit: str, default=None) -> float:
    """objects[k][key] as a finite float; ValueError naming the object and the key.

    Only real numbers are taken: a JSON true/false (Python bool, a subclass of int) or a
    string such as "0.1" is an error rather than the 1.0 or 0.1 that float() would make of it.
    """
    if key not in o:
        if default is not None:
            return default
        raise ValueError(f"objects[{k}].{key}: missing (a number, {unit})")
    v = o[key]
    if isinstance(v, bool | np.bool_) or not isinstance(v, numbers.Real):
        raise ValueError(f"objects[{k}].{key}: must be a number ({unit}), got {_shown(v)}")
    try:
        f = float(v)
    except OverflowError:  # an integer beyond float's range
        f = math.inf
    if not math.isfinite(f):
        raise ValueError(f"objects[{k}].{key}: must be finite ({unit}), got {_shown(v)}")
    return f


def validate_arrangement(objects: list, cfg: SceneConfig) -> list[dict]:
    """Check an arrangement and return it normalised; raise ValueError naming the problem.

    Each object needs "size" ("cube" | "long"), "x", "y" (m, table-centred) and "yaw" (rad,
    default 0), each a finite real number (not a bool, not a string); other keys are ignored.
    Objects must lie wholly on the table, must not overlap, must be at most 8, and must fit the
    scene's block slots (at most `n_blocks - n_long` cubes and `n_long` long blocks).
    """
    if not isinstance(objects, list) or not objects:
        raise ValueError("objects: must be a non-empty list")
    out = []
    for k, o in enumerate(objects):
        if not isinstance(o, dict):
            raise ValueError(f"objects[{k}]: must be an object with size, x, y, yaw")
        size = o.get("size")
        if not isinstance(size, str) or size not in BLOCK_KINDS:
            raise ValueError(f"objects[{k}].size: must be one of {BLOCK_KINDS}, got {_shown(size)}")
        norm = {"size": size}
        norm["x"] = _coordinate(o, k, "x", "m")
        norm["y"] = _coordinate(o, k, "y", "m")
        norm["yaw"] = _coordinate(o, k, "yaw", "rad", default=0.0)
        half = cfg.table_size / 2
        if np.abs(_corners(norm, cfg)).max() > half + 1e-9:
            raise ValueError(f"objects[{k}]: off the table (|x|, |y| of a corner > {half} m)")
        out.append(norm)
    for a in range(len(out)):
        for b in range(a + 1, len(out)):
            if _overlap(_corners(out[a], cfg), _corners(out[b], cfg)):
                raise ValueError(f"objects[{a}] and objects[{b}]: overlap")
    if len(out) > MAX_IN_PLAY:
        raise ValueError(f"objects: {len(out)} objects; at most {MAX_IN_PLAY} are in play at once")
    n_cube = sum(o["size"] == CUBE for o in out)
    n_long = len(out) - n_cube
    if n_cube > cfg.n_blocks - cfg.n_long or n_long > cfg.n_long:
        raise ValueError(
            f"objects: {n_cube} cubes and {n_long} long blocks do not fit the scene's "
            f"{cfg.n_blocks - cfg.n_long} cube and {cfg.n_long} long block slots"
        )
    return out


def load_arrangement(path: str | pathlib.Path, cfg: SceneConfig) -> list[dict]:
    """Read and validate an arrangement JSON file `{"objects": [...]}`; ValueError if bad.

    Every message starts "arrangement PATH: " and names the object (objects[K]) and the key.
    """
    try:
        data = json.loads(pathlib.Path(path).read_text())
    except FileNotFoundError as e:
        raise ValueError(f"arrangement {path}: no such file") from e
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"arrangement {path}: not valid JSON ({e})") from e
    if not isinstance(data, dict) or "objects" not in data:
        raise ValueError(f'arrangement {path}: needs a top-level {{"objects": [...]}}')
    try:
        return validate_arrangement(data["objects"], cfg)
    except ValueError as e:
        raise ValueError(f"arrangement {path}: {e}") from e


def _row(kind: str, n: int, x0: float, y: float, yaw: float, cfg: SceneConfig) -> list[dict]:
    """n blocks side by side along x, centred on x0 + their half span."""
    ext = cfg.long_size if kind == LONG else cfg.cube_size
    along = ext[1] if abs(math.sin(yaw)) > 0.5 else ext[0]
    step = along + PLACE_GAP
    return [{"size": kind, "x": x0 + k * step, "y": y, "yaw": yaw} for k in range(n)]


# The slab's long blocks end at x = -3 cm; a start 1.6 cm past it clears the fingers' footprint
# (1.4 cm), so the descent reaches the table. The cubes' square starts at y = 1 cm.
TEST1_HAND_PUSHES = (
    (-0.014, 0.0605, math.pi),
    (-0.014, 0.020, math.pi),
    (-0.014, -0.020, math.pi),
    (0.06, -0.007, math.pi / 2),
)
"""Four pushes (start x m, y m, direction rad) placed by hand that clear Test 1 with the
detector's grasps between them (`tests/test_env.py`): three long blocks of the slab slid out
along their length from its free end, then one column of the cube square pushed away. Each
frees a grasp from the layout the ones before it leave."""


def fixed_arrangement(name: str, cfg: SceneConfig) -> list[dict]:
    """The hand-placed layouts of tightly touching blocks.

    test1: two tight packs. Four long blocks side by side (long sides touching) form one
      8 x 16 cm slab; four cubes form an 8 x 8 cm square. Every region is at least 8 cm across,
      wider than the gripper's opening, so no grasp exists until pushes separate blocks.
    test2: a pinwheel of four long blocks around a centre cube (one 12 x 12 cm square) and an L of
      three cubes (8 x 8 cm bounding box): no grasp until pushes break them up.
    """
    c, lg = cfg.cube_size[0] + PLACE_GAP, cfg.long_size[1] + PLACE_GAP
    if name == "test1":
        objs = [{"size": LONG, "x": -0.07, "y": -0.06 + k * lg, "yaw": 0.0} for k in range(4)]
        objs += [
            {"size": CUBE, "x": 0.06 + dx * c, "y": 0.03 + dy * c, "yaw": 0.0}
            for dx in (0, 1)
            for dy in (0, 1)
        ]
    elif name == "test2":
        a = cfg.long_size[0] / 2 - cfg.cube_size[0] / 2 + PLACE_GAP / 2  # 2 cm + gap/2
        b = cfg.long_size[1] / 2 + cfg.cube_size[0] / 2 + PLACE_GAP  # 4 cm + gap
        cx, cy = -0.05, 0.0
        objs = [
            {"size": CUBE, "x": cx, "y": cy, "yaw": 0.0},
            {"size": LONG, "x": cx + a, "y": cy + b, "yaw": 0.0},
            {"size": LONG, "x": cx - b, "y": cy + a, "yaw": math.pi / 2},
            {"size": LONG, "x": cx - a, "y": cy - b, "yaw": 0.0},
            {"size": LONG, "x": cx + b, "y": cy - a, "yaw": math.pi / 2},
        ]
        objs += [
            {"size": CUBE, "x": 0.1, "y": 0.07, "yaw": 0.0},
            {"size": CUBE, "x": 0.1 + c, "y": 0.07, "yaw": 0.0},
            {"size": CUBE, "x": 0.1, "y": 0.07 - c, "yaw": 0.0},
        ]
    else:
        raise ValueError(f"scenario: unknown fixed arrangement {name!r} (test1 or test2)")
    return validate_arrangement(objs, cfg)


def _grow_pack(rng: np.random.Generator, kinds: list[str], max_cells: int) -> list[tuple] | None:
    """One pack on a unit grid: each block (a cube is 1 cell, a long block 2) is put where it
    shares an edge with the blocks already placed, the pack at most `max_cells` cells across.
    Returns (kind, cells) per block; cells are (i, j) grid squares. None where a block finds no
    place (the pack grew into a dead end)."""
    taken: set = set()
    out = []
    for kind in kinds:
        shapes = [((0, 0),)] if kind == CUBE else [((0, 0), (1, 0)), ((0, 0), (0, 1))]
        if taken:
            free = {
                (a + da, b + db) for a, b in taken for da, db in ((1, 0), (-1, 0), (0, 1), (0, -1))
            } - taken  # cells that share an edge with the pack
        else:
            free = {(0, 0)}
        every = taken or {(0, 0)}
        lo = (min(c[0] for c in every), min(c[1] for c in every))
        hi = (max(c[0] for c in every), max(c[1] for c in every))
        cands = set()
        for f in free:  # every placement that covers a free cell and overlaps nothing
            for shape in shapes:
                for anchor in shape:
                    cells = tuple((f[0] + a - anchor[0], f[1] + b - anchor[1]) for a, b in shape)
                    if taken.intersection(cells):
                        continue
                    if all(
                        max(hi[d], *(c[d] for c in cells)) - min(lo[d], *(c[d] for c in cells))
                        < max_cells
                        for d in (0, 1)
                    ):
                        cands.add(cells)
        cands = sorted(cands)  # a fixed order, so a seed gives one pack
        if not cands:
            return None
        cells = cands[rng.integers(len(cands))]
        taken |= set(cells)
        out.append((kind, cells))
    return out


def random_packs(n: int, cfg: EnvConfig, seed: int = 0) -> list[list[dict]]:
    """`n` random arrangements of tightly packed blocks (deterministic in `seed`).

    Each takes k blocks (k uniform in [max(min_blocks, 2), max_blocks], kinds drawn from the
    scene's slots, so a 16-slot scene gives any mix) and grows them into one or two packs of
    touching blocks on the cube's grid (at most 4 cells, 16 cm, across; 5 for over 12 cells),
    like the hand-placed Test 1 and Test 2 layouts but random. Each pack is turned by a random yaw
    about its centre and placed by `cfg.pack_placement`: "centre", uniformly in the centred
    square of 0.75 x the push zone, every corner 3 cm inside the table's edge; "table", anywhere
    it fits within `pack_margin` of the edge, slid against an edge or into a corner with
    probabilities `pack_edge` / `pack_corner`, and in a `pack_loose` fraction of layouts some
    blocks lie loose beside the packs. Two packs are at least 4 cm apart (the layout is drawn
    again otherwise). Every arrangement passes `validate_arrangement`. Edge- or corner-only
    packs: `cfg` with pack_edge + pack_corner = 1.
    """
    sc = cfg.scene
    cell = sc.cube_size[0] + PLACE_GAP
    slots = [LONG] * sc.n_long + [CUBE] * (sc.n_blocks - sc.n_long)
    table = cfg.pack_placement == "table"
    out = []
    for p in range(n):
        rng = np.random.default_rng([seed, p])
        k = int(rng.integers(max(cfg.min_blocks, 2), cfg.max_blocks + 1))
        kinds = [slots[i] for i in rng.permutation(len(slots))[:k]]
        loose = []
        if table and k >= 3 and rng.uniform() < cfg.pack_loose:
            n_loose = int(rng.integers(1, k - 1))  # at least 2 blocks stay packed
            loose, kinds = kinds[:n_loose], kinds[n_loose:]
        kp = len(kinds)
        n_packs = 1 if kp < 4 else int(rng.integers(1, 3))
        cut = kp if n_packs == 1 else int(rng.integers(2, kp - 1))
        groups = [kinds[:cut], kinds[cut:]] if n_packs == 2 else [kinds]
        placed = None
        while placed is None:
            # 4 cells (16 cm) across; 5 for a pack of over 12 cells (7 or 8 long blocks, only
            # on 16 slots), which a 4 x 4 square holds only as an exact tiling.
            shapes = [_grow_pack(rng, g, 4 + (_cells(g) > 12)) for g in groups]
            if any(sh is None for sh in shapes):
                continue
            for _ in range(20):  # placements of these packs before growing others
                if table:
                    placed = _place_on_table(rng, shapes, loose, cell, cfg)
                else:
                    placed = _place_packs(rng, shapes, cell, cfg)
                if placed is not None:
                    break
        out.append(validate_arrangement(placed, sc))
    return out


def _cells(kinds: list[str]) -> int:
    """Grid cells that blocks of `kinds` cover (a cube 1, a long block 2)."""
    return sum(1 + (k == LONG) for k in kinds)


def _pack_objects(blocks: list, cell: float, yaw: float) -> list[dict]:
    """Blocks of one `_grow_pack` pack turned by `yaw` about the pack's centre, centred on the
    origin (objects with x, y in m)."""
    centres = [np.mean(cells, axis=0) * cell for _, cells in blocks]
    mid = (np.min(centres, axis=0) + np.max(centres, axis=0)) / 2
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    pack = []
    for (kind, cells), c in zip(blocks, centres, strict=True):
        along_y = kind == LONG and cells[0][0] == cells[1][0]
        x, y = rot @ (c - mid)
        pack.append({"size": kind, "x": x, "y": y, "yaw": yaw + along_y * np.pi / 2})
    return pack


def _moved(pack: list[dict], shift) -> list[dict]:
    return [{**o, "x": o["x"] + shift[0], "y": o["y"] + shift[1]} for o in pack]


def _place_packs(
    rng: np.random.Generator, shapes: list, cell: float, cfg: EnvConfig
) -> list[dict] | None:
    """ "centre" placement: packs from `_grow_pack` turned by a random yaw each, centred
    uniformly within 0.75 x the push zone's half side (m) of the table centre; None unless every
    corner is 3 cm inside the table's edge and two packs are at least 4 cm apart."""
    sc = cfg.scene
    reach = 0.75 * cfg.push_zone_half  # 9 cm at the paper's zone
    edge = sc.table_size / 2 - 0.03
    objs, hulls = [], []
    for blocks in shapes:
        pack = _pack_objects(blocks, cell, rng.uniform(-np.pi, np.pi))
        pack = _moved(pack, rng.uniform(-reach, reach, 2))
        objs += pack
        hulls.append(np.concatenate([_corners(o, sc) for o in pack]))
    inside = all(np.abs(h).max() <= edge for h in hulls)
    apart = len(hulls) == 1 or _hull_gap(hulls[0], hulls[1]) >= 0.04
    return objs if inside and apart else None


def pack_shift(
    rng: np.random.Generator, corners: np.ndarray, cfg: EnvConfig
) -> tuple[np.ndarray, str]:
    """ "table" placement of one pack whose block corners (f32[N, 2], m) are centred on the
    origin: the shift f32[2] (m) that puts it uniformly where it fits inside `pack_margin` of the
    edge, or against an edge ("edge") or into a corner ("corner") with their probabilities;
    returns the shift and "free" / "edge" / "corner"."""
    e = cfg.scene.table_size / 2 - cfg.pack_margin
    lo, hi = -e - corners.min(axis=0), e - corners.max(axis=0)  # the shifts that keep it inside
    shift = rng.uniform(lo, hi)
    u = rng.uniform()
    if u < cfg.pack_corner:
        side = rng.integers(2, size=2)  # one corner: low or high end on each axis
        return np.where(side == 1, hi, lo), "corner"
    if u < cfg.pack_corner + cfg.pack_edge:
        axis, side = int(rng.integers(2)), int(rng.integers(2))
        shift[axis] = (lo, hi)[side][axis]
        return shift, "edge"
    return shift, "free"


def _place_on_table(
    rng: np.random.Generator, shapes: list, loose: list[str], cell: float, cfg: EnvConfig
) -> list[dict] | None:
    """ "table" placement: packs from `_grow_pack` turned by a random yaw each and placed by
    `pack_shift`, then the `loose` blocks (kinds) one by one at uniform places and yaws inside
    `pack_margin` of the edge, overlapping nothing (20 tries each); None unless two packs are at
    least 4 cm apart and every loose block found a place."""
    sc = cfg.scene
    objs, hulls = [], []
    for blocks in shapes:
        pack = _pack_objects(blocks, cell, rng.uniform(-np.pi, np.pi))
        shift, _ = pack_shift(rng, np.concatenate([_corners(o, sc) for o in pack]), cfg)
        pack = _moved(pack, shift)
        objs += pack
        hulls.append(np.concatenate([_corners(o, sc) for o in pack]))
    if len(hulls) == 2 and _hull_gap(hulls[0], hulls[1]) < 0.04:
        return None
    polys = [_corners(o, sc) for o in objs]
    e = sc.table_size / 2 - cfg.pack_margin
    for kind in loose:
        for _ in range(20):
            o = {"size": kind, "x": 0.0, "y": 0.0, "yaw": rng.uniform(-np.pi, np.pi)}
            c = _corners(o, sc)
            x, y = rng.uniform(-e - c.min(axis=0), e - c.max(axis=0))
            o["x"], o["y"] = x, y
            c = c + np.array([x, y])
            if not any(_overlap(c, q) for q in polys):
                objs.append(o)
                polys.append(c)
                break
        else:
            return None
    return objs


def _hull_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance (m) between the convex hulls of two point sets (f32[N, 2], f32[M, 2]), from
    below: the largest gap between their projections over 16 directions (the exact distance is
    the largest over all directions)."""
    gaps = []
    for ang in np.linspace(0, np.pi, 16, endpoint=False):
        n = np.array([np.cos(ang), np.sin(ang)])
        pa, pb = a @ n, b @ n
        gaps.append(max(pb.min() - pa.max(), pa.min() - pb.max()))
    return float(max(gaps))


def arrangement_qpos(objects: list[dict], lay: Layout, cfg: SceneConfig) -> np.ndarray:
    """Block part of qpos (f32[n_blocks, 7]) placing `objects` at rest on the table.

    Objects take the free slots of their kind in order; slots left over are parked.
    """
    q = lay.park_qpos.copy()
    free = {
        kind: [i for i in range(lay.n_blocks) if lay.block_kind[i] == kind] for kind in BLOCK_KINDS
    }
    for o in objects:
        i = free[o["size"]].pop(0)
        q[i, :3] = (o["x"], o["y"], lay.block_half[i, 2] + 1e-4)
        q[i, 3:] = yaw_quat(np.float32(o["yaw"]))
    return q


def random_drop(rng: jax.Array, lay: Layout, cfg: EnvConfig) -> tuple[jax.Array, jax.Array]:
    """A random drop of k blocks, k uniform in [min_blocks, max_blocks] (jittable).

    Returns:
      qpos f32[n_blocks, 7]: dropped blocks spread over the central square of side
        `drop_region` (m) with random yaw, one above another (0.045 m apart) so none starts
        interpenetrating; the others parked. They fall and settle under physics
        afterwards.
      active bool[n_blocks]: which slots are in play.
    """
    n = lay.n_blocks
    k_rng, perm_rng, xy_rng, yaw_rng = jax.random.split(rng, 4)
    k = jax.random.randint(k_rng, (), cfg.min_blocks, cfg.max_blocks + 1)
    order = jax.random.permutation(perm_rng, n)  # order[r] = slot dropped r-th
    rank = jnp.zeros(n, jnp.int32).at[order].set(jnp.arange(n))
    active = rank < k
    xy = jax.random.uniform(xy_rng, (n, 2), minval=-0.5, maxval=0.5) * cfg.drop_region
    yaw = jax.random.uniform(yaw_rng, (n,), minval=-jnp.pi, maxval=jnp.pi)
    z = cfg.drop_height + 0.045 * rank
    pose = jnp.concatenate([xy, z[:, None], yaw_quat(yaw)], axis=-1)
    qpos = jnp.where(active[:, None], pose, jnp.asarray(lay.park_qpos))
    return qpos, active


def pack_bank(lay: Layout, cfg: EnvConfig) -> tuple[np.ndarray, np.ndarray]:
    """`cfg.pack_bank` random packs (`random_packs`, seed 0) as block qpos f32[K, n_blocks, 7]
    and in-play masks bool[K, n_blocks], for `reset_arrangement`."""
    q = np.stack([arrangement_qpos(o, lay, cfg.scene) for o in random_packs(cfg.pack_bank, cfg)])
    return q, q[..., 2] < cfg.scene.park_height / 2


def reset_arrangement(
    rng: jax.Array, lay: Layout, cfg: EnvConfig, packs: tuple | None = None
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The arrangement of a random-scenario reset (jittable): `random_drop(rng)`, or with
    probability `cfg.pack_fraction` one of `packs` (q f32[K, n_blocks, 7], active
    bool[K, n_blocks]: `random_packs` through `arrangement_qpos`). The choice and the pack come
    from streams of their own (fold_in 2 and 3), so the drops of a seed stay as they were.

    Returns qpos f32[n_blocks, 7] and active bool[n_blocks], as `random_drop`, and bool[]:
    whether it placed a pack.
    """
    q, active = random_drop(rng, lay, cfg)
    if packs is None:
        return q, active, jnp.zeros((), bool)
    use = jax.random.uniform(jax.random.fold_in(rng, 2)) < cfg.pack_fraction
    k = jax.random.randint(jax.random.fold_in(rng, 3), (), 0, len(packs[0]))
    q = jnp.where(use, jnp.asarray(packs[0])[k], q)
    return q, jnp.where(use, jnp.asarray(packs[1])[k], active), use
