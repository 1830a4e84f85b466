"""The clutter-clearing environment: one world, brax `Env` API, batched by `jax.vmap` outside.

One `step` is one decision. If the detector found a grasp on the current image and fewer than
`max_failed_grasps` grasps have failed in a row, the world grasps (the action is unused);
otherwise it pushes with the action. The world's typed info (`WorldInfo`, under
`State.info[INFO_KEY]`, beside whatever brax's wrappers keep there) tells which (`is_push`), so
a learner stores only push transitions. The step after an episode ends is a reset step: a fresh
arrangement is dropped and settles for one decision's physics while the gripper is parked
(`is_push` False, reward 0); so resets cost one rollout like any decision and need no second
branch. With `settle_decisions` > 1 the reset step is followed by that many - 1 settle steps of
the same kind (the drop goes on settling; nothing is dropped again), so short decisions can keep
a drop's full settle. (brax's AutoResetWrapper would replay the episode's first state instead of
drawing a new one; it is not needed.)

Push reward (the paper): 1 if a grasp is detected on the image after the push; else 0.5 if more
than `change_fraction` of the 84x84 pixels changed height by more than `change_threshold` (m);
else 0.

A block is removed when a grasp lifts it above `lift_success_height`; it is lost when its centre
leaves the table top (pushed or knocked off); both are parked. A push that loses a block earns
`lost_push_reward` (0) instead; one that freed no grasp and left more blocks beyond the push zone
(where no push start lies behind them) than it found there earns `strand_push_reward` in place
of the change term's 0.5 (the default, the paper's rule). A block that falls off while a fresh
drop settles was never in play: the episode's `n_blocks` counts the blocks on the table after
the settle. An episode ends when no block is left on the table, after `max_pushes` pushes, after
`max_decisions` decisions, or when the world's state became invalid (non-finite, a block far
outside the workspace, exploding speed), which is counted in the episode's metrics and answered
by the usual reset.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from brax.envs.base import Env, State
from flax import struct
from mujoco import mjx

from mjx_clutter import grasp as grasp_lib
from mjx_clutter import primitives as prim
from mjx_clutter import render, scene
from mjx_clutter.config import EnvConfig

INFO_KEY = "world"
"""The key of a state's `WorldInfo` in `State.info` (a dict, which brax's wrappers write into)."""


@struct.dataclass
class Episode:
    """Per-episode figures of one world, set on the step its episode ends (zero on others).

    Sums over episodes give the completion of the random drops alone: `packed` and
    `packed_cleared` count the episodes that began with a random pack."""

    cleared: jax.Array
    """f32[]: 1 when every block was grasped off the table, none lost and no state invalid."""
    pushes: jax.Array
    """i32[]: pushes of the episode."""
    grasp_attempts: jax.Array
    """i32[]: grasps tried."""
    grasp_successes: jax.Array
    """i32[]: grasps that lifted a block."""
    removed: jax.Array
    """i32[]: blocks grasped off the table."""
    lost: jax.Array
    """i32[]: blocks that left the table in a decision."""
    pushes_on_objects: jax.Array
    """i32[]: pushes whose start lay on an object (the height map above the grasp threshold
    under the fingers): their descent stops on its top, and they may skim over it."""
    total_reward: jax.Array
    """f32[]: the sum of the episode's push rewards."""
    decisions: jax.Array
    """i32[]: pushes and grasps of the episode."""
    invalid_resets: jax.Array
    """i32[]: 1 when the episode ended on an invalid state."""
    n_blocks: jax.Array
    """i32[]: blocks on the table once the drop had settled."""
    packed: jax.Array
    """i32[]: 1 for an episode that began with a random pack (`EnvConfig.pack_fraction`)."""
    packed_cleared: jax.Array
    """i32[]: 1 for such an episode that was cleared."""


EPISODE_KEYS = tuple(f.name for f in dataclasses.fields(Episode))
"""Names of the per-episode figures (`Episode`), in order."""

_EPISODE_FLOATS = ("cleared", "total_reward")


@struct.dataclass
class WorldInfo:
    """What one world carries between decisions beside its physics, and what its last step did
    (`State.info[INFO_KEY]`; leading batch axes under vmap). Counters are the running
    episode's; `episode` holds them at its end."""

    rng: jax.Array
    """The world's key: episode k's arrangement is drawn from fold_in(rng, k) alone."""
    episode_index: jax.Array
    """i32[]: the episode (k) that the next reset draws."""
    episode_stride: jax.Array
    """i32[]: added to episode_index at each reset (evaluation: the number of worlds)."""
    layout_q: jax.Array
    """f32[n_blocks, 7]: block qpos (m, quaternion) that a reset places when fixed_layout."""
    layout_active: jax.Array
    """bool[n_blocks]: the slots of layout_q in play."""
    fixed_layout: jax.Array
    """bool[]: resets place layout_q; else a random drop or pack."""
    grasp_only: jax.Array
    """bool[]: never push; where a push is needed the episode ends (the grasp-only baseline)."""
    height: jax.Array
    """f32[grasp_res, grasp_res]: the current height map (m) that grasps and pushes read."""
    policy_height: jax.Array
    """f32[policy_res, policy_res]: the current height map (m) of the policy's resolution."""
    grasp: grasp_lib.Grasp
    """The detector's grasp on `height`."""
    active: jax.Array
    """bool[n_blocks]: blocks in play on the table."""
    needs_reset: jax.Array
    """bool[]: the next step is a reset step."""
    settle_left: jax.Array
    """i32[]: settle steps left after the reset step."""
    failed_in_row: jax.Array
    """i32[]: grasps failed in a row."""
    pushes: jax.Array
    """i32[]: pushes so far."""
    decisions: jax.Array
    """i32[]: pushes and grasps so far."""
    grasp_attempts: jax.Array
    """i32[]: grasps tried so far."""
    grasp_successes: jax.Array
    """i32[]: grasps that lifted a block so far."""
    removed: jax.Array
    """i32[]: blocks grasped off the table so far."""
    lost: jax.Array
    """i32[]: blocks that left the table in a decision so far."""
    pushes_on_objects: jax.Array
    """i32[]: pushes so far whose start lay on an object (`Episode.pushes_on_objects`)."""
    total_reward: jax.Array
    """f32[]: push rewards so far."""
    n_blocks: jax.Array
    """i32[]: blocks on the table once the drop had settled."""
    packed: jax.Array
    """bool[]: the episode began with a random pack."""
    is_push: jax.Array
    """bool[]: the last step pushed."""
    is_grasp: jax.Array
    """bool[]: the last step grasped."""
    grasp_success: jax.Array
    """bool[]: the last step's grasp lifted a block."""
    push_start: jax.Array
    """f32[2]: table point (m) where the last step's action starts its push."""
    push_theta: jax.Array
    """f32[]: that push's direction (rad, from +x, counter-clockwise)."""
    push_stroke: jax.Array
    """f32[]: that push's stroke (m, `primitives.push_stroke`)."""
    episode_end: jax.Array
    """bool[]: the episode ended on the last step."""
    episode: Episode
    """The ended episode's figures (zero unless episode_end)."""


def world_info(state: State) -> WorldInfo:
    """The `WorldInfo` of a state (batch axes as the state's)."""
    return state.info[INFO_KEY]


def replace_world(state: State, **fields) -> State:
    """`state` with these `WorldInfo` fields replaced; brax's info keys are kept."""
    return state.replace(info={**state.info, INFO_KEY: state.info[INFO_KEY].replace(**fields)})


class Decision(NamedTuple):
    """What one step does (`ClutterEnv.decision_schedule`), chosen per world without a branch."""

    schedule: prim.Schedule
    """The gripper's set-points of the decision."""
    push: jax.Array
    """bool[]: it pushes."""
    grasp: jax.Array
    """bool[]: it grasps."""
    wants_push: jax.Array
    """bool[]: a push is needed (refused in grasp-only mode)."""
    stroke: jax.Array
    """f32[]: the push's stroke (m, `primitives.push_stroke`)."""


class Outcome(NamedTuple):
    """What a decision's physics did to the blocks."""

    lifted: jax.Array
    """bool[n_blocks]: blocks a grasp lifted above `lift_success_height` (removed)."""
    lost: jax.Array
    """bool[n_blocks]: blocks whose centre left the table top."""
    active: jax.Array
    """bool[n_blocks]: blocks still in play."""
    invalid: jax.Array
    """bool[]: the world's state became invalid (non-finite, far off, exploding speed)."""


class ClutterEnv(Env):
    """Clutter clearing on the 0.4 m table with MJX physics (one world).

    Attributes:
      cfg: the EnvConfig.
      mj_model: mujoco.MjModel of the scene.
      mjx_model: its mjx.Model.
      layout: static ids (scene.Layout).
    """

    def __init__(self, cfg: EnvConfig | None = None):
        cfg = cfg or EnvConfig()
        self.cfg = cfg = dataclasses.replace(cfg, physics=resolve_physics(cfg.physics))
        self.mj_model = scene.build_model(cfg.scene)
        self.mjx_model = mjx.put_model(self.mj_model)
        self.layout = lay = scene.layout(self.mj_model, cfg.scene)
        d = mujoco.MjData(self.mj_model)
        d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
        for i in range(lay.n_blocks):
            d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + scene.BLOCK_NQ] = lay.park_qpos[i]
        d.ctrl[:] = scene.GRIPPER_PARK[:5]
        mujoco.mj_forward(self.mj_model, d)
        self._data0 = mjx.put_data(self.mj_model, d)
        self.renderer = render.Renderer.from_model(self.mj_model, cfg.render)
        self._fixed = None
        self._rollout = None  # MuJoCo Warp's one-world rollout for `with_worlds`' count
        self.worlds: int | None = None  # that count (None: any, the jax physics)
        self._warp: dict[int, ClutterEnv] = {}
        self._packs = None  # (q f32[K, n_blocks, 7], active bool[K, n_blocks]) of random packs
        if cfg.pack_fraction > 0:
            self._packs = scene.pack_bank(lay, cfg)
        if cfg.scenario != "random":
            if cfg.scenario in ("test1", "test2"):
                objs = scene.fixed_arrangement(cfg.scenario, cfg.scene)
            else:
                objs = scene.load_arrangement(cfg.scenario, cfg.scene)
            q = scene.arrangement_qpos(objs, lay, cfg.scene)
            self._fixed = (q, q[:, 2] < cfg.scene.park_height / 2)

    def with_worlds(self, n: int) -> ClutterEnv:
        """This env for a batch of `n` worlds: itself under the jax physics; under warp a copy
        whose rollout is MuJoCo Warp's for exactly `n` worlds (built once per count), which
        only a `jax.vmap` over `n` worlds may step."""
        if self.cfg.physics != "warp":
            return self
        if n not in self._warp:
            from mjx_clutter import warp_physics

            wr = warp_physics.WarpRollout(self.mj_model, n, self.cfg.decision_steps, self.layout)
            twin = copy.copy(self)
            twin._rollout = warp_physics.world_rollout(
                wr, self.mjx_model, self.layout, self.cfg.decision_steps
            )
            twin._warp, twin.worlds = {n: twin}, n
            self._warp[n] = twin
        return self._warp[n]

    # -- brax Env API ---------------------------------------------------------------------------
    @property
    def observation_size(self) -> tuple[int, int, int]:
        r = self.cfg.render.policy_res
        return (r, r, self.cfg.obs_channels)

    @property
    def action_size(self) -> int:
        return 4

    @property
    def backend(self) -> str:
        return "mjx"

    def init_state(
        self, rng: jax.Array, objects: list[dict] | None = None, grasp_only: bool | None = None
    ) -> State:
        """A state whose next `step` is a reset step (no physics run yet, obs all zero).

        `step(init_state(rng), a)` equals `reset(rng)`; a loop that starts this way compiles only
        `step`. The arrangement of every later reset is carried in the state, so one compiled
        `step` serves every scenario: `objects` (an arrangement list, see scene.py) fixes it for
        this world; by default it is the env's scenario (random drops, or its fixed layout).
        `grasp_only` (default cfg.grasp_only) is carried the same way.
        """
        only = self.cfg.grasp_only if grasp_only is None else grasp_only
        return self.init_state_from(rng, *self.arrangement_layout(objects), only)

    def arrangement_layout(self, objects: list[dict] | None = None) -> tuple:
        """What `init_state` carries of an arrangement, as host arrays: (block qpos
        f32[n_blocks, 7], in play bool[n_blocks], fixed bool[]); `objects` None: the env's
        scenario (its fixed layout, or random drops: parked qpos, none in play, not fixed)."""
        fixed = self._fixed
        if objects is not None:
            objs = scene.validate_arrangement(objects, self.cfg.scene)
            q = scene.arrangement_qpos(objs, self.layout, self.cfg.scene)
            fixed = (q, q[:, 2] < self.cfg.scene.park_height / 2)
        if fixed is None:
            n = self.layout.n_blocks
            return np.asarray(self.layout.park_qpos), np.zeros(n, bool), np.zeros((), bool)
        return np.asarray(fixed[0]), np.asarray(fixed[1]), np.ones((), bool)

    def init_state_from(self, rng, layout_q, layout_active, fixed, grasp_only) -> State:
        """`init_state` from `arrangement_layout`'s arrays and grasp_only bool[] (jittable, so
        worlds of different arrangements are built in one vmapped program)."""
        layout = (jnp.asarray(layout_q), jnp.asarray(layout_active), jnp.asarray(fixed))
        only = jnp.asarray(grasp_only)
        return State(
            pipeline_state=self._data0,
            obs=jnp.zeros(self.observation_size),
            reward=jnp.zeros(()),
            done=jnp.ones(()),
            metrics={},
            info={INFO_KEY: self._initial_world(rng, *layout, only)},
        )

    def reset(self, rng: jax.Array) -> State:
        """A fresh, settled arrangement (`settle_decisions` decisions of physics) and its first
        image."""
        state = self.step(self.init_state(rng), jnp.zeros(4))
        for _ in range(self.cfg.settle_decisions - 1):
            state = self.step(state, jnp.zeros(4))
        return state

    def step(self, state: State, action: jax.Array) -> State:
        """One decision (push, grasp, or the reset step after an episode ended) for action
        f32[4]."""
        w = world_info(state)
        data, active, packed = self._arrange(w, state.pipeline_state)
        d = self.decision_schedule(w, action)
        # Blocks beyond the push zone before the push (a reset step pushes nothing: unused there).
        beyond_before = jnp.sum(w.active & self._beyond_zone(state.pipeline_state))
        data, out = self._run(data, d, active)
        h288, h84, rgb84 = self._images(data)
        new_g = grasp_lib.detect(h288, self.cfg.grasp)
        stranded = jnp.sum(out.active & self._beyond_zone(data)) > beyond_before
        reward = self._push_reward(w, d, out, new_g, h84, stranded)
        start, theta = prim.action_to_push(action, self.cfg)
        new = self._tally(w, action, d, out, reward, packed).replace(
            height=h288,
            policy_height=h84,
            grasp=new_g,
            is_push=d.push,
            is_grasp=d.grasp,
            grasp_success=jnp.any(out.lifted),
            push_start=start,
            push_theta=theta,
            push_stroke=d.stroke,
        )
        return state.replace(
            pipeline_state=data,
            obs=self._obs(h84, rgb84),
            reward=reward,
            done=new.episode_end.astype(jnp.float32),
            info={**state.info, INFO_KEY: new},
        )

    def decision_schedule(self, w: WorldInfo, action: jax.Array) -> Decision:
        """The decision that `step` takes in a world with info `w`, and its set-points.

        A grasp where the current image has one and fewer than `max_failed_grasps` grasps failed
        in a row; else a push with `action` f32[4] (none in grasp-only mode); the gripper parks
        on a reset step and the settle steps after it. Chosen per world without a branch; the
        push's stroke is computed once, for the schedule and the step's info.
        """
        cfg = self.cfg
        settling = _settling(w)
        g = w.grasp
        can_grasp = g.found & (w.failed_in_row < cfg.max_failed_grasps)
        do_grasp = ~settling & can_grasp
        wants_push = ~settling & ~can_grasp
        # A grasp-only policy never pushes: where it would have to, the episode ends uncleared.
        do_push = wants_push & ~w.grasp_only
        height = w.height
        xy, yaw, width_m = grasp_lib.grasp_to_table(g, height.shape[0], cfg.scene.table_size)
        stroke = prim.push_stroke(*prim.action_to_push(action, cfg), height, cfg)
        sched = prim.select(
            do_push,
            prim.push_schedule(action, height, cfg, stroke),
            prim.select(
                do_grasp,
                prim.grasp_schedule(xy, yaw, width_m, self._grasp_depth(g, height), cfg),
                prim.park_schedule(),
            ),
        )
        return Decision(sched, do_push, do_grasp, wants_push, stroke)

    # -- the stages of a step -------------------------------------------------------------------
    def _arrange(self, w: WorldInfo, data: mjx.Data) -> tuple[mjx.Data, jax.Array, jax.Array]:
        """On a reset step, a fresh arrangement from clean solver state; else `data` as it is.

        Returns the physics to run from, the blocks in play bool[n_blocks], and bool[]: the
        episode began with a random pack.
        """
        cfg, lay, needs_reset = self.cfg, self.layout, w.needs_reset
        # Arrangement k of a world comes from its own key and k alone, so the same seed gives
        # the same arrangements whatever the actions (and policies compare on equal ground).
        drop_rng = jax.random.fold_in(w.rng, w.episode_index)
        drop_q, drop_active, drop_pack = scene.reset_arrangement(drop_rng, lay, cfg, self._packs)
        fixed = w.fixed_layout
        packed = jnp.where(needs_reset, drop_pack & ~fixed, w.packed)
        drop_q = jnp.where(fixed, w.layout_q, drop_q)
        drop_active = jnp.where(fixed, w.layout_active, drop_active)
        data = jax.tree.map(lambda a, b: jnp.where(needs_reset, a, b), self._data0, data)
        qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(scene.BLOCK_NQ)
        data = data.replace(qpos=jnp.where(needs_reset, data.qpos.at[qadr].set(drop_q), data.qpos))
        return data, jnp.where(needs_reset, drop_active, w.active), packed

    def _run(self, data: mjx.Data, d: Decision, active: jax.Array) -> tuple[mjx.Data, Outcome]:
        """The decision's physics; lifted blocks are removed, blocks off the table lost, and
        both parked."""
        cfg, lay = self.cfg, self.layout
        if cfg.physics == "warp" and self._rollout is None:
            # Never MJX's physics under a config that says warp (what runs is what is saved).
            raise ValueError(
                "a ClutterEnv with physics 'warp' steps as `env.with_worlds(n)` under a vmap "
                "of n worlds (BatchedEnv, evaluate.run_episodes); other batching needs "
                "physics 'jax'"
            )
        if self._rollout is None:
            data, _ = prim.rollout(
                self.mjx_model, data, d.schedule, ~active, lay, cfg.decision_steps
            )
            overflow = jnp.zeros((), bool)
        else:  # MuJoCo Warp: the vmap of this over the batch is one CUDA-graph call
            data, overflow = self._rollout(data, d.schedule, ~active)
        pos = prim.block_positions(data, lay)
        lifted = active & (pos[:, 2] > cfg.lift_success_height) & d.grasp
        half = cfg.scene.table_size / 2
        off = (jnp.abs(pos[:, 0]) > half) | (jnp.abs(pos[:, 1]) > half) | (pos[:, 2] < -0.05)
        lost = active & ~lifted & off
        active = active & ~lifted & ~lost
        vel = data.qvel
        invalid = (
            overflow  # MuJoCo Warp ran out of contact or constraint capacity
            | ~jnp.all(jnp.isfinite(data.qpos))
            | ~jnp.all(jnp.isfinite(vel))
            | jnp.any(active & (jnp.max(jnp.abs(pos), axis=1) > 0.5))
            | (jnp.max(jnp.abs(vel)) > 50.0)
        )
        data = mjx.kinematics(self.mjx_model, prim.hold_parked(data, ~active, lay))
        return data, Outcome(lifted, lost, active, invalid)

    def _push_reward(
        self, w: WorldInfo, d: Decision, out: Outcome, g: grasp_lib.Grasp, h84, stranded
    ) -> jax.Array:
        """f32[]: the push's reward from the new grasp `g` and policy-resolution map `h84`
        (f32[policy_res, policy_res], m), 0 for other decisions; `stranded` bool[]: the push
        left more blocks beyond the push zone than it found there."""
        cfg = self.cfg
        changed = jnp.mean(jnp.abs(h84 - w.policy_height) > cfg.change_threshold)
        # Strongly typed f32 (Python-float branches alone give a weak type): the state a step
        # returns must have the avals of the one it got, or the next call traces it again.
        change_reward = jnp.where(stranded, cfg.strand_push_reward, 0.5)
        reward = jnp.where(
            d.push,
            jnp.where(g.found, 1.0, jnp.where(changed > cfg.change_fraction, change_reward, 0.0)),
            0.0,
        ).astype(jnp.float32)
        # A push that knocks a block off the table has changed the image, but it has lost the
        # episode (a lost block is never cleared): it earns cfg.lost_push_reward instead.
        return jnp.where(d.push & jnp.any(out.lost), cfg.lost_push_reward, reward)

    def _tally(
        self, w: WorldInfo, action: jax.Array, d: Decision, out: Outcome, reward, packed
    ) -> WorldInfo:
        """`w` with the episode's counters after this step (its push reward f32[], `packed`
        bool[] from `_arrange`), whether the episode ended, and if so its figures; a reset step
        starts the counters from zero."""
        cfg, needs_reset, settling = self.cfg, w.needs_reset, _settling(w)
        z = jnp.zeros((), jnp.int32)
        keep = lambda x: jnp.where(needs_reset, z, x)  # noqa: E731
        success = jnp.any(out.lifted)
        on_top = prim.push_start_height(action, w.height, cfg) > cfg.grasp.height_threshold
        c = {
            "pushes": keep(w.pushes) + d.push,
            "pushes_on_objects": keep(w.pushes_on_objects) + (d.push & on_top),
            "decisions": keep(w.decisions) + (d.push | d.grasp),
            "grasp_attempts": keep(w.grasp_attempts) + d.grasp,
            "grasp_successes": keep(w.grasp_successes) + success,
            "removed": keep(w.removed) + jnp.sum(out.lifted),
            # A block that falls off while a fresh drop settles was never in play: the episode
            # is the blocks left on the table after the settle (n_blocks), and nothing is lost.
            "lost": keep(w.lost) + jnp.where(settling, 0, jnp.sum(out.lost)),
            "n_blocks": jnp.where(settling, jnp.sum(out.active), w.n_blocks),
        }
        c = {k: v.astype(jnp.int32) for k, v in c.items()}
        total_reward = jnp.where(needs_reset, 0.0, w.total_reward) + reward
        failed = jnp.where(
            d.grasp,
            jnp.where(success, 0, w.failed_in_row + 1),
            jnp.where(d.push, 0, keep(w.failed_in_row)),
        )
        clear = ~jnp.any(out.active)
        # A drop whose every block fell off while settling ends at its reset step, uncleared
        # (the next step draws again), so no decision is taken on an empty table.
        done = (settling & clear) | (
            ~settling
            & (
                clear
                | (c["pushes"] >= cfg.max_pushes)
                | (c["decisions"] >= cfg.max_decisions)
                | out.invalid
                | (d.wants_push & w.grasp_only)
            )
        )
        cleared = clear & (c["lost"] == 0) & ~out.invalid & ~settling
        settle_left = jnp.where(
            done, 0, jnp.where(needs_reset, cfg.settle_decisions - 1, w.settle_left - settling)
        )
        figures = {
            **c,
            "cleared": cleared,
            "total_reward": total_reward,
            "invalid_resets": out.invalid,
            "packed": packed,
            "packed_cleared": packed & cleared,
        }
        episode = Episode(**{
            k: jnp.where(done, figures[k], 0).astype(
                jnp.float32 if k in _EPISODE_FLOATS else jnp.int32
            )
            for k in EPISODE_KEYS
        })  # fmt: skip
        return w.replace(
            **c,
            episode_index=(w.episode_index + needs_reset * w.episode_stride).astype(jnp.int32),
            active=out.active,
            needs_reset=done,
            settle_left=settle_left.astype(jnp.int32),
            failed_in_row=failed.astype(jnp.int32),
            total_reward=total_reward,
            packed=packed,
            episode_end=done,
            episode=episode,
        )

    # -- helpers --------------------------------------------------------------------------------
    def _initial_world(self, rng, layout_q, layout_active, fixed_layout, grasp_only) -> WorldInfo:
        """The info of a world before its first reset step: empty images, no grasp, zeros."""
        res, pr = self.cfg.render.grasp_res, self.cfg.render.policy_res
        h288 = jnp.zeros((res, res))
        z = jnp.zeros((), jnp.int32)
        no = jnp.zeros((), bool)
        # No grasp before the first image: zeros of detect's output structure (traced, never
        # compiled: a program that only initialises worlds need not contain the detector).
        shapes = jax.eval_shape(lambda h: grasp_lib.detect(h, self.cfg.grasp), h288)
        g = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        g = g.replace(
            index=jnp.full((), -1, jnp.int32),
            converged=jnp.ones((), bool),
            regions=g.regions.replace(root=jnp.full_like(g.regions.root, -1)),
        )
        episode = Episode(**{
            k: jnp.zeros((), jnp.float32 if k in _EPISODE_FLOATS else jnp.int32)
            for k in EPISODE_KEYS
        })  # fmt: skip
        return WorldInfo(
            rng=rng,
            episode_index=z,
            episode_stride=z + 1,
            layout_q=layout_q,
            layout_active=layout_active,
            fixed_layout=fixed_layout,
            grasp_only=grasp_only,
            height=h288,
            policy_height=jnp.zeros((pr, pr)),
            grasp=g,
            active=jnp.zeros(self.layout.n_blocks, bool),
            needs_reset=jnp.ones((), bool),
            settle_left=z,
            failed_in_row=z,
            pushes=z,
            decisions=z,
            grasp_attempts=z,
            grasp_successes=z,
            removed=z,
            lost=z,
            pushes_on_objects=z,
            total_reward=jnp.zeros(()),
            n_blocks=z,
            packed=no,
            is_push=no,
            is_grasp=no,
            grasp_success=no,
            push_start=jnp.zeros(2),
            push_theta=jnp.zeros(()),
            push_stroke=jnp.zeros(()),
            episode_end=no,
            episode=episode,
        )

    def _grasp_depth(self, g, height: jax.Array) -> jax.Array:
        """Fingertip height (m) for grasp g: `grasp_depth` below the top at the grasp centre,
        above whatever lies under the fingertip landing patches, never below the minimum."""
        res = height.shape[0]
        ij = jnp.clip(jnp.round(g.center).astype(jnp.int32), 1, res - 2)
        # The top near the centre, as the detector reads it: max over the 3x3 pixels there.
        top = jnp.max(jax.lax.dynamic_slice(height, (ij[1] - 1, ij[0] - 1), (3, 3)))
        ends = grasp_lib.finger_heights(height, g, self.cfg.grasp)
        return jnp.maximum(
            jnp.maximum(top - self.cfg.grasp_depth, jnp.max(ends) + 0.003),
            self.cfg.grasp_min_height,
        )

    def _beyond_zone(self, data: mjx.Data) -> jax.Array:
        """bool[n_blocks]: the block's centre lies beyond the push zone (outside the centred
        square of side `push_zone * table_size`, as failures.py counts them)."""
        pos = prim.block_positions(data, self.layout)
        return jnp.max(jnp.abs(pos[:, :2]), axis=1) > self.cfg.push_zone_half

    def _images(self, data: mjx.Data):
        rc = self.cfg.render
        h288 = self.renderer.height_map(data, rc.grasp_res)
        if self.cfg.input == "depth":
            h84 = self.renderer.height_map(data, rc.policy_res)
            rgb84 = None
        else:
            out = self.renderer.render(data, rc.policy_res)
            h84, rgb84 = out.height, out.rgb
        # A world whose state went non-finite still yields finite images; it is reset next step.
        h288 = jnp.nan_to_num(h288, nan=0.0, posinf=0.0, neginf=0.0)
        h84 = jnp.nan_to_num(h84, nan=0.0, posinf=0.0, neginf=0.0)
        return h288, h84, rgb84

    def _obs(self, h84: jax.Array, rgb84) -> jax.Array:
        if self.cfg.input == "depth":
            return h84[..., None]
        rgb84 = jnp.nan_to_num(rgb84)
        if self.cfg.input == "rgb":
            return rgb84
        return jnp.concatenate([rgb84, h84[..., None]], axis=-1)


def resolve_physics(physics: str) -> str:
    """ "jax" or "warp" for an `EnvConfig.physics` value: "auto" is warp where warp-lang and a
    CUDA device are present, else jax."""
    if physics != "auto":
        return physics
    from mjx_clutter import warp_physics

    return "warp" if warp_physics.available() else "jax"


def _settling(w: WorldInfo) -> jax.Array:
    """bool[]: the next step is a reset step or a settle step after one (no decision)."""
    return w.needs_reset | (w.settle_left > 0)


class BatchedEnv(Env):
    """`n` worlds of a ClutterEnv, vmapped at this one edge (like brax's VmapWrapper, with
    `batch_size`), whose `reset` is `init_state`: the first `step` of every world is its reset
    step (not a push), so a training loop compiles the physics once, inside `step`.
    """

    def __init__(self, env: ClutterEnv, batch_size: int):
        self.env = env.with_worlds(batch_size)
        self.batch_size = batch_size

    def reset(self, rng: jax.Array) -> State:
        return jax.vmap(self.env.init_state)(jax.random.split(rng, self.batch_size))

    def step(self, state: State, action: jax.Array) -> State:
        return jax.vmap(self.env.step)(state, action)

    @property
    def cfg(self) -> EnvConfig:
        """The worlds' EnvConfig."""
        return self.env.cfg

    @property
    def observation_size(self):
        return self.env.observation_size

    @property
    def action_size(self) -> int:
        return self.env.action_size

    @property
    def backend(self) -> str:
        return self.env.backend

    @property
    def unwrapped(self) -> ClutterEnv:
        return self.env
