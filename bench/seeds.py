"""Train the default recipe once per seed as a user runs it, then evaluate each run's kept policy.

    python bench/seeds.py --out results/seeds                 # 3 seeds at the README's GPU sizes
    python bench/seeds.py --out /tmp/seeds --quick            # tiny sizes, any machine
    python bench/seeds.py --report results/seeds              # summary and plot again
    python bench/seeds.py --out r/s -- --total-pushes 30000   # flags after -- go to train.py

Each seed is one `train.py` process, timed from launch to exit (compile and validation
included). Then a process of its own (`--evaluate`) evaluates the seed's kept policy (the best
by validation, with its own push chooser, on this machine's physics) on --episodes episodes
each of Test 1, Test 2, random clutter and the held-out packs, in one batch of 4N worlds with
one compiled step (`evaluate.validation_set`): the arrangements of `eval.py --scenario S
--episodes N --seed E` for each S (the noise is drawn for the whole batch, so it differs).
The summary gives each rate with its 95% Wilson interval, the spread over seeds (mean, min,
max: never the best seed alone), the time until validation first met its targets, the targets
met or missed, and the failure modes counted from the episodes of every missed rate.

Writes OUT/seed<S>/ (train.py's workdir), OUT/eval/seed<S>_<scenario>/metrics.json (rates,
rows, failure counts, versions), OUT/summary.json, OUT/summary.md and OUT/validation.png
(validation completion of every seed against seconds from launch, one panel a set).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import subprocess
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from mjx_clutter import metrics  # noqa: E402  (pure Python, no jax)

GPU_TRAIN = ["--num-envs", "1024", "--total-pushes", "22000", "--buffer-size", "200000"]
"""train.py's sizes of the README's GPU command."""
QUICK_TRAIN = [
    "--num-envs", "2", "--total-pushes", "16", "--warmup-pushes", "8", "--batch-size", "8",
    "--buffer-size", "64", "--trunk-channels", "8,16", "--hidden", "32", "--max-decisions", "6",
    "--validate-every", "8", "--validate-episodes", "1", "--select", "0",
]  # fmt: skip
SCENARIOS = metrics.VALIDATION_SETS
TARGETS = {**metrics.TARGETS, "packs": 0.95}
"""Completion each evaluation must reach over its episodes (the robust-policy targets)."""
PROTOCOL_EPISODES = {"test1": 20, "test2": 20, "random": 50, "packs": 20}
"""The paper's episode counts (20 a test layout, 50 random; packs as a test): the first of an
evaluation's episodes, whose arrangements are those of `eval.py --episodes N` at its seed."""
TIME_TARGET_S = 300.0
"""Seconds from launch within which a seed's run must end."""


def parse(argv=None) -> argparse.Namespace:
    """This script's arguments; what follows `--` is passed to train.py."""
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--out", default="", help="output folder (required unless --report)")
    p.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (default 0,1,2)")
    p.add_argument("--episodes", type=int, default=200, help="episodes of each evaluation")
    p.add_argument("--eval-seed", type=int, default=1000, help="seed of the evaluations")
    p.add_argument("--quick", action="store_true", help="tiny sizes (any machine)")
    p.add_argument("--report", default="", help="rewrite the summary and plot of this folder")
    p.add_argument(
        "--evaluate", default="", help="only evaluate the trained --seeds of this folder"
    )
    a = p.parse_args(argv)
    a.train_flags = extra
    try:
        a.seed_list = [int(s) for s in a.seeds.split(",") if s.strip()]
    except ValueError:
        p.error(f"--seeds: comma-separated integers, got {a.seeds!r}")
    if not a.seed_list:
        p.error("--seeds: give at least one seed")
    if a.episodes < 1:
        p.error("--episodes must be >= 1")
    if not (a.out or a.report or a.evaluate):
        p.error("--out DIR is required")
    out = pathlib.Path(a.out or a.report or a.evaluate)
    if a.out and out.exists() and any(out.iterdir()):
        p.error(f"--out {out}: holds files already (pick an empty folder)")
    return a


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run(cmd: list[str]) -> float:
    """Run `cmd` from the project root, its output to ours; seconds it took. Exits on failure."""
    t = time.perf_counter()
    log("$ " + " ".join(cmd))
    code = subprocess.call(cmd, cwd=ROOT)
    if code:
        sys.exit(f"{cmd[1]} exited with {code}")
    return time.perf_counter() - t


def rows(workdir: pathlib.Path) -> list[dict]:
    """metrics.csv of a run, numbers as floats."""
    with open(workdir / "metrics.csv") as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def evaluate_seeds(out: pathlib.Path, seeds: list[int], episodes: int, seed: int) -> None:
    """Every seed's kept policy on `episodes` of each scenario, as eval.py evaluates it (the
    protocol's rules, the machine's physics), written to OUT/eval/seed<S>_<scenario>/."""
    import dataclasses

    from mjx_clutter import checkpoint as ckpt
    from mjx_clutter import evaluate, failures

    for s in seeds:
        workdir = str(out / f"seed{s}")
        pol = ckpt.restore_policy(workdir)
        env_cfg = dataclasses.replace(ckpt.restore_env_config(workdir), physics="auto")
        vset = evaluate.validation_set(env_cfg, episodes)
        rates, res = evaluate.validate(vset, ckpt.push_policy(pol), seed=seed, track=True)
        fails = failures.episode_failures(
            res.rows, res.tracks, vset.worlds, vset.world_episodes, vset.env.cfg, vset.env.layout
        )
        for scen in SCENARIOS:
            picked = [i for i, r in enumerate(res.rows) if vset.names[r["world"]] == scen]
            dest = out / "eval" / f"seed{s}_{scen}"
            dest.mkdir(parents=True, exist_ok=True)
            m = evaluate.metrics_from_episodes([res.rows[i] for i in picked])
            m.update(
                scenario=scen,
                seed=seed,
                checkpoint=workdir,
                step=pol.step,
                chooser=dataclasses.asdict(pol.chooser),
                physics=vset.env.cfg.physics,
                failures=failures.summary([fails[i] for i in picked]),
                versions=metrics.versions(),
                rows=[res.rows[i] for i in picked],
            )
            metrics.write_json(dest / "metrics.json", m)
        log(f"seed {s}: " + ", ".join(f"{k} {v:.3f}" for k, v in rates.items()))


def seed_summary(out: pathlib.Path, seed: int, train_s: float | None) -> dict:
    """One seed's figures: training time, validation's best and time to target, evaluations."""
    r = rows(out / f"seed{seed}")
    hit, best = metrics.first_reached(r), metrics.best_validation(r)
    s = {
        "seed": seed,
        "train_s": train_s,
        "pushes": int(r[-1]["pushes"]),
        "best_interval": int(best["interval"]) if best else None,
        "best_pushes": int(best["pushes"]) if best else None,
        "target_s": hit["wall_s"] if hit else None,
        "eval": {},
    }
    for scen in SCENARIOS:
        path = out / "eval" / f"seed{seed}_{scen}" / "metrics.json"
        if not path.exists():
            continue
        m = json.loads(path.read_text())
        n = m["episodes"]
        k = round(m["completion"] * n)
        s["eval"][scen] = {
            "completion": m["completion"],
            "episodes": n,
            "interval": metrics.wilson(k, n),
            "failures": m.get("failures"),
        }
        first = [r for r in m.get("rows", []) if r["episode"] < PROTOCOL_EPISODES[scen]]
        if first:
            s["eval"][scen]["protocol"] = [round(sum(r["cleared"] for r in first)), len(first)]
        s["versions"] = m.get("versions")
        s["physics"] = m.get("physics")
    return s


def write_summary(out: pathlib.Path, seeds: list[dict], command: str) -> str:
    """summary.md and summary.json from the seeds' figures; returns the Markdown."""
    fmt = lambda v: "-" if v is None else f"{v:.0f}"  # noqa: E731
    v = next((s["versions"] for s in seeds if s.get("versions")), {})
    phys = next((s["physics"] for s in seeds if s.get("physics")), "?")
    lines = [
        f"Card: {metrics.versions_line(v)}; evaluation physics {phys}. Command: `{command}`.",
        "",
        "| seed | launch to end (s) | to validation target (s) | best at pushes | "
        + " | ".join(f"{k} (95% interval)" for k in SCENARIOS)
        + " |",
        "| --- | --- | --- | --- | " + " | ".join("---" for _ in SCENARIOS) + " |",
    ]
    for s in seeds:
        cells = []
        for k in SCENARIOS:
            e = s["eval"].get(k)
            if e is None:
                cells.append("-")
                continue
            lo, hi = e["interval"]
            mark = "" if e["completion"] >= TARGETS[k] else " (missed)"
            cells.append(f"{e['completion']:.3f} ({lo:.2f}-{hi:.2f}){mark}")
        lines.append(
            f"| {s['seed']} | {fmt(s['train_s'])} | {fmt(s['target_s'])} | {s['best_pushes']} | "
            + " | ".join(cells)
            + " |"
        )
    if any("protocol" in e for s in seeds for e in s["eval"].values()):
        lines += [
            "",
            "The protocol's episode counts, the first episodes of the same evaluations (the "
            "arrangements of `eval.py --episodes N` at the same seed; other noise):",
            "",
            "| seed | " + " | ".join(f"{k}, {PROTOCOL_EPISODES[k]} ep." for k in SCENARIOS) + " |",
            "| --- | " + " | ".join("---" for _ in SCENARIOS) + " |",
        ]
        for s in seeds:
            cells = []
            for k in SCENARIOS:
                e = s["eval"].get(k, {})
                if "protocol" not in e:
                    cells.append("-")
                    continue
                c, n = e["protocol"]
                lo, hi = metrics.wilson(c, n)
                cells.append(f"{c / n:.2f} ({lo:.2f}-{hi:.2f})")
            lines.append(f"| {s['seed']} | " + " | ".join(cells) + " |")
    spread = []
    for k in SCENARIOS:
        xs = [s["eval"][k]["completion"] for s in seeds if k in s["eval"]]
        if xs:
            spread.append(f"{k} {sum(xs) / len(xs):.3f} ({min(xs):.3f}-{max(xs):.3f})")
    ts = [s["train_s"] for s in seeds if s["train_s"] is not None]
    lines += ["", f"Over {len(seeds)} seeds, mean (min-max): " + "; ".join(spread) + "."]
    if ts:
        lines.append(
            f"Launch to end: {sum(ts) / len(ts):.0f} s ({min(ts):.0f}-{max(ts):.0f}); target "
            f"{TIME_TARGET_S:.0f} s."
        )
    met = [
        s
        for s in seeds
        if len(s["eval"]) == len(SCENARIOS)
        and all(s["eval"][k]["completion"] >= TARGETS[k] for k in SCENARIOS)
        and (s["train_s"] or 0) <= TIME_TARGET_S
    ]
    goal = ", ".join(f"{k} >= {t}" for k, t in TARGETS.items())
    lines.append(
        f"Seeds meeting every target ({goal}, <= {TIME_TARGET_S:.0f} s): "
        f"{len(met)} of {len(seeds)}."
    )
    missed, detail = {}, {}
    for s in seeds:
        for k, e in s["eval"].items():
            f = e.get("failures")
            if e["completion"] < TARGETS[k] and f:
                for mode, count in f["outcomes"].items():
                    if mode != "cleared":
                        missed.setdefault(k, {}).setdefault(mode, 0)
                        missed[k][mode] += count
                d = detail.setdefault(k, {"touching": 0, "grasp": 0})
                d["touching"] += f.get("limit_with_touching_blocks", 0)
                d["grasp"] += f.get("lost_by_side", {}).get("by a grasp", 0)
    if missed:
        lines += ["", "Failure modes of the missed evaluations (episodes, summed over seeds):"]
        for k, modes in missed.items():
            text = ", ".join(f"{m} {c}" for m, c in sorted(modes.items(), key=lambda x: -x[1]))
            d = detail[k]
            lines.append(
                f"- {k}: {text} ({d['touching']} of the push limits with blocks still touching; "
                f"{d['grasp']} blocks lost by a grasp)"
            )
    md = "\n".join(lines) + "\n"
    metrics.write_text(out / "summary.md", md)
    metrics.write_json(out / "summary.json", {"command": command, "seeds": seeds})
    return md


def plot(out: pathlib.Path, seeds: list[int]) -> None:
    """validation.png: each set's validation completion against seconds from launch."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(SCENARIOS), figsize=(4 * len(SCENARIOS), 3.4), sharey=True)
    val = {s: [x for x in rows(out / f"seed{s}") if not math.isnan(x["val_score"])] for s in seeds}
    # The axis starts just below the lowest rate, so that gaps to the targets can be read.
    low = min([x[f"val_{k}"] for v in val.values() for x in v for k in SCENARIOS] + [0.9])
    for ax, k in zip(axes, SCENARIOS, strict=True):
        for seed in seeds:
            ax.plot([x["wall_s"] for x in val[seed]], [x[f"val_{k}"] for x in val[seed]], "o-",
                    label=f"seed {seed}")  # fmt: skip
        ax.axhline(TARGETS[k], color="grey", ls="--", lw=1, label="target")
        name = {"packs": "held-out packs", "random": "random clutter"}.get(k, f"Test {k[-1]}")
        ax.set_title(f"{name} (target {TARGETS[k]})")
        ax.set_xlabel("seconds from launch")
        ax.set_xlim(left=0)
        ax.set_ylim(max(0.0, math.floor(10 * low - 0.5) / 10), 1.01)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("validation completion")
    axes[-1].legend(loc="lower right", fontsize=8)
    fig.suptitle("Validation during training (each run's own push chooser)")
    fig.tight_layout()
    fig.savefig(out / "validation.png", dpi=110)


def merge_flags(base: list[str], extra: list[str]) -> list[str]:
    """train.py's flags: `base` ("--flag value" pairs) less the pairs whose flag `extra` gives
    again, then `extra`, so that the summary's command reads as a user would type it."""
    given = {t.split("=")[0] for t in extra if t.startswith("--")}
    pairs = zip(base[::2], base[1::2], strict=True)
    return [t for flag, value in pairs if flag not in given for t in (flag, value)] + extra


def main(argv=None) -> int:
    a = parse(argv)
    py = sys.executable
    if a.report:
        out = pathlib.Path(a.report)
        old = json.loads((out / "summary.json").read_text())
        seeds = [seed_summary(out, s["seed"], s["train_s"]) for s in old["seeds"]]
        print(write_summary(out, seeds, old["command"]))
        plot(out, [s["seed"] for s in seeds])
        return 0
    if a.evaluate:
        evaluate_seeds(pathlib.Path(a.evaluate), a.seed_list, a.episodes, a.eval_seed)
        return 0
    out = pathlib.Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    train_flags = merge_flags(QUICK_TRAIN if a.quick else GPU_TRAIN, a.train_flags)
    command = "python train.py " + " ".join(train_flags) + " --seed S --workdir OUT/seedS"
    times = {}
    for seed in a.seed_list:
        workdir = out / f"seed{seed}"
        times[seed] = run(
            [py, "train.py", *train_flags, "--seed", str(seed), "--workdir", str(workdir)]
        )
        log(f"seed {seed}: {times[seed]:.0f} s from launch to exit")
        run([py, __file__, "--evaluate", str(out), "--seeds", str(seed), "--episodes",
             str(a.episodes), "--eval-seed", str(a.eval_seed)])  # fmt: skip
        seeds = [seed_summary(out, s, times[s]) for s in times]
        write_summary(out, seeds, command)  # after every seed: a cut call keeps what it did
    print(write_summary(out, seeds, command))
    plot(out, a.seed_list)
    return 0


if __name__ == "__main__":
    sys.exit(main())
