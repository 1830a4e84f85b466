"""Physics levers: one push decision's MJX rollout under variants of the solver and contact
settings, on the same 8-block scenes, timed and checked against the default settings.

    python bench/levers.py                          # GPU machine: 4096 worlds, docs/levers.json
    python bench/levers.py --worlds 4 --reps 1 --json runs/levers.json    # any machine

For each variant (`SceneConfig` fields, and `EnvConfig`'s step counts, over the defaults)
bench/run.py's scenes (`Bench.scenes`) are dropped from the same keys and settled under that
variant's own physics, then one push decision (0.8 s: 160 steps at the default 5 ms, uniform
random actions from the same key) is timed: median of --reps calls after a warm-up, compile
apart. What the variant changes in the outcome is measured on the same worlds: the deepest
contact penetration over the decision (m), and how far each block ends from where the default
settings leave it (mm; float32 physics of stacked blocks is chaotic, so the default settings run
again with the settled blocks moved by 1e-6 m give the noise floor of that figure, `noise`).

Writes --json: {"meta": ..., "variants": {name: {"overrides", "steps_per_s", "decisions_per_s",
"median_s", "compile_s", "deepest_m", "block_diff_mm": {"median", "p90"}}}} and prints a Markdown
table.
"""

from __future__ import annotations

import argparse
import datetime
import json
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import run as bench_run  # noqa: E402  (bench/run.py: the settled scenes and the physics call)

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)

VARIANTS = {
    "default": {},
    "noise": {},  # the default settings again, the settled blocks moved by 1e-6 m
    # ls_iterations was 8 until the 2026-12-16 levers run measured 4 (now the default).
    "ls_iterations 8": {"ls_iterations": 8},
    "iterations 6": {"iterations": 6},
    "contacts 48 + pairs 8": {"max_contact_points": 48, "max_geom_pairs": 8},
    "elliptic cone": {"cone": "elliptic"},
    "CG solver": {"solver": "CG"},
    # The same 0.8 s decision in half the steps.
    "timestep 10 ms": {"timestep": 0.01, "decision_steps": 80},
}
"""Variant name -> config fields that differ from the defaults."""
ENV_FIELDS = ("decision_steps",)
"""Override fields that are EnvConfig's; every other one is SceneConfig's."""


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--worlds", type=int, default=4096, help="worlds per rollout (default 4096)")
    p.add_argument("--reps", type=int, default=5, help="timed calls after a warm-up (default 5)")
    p.add_argument(
        "--variants",
        default=",".join(VARIANTS),
        help="comma-separated variant names (default: all): " + ", ".join(VARIANTS),
    )
    p.add_argument("--json", default="docs/levers.json", help="results file (default docs/)")
    args = p.parse_args(argv)
    args.variant_list = [v.strip() for v in args.variants.split(",") if v.strip()]
    bad = [v for v in args.variant_list if v not in VARIANTS]
    if bad or args.worlds < 1 or args.reps < 1:
        p.exit(2, f"error: unknown variants {bad}; --worlds and --reps must be >= 1\n")
    if "default" not in args.variant_list:
        args.variant_list.insert(0, "default")  # the reference every other variant is checked on
    return args


def variant_configs(overrides: dict):
    """A variant's overrides as (SceneConfig, EnvConfig): the step counts are EnvConfig's."""
    from mjx_clutter.config import EnvConfig, SceneConfig

    scene = SceneConfig(**{k: v for k, v in overrides.items() if k not in ENV_FIELDS})
    steps = {k: v for k, v in overrides.items() if k in ENV_FIELDS}
    return scene, EnvConfig(scene=scene, **steps)


def variant_rollout(overrides: dict, n: int, shift: float):
    """A variant's push decision on its own settled scenes: bench/run.py's settled 8-block scenes
    and push schedules (`Bench.scenes`), under the variant's physics, with the blocks of the
    settled scenes moved by `shift` (m, along x).

    Returns (run() -> (mjx.Data, deepest f32[n]), compile seconds, env).
    """
    from mjx_clutter.env import ClutterEnv

    env = ClutterEnv(variant_configs(overrides)[1])
    b = bench_run.Bench(argparse.Namespace(worlds=[n]), {}, "levers", env=env)
    sc = b.scenes()
    physics = b.physics_fn(n, sc["data"], sc["sched"], sc["parked"])  # compiled for the settle
    qx = jnp.asarray(env.layout.block_qadr)  # each block's x coordinate in qpos
    data = sc["data"].replace(qpos=sc["data"].qpos.at[:, qx].add(shift))
    compile_s = b.compiles[f"physics@{n}"]["compile_s"]
    return (lambda: physics(data, sc["sched"], sc["parked"])), compile_s, env


def main(argv=None) -> int:
    args = parse_args(argv)
    from mjx_clutter.evaluate import call_seconds

    n = args.worlds
    out = {
        "meta": {
            "date": datetime.date.today().isoformat(),
            "device": jax.devices()[0].device_kind,
            "jax": jax.__version__,
            "worlds": n,
            "reps": args.reps,
        },
        "variants": {},
    }
    ref_pos = None
    for name in args.variant_list:
        ov = VARIANTS[name]
        run, compile_s, env = variant_rollout(ov, n, 1e-6 if name == "noise" else 0.0)
        times = call_seconds(run, repeats=args.reps, warm=1)
        data, deepest = run()
        qadr = env.layout.block_qadr[:, None] + np.arange(3)
        pos = np.asarray(data.qpos)[:, qadr]
        med = float(np.median(times))
        row = {
            "overrides": ov,
            "median_s": med,
            "times_s": times,
            "steps_per_s": n * env.cfg.decision_steps / med,
            "decisions_per_s": n / med,
            "compile_s": compile_s,
            "deepest_m": float(np.min(np.asarray(deepest))),
            "finite": bool(np.isfinite(pos).all()),
        }
        if ref_pos is None:
            ref_pos = pos
        else:
            diff = np.linalg.norm(pos - ref_pos, axis=-1).max(-1) * 1e3
            row["block_diff_mm"] = {
                "median": float(np.median(diff)),
                "p90": float(np.quantile(diff, 0.9)),
            }
        out["variants"][name] = row
        print(f"{name}: {row['steps_per_s']:,.0f} steps/s, compile {compile_s:.1f} s", flush=True)
    path = pathlib.Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    base = out["variants"]["default"]["median_s"]
    print(f"\n{out['meta']['device']}, {n} worlds, median of {args.reps} (one push decision)\n")
    print(
        "| variant | steps/s | decision (s) | speed vs default | deepest contact (mm) "
        "| block end vs default (mm, median / p90) |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for name, r in out["variants"].items():
        d = r.get("block_diff_mm")
        dd = f"{d['median']:.2f} / {d['p90']:.2f}" if d else "-"
        print(
            f"| {name} | {r['steps_per_s']:,.0f} | {r['median_s']:.3g} | "
            f"{base / r['median_s']:.2f}x | "
            f"{-r['deepest_m'] * 1e3:.2f} | {dd} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
