"""Which first pushes free a grasp on the hand-placed layouts: a map of the push zone.

    python bench/push_window.py --out docs/results/push_window_2026-12-17

For each fixed layout (Test 1, Test 2) this runs one push from the settled layout for every
start point of a grid over the push zone and every one of `--directions` directions, and
records its reward (1: a grasp is free afterwards, 0.5: the image changed, 0: neither) and the
blocks it knocked off the table. It also replays hand-placed pushes that free a grasp (the
ones `tests/test_env.py` clears Test 1 with) under the evaluation protocol's action noise, to
show how often the best known push still works when the noise moves it.

What it answers: how large is the part of the action space that frees a grasp on the first
push, and whether the hand-made push still does under the evaluation noise. Nothing is learned
here; it runs on a CPU (about 35 minutes on 2 cores at the defaults, 9,216 grid pushes).

`--failures RESULTS/failures.json` (eval.py's) maps the end states of an evaluation's episodes
that stopped at the push limit instead: each is laid out from the blocks it left (pose as they
ended), on the env config of that evaluation (its config.json beside the file). What it
answers there: whether any push from the zone frees a grasp on a state the policy could not
clear, i.e. whether a better choice among pushes would have done.

Writes OUT/window.json (the summary, and every grid push's reward and blocks lost),
OUT/window_<layout>.png (the layout with each grid start coloured by the best reward over the
directions, and a second panel for the direction with most reward-1 starts) and
OUT/config.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)
from mjx_clutter import scene  # noqa: E402

HAND_PUSHES = {"test1": scene.TEST1_HAND_PUSHES[:3]}
"""Hand-placed pushes replayed under noise, per layout: for Test 1 the three slab pushes of
`scene.TEST1_HAND_PUSHES`, each of which frees a grasp from the settled layout."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    p.add_argument(
        "--layouts",
        default=None,
        help="fixed layouts, comma-separated (default test1,test2; none with --failures)",
    )
    p.add_argument(
        "--failures",
        default=None,
        help="an eval.py failures.json: map the end states of its push-limit episodes, on the "
        "env config of its config.json",
    )
    p.add_argument(
        "--max-layouts",
        type=int,
        default=8,
        help="most push-limit end states taken from --failures, first ones first (default 8)",
    )
    p.add_argument(
        "--grid",
        type=int,
        default=24,
        help="start points per side of the zone (default 24: 1 cm apart)",
    )
    p.add_argument(
        "--directions",
        type=int,
        default=8,
        help="push directions, evenly spaced from +x (default 8)",
    )
    p.add_argument(
        "--noisy", type=int, default=128, help="noisy replays of each hand-made push (default 128)"
    )
    p.add_argument("--noise", type=float, default=None, help="action noise std (default: eval's)")
    p.add_argument("--batch", type=int, default=64, help="worlds stepped at once (default 64)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise draws (default 0)")
    p.add_argument("--out", default="results/push_window", help="output directory")
    args = p.parse_args(argv)
    if min(args.grid, args.directions, args.batch, args.max_layouts) < 1 or args.noisy < 0:
        p.exit(
            2, "error: --grid, --directions, --batch and --max-layouts must be >= 1, --noisy >= 0\n"
        )
    if args.layouts is None:
        args.layouts = "" if args.failures else "test1,test2"
    if (pathlib.Path(args.out) / "window.json").exists():
        p.exit(2, f"error: {args.out} already holds window.json: choose another --out\n")
    return args


def failure_layouts(path: str, most: int) -> tuple[dict, dict]:
    """The end states of the push-limit episodes in eval.py's `failures.json` at `path`, and the
    env config of that evaluation (`config.json` beside it, key "env").

    Returns ({"ep<N>": arrangement (list of {"size", "x", "y", "yaw"}, m and rad), ...} for the
    first `most` such episodes, env config dict). ValueError (one line) if either file is
    missing or malformed, or no episode stopped at the push limit.
    """
    f = pathlib.Path(path)
    try:
        rows = json.loads(f.read_text())
        env = json.loads((f.parent / "config.json").read_text())["env"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"--failures {path}: not an eval.py failures.json with config.json "
                         f"beside it ({type(e).__name__}: {e})") from None  # fmt: skip
    if not isinstance(rows, list):
        raise ValueError(f"--failures {path}: not a list of episodes")
    ends, keys = {}, ("size", "x", "y", "yaw")
    for r in rows:
        if isinstance(r, dict) and r.get("outcome") == "push limit" and r.get("left"):
            ends[f"ep{r['episode']}"] = [{k: o[k] for k in keys} for o in r["left"]]
    if not ends:
        raise ValueError(f"--failures {path}: no episode stopped at the push limit")
    return dict(list(ends.items())[:most]), env


class GraspFree(Exception):
    """The settled layout already shows a grasp: its first decision is that grasp, not a push."""


def first_pushes(env, layout: list[dict], actions, batch: int, progress=None):
    """Reward and blocks lost of one push per action (f32[N, 4]) from the settled `layout`:
    (reward f32[N], lost i32[N], is_push bool[N]). One compiled step serves every call.
    Raises GraspFree, before any push is stepped, if the settled layout needs none."""
    import jax
    import numpy as np

    from mjx_clutter import evaluate

    step = evaluate._step_fn(env)
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    s0, need = evaluate.settled_worlds(env, keys, [layout] * batch)
    if not need.any():
        raise GraspFree
    out = {"reward": [], "lost": [], "is_push": []}
    n = len(actions)
    for i in range(0, n, batch):
        a = np.zeros((batch, 4), np.float32)
        chunk = np.asarray(actions[i : i + batch], np.float32)
        a[: len(chunk)] = chunk
        s = step(s0, a)
        for key, v in (
            ("reward", s.reward),
            ("lost", s.info["lost"]),
            ("is_push", s.info["is_push"]),
        ):
            out[key].append(np.asarray(v)[: len(chunk)])
        if progress:
            progress(min(i + batch, n), n)
    return tuple(np.concatenate(out[k]) for k in ("reward", "lost", "is_push"))


def window_picture(layout, grid_xy, best, per_dir, thetas, cfg):
    """Two panels (BGR uint8): each grid start coloured by its best reward over the directions
    (red 0, orange 0.5, green 1, black ring: some direction lost a block), and the same for the
    direction with most reward-1 starts, with an arrow showing it."""
    import cv2
    import numpy as np

    from mjx_clutter import viz

    px = 360
    size = cfg.scene.table_size
    to_px = lambda x, y: (int(round((x / size + 0.5) * px)), int(round((0.5 - y / size) * px)))  # noqa: E731
    colours = {0.0: (60, 60, 220), 0.5: (40, 160, 240), 1.0: (80, 200, 80)}
    d = int(np.argmax((per_dir["reward"] == 1.0).sum(0)))
    panels = []
    for title, rew, lost, arrow in (
        ("best of all directions", best["reward"], best["lost"], None),
        (
            f"direction {math.degrees(thetas[d]):.0f} deg",
            per_dir["reward"][:, d],
            per_dir["lost"][:, d],
            thetas[d],
        ),
    ):
        img = viz.arrangement_picture(layout, cfg, px)
        for (x, y), r, lo in zip(grid_xy, rew, lost, strict=True):
            c = to_px(x, y)
            key = min(colours, key=lambda k: abs(k - r))
            cv2.circle(img, c, 4, colours[key], -1, cv2.LINE_AA)
            if lo > 0:
                cv2.circle(img, c, 5, (0, 0, 0), 1, cv2.LINE_AA)
        if arrow is not None:
            a, b = to_px(0, 0), to_px(0.05 * math.cos(arrow), 0.05 * math.sin(arrow))
            cv2.arrowedLine(img, a, b, (255, 255, 255), 2, cv2.LINE_AA, tipLength=0.3)
        panels.append(viz._caption(img, title))
    return np.concatenate(panels, 1)


def main(argv=None) -> int:
    args = parse_args(argv)
    import numpy as np
    from tqdm import tqdm

    from mjx_clutter import evaluate, viz
    from mjx_clutter import primitives as prim
    from mjx_clutter.config import EnvConfig, TD3Config, from_dict
    from mjx_clutter.env import ClutterEnv

    env_cfg = evaluate.protocol_config(EnvConfig())
    layouts, skipped = {}, {}
    try:
        if args.failures:
            ends, env_dict = failure_layouts(args.failures, args.max_layouts)
            env_cfg = from_dict(EnvConfig, env_dict)
            for name, objects in ends.items():
                try:
                    layouts[name] = scene.validate_arrangement(objects, env_cfg.scene)
                except ValueError as e:  # e.g. a block overhanging the table's edge
                    skipped[name] = str(e)
            if not layouts:
                raise ValueError(f"--failures {args.failures}: no end state is a valid layout "
                                 f"({next(iter(skipped.values()))})")  # fmt: skip
        for name in (s for s in args.layouts.split(",") if s):
            layouts[name] = scene.fixed_arrangement(name, env_cfg.scene)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    env = ClutterEnv(env_cfg)
    cfg = env.cfg
    noise = TD3Config().eval_noise if args.noise is None else args.noise
    half = cfg.push_zone_half
    ticks = (np.arange(args.grid) + 0.5) / args.grid * 2 * half - half
    grid_xy = [(float(x), float(y)) for y in ticks[::-1] for x in ticks]
    thetas = [2 * math.pi * k / args.directions for k in range(args.directions)]
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary, t0 = {name: {"skipped": why} for name, why in skipped.items()}, time.perf_counter()

    def bar(desc):
        b = tqdm(total=1, desc=desc, unit="push", dynamic_ncols=True)

        def progress(done, total):
            b.total, b.n = total, done
            b.refresh()
            if done == total:
                b.close()

        return progress

    rng = np.random.default_rng(args.seed)
    for name, layout in layouts.items():
        acts = [prim.push_to_action(x, y, th, cfg) for x, y in grid_xy for th in thetas]
        try:
            r, lost, is_push = first_pushes(env, layout, acts, args.batch, bar(f"{name} grid"))
        except GraspFree:
            if not args.failures:
                raise RuntimeError(f"{name}: a grasp is free on the settled layout") from None
            # An end state whose last push freed a grasp: the episode ran out of pushes.
            summary[name] = {"grasp_free": True}
            print(name, json.dumps(summary[name]))
            continue
        if not is_push.all():
            raise RuntimeError(f"{name}: a first decision was not a push (a grasp was free)")
        shape = (len(grid_xy), len(thetas))
        per_dir = {"reward": r.reshape(shape), "lost": lost.reshape(shape)}
        best = {"reward": per_dir["reward"].max(1), "lost": per_dir["lost"].max(1)}
        s = {
            "grid_pushes": int(r.size),
            "fraction_reward_1": float((r == 1.0).mean()),
            "fraction_reward_half": float((r == 0.5).mean()),
            "fraction_lost": float((lost > 0).mean()),
            "starts_with_a_reward_1_direction": float((best["reward"] == 1.0).mean()),
            "reward_1_starts_per_direction": {
                f"{math.degrees(th):.0f}": int((per_dir["reward"][:, k] == 1.0).sum())
                for k, th in enumerate(thetas)
            },
        }
        # Start k of the grid is (x[k], y[k]); reward[k][d] and lost[k][d] are its push along
        # direction d (theta_deg[d]).
        s["grid"] = {
            "x": [round(x, 6) for x, _ in grid_xy],
            "y": [round(y, 6) for _, y in grid_xy],
            "theta_deg": [round(math.degrees(th), 3) for th in thetas],
            "reward": per_dir["reward"].tolist(),
            "lost": per_dir["lost"].astype(int).tolist(),
        }
        viz.save_png(
            window_picture(layout, grid_xy, best, per_dir, thetas, cfg), out / f"window_{name}.png"
        )
        hand = HAND_PUSHES.get(name, ())
        if hand and args.noisy:
            clean = np.array([prim.push_to_action(*p, cfg) for p in hand], np.float32)
            eps = rng.normal(0.0, noise, (len(hand), args.noisy, 4)).astype(np.float32)
            eps[..., 2] = 0.0  # no evaluation noise on a3, the protocol's
            noisy = np.clip(clean[:, None] + eps, -1.0, 1.0).reshape(-1, 4)
            rc, lc, _ = first_pushes(env, layout, np.concatenate([clean, noisy]), args.batch,
                                     bar(f"{name} hand pushes"))  # fmt: skip
            rn, ln = rc[len(hand) :].reshape(len(hand), -1), lc[len(hand) :].reshape(len(hand), -1)
            s["hand_pushes"] = [
                {"x": p[0], "y": p[1], "theta_deg": round(math.degrees(p[2]), 3),
                 "reward_without_noise": float(rc[k]), "noisy_draws": args.noisy,
                 "noisy_fraction_reward_1": float((rn[k] == 1.0).mean()),
                 "noisy_fraction_lost": float((ln[k] > 0).mean())}
                for k, p in enumerate(hand)
            ]  # fmt: skip
        summary[name] = s
        brief = {k: v for k, v in s.items() if k != "grid"}
        print(name, json.dumps(brief))
    (out / "window.json").write_text(json.dumps(summary, separators=(",", ":")) + "\n")
    config = {"args": vars(args), "noise_std": noise, "env": dataclasses.asdict(cfg),
              "seconds": round(time.perf_counter() - t0, 1)}  # fmt: skip
    (out / "config.json").write_text(json.dumps(config, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
