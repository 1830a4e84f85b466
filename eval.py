"""Evaluate a trained push policy, or a baseline, on the paper's protocol.

    python eval.py --checkpoint mjx_clutter/policies/recommended --scenario test1 --episodes 20 \
        --seed 1000 --out results/test1
    python eval.py --checkpoint runs/cpu --episodes 50 --out results/random
    python eval.py --policy random-push --episodes 50 --out results/random_push
    python eval.py --grasp-trials 50 --scenario clutter --env.grasp.mode original --out results/t1

A checkpoint acts as it was trained: its push chooser (chooser.json: the actor alone or
critic-scored candidates, their number, symmetries) and its environment (decision steps, edge
guard, push zone) come from the checkpoint; flags override them (`--select 0`, `--no-push-edge-
guard`, ...) and report.md names the chooser that ran. Training-only settings (random packs,
lost- and strand-push rewards) are reset to the protocol's.

Writes OUT/metrics.json (completion, grasp_rate, reward_per_step, action_efficiency, episodes,
cleared_without_push, per-episode rows, failure counts, versions), OUT/report.md (with a
"Failure modes" table, mjx_clutter/failures.py), OUT/failures.json, OUT/failures.png,
OUT/config.json and with --pictures K, K episode strips. Bad input (a missing or corrupt
checkpoint, a malformed arrangement, an --out that holds results) prints one line on stderr and
exits with code 2, writing nothing.
"""

from __future__ import annotations

import dataclasses
import pathlib
import sys

import mjx_clutter  # before jax starts: sets XLA's CPU scheduler flag
from mjx_clutter import cli, metrics  # pure Python, no jax
from mjx_clutter.config import ChooserConfig, Config
from mjx_clutter.metrics import PAPER, PAPER_TABLE1

POLICIES = ("checkpoint", "random-push", "grasp-only")
SCENARIOS = ("random", "test1", "test2", "packs")
OUT_FILES = ("metrics.json", "report.md", "failures.json", "config.json")


@dataclasses.dataclass(frozen=True)
class Args:
    """Run arguments of eval.py (the checkpoint's env and chooser flags follow them)."""

    checkpoint: str = ""
    """Policy or training folder to evaluate, acting as trained: a run's best policy by
    validation (DIR/best) where it kept one, else its newest step."""
    policy: str = ""
    """What pushes: "checkpoint" (the default with --checkpoint), "random-push" (uniform
    random pushes) or "grasp-only" (never push)."""
    episodes: int = 50
    """Episodes to evaluate."""
    scenario: str = "random"
    """random, test1, test2 or packs: the held-out packs of training's validation, edges and
    corners among them, one a world (with --grasp-trials: single or clutter)."""
    arrangement: str = ""
    """An arrangement JSON file to evaluate on instead of --scenario:
    {"objects": [{"size": "cube"|"long", "x": m, "y": m, "yaw": rad}, ...]}."""
    seed: int = 0
    """Seed of the arrangements and the noise."""
    num_envs: int = 0
    """Parallel worlds; 0: min(episodes, 16) on a CPU, episodes on a GPU."""
    grasp_trials: int = 0
    """Table I: run the grasp check alone for this many grasp attempts (0: off)."""
    pictures: int = 0
    """Episode strips to write (PNG)."""
    timing: bool = False
    """Also time one push decision and one grasp detection."""
    compile_cache: str = "auto"
    """JAX's persistent compilation cache: a folder, 'auto' or 'off'."""
    out: str = ""
    """Output folder (required); one that holds results is refused unless --overwrite."""
    overwrite: bool = False
    """Replace the results an --out folder holds."""


def command_line() -> cli.CommandLine:
    """eval.py's parser: Args, then the env and chooser parts of the config tree."""
    return cli.CommandLine(
        Args,
        Config,
        doc=f"{__doc__}\n--compile-cache: {mjx_clutter.COMPILE_CACHE_HELP}",
        exclude=("td3", "env.scenario"),
        tree_note="Default: the checkpoint's (else the paper's).",
    )


def check(args: Args) -> str | None:
    """Why the run arguments are refused (None when they are not)."""
    if not args.out:
        return "--out DIR is required"
    out = pathlib.Path(args.out)
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a folder"
    if out.is_dir() and not args.overwrite and any((out / f).exists() for f in OUT_FILES):
        return f"--out {out} holds results: pass --overwrite to replace them, or another --out"
    if args.episodes < 1:
        return "--episodes must be >= 1"
    for name in ("num_envs", "grasp_trials", "pictures"):
        if getattr(args, name) < 0:
            return f"--{name.replace('_', '-')} must be >= 0"
    if args.policy and args.policy not in POLICIES:
        return f"--policy must be one of {', '.join(POLICIES)}, got {args.policy!r}"
    if args.policy == "checkpoint" and not args.checkpoint:
        return "--policy checkpoint needs --checkpoint DIR"
    if args.grasp_trials:
        if args.scenario not in ("single", "clutter"):
            return "--grasp-trials needs --scenario single or clutter"
    elif not args.arrangement and args.scenario not in SCENARIOS:
        return f"--scenario must be one of {', '.join(SCENARIOS)}, got {args.scenario!r}"
    if not (args.checkpoint or args.policy or args.grasp_trials):
        return "give --checkpoint DIR or --policy random-push|grasp-only"
    return None


def main(argv=None) -> int:
    cl = command_line()
    args, over, _ = cl.parse(argv)
    why = check(args)
    if why:
        return cli.fail(why)
    policy_name = args.policy or ("checkpoint" if args.checkpoint else None)
    if args.grasp_trials:
        policy_name = "grasp-only"
    chooser_over = {k: v for k, v in over.items() if k.startswith("chooser.")}
    if chooser_over and policy_name != "checkpoint":
        return cli.fail(
            f"{cl.flag_of[next(iter(chooser_over))]} chooses the checkpoint's pushes: not with "
            "--policy or --grasp-trials"
        )

    import jax

    mjx_clutter.use_compile_cache(args.compile_cache)
    from mjx_clutter import evaluate, scene, viz
    from mjx_clutter.env import ClutterEnv

    # Everything that can fail on bad input is checked before anything is written.
    base = Config()
    pol = None
    if args.checkpoint:
        from mjx_clutter import checkpoint as ckpt

        try:
            pol = ckpt.restore_policy(args.checkpoint, push_zone=over.get("env.push_zone"))
            base = dataclasses.replace(
                base, env=ckpt.restore_env_config(args.checkpoint), chooser=pol.chooser
            )
        except (FileNotFoundError, ValueError, TypeError, KeyError) as e:
            return cli.fail(f"--checkpoint {args.checkpoint}: {e}")
    if policy_name != "checkpoint":
        base = dataclasses.replace(base, chooser=ChooserConfig())
    objects = world_objects = None
    try:
        cfg = cl.build(base, over)
        env_cfg = cfg.env
        scenario = args.scenario
        if args.arrangement:
            objects = scene.load_arrangement(args.arrangement, env_cfg.scene)
            scenario = "random"  # the fixed layout travels in the state
        elif args.scenario == "packs":
            world_objects = evaluate.heldout_packs(args.episodes, env_cfg)
            scenario = "random"
        elif args.grasp_trials:
            k = 1 if args.scenario == "single" else env_cfg.scene.max_in_play
            env_cfg = dataclasses.replace(env_cfg, min_blocks=k, max_blocks=k)
            scenario = "random"
        # The engine is this machine's choice, not the checkpoint's (unless --physics says).
        physics = over.get("env.physics", "auto")
        env_cfg = dataclasses.replace(env_cfg, scenario=scenario, physics=physics)
        env = ClutterEnv(evaluate.protocol_config(env_cfg))
        env_cfg = env.cfg
    except ValueError as e:
        return cli.fail(str(e))
    if pol is not None and tuple(pol.obs_shape) != tuple(env.observation_size):
        return cli.fail(
            f"--checkpoint {args.checkpoint}: observations {tuple(pol.obs_shape)} do not match "
            f"the environment's {env.observation_size}"
        )
    chooser = cfg.chooser
    policy = None
    if policy_name == "checkpoint":
        try:
            policy = ckpt.push_policy(pol, chooser)
        except ValueError as e:
            return cli.fail(f"{e} ({args.checkpoint})")

    on_cpu = jax.devices()[0].platform == "cpu"
    episodes = args.grasp_trials or args.episodes  # a grasp trial is at least one attempt
    grasp_trials = args.grasp_trials or None
    num_envs = args.num_envs or (min(episodes, 16) if on_cpu else episodes)
    if world_objects is not None:
        num_envs = episodes  # a held-out pack a world
    from tqdm import tqdm

    print(
        "compiling the evaluation programs: the first run of these settings takes about "
        "1-2 minutes on a CPU; later runs load them from the compile cache",
        file=sys.stderr,
        flush=True,
    )
    bar = None

    def progress(done, total):
        nonlocal bar
        if bar is None:  # created after the first compiled step, so its rate excludes compiles
            bar = tqdm(total=total, desc="episodes", unit="ep", dynamic_ncols=True)
        bar.n = min(done, total)
        bar.refresh()

    res = evaluate.run_episodes(
        env,
        policy,
        episodes=episodes,
        num_envs=num_envs,
        seed=args.seed,
        grasp_only=policy_name == "grasp-only",
        objects=objects,
        world_objects=world_objects,
        record=args.pictures,
        grasp_attempts=grasp_trials,
        progress=progress,
        track=grasp_trials is None,
    )
    if bar is not None:
        bar.close()

    label = {
        "checkpoint": f"TD3 push ({chooser.describe()}) + rule grasp",
        "random-push": "random push + rule grasp",
        "grasp-only": "grasp only",
    }[policy_name]
    where = args.arrangement or args.scenario
    out_metrics = dict(res.metrics)
    mode = env_cfg.grasp.mode
    if grasp_trials is not None:
        attempts = sum(r["grasp_attempts"] for r in res.rows)
        out_metrics["grasp_attempts"] = attempts
        title = f"Table I: grasp check alone, {args.scenario}, {mode} mode"
        paper_rate = PAPER_TABLE1.get((args.scenario, mode))
        report = (
            f"# {title}\n\n| grasp attempts | grasp rate | paper |\n| --- | --- | --- |\n"
            f"| {attempts} | {out_metrics['grasp_rate']:.3f} | "
            f"{paper_rate if paper_rate is not None else 'n/a'} |\n"
        )
    else:
        report = evaluate.format_report(
            f"{label} on {where} ({out_metrics['episodes']} episodes, seed {args.seed})",
            [(label, out_metrics)],
            {where: PAPER[where]} if where in PAPER and policy_name == "checkpoint" else None,
        )
        report += f"\nPush chooser: {chooser.describe() if pol else policy_name}.\n"
        if pol is not None:
            best = ckpt.best_dir(args.checkpoint) is not None
            report += f"Policy: {args.checkpoint}, step {pol.step}"
            report += " (the run's best by validation).\n" if best else ".\n"
    ran_on = metrics.versions()
    report += f"Physics: {env_cfg.physics}, on {metrics.versions_line(ran_on)}.\n"
    fails = None
    if grasp_trials is None:
        from mjx_clutter import failures

        fails = failures.episode_failures(res.rows, res.tracks, num_envs, None, env_cfg, env.layout)
        out_metrics["failures"] = failures.summary(fails)
        report += "\n" + failures.report(fails)
    out_metrics.update(
        policy=policy_name,
        chooser=dataclasses.asdict(chooser) if pol else None,
        scenario=where,
        seed=args.seed,
        seconds=res.seconds,
        versions=ran_on,
        rows=res.rows,
    )
    if args.timing:
        out_metrics["timing"] = evaluate.timing(pol.act if pol else None, env)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    metrics.write_json(out / "metrics.json", out_metrics)
    metrics.write_text(out / "report.md", report)
    if fails is not None:
        metrics.write_json(out / "failures.json", fails, indent=1)
        viz.save_png(failures.picture(fails, env_cfg), out / "failures.png")
    metrics.write_json(
        out / "config.json",
        {
            "args": dataclasses.asdict(args),
            "flags": over,
            "env": dataclasses.asdict(env_cfg),
            "chooser": dataclasses.asdict(chooser),
            "versions": ran_on,
        },
    )
    for w in range(min(args.pictures, num_envs)):
        frames = viz.frames_from_trajectory(res.trajectories, w)
        if frames:
            viz.save_png(viz.episode_strip(frames, env_cfg), out / f"episode_{w}.png")
    print(report)
    print(f"wrote {out / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
