"""metrics: the Wilson interval against hand-computed values, and bench/seeds.py's summary."""

from __future__ import annotations

import importlib.util
import json
import math
import pathlib

import pytest

from mjx_clutter import metrics

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.mark.parametrize(
    "k,n,want",
    [
        # (p + z^2/2n -+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1.96, by hand
        (17, 20, (0.6396, 0.9476)),
        (0, 10, (0.0, 0.2775)),
        (10, 10, (0.7225, 1.0)),
        (190, 200, (0.9104, 0.9726)),
    ],
)
def test_wilson_interval(k, n, want):
    lo, hi = metrics.wilson(k, n)
    assert lo == pytest.approx(want[0], abs=1e-4) and hi == pytest.approx(want[1], abs=1e-4)
    assert lo <= k / n <= hi


def test_wilson_of_no_episodes_is_nan():
    assert all(math.isnan(x) for x in metrics.wilson(0, 0))


def _seeds():
    spec = importlib.util.spec_from_file_location("seeds", ROOT / "bench" / "seeds.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _run(out: pathlib.Path, seed: int, val: list[tuple], evals: dict[str, tuple[int, int]]):
    """A run folder as train.py and eval.py leave it: validation rows (pushes, wall_s, rates of
    test1, test2, random, packs) and eval metrics (cleared, episodes) per scenario."""
    w = out / f"seed{seed}"
    w.mkdir(parents=True)
    head = "interval,pushes,wall_s,val_test1,val_test2,val_random,val_packs,val_score\n"
    lines = [
        f"{i + 1},{p},{t},{a},{b},{c},{d},{(a + b + c + d) / 4}"
        for i, (p, t, a, b, c, d) in enumerate(val)
    ]
    (w / "metrics.csv").write_text(head + "\n".join(lines) + "\n")
    for scen, (k, n) in evals.items():
        d = out / "eval" / f"seed{seed}_{scen}"
        d.mkdir(parents=True)
        outcomes = {"cleared": k, "lost": n - k}
        m = {"completion": k / n, "episodes": n, "failures": {"outcomes": outcomes}}
        if scen == "test1":  # episodes in batch order; the failures among the first
            m["rows"] = [{"episode": e, "cleared": float(e >= n - k)} for e in range(n)[::-1]]
        (d / "metrics.json").write_text(json.dumps(m))


def test_seed_summary_reads_runs_and_counts_targets(tmp_path):
    """Time to target is the first validation meeting Test 1, Test 2 and random together; a
    seed meets the targets only with every evaluation and its time; missed rates list their
    failure modes."""
    s = _seeds()
    val0 = [(4000, 90.0, 0.9, 1.0, 1.0, 0.9), (8000, 120.0, 1.0, 0.96, 1.0, 0.9)]
    _run(
        tmp_path,
        0,
        val0,
        {"test1": (198, 200), "test2": (200, 200), "random": (200, 200), "packs": (195, 200)},
    )
    _run(
        tmp_path,
        1,
        [(4000, 95.0, 0.5, 0.5, 1.0, 0.5)],
        {"test1": (150, 200), "test2": (200, 200), "random": (200, 200), "packs": (200, 200)},
    )
    a = s.seed_summary(tmp_path, 0, 200.0)
    b = s.seed_summary(tmp_path, 1, 250.0)
    assert a["target_s"] == 120.0 and a["best_pushes"] == 8000 and b["target_s"] is None
    assert a["eval"]["test1"]["interval"] == metrics.wilson(198, 200)
    md = s.write_summary(tmp_path, [a, b], "python train.py")
    assert "1 of 2" in md and "test1 0.870 (0.750-0.990)" in md
    assert "- test1: lost 50 (0 of the push limits" in md
    # The protocol's 20 of Test 1: seed 0 missed episodes 0 and 1, seed 1 the first 50.
    assert a["eval"]["test1"]["protocol"] == [18, 20] and b["eval"]["test1"]["protocol"] == [0, 20]
    lo, hi = metrics.wilson(18, 20)
    assert f"| 0 | 0.90 ({lo:.2f}-{hi:.2f}) | - | - | - |" in md
    assert json.loads((tmp_path / "summary.json").read_text())["seeds"][1]["seed"] == 1


def test_seed_flags_after_dash_dash_replace_the_defaults():
    """A flag given after `--` replaces the default pair of the same flag, in either spelling."""
    s = _seeds()
    base = ["--num-envs", "1024", "--total-pushes", "22000", "--buffer-size", "200000"]
    got = s.merge_flags(base, ["--total-pushes", "44000", "--buffer-size=1000", "--no-tb"])
    assert got == ["--num-envs", "1024", "--total-pushes", "44000", "--buffer-size=1000", "--no-tb"]
    assert s.merge_flags(base, []) == base


def test_versions_line_names_card_and_versions():
    v = {"device": "cpu", "jax": "0.10.2", "mujoco": "4.2.0", "mujoco-mjx": "4.2.0"}
    assert metrics.versions_line(v) == (
        "cpu; jax 0.10.2, mujoco 4.2.0, mujoco-mjx 4.2.0, warp-lang None"
    )
