"""Every parameter of mjx_clutter, with units, in one place.

Each dataclass is constructible with no arguments; the defaults are the paper's settings where the
paper gives one, and physically sensible, documented choices where it is silent (README, "Choices").
Fields that fix array shapes or loop counts are static under `jax.jit`; the rest may be traced.
All lengths are metres, angles radians, times seconds, masses kilograms, unless a name says `_px`.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

MAX_BLOCKS = 16
"""Most block slots a scene may hold (8 cube and 8 long slots cover any mix of 8 blocks)."""
MAX_IN_PLAY = 8
"""Most blocks on the table at once (the paper's up to 8; the contact caps are tuned for it)."""
CUBE = "cube"
LONG = "long"
BLOCK_KINDS = (CUBE, LONG)


class ConfigError(ValueError):
    """A bad config value; `field` names the dataclass field (the command line maps it to a
    flag)."""

    def __init__(self, field: str, msg: str):
        super().__init__(f"{field}: {msg}")
        self.field, self.msg = field, msg


def _require(cond: bool, name: str, msg: str) -> None:
    if not cond:
        raise ConfigError(name, msg)


@dataclass(frozen=True)
class SceneConfig:
    """The MJCF scene: table, blocks, gripper, physics options."""

    table_size: float = 0.4
    """Side of the square table top (m). The paper's table is 0.4 m x 0.4 m."""
    n_blocks: int = 8
    """Block bodies in the model (block0 ... block{n-1}); at most 16, of which at most 8 are in
    play at once. Unused ones are parked. 8 slots (4 cube, 4 long) are the paper's scene; 16
    (8 and 8) hold any mix of up to 8 blocks."""
    n_long: int = 4
    """How many of the block bodies are long 4x8x4 cm blocks (the last `n_long` slots); the others
    are 4x4x4 cm cubes."""
    cube_size: tuple[float, float, float] = (0.04, 0.04, 0.04)
    """Full extents of a cube (m): x, y, z."""
    long_size: tuple[float, float, float] = (0.08, 0.04, 0.04)
    """Full extents of a long block (m): x (long side), y, z."""
    block_mass: float = 0.05
    """Mass of every block (kg)."""
    block_friction: float = 0.8
    """Sliding friction coefficient of blocks and table (MuJoCo takes the max of a pair)."""
    contact_solimp: tuple[float, float, float] = (0.95, 0.99, 0.001)
    """MuJoCo solimp of blocks and table (dmin, dmax, width m), stiffer than MuJoCo's default
    (0.9, 0.95): with the default a cube leaning on two blocks crept 2-4 mm/s."""
    contact_solref: tuple[float, float] = (0.01, 1.0)
    """MuJoCo solref of blocks and table (time constant s, damping ratio); default 0.02 s.
    (0.99, 0.999) solimp stopped creep in C but went NaN in float32 MJX."""
    finger_friction: float = 1.5
    """Sliding friction coefficient of the fingertips, high enough to hold a block."""
    max_opening: float = 0.07
    """Largest distance between the inner faces of the two fingers (m): the gripper's opening."""
    finger_thickness: float = 0.01
    """Finger extent along the closing direction (m)."""
    finger_width: float = 0.02
    """Finger extent across the closing direction (m)."""
    finger_length: float = 0.06
    """Finger extent vertically (m); the palm sits above, so blocks up to this tall fit."""
    finger_force: float = 15.0
    """Largest force each finger's actuator applies (N)."""
    gripper_mass: float = 0.4
    """Mass of the gripper's palm carriage (kg); each finger adds 0.05 kg."""
    gripper_kp: float = 4000.0
    """Stiffness of the x, y, z position actuators (N/m); critically damped."""
    yaw_kp: float = 40.0
    """Stiffness of the yaw position actuator (N m / rad); critically damped."""
    finger_kp: float = 2000.0
    """Stiffness of the finger position actuator (N/m); force-limited by `finger_force`."""
    timestep: float = 0.005
    """Physics time step (s)."""
    iterations: int = 10
    """Solver iterations: 4 flipped a landing long block (float32); 6 let a block leaning on
    another creep 2 mm/s; 10 holds it below 0.2 mm/s."""
    ls_iterations: int = 4
    """Solver line-search iterations: 4 runs a push decision 1.16x faster than 8 at 4096 worlds and
    leaves the blocks where 8 does, to within float32 noise (docs/PERFORMANCE.md, "levers")."""
    solver: str = "Newton"
    """Constraint solver, "Newton" or "CG" (MJX's two; CG skips Newton's factorisation of the
    constraint Hessian each iteration and may need more iterations to converge)."""
    cone: str = "pyramidal"
    """Friction cone, "pyramidal" or "elliptic" (elliptic keeps slanted pushes on their line, at
    about 22% more physics cost)."""
    max_contact_points: int = 64
    """MJX contact-point cap per world: a packed layout reaches 48, a grasp 40, a push 43."""
    max_geom_pairs: int = 12
    """MJX cap on box-box candidate pairs per world (the plane table is exempt)."""
    park_height: float = 1.0
    """Height (m) above the table where removed or unused blocks are held, out of every contact
    and above the camera's ray origin."""

    @property
    def max_in_play(self) -> int:
        """Most blocks on this scene's table at once: its slots, at most MAX_IN_PLAY."""
        return min(self.n_blocks, MAX_IN_PLAY)

    def __post_init__(self) -> None:
        _require(self.table_size > 0, "table_size", "must be positive")
        _require(1 <= self.n_blocks <= MAX_BLOCKS, "n_blocks", f"must be in [1, {MAX_BLOCKS}]")
        _require(0 <= self.n_long <= self.n_blocks, "n_long", "must be in [0, n_blocks]")
        for name in ("cube_size", "long_size"):
            v = getattr(self, name)
            _require(len(v) == 3 and all(s > 0 for s in v), name, "needs 3 positive extents")
        for name in (
            "block_mass",
            "block_friction",
            "finger_friction",
            "max_opening",
            "finger_thickness",
            "finger_width",
            "finger_length",
            "finger_force",
            "gripper_mass",
            "gripper_kp",
            "yaw_kp",
            "finger_kp",
            "timestep",
            "park_height",
        ):
            _require(getattr(self, name) > 0, name, "must be positive")
        _require(self.iterations >= 1, "iterations", "must be >= 1")
        _require(self.ls_iterations >= 1, "ls_iterations", "must be >= 1")
        _require(self.cone in ("pyramidal", "elliptic"), "cone", "must be pyramidal or elliptic")
        _require(self.solver in ("Newton", "CG"), "solver", "must be Newton or CG")
        _require(self.max_contact_points >= 1, "max_contact_points", "must be >= 1")
        _require(self.max_geom_pairs >= 1, "max_geom_pairs", "must be >= 1")

    def block_kind(self, i: int) -> str:
        """Kind of block slot i: "cube" or "long"."""
        return LONG if i >= self.n_blocks - self.n_long else CUBE

    def block_extents(self, i: int) -> tuple[float, float, float]:
        """Full extents (m) of block slot i."""
        return self.long_size if self.block_kind(i) == LONG else self.cube_size


@dataclass(frozen=True)
class RenderConfig:
    """The top-down orthographic camera over the table (height maps)."""

    grasp_res: int = 288
    """Side (pixels) of the height map used for grasp detection."""
    policy_res: int = 84
    """Side (pixels) of the height map given to the policy; rendered directly, not resized."""
    table_size: float = 0.4
    """Side of the imaged square (m); equal to the table's, so the map covers the table top."""
    ray_origin_z: float = 0.5
    """Height (m) the vertical rays start from: above any block on the table, below parked ones."""

    def __post_init__(self) -> None:
        _require(self.grasp_res > 0, "grasp_res", "must be positive")
        _require(self.policy_res > 0, "policy_res", "must be positive")
        _require(self.table_size > 0, "table_size", "must be positive")
        _require(self.ray_origin_z > 0, "ray_origin_z", "must be positive")


@dataclass(frozen=True)
class GraspConfig:
    """The morphology grasp detector (the paper's Algorithm 1). Defaults are for 288x288 maps of
    the 0.4 m table (720 px per m)."""

    height_threshold: float = 0.01
    """Binary image: a pixel is object where the height map exceeds this (m)."""
    tau: float = 0.01
    """Validity margin (m): each fingertip landing patch must be lower than the grasp centre by
    more than tau."""
    delta_px: float = 43.2
    """Largest grasp width (pixels): the opening (0.07 m) less 5 mm clearance per finger, 0.06 m."""
    finger_clearance_px: float = 3.6
    """Gap (pixels) between the rectangle's short side and the finger's inner face (5 mm)."""
    finger_thickness_px: float = 7.2
    """Finger extent along the closing direction (pixels), 10 mm."""
    finger_width_px: float = 14.4
    """Finger extent across the closing direction (pixels), 20 mm."""
    max_regions: int = 16
    """Static cap on connected regions considered per image (at least 16)."""
    mode: str = "optimized"
    """"optimized" (validity rule and delta) or "original" (every region, no rule, no delta)."""
    connectivity: int = 8
    """Pixel connectivity of regions, 4 or 8 (8 matches cv2.connectedComponents' default)."""
    square_tol_px: float = 2.0
    """A region whose rectangle's sides differ by at most this (pixels) is a near square (a cube):
    when the grasp across its short side is invalid, the grasp turned by 90 degrees is tried."""
    label_iters: int = 32
    """Static cap on rounds (count) of the labelling loop (hook to the smallest neighbouring label,
    then two pointer jumps). Block scenes converge in about 5; 1-px mazes, spirals and percolation
    noise of 288x288 in at most 10 (tests). An image still changing at the cap has found=False."""
    max_hull_vertices: int = 64
    """Static cap on convex-hull vertices (count) per region; block scenes have at most about 25.
    A region with more is never a grasp candidate (its hull_ok is False)."""
    max_hull_candidates: int = 96
    """Static cap on the rows (count) per hull chain that pass the hull's local pre-filter (the
    vertices of the chain cut into 16-row blocks; at least 2 a block, 36 for a region 288 rows
    tall). Block scenes need at most about 60 (600 random scenes, 1-8 blocks, blobs). A region
    with more is never a grasp candidate (its hull_ok is False), like one over
    max_hull_vertices."""

    hull: str = "auto"
    """Convex-hull method: "blocks" (each row tested within its 16-row block first, then the
    blocks' vertices against each other: 3.2x faster detection on a CPU), "pairwise" (every
    row against every other), or "auto": "blocks" on the CPU backend, "pairwise" elsewhere
    (XLA's GPU compiler did not finish compiling "blocks" in 140 s at 1024 maps). Both find
    the same grasps (tests)."""

    def __post_init__(self) -> None:
        _require(self.height_threshold > 0, "height_threshold", "must be positive")
        _require(
            self.hull in ("auto", "blocks", "pairwise"), "hull", "must be auto, blocks or pairwise"
        )
        _require(self.tau >= 0, "tau", "must be >= 0")
        _require(self.delta_px > 0, "delta_px", "must be positive")
        _require(self.max_regions >= 1, "max_regions", "must be >= 1")
        _require(self.mode in ("original", "optimized"), "mode", "must be original or optimized")
        _require(self.connectivity in (4, 8), "connectivity", "must be 4 or 8")
        _require(self.square_tol_px >= 0, "square_tol_px", "must be >= 0")
        _require(self.label_iters >= 1, "label_iters", "must be >= 1")
        _require(self.max_hull_vertices >= 3, "max_hull_vertices", "must be >= 3")
        _require(self.max_hull_candidates >= 3, "max_hull_candidates", "must be >= 3")


@dataclass(frozen=True)
class EnvConfig:
    """The clutter-clearing environment: arrangements, primitives, episode rules, rewards."""

    scene: SceneConfig = field(default_factory=SceneConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    grasp: GraspConfig = field(default_factory=GraspConfig)
    scenario: str = "random"
    """"random", "test1", "test2", or the path of an arrangement JSON file."""
    min_blocks: int = 1
    """Random drops place k blocks, k uniform in [min_blocks, max_blocks]."""
    max_blocks: int = 8
    """Upper end of k for random drops and packs (at most scene.n_blocks and 8)."""
    drop_region: float = 0.24
    """Side (m) of the central square over which random drops are spread."""
    pack_fraction: float = 0.0
    """Fraction of random-scenario resets that place a random tight pack of touching blocks
    (`scene.random_packs`, one or two packs on a 4 cm grid, like the hand-placed Test 1 and
    Test 2 layouts) instead of a random drop: training on the pushes that such packs need. 0 is
    the paper's protocol, and evaluation always uses 0."""
    pack_bank: int = 1024
    """Distinct random packs drawn at env construction (seed 0) when `pack_fraction` > 0."""
    pack_placement: str = "centre"
    """Where `scene.random_packs` puts packs: "centre" (each pack's centre uniform in the centred
    square of 0.75 x the push zone, every corner 3 cm inside the edge: the packs that trained the
    shipped policy) or "table" (anywhere it fits inside `pack_margin` of the edge, any yaw, slid
    against an edge or into a corner with probabilities `pack_edge` and `pack_corner`, loose
    blocks beside the packs in a `pack_loose` fraction of layouts)."""
    pack_margin: float = 0.01
    """"table" placement: the least gap (m) between a block's corner and the table's edge; a pack
    slid against an edge has a corner at exactly this gap."""
    pack_edge: float = 0.25
    """"table" placement: probability that a pack is slid against one edge (chosen uniformly)."""
    pack_corner: float = 0.25
    """"table" placement: probability that a pack is slid into one corner (against two edges)."""
    pack_loose: float = 0.25
    """"table" placement: fraction of layouts of 3 or more blocks in which 1 to k - 2 of the k
    blocks lie loose, one by one at uniform places and yaws on the table (inside `pack_margin`,
    overlapping nothing), beside the packs of the others, as a random drop scatters them."""
    drop_height: float = 0.03
    """Height (m) of the lowest dropped block's centre; each further block is 0.045 m higher."""
    decision_steps: int = 160
    """Physics steps of one decision (a push or a grasp), the same for both (0.8 s at 5 ms)."""
    settle_decisions: int = 1
    """Decisions' worth of physics (`decision_steps` each, the gripper parked) that a fresh
    arrangement settles for before its first image: the reset step and settle_decisions - 1
    settle steps after it, none of them a decision of the episode. A drop needs about 0.8 s to
    come to rest (blocks fall from up to 0.35 m): one 160-step decision, or two of 80."""
    push_distance: float = 0.1
    """Length (m) of the straight push stroke."""
    push_edge_guard: bool = False
    """Cut a push's stroke where the objects it can move (those on its path and those touching
    them), each moving at most the finger's travel after first contact, could leave the table
    (`primitives.push_stroke`). False: the full stroke wherever it ends (the paper limits where
    a push starts, not what it pushes off)."""
    push_zone: float = 0.6
    """Push start points cover a centred square of this fraction of the table side."""
    push_min_height: float = 0.015
    """Lowest fingertip height (m) while pushing: 1.5 cm above the table as in the paper."""
    hover_height: float = 0.1
    """Fingertip height (m) the gripper arrives at above a start point, over a 2-block stack."""
    grasp_depth: float = 0.025
    """How far (m) below the grasp centre's top surface the fingertips descend."""
    grasp_min_height: float = 0.004
    """Lowest fingertip height (m) during a grasp (fingers do not collide with the table)."""
    lift_height: float = 0.15
    """Fingertip height (m) a grasp lifts to."""
    lift_success_height: float = 0.1
    """A grasp succeeds when a block's centre is above this height (m) at the end of the hold."""
    change_threshold: float = 0.01
    """A pixel of the 84x84 map changed when its height moved by more than this (m)."""
    change_fraction: float = 0.005
    """A push earns 0.5 when more than this fraction of the 84x84 pixels changed."""
    lost_push_reward: float = 0.0
    """Reward of a push that knocks a block off the table, in place of the paper's rule (whose
    image-change term would pay 0.5 for it): a lost block makes the episode uncleared. The paper
    only says that start points are limited so as not to push objects off the table."""
    strand_push_reward: float = 0.5
    """Reward of a push that changed the image, freed no grasp, and left more blocks beyond the
    push zone than it found there, in place of the change term's 0.5 (the paper's rule, the
    default). No push start lies behind a block beyond the zone, so a push can only move it
    along the edge or further out: a pair stranded there is the paper's "double objects"
    failure. Below 0.5 the critic learns that stranding is worse than other changes."""
    max_pushes: int = 15
    """An episode ends after this many pushes."""
    max_failed_grasps: int = 2
    """After this many failed grasps in a row the next decision is a push."""
    max_decisions: int = 40
    """Hard bound on decisions per episode, so every episode ends."""
    grasp_only: bool = False
    """Never push: where a push would be needed the episode ends, uncleared (VPG's baseline)."""
    input: str = "depth"
    """Policy input: "depth" (1 channel), "rgb" (3) or "rgbd" (4)."""
    physics: str = "auto"
    """Engine of a decision's physics: "jax" (MJX's JAX solver, any device), "warp" (MuJoCo
    Warp: the whole rollout one CUDA graph; needs warp-lang and a CUDA device) or "auto": warp
    where both are present, else jax. Runs save the engine that ran."""

    def __post_init__(self) -> None:
        most = self.scene.max_in_play
        _require(
            1 <= self.min_blocks <= self.max_blocks <= most,
            "min_blocks/max_blocks",
            f"need 1 <= min_blocks <= max_blocks <= {most} (n_blocks {self.scene.n_blocks},"
            f" at most {MAX_IN_PLAY} in play)",
        )
        _require(self.input in ("depth", "rgb", "rgbd"), "input", "must be depth, rgb or rgbd")
        _require(self.physics in ("auto", "jax", "warp"), "physics", "must be auto, jax or warp")
        for name in (
            "decision_steps",
            "settle_decisions",
            "max_pushes",
            "max_decisions",
        ):
            _require(getattr(self, name) >= 1, name, "must be >= 1")
        for name in ("push_distance", "push_zone", "drop_region", "hover_height", "lift_height"):
            _require(getattr(self, name) > 0, name, "must be positive")
        _require(0 <= self.pack_fraction <= 1, "pack_fraction", "must be in [0, 1]")
        for name in ("lost_push_reward", "strand_push_reward"):
            _require(-1 <= getattr(self, name) <= 1, name, "must be in [-1, 1]")
        _require(self.pack_bank >= 1, "pack_bank", "must be >= 1")
        _require(
            self.pack_placement in ("centre", "table"), "pack_placement", "must be centre or table"
        )
        _require(
            0 <= self.pack_margin < self.scene.table_size / 4,
            "pack_margin",
            "must be in [0, table_size / 4)",
        )
        for name in ("pack_edge", "pack_corner", "pack_loose"):
            _require(0 <= getattr(self, name) <= 1, name, "must be in [0, 1]")
        _require(
            self.pack_edge + self.pack_corner <= 1 + 1e-9,
            "pack_edge/pack_corner",
            "must sum to at most 1",
        )
        _require(self.push_zone <= 1, "push_zone", "must be <= 1 (starts on the table)")
        _require(
            abs(self.render.table_size - self.scene.table_size) < 1e-9,
            "render.table_size",
            "must equal scene.table_size",
        )

    @property
    def push_zone_half(self) -> float:
        """Half the side (m) of the push zone: an action's start (a1, a2) in [-1, 1] lies
        a1 * push_zone_half, a2 * push_zone_half from the table's centre."""
        return self.push_zone * self.scene.table_size / 2

    @property
    def obs_channels(self) -> int:
        """Channels of the policy observation."""
        return {"depth": 1, "rgb": 3, "rgbd": 4}[self.input]


SYMMETRY_GROUPS = ("none", "mirror", "d4")
"""Names of the table's symmetry groups (`symmetry.GROUPS` holds their elements): replay
augmentation (`TD3Config.augment`) and the push chooser (`ChooserConfig.symmetries`)."""


@dataclass(frozen=True)
class TD3Config:
    """TD3 for pushes and the training loop around it."""

    num_envs: int = 4
    """Parallel worlds."""
    total_pushes: int = 400
    """Training length in stored push transitions (summed over worlds)."""
    seed: int = 0
    """Random seed of everything: networks, noise, arrangements."""
    validate_every: int = 4000
    """train.py validates the policy with its own push chooser every this many stored pushes
    and at the end, on Test 1, Test 2, random drops and held-out packs
    (`evaluate.validation_set`), and keeps the best by mean completion in WORKDIR/best, which
    eval.py and export use. 0: never. Saved with the run, so a resume validates as it did."""
    validate_episodes: int = 0
    """Episodes of each validation set (one batch of 4x this many worlds); 0: min(50,
    num_envs), so a CPU run of a few worlds validates on as many a set."""
    gamma: float = 0.5
    """Discount; the paper finds 0.5 best (0.9 and above worse)."""
    actor_lr: float = 3e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 3e-4
    """Adam learning rate of the critics."""
    batch_size: int = 128
    """Minibatch size of every update."""
    tau: float = 0.01
    """Polyak rate of the target networks."""
    expl_noise: float = 0.2
    """Std of the Gaussian exploration noise in training (action units)."""
    target_noise: float = 0.1
    """Std of the target-policy smoothing noise (not on a3)."""
    target_noise_clip: float = 0.25
    """Clip of the target-policy smoothing noise."""
    eval_noise: float = 0.1
    """Std of the Gaussian noise kept in evaluation (not on a3), as the paper does."""
    policy_delay: int = 2
    """Actor and target updates once every this many critic updates."""
    buffer_size: int = 100_000
    """Replay capacity in push transitions."""
    warmup_pushes: int = 128
    """Pushes with uniform random actions before the policy acts (summed over worlds)."""
    updates_per_step: float = 0.25
    """Gradient updates per stored push (update-to-data ratio)."""
    steps_per_interval: int = 8
    """Environment decisions (of every world) per jitted training interval."""
    trunk_channels: tuple[int, ...] = (32, 64, 64)
    """Channels of the convolutional trunk shared in design by actor and critics."""
    hidden: int = 256
    """Units of the fully connected layer after the trunk (SeLU); also the width of the critic's
    action features and of its layer after the concatenation."""
    bn_momentum: float = 0.99
    """Decay of the critics' BatchNorm running averages per critic update (flax `momentum`)."""
    candidates: int = 0
    """Uniform random actions that the twin critic scores (min of Q1, Q2) beside the actor's own,
    in training only: a world pushes with the best-scored one (exploration noise added), and the
    actor's update also pulls it toward its minibatch rows' best-scored candidate where that
    scores above the actor's action (weight `candidate_pull`). 0: the paper's TD3, the actor's
    action alone. In evaluation the saved push chooser (`ChooserConfig`) decides."""
    augment: str = "none"
    """Replay augmentation by the table's symmetries (`symmetry`): "none" (the paper's), "mirror"
    (each minibatch row mirrored x -> -x or not, at random) or "d4" (each row turned by one of
    the square's 8 symmetries). Needs image observations and the 4-number push action."""
    critic_patch: int = 0
    """Critics that read only the map around the push, turned into the push's frame: a square
    of this many policy pixels, a quarter of it behind the start (`networks.PatchCritic`; 40 at
    84 pixels: 19 cm across). 0: the paper's critics, the whole image and the action's four
    numbers. Needs image observations with square pixels and the 4-number push action."""
    critic_patch_zone: float = 0.6
    """The push zone's side as a fraction of the table's, for `critic_patch` (where an action's
    start lies on the map); the training and evaluation commands copy `EnvConfig.push_zone`
    here, and `td3.make_train` refuses a config where the two differ."""
    candidate_pull: float = 10.0
    """Weight of the actor's squared-distance pull toward the best-scored candidate (action
    units; against -Q1), used when `candidates` > 0. At 1 the two pulls balanced between the
    peaks of the two-peak probe (tests/probe_envs.py, measured with its narrower cone and the
    retired action features); at 10 the actor reached the higher one."""

    @property
    def validation_episodes(self) -> int:
        """Episodes of each validation set: `validate_episodes`, or min(50, num_envs) for 0."""
        return self.validate_episodes or min(50, self.num_envs)

    def __post_init__(self) -> None:
        _require(self.num_envs >= 1, "num_envs", "must be >= 1")
        _require(self.total_pushes >= 1, "total_pushes", "must be >= 1")
        _require(self.validate_every >= 0, "validate_every", "must be >= 0 (0: never)")
        _require(self.validate_episodes >= 0, "validate_episodes", "must be >= 0")
        _require(0 <= self.gamma < 1, "gamma", "must be in [0, 1)")
        _require(self.batch_size >= 1, "batch_size", "must be >= 1")
        _require(0 < self.tau <= 1, "tau", "must be in (0, 1]")
        _require(self.buffer_size >= self.batch_size, "buffer_size", "must be >= batch_size")
        _require(self.policy_delay >= 1, "policy_delay", "must be >= 1")
        _require(self.updates_per_step >= 0, "updates_per_step", "must be >= 0")
        _require(self.steps_per_interval >= 1, "steps_per_interval", "must be >= 1")
        _require(len(self.trunk_channels) >= 1, "trunk_channels", "needs at least one layer")
        _require(self.hidden >= 1, "hidden", "must be >= 1")
        _require(0 <= self.bn_momentum < 1, "bn_momentum", "must be in [0, 1)")
        _require(self.candidates >= 0, "candidates", "must be >= 0")
        _require(self.candidate_pull >= 0, "candidate_pull", "must be >= 0")
        _require(self.augment in SYMMETRY_GROUPS, "augment", f"must be one of {SYMMETRY_GROUPS}")
        _require(self.critic_patch == 0 or self.critic_patch >= 16, "critic_patch",
                 "must be 0 (off) or >= 16 pixels")  # fmt: skip
        _require(0 < self.critic_patch_zone <= 1, "critic_patch_zone", "must be in (0, 1]")


@dataclass(frozen=True)
class ChooserConfig:
    """How a trained policy picks its push at evaluation time (saved beside the policy)."""

    select: int = 0
    """Uniform random pushes that the twin critics score (min of Q1, Q2) beside the actor's own;
    the best-scored one runs, evaluation noise added. 0: the actor alone (the paper's policy).
    A policy trained with `TD3Config.candidates` acts best with as many here."""
    symmetries: str = "none"
    """Also score the actor's pushes on the image turned by each of the table's symmetries
    ("mirror": x -> -x; "d4": the square's 8), each turned back. "none": the image itself."""

    def __post_init__(self) -> None:
        _require(self.select >= 0, "select", "must be >= 0")
        _require(
            self.symmetries in SYMMETRY_GROUPS, "symmetries", f"must be one of {SYMMETRY_GROUPS}"
        )

    @property
    def critic_scored(self) -> bool:
        """Whether this chooser needs the policy's critics."""
        return self.select > 0 or self.symmetries != "none"

    def describe(self) -> str:
        """One phrase naming the chooser, for reports."""
        if not self.critic_scored:
            return "actor alone"
        parts = [f"{self.select} random candidates"] if self.select else []
        if self.symmetries != "none":
            parts.append(f"the actor's {self.symmetries}-turned pushes")
        return "critic-scored: the actor's push, " + " and ".join(parts)


@dataclass(frozen=True)
class Config:
    """One run's whole configuration: the environment, the learner and the push chooser."""

    env: EnvConfig = field(default_factory=EnvConfig)
    td3: TD3Config = field(default_factory=TD3Config)
    chooser: ChooserConfig = field(default_factory=ChooserConfig)


PRESETS: dict[str, dict[str, Any]] = {
    "paper": {},
    "recommended": {
        "env.pack_fraction": 0.5,
        "env.pack_placement": "table",
        "env.decision_steps": 80,
        "env.settle_decisions": 2,
        "env.push_edge_guard": True,
        "env.strand_push_reward": 0.0,
        "env.push_zone": 1.0,
        "td3.critic_patch": 40,
        "td3.augment": "d4",
        "td3.candidates": 64,
        "td3.updates_per_step": 0.5,
        "td3.warmup_pushes": 2048,
        "td3.steps_per_interval": 4,
        "chooser.select": 64,
    },
}
"""Named bundles of settings over `Config()`, by dotted field path. "paper": the paper's method
(the dataclass defaults). "recommended" (train.py's default): that of the shipped
`policies/recommended` (0.95 / 0.965 of Test 1 / Test 2 over 200 episodes a layout,
docs/RESULTS.md) but for where packs lie, which that policy did not train on: its packs lay
centred; here anywhere on the table, against edges and into corners, beside loose blocks
("table" placement). Any mix of up to 8 blocks needs the 16-slot scene on top
(`--env.scene.n-blocks 16 --env.scene.n-long 8`), left out here for its physics cost
(docs/RESULTS.md). Also: random packs in half of training's resets, 80-step decisions, the
edge guard, push starts over the whole table with no stranding reward, patch critics, the table's
symmetries in the replay, 64 critic-scored candidates in training and in evaluation, 0.5
updates a stored push, 2,048 warm-up pushes and 4 decisions an interval (its replay held
200,000 pushes: `--buffer-size 200000` on a GPU)."""

RETIRED: dict[str, dict[str, Any]] = {
    "EnvConfig": {
        "settle_steps": None,
        "drop_region_min": 0.24,
        "push_edge_margin": 0.0,
        "push_zone_guard": False,
        "push_zone_margin": None,
    },
    "TD3Config": {
        "action_octaves": 0,
        "augment_shift": 0,
        "direction_head": False,
        "critic_zone_channel": False,
    },
}
"""Fields that measurements retired, by class, with the one value under which a saved config
still means what it meant (None: any value). `from_dict` drops them with a one-line notice, and
refuses a config that set one otherwise (it trained something this version cannot rebuild)."""

_NESTED = {"scene": SceneConfig, "render": RenderConfig, "grasp": GraspConfig}


def to_dict(cfg: Any) -> dict:
    """A config dataclass (nested) as plain JSON-able data."""
    return dataclasses.asdict(cfg)


def from_dict(cls: type, data: dict, notice=None) -> Any:
    """Rebuild a config dataclass from `to_dict` output. Retired keys (`RETIRED`) at their
    neutral value are dropped with a one-line notice to `notice` (stderr when None); other
    unknown keys, and retired ones set otherwise, raise ValueError."""
    import sys

    names = {f.name for f in dataclasses.fields(cls)}
    retired = RETIRED.get(cls.__name__, {})
    kwargs, dropped = {}, []
    for k, v in data.items():
        if k not in names:
            if k not in retired:
                raise ValueError(f"{cls.__name__}: unknown field {k!r}")
            neutral = retired[k]
            if neutral is not None and v != neutral:  # 0 == 0.0 == False: numbers compare
                raise ValueError(
                    f"{cls.__name__}: {k}={v!r} is a retired option (this version supports "
                    f"only {neutral!r}); load it with an earlier release"
                )
            dropped.append(k)
            continue
        sub = _NESTED.get(k)
        if sub is not None and isinstance(v, dict):
            v = from_dict(sub, v, notice)
        elif isinstance(v, list):
            v = tuple(v)
        kwargs[k] = v
    if dropped:
        (notice or (lambda m: print(m, file=sys.stderr)))(
            f"note: {cls.__name__} dropped retired fields {', '.join(sorted(dropped))}"
        )
    return cls(**kwargs)


def dumps(cfg: Any) -> str:
    """JSON text of a config dataclass."""
    return json.dumps(to_dict(cfg), indent=2, sort_keys=True)
