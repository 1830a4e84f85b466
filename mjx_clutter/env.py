"""The clutter-clearing environment: one world, brax `Env` API, batched by `jax.vmap` outside.

One `step` is one decision. If the detector found a grasp on the current image and fewer than
`max_failed_grasps` grasps have failed in a row, the world grasps (the action is unused);
otherwise it pushes with the action. `info["is_push"]` tells which, so a learner stores only push
transitions. The step after an episode ends is a reset step: a fresh arrangement is dropped and
settles for one decision's physics while the gripper is parked (`is_push` False, reward 0); so
resets cost one rollout like any decision and need no second branch. With `settle_decisions` > 1
the reset step is followed by that many - 1 settle steps of the same kind (the drop goes on
settling; nothing is dropped again), so short decisions can keep a drop's full settle.
(brax's AutoResetWrapper would replay the episode's first state instead of drawing a new one; it
is not needed.)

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

import jax
import jax.numpy as jnp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from mjx_clutter import grasp as grasp_lib
from mjx_clutter import primitives as prim
from mjx_clutter import render, scene
from mjx_clutter.config import EnvConfig

EPISODE_KEYS = (
    "cleared",
    "pushes",
    "grasp_attempts",
    "grasp_successes",
    "removed",
    "lost",
    "pushes_on_objects",
    "total_reward",
    "decisions",
    "invalid_resets",
    "n_blocks",
    "packed",
    "packed_cleared",
)
"""Per-episode metrics, reported in `info["episode"]` on the step an episode ends.
`pushes_on_objects` counts pushes whose start point lay on an object (the height map above the
grasp threshold under the fingers): their descent stops on its top, and they may skim over it.
`packed` is 1 for an episode that began with a random pack (`EnvConfig.pack_fraction`) and
`packed_cleared` 1 for one of those that was cleared, so that sums over episodes give the
completion of the random drops alone."""


class ClutterEnv(Env):
    """Clutter clearing on the 0.4 m table with MJX physics (one world).

    Attributes:
      cfg: the EnvConfig.
      mj_model: mujoco.MjModel of the scene.
      mjx_model: its mjx.Model.
      layout: static ids (scene.Layout).
    """

    def __init__(self, cfg: EnvConfig | None = None):
        self.cfg = cfg = cfg or EnvConfig()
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
        res = self.cfg.render.grasp_res
        pr = self.cfg.render.policy_res
        fixed = self._fixed
        if objects is not None:
            objs = scene.validate_arrangement(objects, self.cfg.scene)
            q = scene.arrangement_qpos(objs, self.layout, self.cfg.scene)
            fixed = (q, q[:, 2] < self.cfg.scene.park_height / 2)
        info = self._initial_info(rng, jnp.zeros((res, res)), jnp.zeros((pr, pr)))
        info["grasp_only"] = jnp.asarray(self.cfg.grasp_only if grasp_only is None else grasp_only)
        if fixed is None:
            info["layout_q"] = jnp.asarray(self.layout.park_qpos)
            info["layout_active"] = jnp.zeros(self.layout.n_blocks, bool)
            info["fixed_layout"] = jnp.zeros((), bool)
        else:
            info["layout_q"] = jnp.asarray(fixed[0])
            info["layout_active"] = jnp.asarray(fixed[1])
            info["fixed_layout"] = jnp.ones((), bool)
        return State(
            pipeline_state=self._data0,
            obs=jnp.zeros(self.observation_size),
            reward=jnp.zeros(()),
            done=jnp.ones(()),
            metrics={},
            info=info,
        )

    def reset(self, rng: jax.Array) -> State:
        """A fresh, settled arrangement (`settle_decisions` decisions of physics) and its first
        image."""
        state = self.step(self.init_state(rng), jnp.zeros(4))
        for _ in range(self.cfg.settle_decisions - 1):
            state = self.step(state, jnp.zeros(4))
        return state

    def step(self, state: State, action: jax.Array) -> State:
        """One decision (push, grasp, or the reset step after an episode ended)."""
        cfg, lay = self.cfg, self.layout
        info = state.info
        needs_reset = info["needs_reset"]
        # A reset step or one of the settle steps after it: the drop settles, nothing is decided.
        settling = _settling(info)
        # Arrangement k of a world comes from its own key and k alone, so the same seed gives
        # the same arrangements whatever the actions (and policies compare on equal ground).
        # A world's episodes are episode_index, + episode_stride, ...: evaluation numbers the
        # episodes of all its worlds in one sequence, so they do not depend on the world count.
        drop_rng = jax.random.fold_in(info["rng"], info["episode_index"])
        episode_index = info["episode_index"] + needs_reset * info["episode_stride"]

        sched, do_push, do_grasp, wants_push, stroke = self.decision_schedule(info, action)

        # Arrangement for a reset step; a reset also starts from clean solver state.
        drop_q, drop_active, drop_pack = scene.reset_arrangement(drop_rng, lay, cfg, self._packs)
        fixed = info["fixed_layout"]
        packed = jnp.where(needs_reset, drop_pack & ~fixed, info["packed"])
        drop_q = jnp.where(fixed, info["layout_q"], drop_q)
        drop_active = jnp.where(fixed, info["layout_active"], drop_active)
        data = jax.tree.map(
            lambda a, b: jnp.where(needs_reset, a, b), self._data0, state.pipeline_state
        )
        qadr = jnp.asarray(lay.block_qadr)[:, None] + jnp.arange(scene.BLOCK_NQ)
        data = data.replace(qpos=jnp.where(needs_reset, data.qpos.at[qadr].set(drop_q), data.qpos))
        active = jnp.where(needs_reset, drop_active, info["active"])

        # Blocks beyond the push zone before the push (a reset step pushes nothing: unused there).
        beyond_before = jnp.sum(info["active"] & self._beyond_zone(state.pipeline_state))
        data, _ = prim.rollout(self.mjx_model, data, sched, ~active, lay, cfg.decision_steps)

        # Outcomes: lifted blocks are removed, blocks off the table lost; both are parked.
        pos = prim.block_positions(data, lay)
        lifted = active & (pos[:, 2] > cfg.lift_success_height) & do_grasp
        success = jnp.any(lifted)
        half = cfg.scene.table_size / 2
        off = (jnp.abs(pos[:, 0]) > half) | (jnp.abs(pos[:, 1]) > half) | (pos[:, 2] < -0.05)
        lost = active & ~lifted & off
        active = active & ~lifted & ~lost
        vel = data.qvel
        invalid = (
            ~jnp.all(jnp.isfinite(data.qpos))
            | ~jnp.all(jnp.isfinite(vel))
            | jnp.any(active & (jnp.max(jnp.abs(pos), axis=1) > 0.5))
            | (jnp.max(jnp.abs(vel)) > 50.0)
        )
        data = mjx.kinematics(self.mjx_model, prim.hold_parked(data, ~active, lay))

        # The new images and the grasp on them.
        h288, h84, rgb84 = self._images(data)
        new_g = grasp_lib.detect(h288, cfg.grasp)
        changed = jnp.mean(jnp.abs(h84 - info["h84"]) > cfg.change_threshold)
        # Strongly typed f32 (Python-float branches alone give a weak type): the state a step
        # returns must have the avals of the one it got, or the next call traces it again.
        stranded = jnp.sum(active & self._beyond_zone(data)) > beyond_before
        change_reward = jnp.where(stranded, cfg.strand_push_reward, 0.5)
        reward = jnp.where(
            do_push,
            jnp.where(
                new_g.found, 1.0, jnp.where(changed > cfg.change_fraction, change_reward, 0.0)
            ),
            0.0,
        ).astype(jnp.float32)
        # A push that knocks a block off the table has changed the image, but it has lost the
        # episode (a lost block is never cleared): it earns cfg.lost_push_reward instead.
        reward = jnp.where(do_push & jnp.any(lost), cfg.lost_push_reward, reward)

        # Counters and episode end.
        z = jnp.zeros((), jnp.int32)
        keep = lambda k: jnp.where(needs_reset, z, info[k])  # noqa: E731
        pushes = keep("pushes") + do_push
        on_top = prim.push_start_height(action, info["height"], cfg) > cfg.grasp.height_threshold
        pushes_on = keep("pushes_on_objects") + (do_push & on_top)
        decisions = keep("decisions") + (do_push | do_grasp)
        attempts = keep("grasp_attempts") + do_grasp
        successes = keep("grasp_successes") + success
        removed = keep("removed") + jnp.sum(lifted)
        # A block that falls off while a fresh drop settles was never in play: the episode is
        # the blocks left on the table after the settle (n_blocks), and nothing is lost.
        n_lost = keep("lost") + jnp.where(settling, 0, jnp.sum(lost))
        total_reward = jnp.where(needs_reset, 0.0, info["total_reward"]) + reward
        failed = jnp.where(
            do_grasp,
            jnp.where(success, 0, info["failed_in_row"] + 1),
            jnp.where(do_push, 0, keep("failed_in_row")),
        )
        n_blocks = jnp.where(settling, jnp.sum(active), info["n_blocks"])
        clear = ~jnp.any(active)
        # A drop whose every block fell off while settling ends at its reset step, uncleared
        # (the next step draws again), so no decision is taken on an empty table.
        done = (settling & clear) | (
            ~settling
            & (
                clear
                | (pushes >= cfg.max_pushes)
                | (decisions >= cfg.max_decisions)
                | invalid
                | (wants_push & info["grasp_only"])
            )
        )
        cleared = clear & (n_lost == 0) & ~invalid & ~settling
        settle_left = jnp.where(
            done,
            0,
            jnp.where(needs_reset, cfg.settle_decisions - 1, info["settle_left"] - settling),
        )
        episode = {
            "cleared": cleared.astype(jnp.float32),
            "pushes": pushes,
            "grasp_attempts": attempts,
            "grasp_successes": successes,
            "removed": removed,
            "lost": n_lost,
            "pushes_on_objects": pushes_on,
            "total_reward": total_reward,
            "decisions": decisions,
            "invalid_resets": invalid.astype(jnp.int32),
            "n_blocks": n_blocks,
            "packed": packed,
            "packed_cleared": packed & cleared,
        }
        episode = {
            k: jnp.where(done, v, 0).astype(
                jnp.float32 if k in ("cleared", "total_reward") else jnp.int32
            )
            for k, v in episode.items()
        }
        start, theta = prim.action_to_push(action, cfg)
        new_info = {
            "episode_index": episode_index.astype(jnp.int32),
            "height": h288,
            "h84": h84,
            "grasp": new_g,
            "active": active,
            "needs_reset": done,
            "settle_left": settle_left.astype(jnp.int32),
            "failed_in_row": failed.astype(jnp.int32),
            "pushes": pushes.astype(jnp.int32),
            "decisions": decisions.astype(jnp.int32),
            "grasp_attempts": attempts.astype(jnp.int32),
            "grasp_successes": successes.astype(jnp.int32),
            "removed": removed.astype(jnp.int32),
            "lost": n_lost.astype(jnp.int32),
            "pushes_on_objects": pushes_on.astype(jnp.int32),
            "total_reward": total_reward,
            "n_blocks": n_blocks.astype(jnp.int32),
            "packed": packed,
            "is_push": do_push,
            "is_grasp": do_grasp,
            "grasp_success": success,
            "push_start": start,
            "push_theta": theta,
            "push_stroke": stroke,
            "episode_end": done,
            "episode": episode,
        }
        return state.replace(
            pipeline_state=data,
            obs=self._obs(h84, rgb84),
            reward=reward,
            done=done.astype(jnp.float32),
            info={**info, **new_info},
        )

    def decision_schedule(self, info: dict, action: jax.Array):
        """The decision that `step` takes in a state with this `info`, and its set-points.

        A grasp where the current image has one and fewer than `max_failed_grasps` grasps failed
        in a row; else a push with `action` f32[4] (none in grasp-only mode); the gripper parks
        on a reset step and the settle steps after it. Chosen per world without a branch.

        Returns:
          (primitives.Schedule, do_push bool[], do_grasp bool[], wants_push bool[], stroke f32[]);
          wants_push is a push that grasp-only mode refused, stroke the push's stroke (m,
          `primitives.push_stroke`), computed once for the schedule and the step's info.
        """
        cfg = self.cfg
        settling = _settling(info)
        g = info["grasp"]
        can_grasp = g.found & (info["failed_in_row"] < cfg.max_failed_grasps)
        do_grasp = ~settling & can_grasp
        wants_push = ~settling & ~can_grasp
        # A grasp-only policy never pushes: where it would have to, the episode ends uncleared.
        do_push = wants_push & ~info["grasp_only"]
        height = info["height"]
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
        return sched, do_push, do_grasp, wants_push, stroke

    # -- helpers --------------------------------------------------------------------------------
    def _initial_info(self, rng: jax.Array, h288: jax.Array, h84: jax.Array) -> dict:
        z = jnp.zeros((), jnp.int32)
        # No grasp before the first image: zeros of detect's output structure (traced, never
        # compiled: a program that only initialises worlds need not contain the detector).
        shapes = jax.eval_shape(lambda h: grasp_lib.detect(h, self.cfg.grasp), h288)
        g = jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)
        g = g.replace(
            index=jnp.full((), -1, jnp.int32),
            converged=jnp.ones((), bool),
            regions=g.regions.replace(root=jnp.full_like(g.regions.root, -1)),
        )
        return {
            "rng": rng,
            "episode_index": z,
            "episode_stride": z + 1,
            "height": h288,
            "h84": h84,
            "grasp": g,
            "active": jnp.zeros(self.layout.n_blocks, bool),
            "needs_reset": jnp.ones((), bool),
            "settle_left": z,
            "failed_in_row": z,
            "pushes": z,
            "decisions": z,
            "grasp_attempts": z,
            "grasp_successes": z,
            "removed": z,
            "lost": z,
            "pushes_on_objects": z,
            "total_reward": jnp.zeros(()),
            "n_blocks": z,
            "packed": jnp.zeros((), bool),
            "is_push": jnp.zeros((), bool),
            "is_grasp": jnp.zeros((), bool),
            "grasp_success": jnp.zeros((), bool),
            "push_start": jnp.zeros(2),
            "push_theta": jnp.zeros(()),
            "push_stroke": jnp.zeros(()),
            "episode_end": jnp.zeros((), bool),
            "episode": {
                k: jnp.zeros((), jnp.float32 if k in ("cleared", "total_reward") else jnp.int32)
                for k in EPISODE_KEYS
            },
        }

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


def _settling(info: dict) -> jax.Array:
    """bool[]: the next step is a reset step or a settle step after one (no decision)."""
    return info["needs_reset"] | (info["settle_left"] > 0)


class BatchedEnv(Env):
    """`n` worlds of a ClutterEnv, vmapped at this one edge (like brax's VmapWrapper, with
    `batch_size`), whose `reset` is `init_state`: the first `step` of every world is its reset
    step (not a push), so a training loop compiles the physics once, inside `step`.
    """

    def __init__(self, env: ClutterEnv, batch_size: int):
        self.env = env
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
