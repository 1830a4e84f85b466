"""Reproduce the paper's Tables II-IV on one GPU: train, evaluate, write every table and picture.

    python bench/reproduce.py --out results/repro                  # every part (GPU)
    python bench/reproduce.py --parts main,gamma --out results/a   # some parts
    python bench/reproduce.py --quick --out /tmp/repro             # tiny sizes, any machine
    python bench/reproduce.py --report results/a,results/b         # tables + plots from runs

Parts (each one compiled program for training, one for evaluation per input type):
  main   depth input, gamma 0.5, seed --main-seed on --worlds worlds for --seconds: the learning
         curve, the time from launch to --target completion (compile included) and the policy
         that is shipped (OUT/policies/main, a policy-only checkpoint).
  gamma  gamma 0.5, 0.9, 0.99 x --seeds seeds, vmapped into one program of --sweep-worlds
         worlds per run (Table II).
  input  each of --inputs (rgb, rgbd by default) x --seeds seeds, one vmapped program each
         (Table III; depth's row comes from the gamma part's gamma-0.5 runs unless --inputs
         names depth, which trains it here for --sweep-seconds like the others).
The config tree's flags set what every run trains with (`--preset`, default paper: the paper's
method, over this script's run sizes `BASE`); each part sets the input, the discount, the seed
and the worlds. Every trained run is then evaluated with the paper's protocol (evaluation noise
0.1, none on a3): 50 random-clutter episodes, 20 of Test 1 and 20 of Test 2, all runs of one
input type in one batch with one compiled step; where the chooser is critic-scored
(`--chooser.select`, `--chooser.symmetries`) and the runs kept their critics, a second pass
evaluates that chooser on the same episodes. The training curve's completion is the share of
cleared episodes over the most recent whole intervals holding --window ended episodes
(`metrics.RunningCompletion`; exploration noise 0.2 included), of random drops only: with
--env.pack-fraction the episodes that began with a pack are left out.

Writes OUT/results.json (every number, the config, the card, wall-clocks), OUT/config.json,
OUT/curves.csv, OUT/strip_test1.png, OUT/strip_test2.png, OUT/policies/<run>/. `--report
DIR,...` merges the results.json of several runs (and eval.py output directories) into
--report-to and learning_curves.png beside it.
"""

from __future__ import annotations

import csv
import dataclasses
import datetime
import json
import math
import pathlib
import shutil
import sys
import time

T_LAUNCH = time.perf_counter()  # "from launch": jax is imported later, inside main

# Pure Python (no jax yet), so imported here.
from mjx_clutter import cli, metrics, use_compile_cache  # noqa: E402
from mjx_clutter import config as config_lib  # noqa: E402
from mjx_clutter.config import ChooserConfig, Config, EnvConfig, TD3Config  # noqa: E402
from mjx_clutter.metrics import PAPER, PAPER_TABLE1  # noqa: E402

ROOT = pathlib.Path(__file__).resolve().parent.parent

PAPER_TABLE3 = {"rgb": (0.32, 0.76), "depth": (0.57, 0.94), "rgbd": (0.58, 0.92)}
"""The paper's Table III: (reward per step, completion) per input type."""
GAMMAS = (0.5, 0.9, 0.99)
EVAL_LAYOUT = (("test1", 20), ("test2", 20), ("random", 50))
"""Episodes per run and scenario in evaluation (the paper's protocol)."""


@dataclasses.dataclass(frozen=True)
class Args:
    """Run arguments of bench/reproduce.py (the config tree's flags come after them)."""

    out: str = "results/repro"
    """Output directory (results.json, curves.csv, pictures, the policy checkpoints)."""
    parts: str = "main,gamma,input"
    """Comma-separated parts to run: main, gamma, input."""
    worlds: int = 1024
    """Parallel worlds of the main run."""
    seconds: float = 180.0
    """Training wall-clock of the main run (s, compile excluded; stops earlier at --pushes)."""
    pushes: int = 10_000_000
    """Most stored pushes of the main run."""
    main_seed: int = 0
    """Seed of the main run (network initialisation, exploration, training drops)."""
    sweep_worlds: int = 256
    """Worlds per run in the gamma and input sweeps."""
    sweep_seconds: float = 120.0
    """Training wall-clock of each sweep program (s, compile excluded)."""
    seeds: int = 3
    """Seeds per setting in the sweeps."""
    inputs: str = "rgb,rgbd"
    """Comma-separated input types the input part trains (rgb, rgbd, depth). Without depth,
    Table III's depth row is the gamma part's gamma-0.5 runs."""
    target: float = 0.94
    """Training completion whose first crossing is timed from launch (running, over random-drop
    episodes begun after the warm-up)."""
    window: int = 200
    """Ended training episodes the running completion spans (whole intervals)."""
    eval_seed: int = 1000
    """Seed of the evaluation episodes (arrangements and noise)."""
    deadline: float = 1e9
    """Seconds from launch by which training must end: parts that no longer fit are skipped
    and training is shortened (for machines lent by the minute)."""
    compile_allowance: float = 180.0
    """Seconds reserved for a part's compile when fitting it before --deadline."""
    eval: bool = True
    """Evaluate the trained policies (--no-eval: train and save them only, and evaluate later
    with --eval-only, e.g. on a CPU)."""
    eval_only: bool = False
    """Evaluate the saved policies of an earlier run in --out and add the metrics (its saved
    config, with the chooser flags given here)."""
    quick: bool = False
    """Tiny sizes and a small network (`QUICK_RUN`, `QUICK_TREE`): checks the script end to end
    on a CPU."""
    compile_cache: str = "off"
    """JAX's persistent compilation cache (train.py --help); off by default, so that the time
    to --target from launch includes every compile."""
    report: tuple[str, ...] = ()
    """Only write --report-to and learning_curves.png beside it from these comma-separated
    output directories (reproduce runs and eval.py runs)."""
    report_to: str = str(ROOT / "docs" / "RESULTS.md")
    """Markdown file that --report writes."""


BASE = {
    "td3.updates_per_step": 0.5,
    "td3.warmup_pushes": 2048,
    "td3.buffer_size": 200_000,
    "td3.steps_per_interval": 4,
}
"""This script's run sizes over `Config()`, under --preset and the tree flags: 0.5 updates per
push and 2048 warm-up pushes, with the env's lost-block rules, took random clutter from 0.82
(0.25 and 4096 before them) to 0.94 (README, "Choices"); the main run's replay (the sweeps'
runs hold a quarter of it each); 4 decisions per interval (one host read each)."""

EXCLUDE = (
    "env.input",
    "env.scenario",
    "td3.num_envs",
    "td3.seed",
    "td3.gamma",
    "td3.total_pushes",
    "td3.validate_every",  # train.py's validation: these runs are evaluated after training
    "td3.validate_episodes",
    "td3.critic_patch_zone",
)
"""Tree fields the parts set (input, discount, seed, worlds), that --seconds and --pushes
replace (the training length), or that follow another (the patch critics' zone is
`env.push_zone`); training is on random drops (and packs), evaluation on the protocol's."""

QUICK_RUN = dict(worlds=2, sweep_worlds=2, seeds=1, seconds=1.0, sweep_seconds=1.0, window=1)
"""What --quick sets of the run arguments (and 1 + 1 + 2 evaluation episodes per run)."""
QUICK_TREE = {
    "td3.warmup_pushes": 4,
    "td3.buffer_size": 256,
    "td3.steps_per_interval": 2,
    "td3.trunk_channels": (8, 16),
    "td3.hidden": 32,
    "td3.batch_size": 16,
}
"""What --quick sets of the config tree, under --preset and the tree flags."""

COMMAND_LINE = cli.CommandLine(
    Args,
    Config,
    doc=__doc__
    + "\nThis script's base under --preset and the tree flags (BASE): "
    + " ".join(cli.to_argv(BASE)),
    exclude=EXCLUDE,
    presets=config_lib.PRESETS,
    preset_default="paper",
    tree_note="Over --preset and this script's run sizes (BASE, at the end of this help).",
)


def parse(argv=None) -> tuple[Args, Config]:
    """(run arguments, the config every run trains with) of a command line; ValueError (one
    line naming the flag) on a value the config refuses, SystemExit(2) on a malformed flag."""
    args, over, preset = COMMAND_LINE.parse(argv)
    if args.quick:
        args = dataclasses.replace(args, **QUICK_RUN)
    base = cli.apply(Config(), {**BASE, **(QUICK_TREE if args.quick else {})})
    cfg = COMMAND_LINE.build(base, over, preset)
    # The patch critics place a push's start on the map in the zone the env draws it from.
    td3 = dataclasses.replace(cfg.td3, critic_patch_zone=cfg.env.push_zone)
    return args, dataclasses.replace(cfg, td3=td3)


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - T_LAUNCH:7.1f} s] {msg}", file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------------------------
# Training


def train_runs(name, env_cfg, td3_cfg, keys, gammas, seconds, max_pushes, args, curves):
    """Train R runs (R = len(keys)) in one program for `seconds` of wall-clock after compile.

    Returns (actor params and critic variables {"params", "batch_stats"}, each with a leading
    axis R; per-run summaries; the env).
    Appends one curve row per run and interval to `curves`.
    """
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mjx_clutter import td3
    from mjx_clutter.env import BatchedEnv, ClutterEnv

    env = ClutterEnv(env_cfg)
    benv = BatchedEnv(env, td3_cfg.num_envs)
    n_runs = len(keys)
    single = n_runs == 1
    if single:
        # One run gets the plain program (no vmap: its conds skip what they need not compute).
        init, interval = td3.make_train(benv, td3_cfg)
        carry = init(keys[0])
    else:
        init, interval = td3.make_train_runs(benv, td3_cfg, n_runs)
        carry = init(jnp.stack(keys), jnp.asarray(gammas, jnp.float32))
    jax.block_until_ready(carry)
    log(f"{name}: {n_runs} run(s) x {td3_cfg.num_envs} worlds initialised")

    window = args.window
    every = [metrics.RunningCompletion(window) for _ in range(n_runs)]
    # The target crossing counts only episodes that began once the warm-up was over (the
    # `policy_episodes` metrics, counted per world in the loop): warm-up episodes are random
    # pushes, and the first intervals end the short (mostly cleared) episodes of the start.
    policy = [metrics.RunningCompletion(window) for _ in range(n_runs)]
    policy_ended = [0.0] * n_runs  # the window spans `window` episodes once this many ended
    summary = [
        {"gamma": float(g), "crossed_target_s": None, "target": args.target,
         "target_window": window}
        for g in gammas
    ]  # fmt: skip
    t_train = None
    compile_s = 0.0
    k = 0
    while True:
        t0 = time.perf_counter()
        carry, m = interval(carry)
        m = jax.device_get(m)
        dt = time.perf_counter() - t0
        if t_train is None:  # the first call compiles
            t_train, compile_s = time.perf_counter(), dt
            log(f"{name}: first interval (compile included) {dt:.1f} s")
        k += 1
        now = time.perf_counter() - T_LAUNCH
        ms = [m] if single else [jax.tree.map(lambda x, r=r: x[r], m) for r in range(n_runs)]
        for r, mr in enumerate(ms):
            # Random drops only: the target is random clutter's, and the episodes that began
            # with a pack (--env.pack-fraction) are harder.
            eps = float(mr.get("episodes", 0)) - float(mr.get("episode/packed", 0))
            clr = float(mr.get("episode/cleared", 0)) - float(mr.get("episode/packed_cleared", 0))
            every[r].add(eps, clr)
            eps_p = float(mr["policy_episodes"]) - float(mr.get("policy_episode/packed", 0))
            clr_p = float(mr.get("policy_episode/cleared", 0)) - float(
                mr.get("policy_episode/packed_cleared", 0)
            )
            policy[r].add(eps_p, clr_p)
            policy_ended[r] += eps_p
            row = {
                "part": name,
                "run": r,
                "gamma": summary[r]["gamma"],
                "interval": k,
                "pushes": int(mr["total_pushes"]),
                "seconds_from_launch": round(now, 2),
                "episodes": int(eps),
                "cleared": int(round(clr)),
                "completion": every[r].value,
                "completion_policy": policy[r].value,
                "reward_per_push": float(mr["push_reward_mean"]),
                "critic_loss": float(mr["critic_loss"]),
                "q_mean": float(mr["q_mean"]),
                "updates": int(mr["updates"]),
                "interval_s": dt,
            }
            curves.append(row)
            if (
                summary[r]["crossed_target_s"] is None
                and policy_ended[r] >= window
                and policy[r].value >= args.target
            ):
                summary[r]["crossed_target_s"] = now
                summary[r]["crossed_target_pushes"] = row["pushes"]
        pushes = min(int(mr["total_pushes"]) for mr in ms)
        if k % 5 == 0:
            last = curves[-n_runs:]
            log(
                f"{name}: interval {k}, {pushes} pushes/run, {dt:.2f} s/interval, completion "
                + " ".join(f"{c['completion']:.2f}" for c in last)
                + ", reward/push "
                + " ".join(f"{c['reward_per_push']:.2f}" for c in last)
            )
        if time.perf_counter() - t_train >= seconds or pushes >= max_pushes:
            break
    train_s = time.perf_counter() - t_train
    ts = carry.train_state
    nets = (ts.actor_params, {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats})
    actor, critic = nets if not single else jax.tree.map(lambda x: x[None], nets)
    tot_pushes = np.atleast_1d(np.asarray(ts.pushes))
    tot_upd = np.atleast_1d(np.asarray(ts.critic_steps))
    for r in range(n_runs):
        summary[r].update(
            pushes=int(tot_pushes[r]),
            updates=int(tot_upd[r]),
            intervals=k,
            train_seconds=train_s,
            compile_and_first_interval_s=compile_s,
            pushes_per_s=float(tot_pushes[r]) / (train_s + compile_s),
        )
    return actor, critic, summary, env


# ---------------------------------------------------------------------------------------------
# Evaluation


def evaluate_runs(env, td3_cfg, actor_r, args, record: bool, critic_r=None, chooser=None):
    """The paper's protocol for every run of one input type, in one batch. With `critic_r`
    (the runs' critics, stacked like `actor_r`), the critic-scored policy of `chooser`
    (`choosers.make_select` over `chooser.select` random actions and, with `chooser.symmetries`,
    the actor's pushes on the turned images) instead of the actor alone.

    Returns (per run: {scenario: metrics}, trajectories of the first run's first Test 1 and
    Test 2 worlds when `record`, seconds).
    """
    from mjx_clutter import choosers, evaluate, failures, scene

    per_run = []
    layout = (("test1", 1), ("test2", 1), ("random", 2)) if args.quick else EVAL_LAYOUT
    for scen, n in layout:
        objs = None if scen == "random" else scene.fixed_arrangement(scen, env.cfg.scene)
        per_run += [(scen, objs)] * n
    # The first world of each fixed layout leads, so that `record=2` records one of each.
    t1 = next(i for i, (s, _) in enumerate(per_run) if s == "test1")
    t2 = next(i for i, (s, _) in enumerate(per_run) if s == "test2")
    order = [t1, t2] + [i for i in range(len(per_run)) if i not in (t1, t2)]
    per_run = [per_run[i] for i in order]
    n_runs = jax_leading(actor_r)
    worlds = per_run * n_runs
    # Each run's worlds of a scenario run that scenario's episodes 0, 1, ...: the episodes
    # eval.py runs (and the baselines ran) with the same seed, the same for every run. Until
    # 2026-12-17 a world ran the episode of its index in the whole batch, so random clutter
    # was episodes 40-89 for the first run, 130-179 for the second, and so on.
    seen: dict[str, int] = {}
    episode_of = []
    for scen, _ in per_run:
        episode_of.append(seen.get(scen, 0))
        seen[scen] = episode_of[-1] + 1
    if critic_r is None:
        policy = evaluate.stacked_policy(choosers.make_act(td3_cfg), actor_r, td3_cfg.eval_noise)
    else:
        sel, n = choosers.make_select(td3_cfg, group=chooser.symmetries), chooser.select
        policy = evaluate.stacked_policy(
            lambda p, x, r, std: sel(p[0], p[1], x, r, n, std), (actor_r, critic_r),
            td3_cfg.eval_noise,
        )  # fmt: skip
    res = evaluate.run_episodes(
        env,
        policy,
        episodes=len(worlds),
        num_envs=len(worlds),
        seed=args.eval_seed,
        world_objects=[o for _, o in worlds],
        world_episodes=episode_of * n_runs,
        record=2 if record else 0,
        track=True,
    )
    fails = failures.episode_failures(
        res.rows, res.tracks, len(worlds), episode_of * n_runs, env.cfg, env.layout
    )
    out = []
    w_per = len(per_run)
    for r in range(n_runs):
        m = {}
        for scen, _ in layout:
            keep = [
                i
                for i, row in enumerate(res.rows)
                if row["world"] // w_per == r and per_run[row["world"] % w_per][0] == scen
            ]
            rows = [res.rows[i] for i in keep]
            m[scen] = evaluate.metrics_from_episodes(rows)
            m[scen]["failures"] = failures.summary([fails[i] for i in keep])
            for key in ("lost", "pushes", "pushes_on_objects", "invalid_resets"):
                m[scen][key] = sum(row[key] for row in rows)
            m[scen]["push_limit"] = sum(
                1 for row in rows if not row["cleared"] and row["pushes"] >= env.cfg.max_pushes
            )
        out.append(m)
    return out, res.trajectories, res.seconds


def jax_leading(tree) -> int:
    import jax

    return int(jax.tree.leaves(tree)[0].shape[0])


# ---------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    try:
        args, cfg = parse(argv)
    except ValueError as e:
        return cli.fail(str(e))
    except SystemExit as e:  # argparse: a malformed flag (one line printed) or --help
        return int(e.code or 0)
    if args.report:
        return write_report(list(args.report), pathlib.Path(args.report_to))
    parts = [p for p in args.parts.split(",") if p]
    bad = [p for p in parts if p not in ("main", "gamma", "input")]
    if bad or not parts:
        return cli.fail(f"--parts: unknown part(s) {bad or parts}; choose from main, gamma, input")
    inputs = [i for i in args.inputs.split(",") if i]
    bad = [i for i in inputs if i not in PAPER_TABLE3]
    if bad or not inputs:
        return cli.fail(f"--inputs: unknown input(s) {bad or inputs}; choose from rgb, rgbd, depth")
    if min(args.worlds, args.sweep_worlds, args.seeds, args.window) < 1:
        return cli.fail("--worlds, --sweep-worlds, --seeds and --window must be >= 1")
    if args.seconds <= 0 or args.sweep_seconds <= 0 or args.deadline <= 0:
        return cli.fail("--seconds, --sweep-seconds and --deadline must be > 0")
    if "gamma" in parts or "input" in parts:
        try:  # the sweeps' runs hold a quarter of the main run's replay each
            dataclasses.replace(cfg.td3, buffer_size=cfg.td3.buffer_size // 4)
        except ValueError as e:
            return cli.fail(f"--td3.buffer-size: a quarter of it (each sweep run's replay): {e}")
    out = pathlib.Path(args.out)
    if args.eval_only:
        if not (out / "results.json").exists():
            return cli.fail(f"--eval-only: no results.json in {out}")
        results = json.loads((out / "results.json").read_text())
        try:
            chooser = _eval_only_chooser(results, argv)
        except ValueError as e:
            return cli.fail(str(e))
    elif (out / "results.json").exists():
        return cli.fail(f"{out} already holds results: choose another --out (or --eval-only)")

    import jax
    import mujoco

    use_compile_cache(args.compile_cache)
    if args.eval_only:
        evaluate_saved(out, results, args, chooser)
        return 0

    from mjx_clutter import checkpoint as ckpt

    out.mkdir(parents=True, exist_ok=True)
    results = {
        "date": datetime.date.today().isoformat(),
        "device": jax.devices()[0].device_kind,
        "platform": jax.devices()[0].platform,
        "jax": jax.__version__,
        "mujoco": mujoco.__version__,
        # The report-mode arguments say nothing of this run.
        "args": {k: v for k, v in dataclasses.asdict(args).items() if not k.startswith("report")},
        "config": config_lib.to_dict(cfg),
        "command": "python bench/reproduce.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "runs": {},
        "skipped": [],
    }
    metrics.write_json(out / "config.json", {"args": results["args"], "config": results["config"]})
    curves: list[dict] = []

    def save():
        metrics.write_json(out / "results.json", results)
        if curves:
            with (out / "curves.csv").open("w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(curves[0]))
                w.writeheader()
                w.writerows(curves)

    def budget(seconds: float) -> float | None:
        """Training seconds that still fit before --deadline (None, skip the part, when less
        than half of them do)."""
        left = args.deadline - (time.perf_counter() - T_LAUNCH) - args.compile_allowance
        return None if left < 0.5 * seconds else min(seconds, left)

    def td3_cfg(n: int, buffer: int, **kw) -> TD3Config:
        return dataclasses.replace(cfg.td3, num_envs=n, buffer_size=buffer, **kw)

    def train_part(name, inp, tcfg, labels, keys, gammas, seconds, seeds):
        secs = budget(seconds)
        if secs is None:
            log(f"{name}: skipped, not enough time before --deadline")
            results["skipped"].append(name)
            return
        env_cfg = dataclasses.replace(cfg.env, input=inp)
        actor, critic, summ, env = train_runs(
            name, env_cfg, tcfg, keys, gammas, secs, args.pushes, args, curves
        )
        for r, lab in enumerate(labels):
            results["runs"][lab] = {
                "input": inp,
                "seed": seeds[r],
                "worlds": tcfg.num_envs,
                "td3": config_lib.to_dict(tcfg),
                **summ[r],
            }
            ckpt.save_policy(
                str(out / "policies" / lab),
                summ[r]["pushes"],
                jax.tree.map(lambda x, r=r: x[r], actor),
                tcfg,
                obs_shape=env.observation_size,
                env_cfg=env_cfg,
                # The critics too (about twice the actor's size), so that any run's policy can
                # be evaluated critic-scored (`Policy.select`), whatever this run's chooser.
                critic_vars=jax.tree.map(lambda x, r=r: x[r], critic),
                chooser=cfg.chooser,
            )
        save()

    key = jax.random.PRNGKey
    buffer = cfg.td3.buffer_size
    if "main" in parts:
        s = args.main_seed
        tcfg = td3_cfg(args.worlds, buffer, seed=s, gamma=0.5)
        train_part("main", "depth", tcfg, ["main"], [key(s)], [0.5], args.seconds, [s])
    if "gamma" in parts:
        tcfg = td3_cfg(args.sweep_worlds, buffer // 4, seed=1)
        pairs = [(g, s) for g in GAMMAS for s in range(1, args.seeds + 1)]
        train_part(
            "gamma", "depth", tcfg, [f"gamma{g}_seed{s}" for g, s in pairs],
            [jax.random.fold_in(key(s), int(g * 100)) for g, s in pairs],
            [g for g, _ in pairs], args.sweep_seconds, [s for _, s in pairs],
        )  # fmt: skip
    if "input" in parts:
        for inp in inputs:
            tcfg = td3_cfg(args.sweep_worlds, buffer // 4, seed=1)
            seeds = list(range(1, args.seeds + 1))
            train_part(
                inp, inp, tcfg, [f"{inp}_seed{s}" for s in seeds],
                [jax.random.fold_in(key(s), 7) for s in seeds], [0.5] * len(seeds),
                args.sweep_seconds, seeds,
            )  # fmt: skip
    results["train_seconds_total"] = time.perf_counter() - T_LAUNCH
    save()
    if args.eval:
        evaluate_saved(out, results, args, cfg.chooser)
    log(f"done: {out / 'results.json'}")
    return 0


def saved_chooser(results: dict) -> ChooserConfig:
    """The chooser a results.json's runs trained for: its config's, or for results written
    before the file held one, the critic-scored choice over the candidates they trained with
    (how they were evaluated then)."""
    if "config" in results:
        return config_lib.from_dict(ChooserConfig, results["config"]["chooser"])
    return ChooserConfig(select=int(results.get("args", {}).get("candidates", 0)))


def _eval_only_chooser(results: dict, argv) -> ChooserConfig:
    """--eval-only's chooser: the saved one with the command's chooser flags applied (other
    tree flags change nothing of a trained policy's evaluation)."""
    _, over, _ = COMMAND_LINE.parse(argv)
    mine = {k[len("chooser.") :]: v for k, v in over.items() if k.startswith("chooser.")}
    flags = {
        p[len("chooser.") :]: f for p, f in COMMAND_LINE.flag_of.items() if p.startswith("chooser.")
    }
    return cli.apply(saved_chooser(results), mine, flags)


def evaluate_saved(out: pathlib.Path, results: dict, args: Args, chooser: ChooserConfig) -> None:
    """Evaluate every trained run's saved policy (OUT/policies/<run>), one batch per input
    type, by the actor and, where `chooser` is critic-scored and the runs kept their critics,
    by `chooser`; write the metrics and the main run's Test 1 / Test 2 strips."""
    import jax

    from mjx_clutter import checkpoint as ckpt
    from mjx_clutter import viz

    t0 = time.perf_counter()
    by_input: dict[str, list[str]] = {}
    for lab, run in results["runs"].items():
        by_input.setdefault(run["input"], []).append(lab)
    results["chooser"] = config_lib.to_dict(chooser)
    for inp, labels in by_input.items():
        labels = sorted(labels, key=lambda n: n != "main")  # the main run first: it is recorded
        pols = [ckpt.restore_policy(str(out / "policies" / lab)) for lab in labels]
        env = eval_env(out / "policies" / labels[0])
        actor_r = jax.tree.map(lambda *x: jax.numpy.stack(x), *[p.params for p in pols])
        record = labels[0] == "main"
        log(f"evaluating {len(labels)} {inp} run(s) on {jax.devices()[0].platform}")
        per_run, traj, secs = evaluate_runs(env, pols[0].cfg, actor_r, args, record)
        for lab, m in zip(labels, per_run, strict=True):
            results["runs"][lab]["eval"] = m
            results["runs"][lab]["eval_device"] = jax.devices()[0].device_kind
        results.setdefault("eval_seconds", {})[inp] = secs
        log(f"evaluated {inp} in {secs:.1f} s")
        # Saved before the critic-scored pass: a failure there (out of memory on a shared card,
        # 2026-12-21) keeps the actor's metrics.
        metrics.write_json(out / "results.json", results)
        if chooser.critic_scored and all(p.critic_vars is not None for p in pols):
            critic_r = jax.tree.map(lambda *x: jax.numpy.stack(x), *[p.critic_vars for p in pols])
            per_run, _, secs = evaluate_runs(
                env, pols[0].cfg, actor_r, args, False, critic_r, chooser
            )
            for lab, m in zip(labels, per_run, strict=True):
                results["runs"][lab]["eval_select"] = m
            results["eval_seconds"][f"{inp}_select"] = secs
            log(f"evaluated {inp}, {chooser.describe()}, in {secs:.1f} s")
        metrics.write_json(out / "results.json", results)
        if record and traj is not None:
            for w, name in ((0, "test1"), (1, "test2")):
                frames = viz.frames_from_trajectory(traj, w)
                if frames:
                    viz.save_png(viz.episode_strip(frames, env.cfg), out / f"strip_{name}.png")
    log(f"evaluation done in {time.perf_counter() - t0:.0f} s")


def eval_env(policy_dir: pathlib.Path):
    """The env that a saved run is evaluated in: the protocol's arrangements and rewards
    (`evaluate.protocol_config`) on the env config it trained with (its decisions, input)."""
    from mjx_clutter import checkpoint as ckpt
    from mjx_clutter import evaluate
    from mjx_clutter.env import ClutterEnv

    return ClutterEnv(evaluate.protocol_config(ckpt.restore_env_config(str(policy_dir))))


# ---------------------------------------------------------------------------------------------
# Report


def _load(dirs: list[str]) -> tuple[dict, list[dict], dict, list[dict], list[dict]]:
    """Merged runs, curve rows, run metadata per run, Table I results and baseline episode runs
    (eval.py without --grasp-trials) from output dirs."""
    runs, curves, meta, table1, baselines = {}, [], {}, [], []
    for d in dirs:
        d = pathlib.Path(d)
        if (d / "results.json").exists():
            r = json.loads((d / "results.json").read_text())
            info = {k: r.get(k) for k in ("date", "device", "jax", "mujoco", "command", "note")}
            info["dir"] = d
            info["total_seconds"] = r.get("train_seconds_total")
            info["eval_device"] = next(
                (run.get("eval_device") for run in r["runs"].values() if "eval_device" in run),
                None,
            )
            info["eval_seconds"] = sum(r.get("eval_seconds", {}).values()) or None
            info["args"] = r.get("args", {})
            info["settings"] = _settings(r)
            info["chooser_label"] = _chooser_label(r)
            # A run or curve part named like one of an earlier directory (another "main", say)
            # is a variant: it is kept as "<name> (<directory>)".
            # A part is named by its runs' prefix ("main", "rgb" of "rgb_seed1") or was logged
            # by an earlier directory ("gamma", whose runs are "gamma0.5_seed1", ...).
            seen = {c["part"] for c in curves}
            for name, run in r["runs"].items():
                label = name if name not in runs else f"{name} ({d.name})"
                if label != name:
                    seen.add(name.split("_seed")[0])
                runs[label] = run
                meta[label] = info
            if (d / "curves.csv").exists():
                with (d / "curves.csv").open() as f:
                    for row in csv.DictReader(f):
                        c = {k: (v if k == "part" else float(v)) for k, v in row.items()}
                        if c["part"] in seen:
                            c["part"] = f"{c['part']} ({d.name})"
                        curves.append(c)
        elif (d / "metrics.json").exists():
            m = json.loads((d / "metrics.json").read_text())
            cfg = json.loads((d / "config.json").read_text())
            args = eval_args(cfg)
            # eval.py writes Table I grasp trials and episode runs (baseline policies) alike.
            dest = table1 if args.get("grasp_trials") else baselines
            dest.append({"metrics": m, "args": args, "env": cfg.get("env", {})})
        else:
            raise FileNotFoundError(f"{d}: neither results.json nor metrics.json")
    return runs, curves, meta, table1, baselines


OLD_FLAGS = {
    "train_pack_fraction": "env.pack_fraction",
    "train_lost_push_reward": "env.lost_push_reward",
    "train_strand_push_reward": "env.strand_push_reward",
    "train_drop_region_min": "env.drop_region_min",
    "decision_steps": "env.decision_steps",
    "settle_decisions": "env.settle_decisions",
    "push_edge_guard": "env.push_edge_guard",
    "push_zone": "env.push_zone",
    "candidates": "td3.candidates",
    "augment": "td3.augment",
    "critic_patch": "td3.critic_patch",
    "action_octaves": "td3.action_octaves",
    "augment_shift": "td3.augment_shift",
    "direction_head": "td3.direction_head",
    "critic_zone_channel": "td3.critic_zone_channel",
}
"""The "args" of a results.json written before it held the config tree: each flag's key, by
the tree path it set (some are retired fields, `config.RETIRED`)."""


def _flat(tree: dict, prefix: str = "") -> dict:
    """A nested config dict by dotted path: {"env.scene.timestep": 0.005, ...}."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _settings(results: dict) -> dict:
    """What a results.json's runs trained with, by dotted config path: its config tree, or the
    defaults under the flags of one written before it held the tree (`OLD_FLAGS`)."""
    if results.get("config"):
        return _flat(results["config"])
    args = results.get("args") or {}
    old = {path: args[k] for k, path in OLD_FLAGS.items() if args.get(k) is not None}
    return {**_flat(config_lib.to_dict(Config())), **old}


def _retired(settings: dict) -> list[str]:
    """Each retired field (`config.RETIRED`) that `settings` set otherwise than its neutral
    value, as "path value": what an old run trained with that this version cannot rebuild."""
    classes = {"env": "EnvConfig", "td3": "TD3Config"}
    out = []
    for path, v in settings.items():
        head, _, name = path.partition(".")
        retired = config_lib.RETIRED.get(classes.get(head, ""), {})
        if name not in retired or retired[name] is None or v in (None, retired[name]):
            continue
        if not isinstance(v, bool) and isinstance(v, (int, float)):
            if float(v) == float(retired[name]):
                continue
        out.append(f"{path} {v}")
    return out


def _chooser_label(results: dict) -> str:
    """The critic-scored policy a results.json's "eval_select" metrics were evaluated as: the
    chooser of its evaluation, of its config, or (written before either) the candidates its
    runs trained with."""
    c = results.get("chooser") or (results.get("config") or {}).get("chooser")
    if c is None:
        return f"critic-scored, {(results.get('args') or {}).get('candidates', '?')} candidates"
    parts = [f"{c['select']} candidates"] if c.get("select") else []
    if c.get("symmetries", "none") != "none":
        parts.append(f"{c['symmetries']}-turned pushes")
    return "critic-scored, " + " and ".join(parts)


FORMER_DECISION = (160, 1)
"""(steps a decision, settle decisions) of configs saved before either field existed."""


def _decision_length(d: dict) -> tuple[int, int]:
    """(decision_steps, settle_decisions) of a saved env config, `FORMER_DECISION` where they
    are missing."""
    return (
        d.get("decision_steps") or FORMER_DECISION[0],
        d.get("settle_decisions") or FORMER_DECISION[1],
    )


def _arrangements(s: dict) -> str:
    """What a seed group trained with beyond the paper's method, in words, from its settings
    (`_settings`): packs always, the rest where it differs from the defaults."""
    env = EnvConfig()
    arr = f"packs {s['env.pack_fraction']:g}"
    if s["env.lost_push_reward"] != env.lost_push_reward:
        arr += f", lost-block push reward {s['env.lost_push_reward']:g}"
    if s["env.strand_push_reward"] != env.strand_push_reward:
        arr += f", stranding push reward {s['env.strand_push_reward']:g}"
    if s["env.decision_steps"] != env.decision_steps:
        arr += f", {s['env.decision_steps']}-step decisions (settle {s['env.settle_decisions']})"
    if s["td3.candidates"]:
        arr += f", {s['td3.candidates']} candidates"
    if s["td3.augment"] != "none":
        arr += f", replay turned by symmetries ({s['td3.augment']})"
    if s["env.push_edge_guard"]:
        arr += ", edge guard on the stroke"
    if s["env.push_zone"] != env.push_zone:
        arr += f", push zone {s['env.push_zone']} of the table"
    if s["td3.critic_patch"]:
        arr += f", critics on a {s['td3.critic_patch']}-px push-frame patch"
    retired = _retired(s)
    return arr + (f", retired: {', '.join(retired)}" if retired else "")


def _test1_failures(evals: list[dict]) -> str:
    """Test 1's blocks lost and pushes started on a block, summed over runs' evaluations
    ("lost / on of pushes"; "-" for a count that an evaluation lacks)."""
    t1 = [e.get("test1", {}) for e in evals]
    lost = sum(t.get("lost", 0) for t in t1) if all("lost" in t for t in t1) else "-"
    if all("pushes_on_objects" in t and "pushes" in t for t in t1):
        on = f"{sum(t['pushes_on_objects'] for t in t1):,} of {sum(t['pushes'] for t in t1):,}"
    else:
        on = "-"
    return f"{lost} / {on}"


def eval_args(cfg: dict) -> dict:
    """An eval.py folder's config.json as the flat run arguments the tables read: eval.py's
    own (its run arguments, the config flags it was given by dotted path, the chooser and grasp
    mode that ran), or an older eval.py's flat `args` as they are."""
    if "flags" not in cfg:
        return cfg["args"]
    a = dict(cfg["args"])
    a["grasp_trials"] = a.get("grasp_trials") or None
    a["policy"] = a.get("policy") or ("checkpoint" if a.get("checkpoint") else None)
    a["grasp_mode"] = cfg["env"]["grasp"]["mode"]
    if a["policy"] == "checkpoint":
        a.update(select=cfg["chooser"]["select"], symmetries=cfg["chooser"]["symmetries"])
    for path, v in cfg["flags"].items():
        if path.startswith("env.") and path.count(".") == 1:
            a[path[4:]] = v
    return a


def _eval_flags(args: dict) -> str:
    """The eval.py flags of a saved run that change its episodes beyond the table's columns
    (" --select 64 --decision-steps 80", say; "" for none)."""
    # Flags of eval.py as saved by its runs, retired ones (ensemble, push_edge_margin) too: an
    # old run's command reads as it ran.
    flags = (
        ("select", "--select"),
        ("symmetries", "--symmetries"),
        ("ensemble", "--ensemble"),
        ("decision_steps", "--decision-steps"),
        ("settle_decisions", "--settle-decisions"),
        ("push_edge_guard", "--push-edge-guard"),
        ("push_edge_margin", "--push-edge-margin"),
    )

    def value(v) -> str:
        return " ".join(map(str, v)) if isinstance(v, list) else str(v)

    zone = args.get("push_zone")  # None (eval.py's default) or the paper's: unsaid
    return "".join(
        f" {f}" if args[k] is True else f" {f} {value(args[k])}"
        for k, f in flags
        if args.get(k) and args[k] != "none"
    ) + (f" --push-zone {zone}" if zone not in (None, EnvConfig.push_zone) else "")


def _is_variant(name: str) -> bool:
    """Whether a run's label names its directory: "main (packs)", run of a later directory."""
    return name.endswith(")") and " (" in name


def _group_label(name: str) -> str:
    """A run's seed group: "depth_seed2 (optA)" -> "depth (optA)", "main" -> "main"."""
    base, sep, rest = name.partition(" (")
    return base.split("_seed")[0] + sep + rest


def _span(xs: list[int]) -> str:
    """'a-b' of integer counts, one count alone, or '-' for none."""
    if not xs:
        return "-"
    lo, hi = min(xs), max(xs)
    return f"{lo:,}" if lo == hi else f"{lo:,}-{hi:,}"


def _policy_window_measured(curves: list[dict], part: str) -> bool:
    """Whether any interval of `part` had a running completion over episodes begun after the
    warm-up (curves.csv leaves it NaN until then)."""
    return any(
        math.isfinite(c.get("completion_policy", math.nan)) for c in curves if c["part"] == part
    )


def _cells(m: dict, blank: str = "-") -> str:
    """Table cells of the four metrics of one evaluation; `blank` where a metric is NaN (no
    grasp or no push to count)."""
    keys = ("completion", "grasp_rate", "reward_per_step", "action_efficiency")
    # Strict JSON holds NaN as null; older files hold NaN.
    return " | ".join(blank if m[k] is None or m[k] != m[k] else _ms([m[k]]) for k in keys)


def _floor(names: list[str], ev) -> str:
    """The runs' random-clutter episodes cleared without a push (the grasp-only completion of
    the same episodes in the evaluating batch), "mean +- std (n)"."""
    return _ms([ev(n, "random", "cleared_without_push") for n in names])


def _ms(values: list[float]) -> str:
    """'mean +- std (n)' of finite values."""
    import numpy as np

    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return "n/a"
    if v.size == 1:
        return f"{v[0]:.3f}"
    return f"{v.mean():.3f} +- {v.std(ddof=1):.3f} (n={v.size})"


def write_report(dirs: list[str], out_md: pathlib.Path | None = None) -> int:
    """docs/RESULTS.md tables and docs/learning_curves.png from reproduce (and Table I
    eval.py) output directories."""
    try:
        runs, curves, meta, table1, baselines = _load(dirs)
    except (FileNotFoundError, KeyError, json.JSONDecodeError) as e:
        return cli.fail(str(e))
    out_md = out_md or ROOT / "docs" / "RESULTS.md"
    # The main run's episode strips, copied beside the report.
    strips: dict[str, list[str]] = {}
    if "main" in meta:
        d = meta["main"]["dir"]
        for name in ("strip_test1.png", "strip_test2.png"):
            if (d / name).exists():
                out_md.parent.mkdir(parents=True, exist_ok=True)
                if (d / name).resolve() != (out_md.parent / name).resolve():
                    shutil.copyfile(d / name, out_md.parent / name)
                strips.setdefault("main", []).append(name)
    L = ["# Results", ""]
    L += [
        "Every number below was produced by the command beside it; the raw files are the",
        "`results.json` / `metrics.json` of each run. Evaluation follows the paper: evaluation",
        "noise 0.1 on every action component but a3, 50 random-clutter episodes, 20 episodes of",
        "Test 1 and of Test 2. Seeds are given per row; +- is the standard deviation over seeds.",
        "",
    ]
    seen = {}
    for name, m in meta.items():
        seen.setdefault(m["command"], (m, []))[1].append(name)
    L += (
        []
        if not seen
        else [
            "| runs | command | trained on | date | jax / mujoco | wall-clock of training "
            "(launch to last interval) | evaluated on (wall-clock) |"
        ]
    )
    L += [] if not seen else ["| --- | --- | --- | --- | --- | --- | --- |"]
    for cmd, (m, names) in seen.items():
        tot, ev_s = m.get("total_seconds"), m.get("eval_seconds")
        L.append(
            f"| {', '.join(names)} | `{cmd}` | {m['device']} | {m['date']} | "
            f"{m['jax']} / {m['mujoco']} | {'n/a' if tot is None else f'{tot:.0f} s'} | "
            f"{m.get('eval_device') or 'n/a'}"
            f"{'' if ev_s is None else f' ({ev_s:.0f} s)'} |"
        )
    L.append("")
    # A results.json may carry a "note" (how the card was shared, what changed since): shown.
    notes = [f"Note on {', '.join(n)}: {m['note']}" for m, n in seen.values() if m.get("note")]
    L += notes + ([""] if notes else [])

    if not runs:
        L += [
            "No training run is reported here yet: `python bench/reproduce.py` on a GPU trains",
            "and evaluates the runs of Tables II-IV, and `--report` adds them to this file.",
            "",
        ]
    if table1:
        L += ["## Table I: grasp rate of the detector alone", ""]
        L += [
            "No pushes: `single` drops one random block, `clutter` all eight; a world with no",
            "grasp left is reset (the paper's protocol). Each run stops after the decision in",
            "which the 50th grasp attempt began, so its parallel worlds finish their current",
            "grasps: the attempt counts are at least 50. The detector and the physics are the",
            "same code on a CPU and a GPU, and Table I has nothing learned in it.",
            "",
        ]
        L += ["| objects | mode | grasp attempts | grasp rate | paper | command |"]
        L += ["| --- | --- | --- | --- | --- | --- |"]
        for t in sorted(table1, key=lambda t: (t["args"]["scenario"], t["args"]["grasp_mode"])):
            a, m = t["args"], t["metrics"]
            pp = PAPER_TABLE1.get((a["scenario"], a["grasp_mode"]))
            L.append(
                f"| {a['scenario']} | {a['grasp_mode']} | {m['grasp_attempts']} | "
                f"{m['grasp_rate']:.3f} | {'-' if pp is None else pp} | `python eval.py "
                f"--grasp-trials {a['grasp_trials']} --scenario {a['scenario']} --env.grasp.mode "
                f"{a['grasp_mode']} --seed {a['seed']}` |"
            )
        L.append("")

    learned = [b for b in baselines if b["metrics"].get("policy") == "checkpoint"]
    baselines = [b for b in baselines if b["metrics"].get("policy") != "checkpoint"]
    if baselines:
        L += ["## Baselines: nothing learned", ""]
        L += [
            "The same environment and detector with pushes that nothing learned: uniform random",
            "push actions (`random-push`) or no pushes at all (`grasp-only`: an episode that",
            "needs a push ends uncleared). A trained policy has to beat these rows. They ran on",
            "a CPU: the same code as on a GPU, and nothing in them is learned.",
            "",
            "| policy | scenario | episodes | completion | grasp rate | reward/step |"
            " action efficiency | command |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        order = {"random": 0, "test1": 1, "test2": 2}
        for b in sorted(
            baselines, key=lambda b: (b["args"]["policy"], order.get(b["args"]["scenario"], 3))
        ):
            a, m = b["args"], b["metrics"]
            vals = _cells(m)
            L.append(
                f"| {a['policy']} | {a['scenario']} | {m['episodes']} | {vals} | "
                f"`python eval.py --policy {a['policy']} "
                f"--scenario {a['scenario']} --episodes {a['episodes']} --seed {a['seed']}"
                # The worlds' keys come from the seed split over the worlds: part of the recipe.
                + ("" if a.get("num_envs") is None else f" --num-envs {a['num_envs']}")
                + _eval_flags(a)
                + "` |"
            )
        L.append("")

    if learned:
        L += ["## Trained policies evaluated with eval.py", ""]
        L += [
            "`eval.py --checkpoint` on a CPU, with the baselines' seed where they share it: the",
            "same arrangements as the baseline rows of that seed (episode e is drawn from the seed",
            "and e alone).",
            "",
            "| checkpoint | scenario | steps a decision (settle decisions) | episodes |"
            " completion | grasp rate | reward/step | action efficiency | command |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]

        def steps(b):
            return _decision_length(b.get("env", {}))

        for b in sorted(
            learned, key=lambda b: (b["args"]["checkpoint"], b["args"]["scenario"], -steps(b)[0])
        ):
            a, m = b["args"], b["metrics"]
            vals = _cells(m)
            n, k = steps(b)
            L.append(
                f"| `{a['checkpoint']}` | {a['scenario']} | {n} ({k}) | "
                f"{m['episodes']} | {vals} | "
                f"`python eval.py --checkpoint {a['checkpoint']} --scenario {a['scenario']} "
                f"--episodes {a['episodes']} --seed {a['seed']}{_eval_flags(a)}` |"
            )
        L.append("")

    def ev(name, scen, key, which="eval"):
        return runs[name].get(which, {}).get(scen, {}).get(key)

    def choosers(name):
        """(metrics key, label) of each policy a run was evaluated as: the actor, and the
        critic-scored choice where the run trained with candidates."""
        out = [("eval", "actor")]
        if "eval_select" in runs[name]:
            out.append(("eval_select", meta[name]["chooser_label"]))
        return out

    def shared_choosers(names):
        """The choosers every run of `names` was evaluated as (the actor where there are none)."""
        if not names:
            return [("eval", "actor")]
        return [c for c in choosers(names[0]) if all(c in choosers(n) for n in names)]

    if "main" in runs:
        r = runs["main"]
        L += [f"## The main run: depth, gamma 0.5, seed {r.get('seed', 0)}", ""]
        cross = r.get("crossed_target_s")
        L += [
            f"{r['worlds']} worlds, {r['pushes']:,} pushes and {r['updates']:,} gradient updates "
            f"in {r['train_seconds']:.0f} s of training after "
            f"{r['compile_and_first_interval_s']:.0f} s for compile and the first interval. "
            f"Training completion (the last {r.get('target_window', 200)} episodes begun after the "
            f"warm-up, exploration noise on) "
            + (
                f"never reached {r.get('target', 0.94)}"
                if cross is None and _policy_window_measured(curves, "main")
                else "was not measured: training ended before an episode begun after the warm-up "
                f"could end ({r['pushes']:,} pushes)"
                if cross is None
                else f"first reached {r.get('target', 0.94)} {cross:.0f} s after launch, compile "
                f"included, at {r['crossed_target_pushes']:,} pushes"
            )
            + ".",
            "",
            "| scenario | episodes | completion | grasp rate | reward/step | action efficiency |"
            " paper (completion / grasp rate / reward) | uncleared: push limit / lost block |"
            " pushes started on a block / pushes | cleared without a push |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        paper = {
            k: f"{v['completion']} / {v.get('grasp_rate', '-')} / {v['reward_per_step']}"
            for k, v in PAPER.items()
        }
        main_choosers = choosers("main")
        for which, label in main_choosers:
            for scen in ("random", "test1", "test2"):
                e = r.get(which, {}).get(scen)
                if not e:
                    continue
                vals = _cells(e, blank="n/a")
                on = (
                    f"{e['pushes_on_objects']} / {e['pushes']}"
                    if "pushes_on_objects" in e and "pushes" in e
                    else "-"  # evaluated before the count existed
                )
                # A run evaluated as one policy keeps the plain scenario names.
                name = scen if len(main_choosers) == 1 else f"{scen} ({label})"
                L.append(
                    f"| {name} | {e['episodes']} | {vals} | {paper[scen]} | "
                    f"{e['push_limit']} / {e['lost']} | {on} | "
                    f"{_ms([e.get('cleared_without_push')])} |"
                )
        L.append("")
        if strips.get("main"):
            L += [
                "Episode strips of the main run's policy (the first evaluation episode of each):",
                "",
            ]
            L += [f"![{n}]({n})" for n in strips["main"]] + [""]

    # Runs named like an earlier directory's ("depth_seed1 (optA)") and runs kept with their
    # critics: one row per directory's seed group and policy, beside the settings it varies.
    groups: dict[str, list[str]] = {}
    for n in runs:
        if _is_variant(n) or "eval_select" in runs[n]:
            groups.setdefault(_group_label(n), []).append(n)
    if groups:
        L += ["## More runs (each seed group beside the settings it varies)", ""]
        L += [
            "Runs named like an earlier directory's, reported with that directory's name, and "
            "runs that kept their critics. The command above gives each one's settings; the "
            "training arrangements are repeated here. Evaluation is the protocol's: random clutter "
            "on episodes 0-49 of the seed for evaluations since 2026-12-17 and on other episodes "
            "before (see the grasp-only bars under Table III); in brackets the share cleared "
            "without a push, the grasp-only bar of the row's own episodes. A critic-scored row "
            "is the same runs evaluated by their chooser (`--chooser.select N`: the best by "
            "min(Q1, Q2) of the actor's action and N uniform random ones).",
            "",
            "| runs | seeds | training arrangements | worlds | pushes a run | policy | "
            "random: completion (without a push) | test1: completion / grasp rate | "
            "test2: completion / grasp rate | reward/step (random / test1 / test2) | "
            "test1: blocks lost / pushes started on a block (all seeds) |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
        ]
        for label, names in groups.items():
            r, arr = runs[names[0]], _arrangements(meta[names[0]]["settings"])
            head = (
                f"| {label} | {len(names)} | {arr} | {r['worlds']} | "
                f"{_span([runs[n]['pushes'] for n in names])} | "
            )
            pols = shared_choosers(names)
            for key, pol in pols:

                def cell(scen, k, key=key, names=names):
                    return _ms([runs[n].get(key, {}).get(scen, {}).get(k) for n in names])

                L.append(
                    head
                    + f"{pol} | {cell('random', 'completion')} "
                    + f"({cell('random', 'cleared_without_push')}) | "
                    + " | ".join(
                        f"{cell(sc, 'completion')} / {cell(sc, 'grasp_rate')}"
                        for sc in ("test1", "test2")
                    )
                    + " | "
                    + " / ".join(cell(sc, "reward_per_step") for sc in ("random", "test1", "test2"))
                    + f" | {_test1_failures([runs[n].get(key, {}) for n in names])} |"
                )
        L.append("")

    gam = {g: [n for n in runs if n.startswith(f"gamma{g}_") and not _is_variant(n)]
           for g in GAMMAS}  # fmt: skip
    short = [
        n for n, run in runs.items()
        if run["pushes"] < run.get("td3", {}).get("warmup_pushes", 0)
    ]  # fmt: skip
    if any(gam.values()):
        L += ["## Table II: discount factor (depth input, random clutter, 50 episodes a seed)", ""]
        if short:
            L += [
                f"**Not a measurement of gamma:** {len(short)} of these runs stopped before their "
                "warm-up ended (fewer stored pushes than `warmup_pushes`, all of them uniform "
                "random), so their actors never acted in training.",
                "",
            ]
        L += [
            "| gamma | seeds | completion | reward/step | grasp rate | action efficiency |"
            " pushes a run (warm-up) | cleared without a push (the grasp-only bar) |"
        ]
        L += ["| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for g, names in gam.items():
            if names:
                warm = runs[names[0]].get("td3", {}).get("warmup_pushes", "?")
                ps = [runs[n]["pushes"] for n in names]
                pushes = f"{_span(ps)} ({warm})"
                L.append(
                    f"| {g} | {len(names)} | "
                    + " | ".join(
                        _ms([ev(n, "random", k) for n in names])
                        for k in (
                            "completion",
                            "reward_per_step",
                            "grasp_rate",
                            "action_efficiency",
                        )
                    )  # fmt: skip
                    + f" | {pushes} | {_floor(names, ev)} |"
                )
        L += ["| 0.5 (paper) | 1 | 0.94 | 0.57 | - | - | - | - |", ""]
    inp = {
        "rgb": [n for n in runs if n.startswith("rgb_") and not _is_variant(n)],
        # Depth trained in the input part (the same seconds as rgb and rgbd) when it was.
        "depth": [n for n in runs if n.startswith("depth_") and not _is_variant(n)]
        or gam.get(0.5, []),
        "rgbd": [n for n in runs if n.startswith("rgbd_") and not _is_variant(n)],
    }
    if inp["rgb"] or inp["rgbd"]:
        L += ["## Table III: input type (gamma 0.5, random clutter, 50 episodes a seed)", ""]
        L += [
            "| input | seeds | reward/step | completion | paper (reward / completion) "
            "| pushes a run | uncleared at the push limit (all seeds) "
            "| cleared without a push (the grasp-only bar) |"
        ]
        L += ["| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for k, names in inp.items():
            pr = PAPER_TABLE3[k]
            ps = [runs[n]["pushes"] for n in names]
            # Runs trained with candidates: a critic-scored row beside the actor's.
            pols = shared_choosers(names)
            for which, label in pols:

                def e(n, scen, key, which=which):
                    return ev(n, scen, key, which)

                stuck = sum(e(n, "random", "push_limit") or 0 for n in names)
                L.append(
                    f"| {k if len(pols) == 1 else f'{k} ({label})'} | {len(names)} | "
                    f"{_ms([e(n, 'random', 'reward_per_step') for n in names])} | "
                    f"{_ms([e(n, 'random', 'completion') for n in names])} | {pr[0]} / {pr[1]} | "
                    + _span(ps)
                    + f" | {stuck} | {_floor(names, e)} |"
                )
        # What nothing learned clears on the same arrangements: the bar a trained row must pass.
        go = [
            b["metrics"]["completion"]
            for b in baselines
            if b["args"].get("policy") == "grasp-only" and b["args"].get("scenario") == "random"
        ]
        if go:
            L += [
                "",
                f"The grasp-only baseline clears {go[0]:.3f} of the 50 drops that eval.py runs "
                "with this seed (episodes 0-49, on a CPU); evaluations by bench/reproduce.py "
                "since 2026-12-17 run the same ones. Earlier ones ran other drops of the seed "
                "(episodes 40-89 for a program's first run, 130-179 for its second, and so on), "
                "so that figure is not their bar. The last column is the bar of a row's own "
                "episodes: those cleared before any push, which grasp-only clears too (an "
                "episode goes as under grasp-only until its first push); 'n/a' where the "
                "evaluation predates the count.",
            ]
        L.append("")
    # Runs that never left the warm-up are not trained policies: Table IV leaves them out.
    depth_names = [n for n in (["main"] if "main" in runs else []) + gam.get(0.5, [])
                   if n not in short]  # fmt: skip
    if depth_names and any(ev(n, "test1", "episodes") for n in depth_names):
        L += ["## Table IV: Test 1 and Test 2 (depth, gamma 0.5, 20 episodes each a run)", ""]
        L += ["| layout | runs | pushes a run | grasp rate | reward/step | completion | paper |"]
        L += ["| --- | --- | --- | --- | --- | --- | --- |"]
        # The main run and the sweep's shorter runs trained on very different amounts of data:
        # one row each rather than one mean over both.
        groups = [[n] for n in depth_names if n == "main"]
        groups += [[n for n in depth_names if n != "main"]]
        for scen in ("test1", "test2"):
            pp = PAPER[scen]
            pg, pr, pc = pp["grasp_rate"], pp["reward_per_step"], pp["completion"]
            for names in (g for g in groups if g):
                ps = [runs[n]["pushes"] for n in names]
                pushes = _span(ps)
                # The group's choosers are those every run of it was evaluated as.
                shared = shared_choosers(names)
                for which, label in shared:
                    runs_cell = ", ".join(names) + ("" if len(shared) == 1 else f" ({label})")
                    L.append(
                        f"| {scen} | {runs_cell} | {pushes} | "
                        + " | ".join(
                            _ms([ev(n, scen, k, which) for n in names])
                            for k in ("grasp_rate", "reward_per_step", "completion")
                        )
                        + f" | {pg} / {pr} / {pc} |"
                    )
        L.append("")
    if curves:
        _plot_curves(curves, out_md.parent / "learning_curves.png")
        L += ["## Learning curves", "", "![learning curves](learning_curves.png)", ""]
    # Hand-written "###" subsections of the earlier report (analyses, probes) are kept under
    # their section: regenerating the tables must not erase what was written about them.
    kept = _kept_subsections(out_md.read_text()) if out_md.exists() else {}
    out_md.write_text("\n".join(_with_kept(L, kept)) + "\n")
    print(f"wrote {out_md}")
    return 0


def _kept_subsections(text: str) -> dict[str, list[str]]:
    """Each "## " section's "###" subsections (their lines, up to the next "## " heading) of a
    report, by the section's heading line."""
    kept: dict[str, list[str]] = {}
    section, keeping = None, False
    for ln in text.splitlines():
        if ln.startswith("## "):
            section, keeping = ln, False
        elif ln.startswith("### ") and section is not None:
            keeping = True
        if keeping:
            kept.setdefault(section, []).append(ln)
    for block in kept.values():  # blank lines between sections are the report's own
        while block and not block[-1].strip():
            block.pop()
    return kept


def _with_kept(lines: list[str], kept: dict[str, list[str]]) -> list[str]:
    """`lines` with each kept subsection at the end of its section; a section no longer
    generated is added at the end with its heading, so nothing written by hand is lost."""
    out, section = [], None

    def flush():
        if section in kept:
            out.extend([*kept.pop(section), ""])

    for ln in lines:
        if ln.startswith("## "):
            flush()
            section = ln
        out.append(ln)
    flush()
    for heading, block in kept.items():
        out.extend([heading, "", *block, ""])
    return out


def _plot_curves(curves: list[dict], path: pathlib.Path) -> None:
    """Completion and reward per push against pushes and against seconds from launch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(14, 7), layout="constrained")
    groups: dict = {}
    for row in curves:
        label = row["part"] if row["part"] != "gamma" else f"gamma {row['gamma']:g}"
        groups.setdefault((label, int(row["run"])), []).append(row)
    # One colour a label, spread over a colour map: the default cycle repeats after ten.
    names = sorted({label for label, _run in groups})
    cmap = matplotlib.colormaps["turbo" if len(names) > 10 else "tab10"]
    colours = {n: cmap(i / max(len(names) - 1, 1) if len(names) > 10 else i)
               for i, n in enumerate(names)}  # fmt: skip
    seen: set = set()
    for (label, _run), rows in sorted(groups.items()):
        new = label not in seen  # one legend entry per label (a gamma's seeds share it)
        seen.add(label)
        c = colours[label]
        kw = dict(color=c, lw=2 if label == "main" else 0.8, label=label if new else None)
        x_p = [r["pushes"] for r in rows]
        x_s = [r["seconds_from_launch"] for r in rows]
        # Solid: completion over episodes begun after the warm-up, where recorded (NaN until an
        # episode begun then can have ended). Dotted: the raw running value over every episode,
        # which starts high because the first episodes to end are the short ones.
        lines = [(0, "completion", dict(kw, ls=":", label=None))]
        if "completion_policy" in rows[0]:
            lines.append((0, "completion_policy", kw))
        lines.append((1, "reward_per_push", kw))
        for j, key, style in lines:
            y = [r[key] for r in rows]
            ax[j, 0].plot(x_p, y, **style)
            ax[j, 1].plot(x_s, y, **style)
    for j, key in enumerate(
        (
            "training completion (running)",
            "reward per push (interval)",
        )
    ):
        ax[j, 0].set_ylabel(key)
        ax[j, 0].set_xlabel("stored pushes (per run)")
        ax[j, 1].set_xlabel("seconds from launch (compile included, log scale)")
        # Log seconds: GPU runs of minutes and CPU runs of an hour on one axis.
        ax[j, 1].set_xscale("log")
        ax[j, 1].axvline(180, color="k", lw=0.6, ls="--")
        for a in ax[j]:
            a.grid(alpha=0.3)
            a.set_ylim(0, 1.02)
    # Beside the plots, not on them: a report gathers dozens of runs. Every run has a reward
    # line, so that panel's handles name each label once.
    fig.legend(*ax[1, 0].get_legend_handles_labels(), loc="outside right upper", fontsize=7)
    fig.suptitle(
        "completion: solid over episodes begun after the warm-up, dotted over every episode; "
        "dashed: the 3 minutes of the time-to-target",
        fontsize=9,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
