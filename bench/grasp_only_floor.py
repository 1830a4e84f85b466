"""The grasp-only completion of the random-clutter episodes that older `bench/reproduce.py`
evaluations ran: the bar each of those runs has to pass.

    python bench/grasp_only_floor.py --runs 9 --out docs/results/grasp_only_floor_2026-12-17

Until 2026-12-17 `bench/reproduce.py` evaluated a program's runs in one batch of worlds, and
each world ran the episode of its index in the whole batch: the first run's 50 random-clutter
worlds ran episodes 40-89 of the seed, the second run's 130-179, and so on (90 worlds a run:
20 of Test 1, 20 of Test 2, 50 random). This runs the grasp-only baseline on exactly those
episodes (`evaluate.run_episodes(world_episodes=...)`), so that each old row can be set beside
the completion that grasps alone reach on its own arrangements. Until its first push an
episode goes as it does under grasp-only, so a push policy on the same device clears at least
those. Runs on a CPU (about 17 minutes for 9 runs on 2 busy cores).

Writes OUT/floor.json (per run: episodes, completion) and OUT/config.json.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)

WORLDS_PER_RUN = 90
"""Worlds of one run in an old evaluation batch (20 Test 1, 20 Test 2, 50 random)."""
FIRST_RANDOM = 40
"""Index of a run's first random-clutter world in that batch."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    p.add_argument("--runs", type=int, default=9, help="runs of the old program (default 9)")
    p.add_argument("--episodes", type=int, default=50, help="random episodes a run (default 50)")
    p.add_argument("--seed", type=int, default=1000, help="evaluation seed (default 1000)")
    p.add_argument("--out", default="results/grasp_only_floor", help="output directory")
    args = p.parse_args(argv)
    if args.runs < 1 or args.episodes < 1:
        p.exit(2, "error: --runs and --episodes must be >= 1\n")
    if (pathlib.Path(args.out) / "floor.json").exists():
        p.exit(2, f"error: {args.out} already holds floor.json: choose another --out\n")
    return args


def old_episodes(run: int, episodes: int) -> list[int]:
    """The random-clutter episode indices that run `run` of an old program was evaluated on."""
    start = run * WORLDS_PER_RUN + FIRST_RANDOM
    return list(range(start, start + episodes))


def main(argv=None) -> int:
    args = parse_args(argv)
    from mjx_clutter import evaluate
    from mjx_clutter.config import EnvConfig
    from mjx_clutter.env import ClutterEnv

    env = ClutterEnv(evaluate.protocol_config(EnvConfig()))
    eps = [e for r in range(args.runs) for e in old_episodes(r, args.episodes)]
    t0 = time.perf_counter()
    res = evaluate.run_episodes(
        env, None, episodes=len(eps), num_envs=len(eps), seed=args.seed, grasp_only=True,
        world_objects=[None] * len(eps), world_episodes=eps,
    )  # fmt: skip
    runs = {}
    for r in range(args.runs):
        rows = [row for row in res.rows if row["world"] // args.episodes == r]
        e = old_episodes(r, args.episodes)
        runs[str(r)] = {
            "episodes": f"{e[0]}-{e[-1]}",
            "completion": sum(row["cleared"] for row in rows) / len(rows),
        }
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "floor.json").write_text(
        json.dumps({"seed": args.seed, "seconds": time.perf_counter() - t0, "runs": runs}, indent=2)
    )
    (out / "config.json").write_text(json.dumps(vars(args), indent=2))
    for r, v in runs.items():
        print(f"run {r}: episodes {v['episodes']}: grasp-only completion {v['completion']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
