"""Evaluation: the paper's metrics over parallel episodes, baselines, the grasp-only Table I.

Metrics (over the evaluated episodes E; sums run over E):
  completion        = episodes in which every block was grasped off the table, none lost over
                      the edge and no invalid state / |E|
  grasp_rate        = successful grasps / grasp attempts
  reward_per_step   = sum of push rewards / pushes (the mean push reward)
  action_efficiency = blocks removed by grasps / decisions (pushes + grasps), as VPG reports it

Policies: "checkpoint" (a trained actor with evaluation noise 0.1 on every component but a3, as
the paper evaluates), "random-push" (uniform random push actions; the policy is never consulted),
"grasp-only" (never pushes: where a push would be needed the episode ends uncleared, VPG's
grasping-only baseline).

Episodes run in `num_envs` parallel worlds; world w runs its episodes one after another and the
k-th episode of world w is episode number k * num_envs + w; the first `episodes` of them count.
The same seed gives the same episodes for every policy (arrangements are drawn from the world's
own key, independent of the actions).

    python -m mjx_clutter.evaluate --scenario test2 --out strip.png   # an episode strip
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from mjx_clutter import metrics, scene
from mjx_clutter.config import EnvConfig
from mjx_clutter.env import EPISODE_KEYS, ClutterEnv, replace_world, world_info


def metrics_from_episodes(rows: list[dict]) -> dict:
    """The paper's metrics from per-episode rows (each with the keys of env.EPISODE_KEYS).

    Returns a dict with completion, grasp_rate, reward_per_step, action_efficiency (floats;
    NaN where the denominator is 0), episodes (int) and cleared_without_push: the share of
    episodes cleared by grasps alone. Until its first push an episode goes as it would under
    the grasp-only baseline (grasps are the detector's and noise only touches pushes), so this
    is the grasp-only completion of the same episodes in the same batch on the same device:
    the bar a push policy is measured against. (Another batch shape or device rounds the
    physics otherwise, and a drop of 8 blocks can turn on that.)
    """
    n = len(rows)
    tot = {k: float(sum(r[k] for r in rows)) for k in EPISODE_KEYS}
    div = lambda a, b: a / b if b > 0 else float("nan")  # noqa: E731
    return {
        "completion": div(tot["cleared"], n),
        "grasp_rate": div(tot["grasp_successes"], tot["grasp_attempts"]),
        "reward_per_step": div(tot["total_reward"], tot["pushes"]),
        "action_efficiency": div(tot["removed"], tot["decisions"]),
        "episodes": n,
        "cleared_without_push": div(sum(1 for r in rows if r["cleared"] and not r["pushes"]), n),
    }


@dataclasses.dataclass
class Result:
    """Episodes of one evaluation run.

    Attributes:
      rows: per-episode dicts (EPISODE_KEYS plus "episode" index and "world").
      metrics: `metrics_from_episodes(rows)`.
      trajectories: recorded decisions of the first worlds (see viz.frames_from_trajectory).
      seconds: wall-clock of the run (s), compile included.
      tracks: with `run_episodes(track=True)`, every world's blocks at every step (see
        `failures.episode_failures`): qpos f32[T + 1, B, n_blocks, 7] (m, quaternion) and
        active bool[T + 1, B, n_blocks], index t the state before step t (t + 1 after it);
        per step t: lost_after int[T, B] (the episode's lost-block counter after it), is_push,
        is_grasp, episode_end bool[T, B], push_start f32[T, B, 2] (m), push_theta f32[T, B]
        (rad), push_stroke f32[T, B] (m); else None.
    """

    rows: list[dict]
    metrics: dict
    trajectories: dict | None
    seconds: float
    tracks: dict | None = None


def run_episodes(
    env: ClutterEnv,
    policy: Callable[[jax.Array, jax.Array], jax.Array] | None,
    *,
    episodes: int,
    num_envs: int,
    seed: int,
    grasp_only: bool = False,
    objects: list[dict] | None = None,
    world_objects: list[list[dict] | None] | None = None,
    world_episodes: list[int] | None = None,
    record: int = 0,
    grasp_attempts: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    track: bool = False,
    observe: Callable[[object, jax.Array, object], None] | None = None,
) -> Result:
    """Run `episodes` episodes in `num_envs` parallel worlds.

    Args:
      env: the environment (its scenario gives the arrangements unless `objects` is given).
      policy: `policy(obs f32[B, 84, 84, C], rng) -> f32[B, 4]` in [-1, 1], jittable; None for
        uniform random pushes (never consulted, there is nothing to consult).
      episodes: how many episodes count.
      num_envs: parallel worlds.
      seed: seed of the arrangements (episode e is drawn from the seed and e alone, whatever
        num_envs) and of the policy's noise.
      grasp_only: never push (the grasp-only baseline and the Table I grasp check).
      objects: a fixed arrangement for every world (list of objects), or None.
      world_objects: instead, one arrangement (or None: the env's scenario) per world, so that
        several scenarios run in one batch with one compiled step; needs num_envs == episodes
        (each world runs one episode).
      world_episodes: with `world_objects`, the episode index of each world (default: the
        world's index), so that the worlds of one scenario in a mixed batch run its episodes
        0, 1, ... as a run of that scenario alone does.
      record: record the decisions of the first `record` worlds for pictures.
      grasp_attempts: stop instead once this many grasps were attempted (Table I); `episodes`
        is then only an upper bound on the episodes.
      progress: called as progress(done, total) between chunks.
      track: also keep every world's block poses before the first step and after every step
        (`Result.tracks`, for `failures.episode_failures`): one small host read a step.
      observe: called as observe(state_before, action, state_after) after every step, with the
        batched device states and actions f32[num_envs, 4] (for diagnostics that replay a step).
    """
    t0 = time.perf_counter()
    num_envs = max(1, min(num_envs, episodes))
    env = env.with_worlds(num_envs)  # under warp: MuJoCo Warp's rollout for this batch
    rounds = math.ceil(episodes / num_envs)
    rng = jax.random.PRNGKey(seed)
    world_rng, policy_rng = jax.random.split(rng)
    # Episode e (= round * num_envs + world) is drawn from the seed and e alone: every world
    # holds the same key and numbers its episodes world, world + num_envs, ..., so the same seed
    # gives the same arrangements whatever the world count (so on a CPU and on a GPU).
    keys = jnp.broadcast_to(world_rng, (num_envs, *world_rng.shape))
    if world_objects is None:
        state = jax.vmap(lambda k: env.init_state(k, objects, grasp_only))(keys)
    else:
        if len(world_objects) != num_envs or rounds != 1:
            raise ValueError(
                f"run_episodes: world_objects needs one arrangement per episode and world "
                f"({len(world_objects)} for {episodes} episodes in {num_envs} worlds)"
            )
        state = init_worlds(env, keys, world_objects, grasp_only)
    if world_episodes is None:
        world_episodes = list(range(num_envs))
    elif world_objects is None or len(world_episodes) != num_envs:
        raise ValueError("run_episodes: world_episodes needs world_objects, one index a world")
    state = _number_episodes(state, world_episodes)
    k_rec = min(record, num_envs)
    step = _step_fn(env)
    random_actions = jax.jit(
        lambda r: jax.random.uniform(r, (num_envs, 4), minval=-1.0, maxval=1.0)
    )
    ep_done = np.zeros(num_envs, int)
    rows: list[dict] = []
    traj: dict[str, list] = {}
    tracks: dict[str, list] = {}
    qadr = jnp.asarray(env.layout.block_qadr)[:, None] + jnp.arange(scene.BLOCK_NQ)
    attempts = 0
    rng = policy_rng
    # Committed like every state the step returns, so that the policy's jitted call sees one
    # kind of observation (the step commits its own inputs, `_step_fn`).
    state = jax.device_put(state, jax.devices()[0])

    def keep(rec):  # host copies of a step's tracked arrays
        for k, v in jax.device_get(rec).items():
            tracks.setdefault(k, []).append(v)

    def poses(st):  # the poses before a step are those after the step before it
        return {"qpos": st.pipeline_state.qpos[:, qadr], "active": world_info(st).active}

    if track:
        keep(poses(state))
    # Every episode takes at most max_decisions decisions, its reset step and settle steps.
    for _ in range(rounds * (env.cfg.max_decisions + env.cfg.settle_decisions) + 1):
        rng, r = jax.random.split(rng)
        action = random_actions(r) if policy is None else policy(state.obs, r)
        prev = state
        state = step(state, action)
        if observe is not None:
            observe(prev, action, state)
        info = world_info(state)
        end, episode = jax.device_get((info.episode_end, info.episode))
        for w in np.nonzero(end)[0]:
            if ep_done[w] < rounds:
                row = {k: getattr(episode, k)[w].item() for k in EPISODE_KEYS}
                row.update(episode=int(ep_done[w] * num_envs + world_episodes[w]), world=int(w))
                # The last round's worlds past `episodes` run on but do not count (their
                # grasp attempts still do, for `grasp_attempts`).
                if ep_done[w] * num_envs + w < episodes:
                    rows.append(row)
                attempts += row["grasp_attempts"]
            ep_done[w] += 1
        if k_rec:
            g = world_info(prev).grasp
            rec = {
                "height": world_info(prev).height,
                "center": g.center,
                "angle": g.angle,
                "width": g.width,
                "reward": state.reward,
            }
            rec.update(
                {
                    k: getattr(info, k)
                    for k in (
                        "is_push",
                        "is_grasp",
                        "grasp_success",
                        "push_start",
                        "push_theta",
                        "push_stroke",
                        "episode_end",
                    )
                }
            )
            for k, v in jax.device_get({k: v[:k_rec] for k, v in rec.items()}).items():
                traj.setdefault(k, []).append(v[None])
        if track:
            tracked = (
                "is_push", "is_grasp", "episode_end", "push_start", "push_theta", "push_stroke"
            )  # fmt: skip
            keep(
                {**poses(state), "lost_after": info.lost, **{k: getattr(info, k) for k in tracked}}
            )
        if progress is not None:
            progress(len(rows), episodes)
        if grasp_attempts is not None and attempts >= grasp_attempts:
            break
        if np.all(ep_done >= rounds):
            break
    rows = sorted(rows, key=lambda r: (r["episode"], r["world"]))
    trajectories = {k: np.concatenate(v) for k, v in traj.items()} if k_rec else None
    stacked = {k: np.stack(v) for k, v in tracks.items()} if track else None
    return Result(
        rows, metrics_from_episodes(rows), trajectories, time.perf_counter() - t0, stacked
    )


def init_worlds(env: ClutterEnv, keys: jax.Array, world_objects: list, grasp_only: bool = False):
    """Initial states (`env.init_state`, batched) of worlds with their own arrangements.

    Args:
      keys: [N] PRNG keys; world_objects: N arrangements (lists of objects) or None each.
    Returns:
      a State with leading axis N, world i built from keys[i] and world_objects[i], in one
      compiled program whatever the arrangements (they enter as arrays).
    """
    layouts = [env.arrangement_layout(o) for o in world_objects]
    q, active, fixed = (np.stack(x) for x in zip(*layouts, strict=True))
    return _init_fn(env)(keys, q, active, fixed, np.asarray(grasp_only))


def _init_fn(env: ClutterEnv):
    """`jax.jit(jax.vmap(env.init_state_from))` over the worlds (grasp_only shared), one per
    env class and config, as `_step_fn`."""
    key = ("init", type(env), env.cfg)
    if key not in _STEPS:
        _STEPS[key] = jax.jit(jax.vmap(env.init_state_from, in_axes=(0, 0, 0, 0, None)))
    return _STEPS[key]


def _number_episodes(state, world_episodes) -> object:
    """`state` with the episode numbering `env.step` reads at a reset: world i runs episode
    world_episodes[i] first, then every N-th after it (N worlds)."""
    n = len(world_episodes)
    return replace_world(
        state,
        episode_index=jnp.asarray(list(world_episodes), dtype=jnp.int32),
        episode_stride=jnp.full(n, n, jnp.int32),
    )


def settled_worlds(env: ClutterEnv, keys: jax.Array, world_objects: list):
    """`init_worlds` stepped through the reset and its settle decisions (`settle_decisions`
    zero-action steps of the evaluation's compiled step): the states whose images a policy sees
    first, as in `run_episodes`.

    Args:
      keys: [N] PRNG keys; world_objects: N arrangements or None each (the env's random reset).
    Returns:
      (state with leading axis N, need bool[N]: no grasp on the image and a block on the table,
      so the first decision is a push).
    """
    # Numbered as in run_episodes, so that both share one compiled step.
    state = _number_episodes(init_worlds(env, keys, world_objects), range(len(world_objects)))
    step = _step_fn(env)
    for _ in range(env.cfg.settle_decisions):
        state = step(state, jnp.zeros((len(world_objects), 4), jnp.float32))
    w = world_info(state)
    need = ~np.asarray(w.grasp.found) & np.asarray(w.active).any(axis=1)
    return state, need


def stacked_policy(act: Callable, params_r, noise_std: float) -> Callable:
    """One policy over worlds grouped by run: worlds [r * W, (r + 1) * W) act with params of
    run r (`params_r`: a pytree with a leading axis R), in one jitted call.

    Args:
      act: `choosers.make_act(cfg)`'s function; noise_std: its evaluation noise (none on a3).
    Returns:
      `policy(obs f32[R * W, H, W, C], rng) -> f32[R * W, 4]`.
    """
    n_runs = jax.tree.leaves(params_r)[0].shape[0]

    @jax.jit
    def policy(obs, rng):
        o = obs.reshape(n_runs, -1, *obs.shape[1:])
        a = jax.vmap(lambda p, x, r: act(p, x, r, noise_std))(
            params_r, o, jax.random.split(rng, n_runs)
        )
        return a.reshape(obs.shape[0], -1)

    return policy


_STEPS: dict = {}


def protocol_config(cfg: EnvConfig) -> EnvConfig:
    """`cfg` with the evaluation protocol's random drops (EnvConfig's drop square, no random
    packs) and its lost- and strand-push rewards: a policy trained on other drops, on packs or
    with other penalties is scored on the same arrangements and rewards as every other
    policy."""
    base = EnvConfig()
    return dataclasses.replace(
        cfg,
        drop_region=base.drop_region,
        pack_fraction=0.0,
        lost_push_reward=base.lost_push_reward,
        strand_push_reward=base.strand_push_reward,
    )


def _step_fn(env: ClutterEnv):
    """`jax.jit(jax.vmap(env.step))`, one per env class and config. Evaluation steps one
    decision per call (the host reads the episode ends in between); the same program serves
    every policy, and the policy runs as its own jitted call. `step` reads the arrangement from
    the state, so envs of equal config share one traced and compiled step."""
    key = (type(env), env.cfg, env.worlds)  # under warp, a step per world count
    if key not in _STEPS:
        jitted = jax.jit(jax.vmap(env.step))
        dev = jax.devices()[0]

        def step(state, action):
            # Inputs committed to one device whatever the caller passes (a fresh state, numpy
            # actions, another jitted call's output): each mix of committed and uncommitted
            # arguments is another compile of the whole step.
            return jitted(*jax.device_put((state, action), dev))

        step._cache_size = jitted._cache_size  # the traces so far (trace-count tests)
        _STEPS[key] = step
    return _STEPS[key]


def strip_for(scenario: str, checkpoint: str | None, seed: int, decisions: int):
    """An episode strip (BGR uint8 image) of one episode on `scenario`, at most `decisions`
    decisions: random pushes, or the policy of a training workdir."""
    from mjx_clutter import viz

    policy = None
    env_cfg = EnvConfig(scenario=scenario)
    if checkpoint is not None:
        from mjx_clutter import checkpoint as ckpt

        pol = ckpt.restore_policy(checkpoint)
        policy = lambda obs, r: pol.act(obs, r)  # noqa: E731
    env = ClutterEnv(dataclasses.replace(env_cfg, max_decisions=decisions))
    res = run_episodes(env, policy, episodes=1, num_envs=1, seed=seed, record=1)
    return viz.episode_strip(viz.frames_from_trajectory(res.trajectories, 0), env.cfg)


def main(argv: list[str] | None = None) -> int:
    """`python -m mjx_clutter.evaluate`: write an episode strip of random pushes (or a
    checkpoint's policy) on a scenario as PNG."""
    import argparse
    import sys

    from mjx_clutter import viz

    p = argparse.ArgumentParser(
        prog="python -m mjx_clutter.evaluate", description="Write an episode strip as PNG."
    )
    p.add_argument(
        "--scenario",
        default="test1",
        help="random, test1, test2 or an arrangement JSON file (default test1)",
    )
    p.add_argument(
        "--checkpoint",
        default=None,
        help="training workdir whose policy pushes (default: uniform random pushes)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument(
        "--decisions", type=int, default=24, help="decisions to simulate at most (default 24)"
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    args = p.parse_args(argv)
    if args.decisions < 1:
        print("error: --decisions must be >= 1", file=sys.stderr)
        return 2
    try:
        img = strip_for(args.scenario, args.checkpoint, args.seed, args.decisions)
    except (ValueError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    viz.save_png(img, args.out)
    print(f"wrote {args.out}")
    return 0


def format_report(title: str, results: list[tuple[str, dict]], paper: dict | None = None) -> str:
    """A Markdown table of metrics, one row per (label, metrics), like the paper's tables."""
    lines = [
        f"# {title}",
        "",
        "| policy | episodes | completion | 95% interval | grasp rate | reward/step | "
        "action efficiency |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    fmt = lambda v: "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3f}"  # noqa: E731
    for label, m in results:
        lo, hi = metrics.wilson(m["completion"] * m["episodes"], m["episodes"])
        lines.append(
            f"| {label} | {m['episodes']} | {fmt(m['completion'])} | {fmt(lo)}-{fmt(hi)} | "
            f"{fmt(m['grasp_rate'])} | {fmt(m['reward_per_step'])} | "
            f"{fmt(m['action_efficiency'])} |"
        )
    if paper:
        for label, m in paper.items():
            lines.append(
                f"| {label} (paper) | {m.get('episodes', '')} | {fmt(m.get('completion'))} | "
                f"n/a | {fmt(m.get('grasp_rate'))} | {fmt(m.get('reward_per_step'))} | n/a |"
            )
    return "\n".join(lines) + "\n"


def call_seconds(f: Callable, *args, repeats: int, warm: int = 1) -> list[float]:
    """Wall-clock seconds of `repeats` calls of f(*args), each waited for with
    `jax.block_until_ready`, after `warm` untimed calls (the first one compiles)."""
    for _ in range(warm):
        jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t)
    return ts


def timing(policy_act: Callable | None, env: ClutterEnv, batch: int = 1024, repeats: int = 5):
    """Latency (s, median of `repeats` after a warm-up) of one push decision (policy on one
    84x84 image) and one grasp detection (one 288x288 map), and per image in a batch."""
    from mjx_clutter import grasp as grasp_lib

    rng = jax.random.PRNGKey(0)
    state = jax.vmap(env.reset)(jax.random.split(rng, 2))
    h = world_info(state).height
    obs = state.obs
    det = jax.jit(jax.vmap(lambda m: grasp_lib.detect(m, env.cfg.grasp)))

    def med(f, *a):
        return float(np.median(call_seconds(f, *a, repeats=repeats)))

    out = {
        "grasp_detect_single_s": med(det, h[:1]),
        "grasp_detect_batch_per_image_s": med(det, jnp.tile(h[:1], (batch, 1, 1))) / batch,
    }
    if policy_act is not None:
        out["push_decision_single_s"] = med(policy_act, obs[:1], rng)
        out["push_decision_batch_per_image_s"] = (
            med(policy_act, jnp.tile(obs[:1], (batch, 1, 1, 1)), rng) / batch
        )
    out["batch"] = batch
    out["device"] = str(jax.devices()[0])
    return out


HELDOUT_SEED = 900_001
"""Seed of the held-out packs (`heldout_packs`) and of validation's episodes: training draws its
pack bank with seed 0 and its drops from the run's seed, evaluations in the docs use 1000."""


def heldout_packs(n: int, cfg: EnvConfig) -> list[list[dict]]:
    """`n` random packs of 2 to 8 blocks (as many as the scene's slots allow, any mix they
    allow) drawn with `HELDOUT_SEED`, which no training bank uses, anywhere on the table: against
    an edge, in a corner or free (EnvConfig's "table" placement and its probabilities), so the
    same packs whatever placement a run trained on."""
    base = EnvConfig()
    held = dataclasses.replace(
        cfg,
        min_blocks=2,
        max_blocks=cfg.scene.max_in_play,
        pack_placement="table",
        **{f: getattr(base, f) for f in ("pack_margin", "pack_edge", "pack_corner", "pack_loose")},
    )
    return scene.random_packs(n, held, HELDOUT_SEED)


@dataclasses.dataclass(frozen=True)
class ValidationSet:
    """A fixed set of episodes, one world each: `episodes` of every set in
    `metrics.VALIDATION_SETS`.

    Attributes:
      env: the protocol's env (`protocol_config`, random scenario: layouts travel per world).
      world_objects: one arrangement per world (None: the protocol's random drop).
      world_episodes: the episode index of each world within its set.
      names: the set of each world.
    """

    env: ClutterEnv
    world_objects: list
    world_episodes: list[int]
    names: list[str]

    @property
    def worlds(self) -> int:
        return len(self.names)


def validation_set(cfg: EnvConfig, episodes: int) -> ValidationSet:
    """The validation set of a run trained on `cfg`: `episodes` of each of Test 1, Test 2, the
    protocol's random drops and `heldout_packs`, under the protocol's rules."""
    env_cfg = protocol_config(dataclasses.replace(cfg, scenario="random"))
    layouts = {
        "test1": [scene.fixed_arrangement("test1", cfg.scene)] * episodes,
        "test2": [scene.fixed_arrangement("test2", cfg.scene)] * episodes,
        "random": [None] * episodes,
        "packs": heldout_packs(episodes, env_cfg),
    }
    objs = [o for name in metrics.VALIDATION_SETS for o in layouts[name]]
    return ValidationSet(
        env=ClutterEnv(env_cfg),
        world_objects=objs,
        world_episodes=list(range(episodes)) * len(metrics.VALIDATION_SETS),
        names=[name for name in metrics.VALIDATION_SETS for _ in range(episodes)],
    )


def validate(
    vset: ValidationSet, policy: Callable, seed: int = HELDOUT_SEED, track: bool = False
) -> tuple[dict[str, float], Result]:
    """Completion of `policy` on each set of `vset` ({name: rate}) and the run's `Result`, one
    batch of vset.worlds worlds: the same episodes and noise at every call of one `seed`
    (random drops of episode e are those of `run_episodes` on the random scenario with `seed`).
    """
    res = run_episodes(
        vset.env,
        policy,
        episodes=vset.worlds,
        num_envs=vset.worlds,
        seed=seed,
        world_objects=vset.world_objects,
        world_episodes=vset.world_episodes,
        track=track,
    )
    cleared: dict[str, list] = {name: [] for name in metrics.VALIDATION_SETS}
    for r in res.rows:
        cleared[vset.names[r["world"]]].append(r["cleared"])
    return {k: float(np.mean(v)) for k, v in cleared.items()}, res


if __name__ == "__main__":
    raise SystemExit(main())
