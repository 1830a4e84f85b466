"""Evaluate a trained push policy, or a baseline, on the paper's protocol.

    python eval.py --checkpoint runs/cpu --episodes 50 --out results/random
    python eval.py --checkpoint runs/cpu --scenario test1 --episodes 20 --out results/test1
    python eval.py --policy random-push --episodes 50 --out results/random_push
    python eval.py --grasp-trials 50 --scenario clutter --grasp-mode optimized --out results/t1

Writes OUT/metrics.json (completion, grasp_rate, reward_per_step, action_efficiency, episodes,
cleared_without_push: the grasp-only completion of the same episodes, per-episode rows, failure
counts), OUT/report.md (with a "Failure modes" table: why each uncleared episode failed, see
mjx_clutter/failures.py), OUT/failures.json (each episode's outcome, lost blocks and the pushes
that lost them, blocks left), OUT/failures.png (those on a top view), OUT/config.json, and with
--pictures K, K episode strips.
Bad input (missing or corrupt checkpoint, a malformed arrangement) prints one line on stderr and
exits with code 2, writing nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys

import mjx_clutter  # before jax starts: sets XLA's CPU scheduler flag
from mjx_clutter.config import SYMMETRY_GROUPS  # pure Python, no jax

PAPER = {
    "random": {"completion": 0.94, "reward_per_step": 0.57, "episodes": 50},
    "test1": {"completion": 0.85, "grasp_rate": 0.742, "reward_per_step": 0.58, "episodes": 20},
    "test2": {"completion": 0.90, "grasp_rate": 0.728, "reward_per_step": 0.62, "episodes": 20},
}
# The paper's Table I gives the single-object rate (96%) in its "original" column only.
PAPER_TABLE1 = {
    ("single", "original"): 0.96,
    ("clutter", "original"): 0.54,
    ("clutter", "optimized"): 0.84,
}


def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n")[1].strip(),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--checkpoint", help="training workdir (its latest checkpoint's policy)")
    p.add_argument(
        "--policy",
        choices=["checkpoint", "random-push", "grasp-only"],
        default=None,
        help="what pushes: the checkpoint's policy (default when "
        "--checkpoint is given), uniform random pushes, or never push",
    )
    p.add_argument(
        "--select",
        type=int,
        default=0,
        metavar="N",
        help="push with the best, by the checkpoint's critics (min(Q1, Q2)), of the actor's "
        "action and N uniform random ones, then the evaluation noise; needs a checkpoint that "
        "holds the critics (a training workdir, or a policy saved with them). 0: the actor "
        "alone, the paper's policy (default 0)",
    )
    p.add_argument(
        "--symmetries",
        choices=[g for g in SYMMETRY_GROUPS if g != "none"],
        default=None,
        help="push with the best, by the checkpoint's critics, of the actor's pushes on the "
        "image turned by each of the table's symmetries (mirror: x -> -x; d4: the 8 of a "
        "square), each turned back; needs critics as --select does; with --select N, these "
        "and the N random ones are scored together on the image itself (default: the actor "
        "alone)",
    )
    p.add_argument(
        "--ensemble",
        nargs="+",
        metavar="DIR",
        default=None,
        help="more trained checkpoints (each holding its critics) that join --checkpoint's: "
        "every actor proposes its push (with --symmetries, on each turned image), --select's "
        "random ones join them, and each candidate scores the minimum over all the critics "
        "(the environment is --checkpoint's)",
    )
    p.add_argument("--episodes", type=int, default=50, help="episodes to evaluate (default 50)")
    g = p.add_mutually_exclusive_group()
    g.add_argument(
        "--scenario",
        default="random",
        help="random | test1 | test2 (with --grasp-trials: single | clutter)",
    )
    g.add_argument(
        "--arrangement",
        help="arrangement JSON file, "
        '{"objects": [{"size": "cube"|"long", "x": m, "y": m, "yaw": rad}, ...]}',
    )
    p.add_argument("--seed", type=int, default=0, help="seed of arrangements and noise")
    p.add_argument(
        "--drop-region-min",
        type=float,
        default=None,
        help="smallest side (m) of random drop squares, each drawn up to 0.24 m (default: 0.24, "
        "the evaluation protocol, whatever the checkpoint was trained on)",
    )
    p.add_argument(
        "--decision-steps",
        type=int,
        default=None,
        help="physics steps of one decision (5 ms each; default: the checkpoint's, else "
        "EnvConfig's 160)",
    )
    p.add_argument(
        "--settle-decisions",
        type=int,
        default=None,
        help="decisions' worth of physics a fresh drop settles for before its first image "
        "(default: the checkpoint's, else EnvConfig's 1; 2 with --decision-steps 80 settles as "
        "long as 1 with 160)",
    )
    p.add_argument(
        "--push-edge-guard",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="cut a push's stroke where the objects it can move (on its path or touching one) "
        "could leave the table (default: the checkpoint's, else off, the paper's full stroke)",
    )
    p.add_argument(
        "--push-zone-guard",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="cut a push's stroke, by --push-edge-guard's rule, where a block it moves would "
        "leave the push zone (its far side 2 cm past the zone's edge), so that blocks are not "
        "stranded beyond the pushes' reach (default: the checkpoint's, else off)",
    )
    p.add_argument(
        "--push-edge-margin",
        type=float,
        default=None,
        help="with the edge guard, how far (m) inside the table's edge it stops a moved block's "
        "far side: room for what slides on after the finger stops (default: the checkpoint's, "
        "else 0, at the edge)",
    )
    p.add_argument(
        "--push-zone",
        type=float,
        default=None,
        help="side of the square that push starts cover, as a fraction of the table's side, in "
        "(0, 1] (default: the checkpoint's, else 0.6, the paper's); a checkpoint's patch "
        "critics read the map around the starts in the new square, the actor's (a1, a2) scale "
        "with it",
    )
    p.add_argument(
        "--num-envs",
        type=int,
        default=None,
        help="parallel worlds (default: min(episodes, 16) on CPU, episodes on GPU)",
    )
    p.add_argument(
        "--grasp-trials",
        type=int,
        default=None,
        help="Table I: run the grasp check alone for this many grasp attempts",
    )
    p.add_argument(
        "--grasp-mode",
        choices=["original", "optimized"],
        default="optimized",
        help="grasp detector mode (Table I compares both; default optimized)",
    )
    p.add_argument("--pictures", type=int, default=0, help="episode strips to write (PNG)")
    p.add_argument(
        "--timing",
        action="store_true",
        help="also time one push decision and one grasp detection (single, batch)",
    )
    p.add_argument(
        "--compile-cache", default="auto", help=f"{mjx_clutter.COMPILE_CACHE_HELP} (default auto)"
    )
    p.add_argument("--out", required=True, help="output directory")
    return p.parse_args(argv)


def fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    args = parse(argv)
    if args.episodes < 1:
        return fail("--episodes must be >= 1")
    if args.num_envs is not None and args.num_envs < 1:
        return fail("--num-envs must be >= 1")
    if args.grasp_trials is not None and args.grasp_trials < 1:
        return fail("--grasp-trials must be >= 1")
    if args.pictures < 0:
        return fail("--pictures must be >= 0")
    if args.select < 0:
        return fail("--select must be >= 0")
    if args.push_zone is not None and not 0 < args.push_zone <= 1:
        return fail("--push-zone must be in (0, 1]")
    if args.select and not args.checkpoint:
        return fail("--select needs --checkpoint DIR")
    if args.ensemble and not args.checkpoint:
        return fail("--ensemble needs --checkpoint DIR")
    if args.symmetries and not args.checkpoint:
        return fail("--symmetries needs --checkpoint DIR")
    policy_name = args.policy or ("checkpoint" if args.checkpoint else None)
    if args.grasp_trials is not None:
        policy_name = "grasp-only"
        if args.scenario not in ("single", "clutter"):
            return fail("--grasp-trials needs --scenario single or clutter")
    elif policy_name is None:
        return fail("give --checkpoint DIR or --policy random-push|grasp-only")
    if policy_name == "checkpoint" and not args.checkpoint:
        return fail("--policy checkpoint needs --checkpoint DIR")
    if (args.select or args.symmetries or args.ensemble) and policy_name != "checkpoint":
        return fail(
            "--select / --symmetries score the checkpoint's pushes: not with --policy or "
            "--grasp-trials"
        )

    import jax

    mjx_clutter.use_compile_cache(args.compile_cache)
    from mjx_clutter import evaluate, scene, viz
    from mjx_clutter.config import EnvConfig, GraspConfig
    from mjx_clutter.env import ClutterEnv

    # Everything that can fail on bad input is checked before anything is written.
    env_cfg = EnvConfig()
    pol = ensemble = None
    if args.checkpoint:
        from mjx_clutter import checkpoint as ckpt

        try:
            pol = ckpt.restore_policy(args.checkpoint, push_zone=args.push_zone)
            env_cfg = ckpt.restore_env_config(args.checkpoint)
        except (FileNotFoundError, ValueError, TypeError, KeyError) as e:
            return fail(f"checkpoint {args.checkpoint}: {e}")
        if args.ensemble:
            try:
                members = [pol] + [
                    ckpt.restore_policy(d, push_zone=args.push_zone) for d in args.ensemble
                ]
                ensemble = ckpt.ensemble_select(members, args.symmetries or "none")
            except (FileNotFoundError, ValueError, TypeError, KeyError) as e:
                return fail(f"--ensemble: {e}")
    objects = None
    scenario = args.scenario
    try:
        if args.arrangement:
            objects = scene.load_arrangement(args.arrangement, env_cfg.scene)
            scenario = "random"  # the fixed layout travels in the state
        elif args.grasp_trials is not None:
            k = 1 if args.scenario == "single" else env_cfg.scene.n_blocks
            env_cfg = dataclasses.replace(
                env_cfg,
                min_blocks=k,
                max_blocks=k,
                grasp=dataclasses.replace(env_cfg.grasp, mode=args.grasp_mode),
            )
            scenario = "random"
        elif args.scenario not in ("random", "test1", "test2"):
            return fail(f"--scenario must be random, test1 or test2, got {args.scenario!r}")
        else:
            env_cfg = dataclasses.replace(
                env_cfg, grasp=dataclasses.replace(env_cfg.grasp, mode=args.grasp_mode)
            )
        overrides = {
            k: v
            for k, v in (
                ("decision_steps", args.decision_steps),
                ("settle_decisions", args.settle_decisions),
                ("push_edge_guard", args.push_edge_guard),
                ("push_zone_guard", args.push_zone_guard),
                ("push_edge_margin", args.push_edge_margin),
                ("push_zone", args.push_zone),
            )
            if v is not None
        }
        env_cfg = evaluate.protocol_config(
            dataclasses.replace(env_cfg, scenario=scenario, **overrides), args.drop_region_min
        )
        env = ClutterEnv(env_cfg)
    except ValueError as e:
        return fail(str(e))
    if pol is not None and tuple(pol.obs_shape) != tuple(env.observation_size):
        return fail(
            f"checkpoint observations {tuple(pol.obs_shape)} do not match the "
            f"environment's {env.observation_size}"
        )
    assert isinstance(env_cfg.grasp, GraspConfig)

    on_cpu = jax.devices()[0].platform == "cpu"
    episodes = args.episodes
    grasp_trials = args.grasp_trials
    if grasp_trials is not None:
        episodes = grasp_trials  # at least one attempt per episode, so this bounds them
    num_envs = args.num_envs or (min(episodes, 16) if on_cpu else episodes)
    if policy_name in ("random-push", "grasp-only"):
        policy = None
    else:
        try:
            policy = ckpt.push_policy(pol, args.select, args.symmetries, ensemble)
        except ValueError as e:
            return fail(f"{e} ({args.checkpoint})")
        hint = ckpt.chooser_hint(pol, args.select, args.symmetries, ensemble)
        if hint:
            print(hint, file=sys.stderr)

    from tqdm import tqdm

    bar = tqdm(total=episodes, desc="episodes", unit="ep", dynamic_ncols=True)

    def progress(done, total):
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
        record=args.pictures,
        grasp_attempts=grasp_trials,
        progress=progress,
        track=grasp_trials is None,
    )
    bar.close()

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    label = {
        "checkpoint": "TD3 push + rule grasp",
        "random-push": "random push + rule grasp",
        "grasp-only": "grasp only",
    }[policy_name]
    if args.select:
        label = f"TD3 push (critic-scored, {args.select} candidates) + rule grasp"
        if args.symmetries:
            label = (
                f"TD3 push (critic-scored: {args.select} candidates and the actor's "
                f"{args.symmetries}-turned pushes) + rule grasp"
            )
    elif args.symmetries:
        label = f"TD3 push (critic-picked orientation, {args.symmetries}) + rule grasp"
    if args.ensemble:
        turned = f" on each {args.symmetries}-turned image" if args.symmetries else ""
        label = (
            f"TD3 push (ensemble of {1 + len(args.ensemble)} runs: every actor's pushes{turned} "
            f"and {args.select} random ones, scored by every critic) + rule grasp"
        )
    where = args.arrangement or args.scenario
    metrics = dict(res.metrics)
    if grasp_trials is not None:
        attempts = sum(r["grasp_attempts"] for r in res.rows)
        metrics["grasp_attempts"] = attempts
        title = f"Table I: grasp check alone, {args.scenario}, {args.grasp_mode} mode"
        paper_rate = PAPER_TABLE1.get((args.scenario, args.grasp_mode))
        report = (
            f"# {title}\n\n| grasp attempts | grasp rate | paper |\n| --- | --- | --- |\n"
            f"| {attempts} | {metrics['grasp_rate']:.3f} | "
            f"{paper_rate if paper_rate is not None else 'n/a'} |\n"
        )
    else:
        report = evaluate.format_report(
            f"{label} on {where} ({metrics['episodes']} episodes, seed {args.seed})",
            [(label, metrics)],
            {where: PAPER[where]} if where in PAPER and policy_name == "checkpoint" else None,
        )
    fails = None
    if grasp_trials is None:
        from mjx_clutter import failures

        fails = failures.episode_failures(res.rows, res.tracks, num_envs, None, env_cfg, env.layout)
        metrics["failures"] = failures.summary(fails)
        report += "\n" + failures.report(fails)
    metrics.update(
        policy=policy_name,
        select=args.select,
        symmetries=args.symmetries,
        ensemble=args.ensemble,
        scenario=where,
        seed=args.seed,
        seconds=res.seconds,
        rows=res.rows,
    )
    if args.timing:
        metrics["timing"] = evaluate.timing(pol.act if pol else None, env)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    (out / "report.md").write_text(report)
    if fails is not None:
        (out / "failures.json").write_text(json.dumps(fails, indent=1))
        viz.save_png(failures.picture(fails, env_cfg), out / "failures.png")
    (out / "config.json").write_text(
        json.dumps({"args": vars(args), "env": dataclasses.asdict(env_cfg)}, indent=2, default=str)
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
