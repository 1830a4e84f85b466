"""bench/reproduce.py's report, from small hand-written result files in tmp_path (no JAX work
but one policy restore): every table shows the numbers of its runs beside the paper's, bad input
fails with one line, and evaluation results are saved as they come, as strict JSON."""

from __future__ import annotations

import json
import math
import pathlib
import shutil

import pytest

from mjx_clutter.config import ChooserConfig, Config, EnvConfig, to_dict


@pytest.fixture(scope="module")
def repro(bench_script):
    return bench_script("reproduce")


def _metrics(completion, grasp_rate, reward, eff, episodes):
    return {
        "completion": completion,
        "grasp_rate": grasp_rate,
        "reward_per_step": reward,
        "action_efficiency": eff,
        "episodes": episodes,
        "push_limit": 1,
        "lost": 0,
    }


def _results(tmp_path):
    """A reproduce output dir with the main run and two gamma runs (0.5 and 0.9)."""
    d = tmp_path / "repro"
    d.mkdir()
    ev = {
        "random": _metrics(0.98, 0.95, 0.6, 0.8, 50),
        "test1": {**_metrics(0.95, 0.9, 0.7, 0.5, 20), "pushes": 30, "pushes_on_objects": 12},
        "test2": _metrics(1.0, 0.85, 0.65, 0.6, 20),
    }
    run = {
        "input": "depth",
        "worlds": 1024,
        "pushes": 123456,
        "updates": 30864,
        "train_seconds": 120.0,
        "compile_and_first_interval_s": 70.0,
        "crossed_target_s": 95.5,
        "crossed_target_pushes": 40960,
    }
    runs = {
        "main": {**run, "seed": 0, "gamma": 0.5, "eval": ev},
        "gamma0.5_seed1": {
            **run,
            "seed": 1,
            "gamma": 0.5,
            "eval": {**ev, "random": _metrics(0.90, 0.9, 0.5, 0.7, 50)},
        },
        "gamma0.9_seed1": {
            **run,
            "pushes": 1700,
            "td3": {"warmup_pushes": 4096},
            "seed": 1,
            "gamma": 0.9,
            "eval": {**ev, "random": _metrics(0.80, 0.9, 0.4, 0.7, 50)},
        },
    }
    res = {
        "date": "2026-12-14",
        "device": "NVIDIA H100 80GB HBM3",
        "jax": "0.8.0",
        "mujoco": "4.0.1",
        "command": "python bench/reproduce.py --parts main,gamma",
        "train_seconds_total": 400.0,
        "eval_seconds": {"depth": 60.0},
        "runs": runs,
    }
    (d / "results.json").write_text(json.dumps(res))
    return d


def _row(lines: list[str], prefix: str) -> list[str]:
    """The cells of the one Markdown table row starting with `prefix`."""
    hits = [ln for ln in lines if ln.startswith(prefix)]
    assert len(hits) == 1, (prefix, hits)
    return [c.strip() for c in hits[0].strip("|").split("|")]


def _eval_dir(tmp_path, name, args, metrics, env=None):
    d = tmp_path / name
    d.mkdir()
    (d / "metrics.json").write_text(json.dumps(metrics))
    cfg = {"args": args} if env is None else {"args": args, "env": env}
    (d / "config.json").write_text(json.dumps(cfg))
    return d


def test_report_tables(tmp_path, repro):
    res = _results(tmp_path)
    t1 = _eval_dir(
        tmp_path,
        "t1",
        {"grasp_trials": 50, "scenario": "single", "grasp_mode": "original", "seed": 0},
        {"grasp_attempts": 50, "grasp_rate": 0.98},
    )
    base = _eval_dir(
        tmp_path,
        "base",
        {"grasp_trials": None, "policy": "random-push", "scenario": "test1", "episodes": 20,
         "seed": 1000},
        _metrics(0.0, 0.963, 0.088, 0.098, 20),
    )  # fmt: skip
    shipped = _eval_dir(
        tmp_path,
        "shipped",
        {"grasp_trials": None, "policy": None, "checkpoint": "mjx_clutter/policies/paper",
         "scenario": "random", "episodes": 50, "seed": 1000},
        {**_metrics(0.9, 1.0, 0.4, 0.8, 50), "policy": "checkpoint"},
    )  # fmt: skip
    shipped80 = _eval_dir(
        tmp_path,
        "shipped80",
        {"grasp_trials": None, "policy": None, "checkpoint": "mjx_clutter/policies/paper",
         "scenario": "random", "episodes": 50, "seed": 1000, "decision_steps": 80,
         "settle_decisions": 2},
        {**_metrics(0.98, 1.0, 0.6, 0.9, 50), "policy": "checkpoint"},
        env={"decision_steps": 80, "settle_decisions": 2},
    )  # fmt: skip
    md = tmp_path / "RESULTS.md"
    dirs = [str(res), str(t1), str(base), str(shipped80), str(shipped)]
    assert repro.write_report(dirs, md) == 0
    text = md.read_text()
    lines = text.splitlines()

    def row(prefix):
        return _row(lines, prefix)

    # Table I: the paper's 96% sits beside the single-object original-mode row.
    assert row("| single | original |")[2:5] == ["50", "0.980", "0.96"]
    # The baseline row, with the command that reproduces it.
    b = row("| random-push | test1 |")
    assert b[2:7] == ["20", "0.000", "0.963", "0.088", "0.098"]
    assert "--policy random-push --scenario test1 --episodes 20 --seed 1000" in b[7]
    # A trained checkpoint's eval.py run has its own table, not the baselines'.
    # Its decision length is a column (a config without one: EnvConfig's former 160 steps) and
    # part of the command; the longer decisions come first.
    c = row("| `mjx_clutter/policies/paper` | random | 160 (1) |")
    assert c[3:5] == ["50", "0.900"]
    assert "--checkpoint mjx_clutter/policies/paper --scenario random --episodes 50" in c[8]
    assert "--decision-steps" not in c[8]
    c80 = row("| `mjx_clutter/policies/paper` | random | 80 (2) |")
    assert c80[3:5] == ["50", "0.980"]
    assert c80[8].endswith("--seed 1000 --decision-steps 80 --settle-decisions 2`")
    assert lines.index(next(x for x in lines if "| 160 (1) |" in x)) < lines.index(
        next(x for x in lines if "| 80 (2) |" in x)
    )
    # The main run: the crossing time from launch and its evaluation beside the paper's.
    assert "first reached 0.94 96 s after launch, compile included, at 40,960 pushes" in text
    m = row("| test1 | 20 |")
    assert m[2:6] == ["0.950", "0.900", "0.700", "0.500"]
    assert m[6] == "0.85 / 0.742 / 0.58"
    assert m[8] == "12 / 30" and row("| test2 | 20 |")[8] == "-"  # counted / not recorded
    # Table II: gamma 0.5 pools its seed runs (one here, so no spread); 0.9 has its own row.
    assert row("| 0.5 | 1 |")[2] == "0.900"
    assert row("| 0.9 | 1 |")[2] == "0.800" and row("| 0.9 | 1 |")[6] == "1,700 (4096)"
    assert "1 of these runs stopped before their warm-up ended" in text
    # Table IV: one row for the main run, one for the gamma-0.5 sweep runs, with their pushes.
    t4 = row("| test1 | main |")
    assert t4[3] == "0.900" and t4[5] == "0.950"
    t4 = row("| test1 | gamma0.5_seed1 |")
    assert t4[2] == "123,456" and t4[5] == "0.950"
    # The run's card and wall-clocks.
    assert "| NVIDIA H100 80GB HBM3 | 2026-12-14 |" in text and "400 s" in text


def test_report_variants_and_table3(tmp_path, repro):
    """A second directory's "main" run is reported as a variant (its own row, its own curve
    part) and does not replace the first; Table III takes depth from the input part's depth
    runs when there are any, with pushes, push-limit counts, the grasp-only bar and the same
    device's count of episodes cleared without a push."""
    first = _results(tmp_path)
    data = json.loads((first / "results.json").read_text())
    ev = data["runs"]["main"]["eval"]
    second = tmp_path / "packs"
    second.mkdir()
    runs = {
        "main": {**data["runs"]["main"], "pushes": 999,
                 "eval": {**ev, "random": _metrics(0.5, 1.0, 0.25, 0.9, 50)}},
        "depth_seed1": {**data["runs"]["main"], "pushes": 1300,
                        "eval": {**ev, "random": {**_metrics(0.7, 1.0, 0.2, 0.8, 50),
                                                  "push_limit": 4,
                                                  "cleared_without_push": 0.66}}},
        "rgb_seed1": {**data["runs"]["main"], "input": "rgb", "pushes": 1100,
                      "eval": {**ev, "random": {**_metrics(0.6, 1.0, 0.1, 0.8, 50),
                                                "push_limit": 7}}},
    }  # fmt: skip
    # Written with the config tree (the current format).
    cfg = to_dict(Config(env=EnvConfig(pack_fraction=0.5)))
    (second / "results.json").write_text(json.dumps({**data, "runs": runs, "config": cfg}))
    head = "part,run,gamma,interval,pushes,seconds_from_launch,completion,completion_policy,"
    (second / "curves.csv").write_text(head + "reward_per_push\nmain,0,0.5,1,100,80,0.5,0.5,0.1\n")
    go = _eval_dir(
        tmp_path,
        "go",
        {"grasp_trials": None, "policy": "grasp-only", "scenario": "random", "episodes": 50,
         "seed": 1000},
        _metrics(0.88, 0.995, 0.0, 0.995, 50),
    )  # fmt: skip
    md = tmp_path / "RESULTS.md"
    assert repro.write_report([str(first), str(second), str(go)], md) == 0
    lines = md.read_text().splitlines()

    def row(prefix):
        return _row(lines, prefix)

    # The first directory's main run stays the main run (its 123,456 pushes in Table IV).
    assert row("| test1 | main |")[2] == "123,456"
    v = row("| main (packs) |")
    assert v[1:3] == ["1", "packs 0.5"]
    assert v[4:7] == ["999", "actor", "0.500 (n/a)"] and v[9] == "0.250 / 0.700 / 0.650"
    # Table III: depth from depth_seed1 (not the gamma-0.5 run's 0.900), pushes and push limits.
    d = row("| depth | 1 |")
    assert d[3] == "0.700" and d[5] == "1,300" and d[6] == "4"
    assert d[7] == "0.660"  # the same device's grasp-only floor, where it was counted
    assert row("| rgb | 1 |")[3] == "0.600" and row("| rgb | 1 |")[6:8] == ["7", "n/a"]
    assert any(x.startswith("The grasp-only baseline clears 0.880 of the 50 drops that eval.py")
               for x in lines)  # fmt: skip
    # The variant's curve is its own part: the learning curves plot reads it apart from main.
    _, curves, *_ = repro._load([str(first), str(second)])
    assert [c["part"] for c in curves] == ["main (packs)"]


def test_report_seed_groups_and_critic_scored_rows(tmp_path, repro):
    """Seed runs kept with their critics and a later directory's seed runs ("depth_seed1
    (ctlB)", ...) are one group row per policy, mean +- std over the seeds, with a critic-scored
    row from `eval_select`; a later directory's runs stay out of Table III. The directories are
    of the format before the config tree (flat flags, a retired one among them)."""
    first = _results(tmp_path)
    data = json.loads((first / "results.json").read_text())
    base = data["runs"]["main"]
    opt, ctl = tmp_path / "optA", tmp_path / "ctlB"
    runs, plain = {}, {}
    for seed, (c, cs) in enumerate([(0.6, 0.8), (0.8, 1.0)], start=1):
        ev = {**base["eval"], "random": _metrics(c, 1.0, 0.2, 0.8, 50)}
        sel = {**base["eval"], "test1": _metrics(cs, 0.9, 0.5, 0.5, 20)}
        runs[f"depth_seed{seed}"] = {**base, "pushes": 1000 + seed, "eval": ev, "eval_select": sel}
        plain[f"depth_seed{seed}"] = {**base, "pushes": 900, "eval": base["eval"]}
    runs["rgb_seed1"] = {**base, "input": "rgb", "eval": base["eval"]}
    args = {
        "train_pack_fraction": 0.5,
        "train_lost_push_reward": -1.0,
        "decision_steps": 80,
        "settle_decisions": 2,
        "action_octaves": 4,
        "candidates": 64,
    }
    for d, rs, a in ((opt, runs, args), (ctl, plain, {})):
        d.mkdir()
        (d / "results.json").write_text(json.dumps({**data, "runs": rs, "args": a}))
    md = tmp_path / "RESULTS.md"
    assert repro.write_report([str(first), str(opt), str(ctl)], md) == 0
    lines = md.read_text().splitlines()

    def rows(prefix):
        return [_row([ln], prefix) for ln in lines if ln.startswith(prefix)]

    a = rows("| depth | 2 | packs")
    assert [r[5] for r in a] == ["actor", "critic-scored, 64 candidates"]
    assert a[0][2] == (
        "packs 0.5, lost-block push reward -1, 80-step decisions (settle 2), 64 candidates, "
        "retired: td3.action_octaves 4"
    )
    # Test 1's failure counts, summed over the seeds (12 of 30 pushes on a block each).
    assert a[0][10] == "0 / 24 of 60"
    assert a[0][4] == "1,001-1,002" and a[0][6] == "0.700 +- 0.141 (n=2) (n/a)"
    assert a[1][7] == "0.900 +- 0.141 (n=2) / 0.900 +- 0.000 (n=2)"
    # The control trained without candidates (no eval_select): an actor row alone.
    b = rows("| depth (ctlB) |")
    assert [(r[1], r[2], r[4], r[5]) for r in b] == [("2", "packs 0", "900", "actor")]
    # Table III's depth rows are optA's two runs, not the four depth runs of optA and ctlB:
    # the actor's and the critic-scored policy's (no random-clutter metrics in `sel`); rgb
    # evaluated by its actor alone keeps one plain row.
    assert _row(lines, "| depth (actor) | 2 | 0.")[3] == "0.700 +- 0.141 (n=2)"
    scored = base["eval"]["random"]["completion"]  # `sel`'s random clutter: the base eval's
    assert _row(lines, "| depth (critic-scored, 64 candidates) | 2 |")[3] == (
        f"{scored:.3f} +- 0.000 (n=2)"
    )
    assert _row(lines, "| rgb | 1 |")[1] == "1"


def test_report_main_run_critic_scored_rows(tmp_path, repro):
    """A main run evaluated by its actor and by a critic-scored chooser has an actor row and a
    critic-scored row (named by the chooser it was evaluated with) per scenario in its table and
    in Table IV; the gamma runs (actor only) keep one row."""
    d = _results(tmp_path)
    data = json.loads((d / "results.json").read_text())
    main = data["runs"]["main"]
    main["eval_select"] = {
        "random": _metrics(1.0, 1.0, 0.5, 0.9, 50),
        "test1": _metrics(0.95, 0.98, 0.6, 0.6, 20),
        "test2": _metrics(1.0, 0.97, 0.62, 0.6, 20),
    }
    chooser = to_dict(ChooserConfig(select=64, symmetries="d4"))
    (d / "results.json").write_text(json.dumps({**data, "chooser": chooser}))
    md = tmp_path / "RESULTS.md"
    assert repro.write_report([str(d)], md) == 0
    lines = md.read_text().splitlines()
    actor, scored = "(actor)", "(critic-scored, 64 candidates and d4-turned pushes)"
    assert _row(lines, f"| test1 {actor} | 20 |")[2] == "0.950"  # the actor's eval
    assert _row(lines, f"| test2 {scored} | 20 |")[2:5] == ["1.000", "0.970", "0.620"]
    assert _row(lines, f"| random {scored} | 50 |")[2] == "1.000"
    assert _row(lines, f"| test2 | main {actor} |")[5] == "1.000"  # _results' actor: 1.0
    assert _row(lines, f"| test1 | main {scored} |")[3:6] == ["0.980", "0.600", "0.950"]
    assert _row(lines, "| test1 | gamma0.5_seed1 |")[5] == "0.950"


def test_report_keeps_hand_written_subsections(tmp_path, repro):
    """Regenerating the report keeps each "###" subsection written under a section, once, at
    that section's end; a subsection whose section is gone comes back with its heading."""
    res = _results(tmp_path)
    md = tmp_path / "RESULTS.md"
    assert repro.write_report([str(res)], md) == 0
    lines = md.read_text().splitlines()
    t4 = next(i for i, ln in enumerate(lines) if ln.startswith("## Table IV"))
    nxt = next((i for i, ln in enumerate(lines) if i > t4 and ln.startswith("## ")), len(lines))
    note = ["### Why Test 1 is hard", "", "Narrow peaks.", ""]
    gone = ["## Table V: not generated", "", "### An old probe", "kept", ""]
    md.write_text("\n".join(lines[:nxt] + note + lines[nxt:] + gone) + "\n")
    for _ in range(2):  # idempotent
        assert repro.write_report([str(res)], md) == 0
        after = md.read_text().splitlines()
        assert after.count("### Why Test 1 is hard") == 1 and after.count("### An old probe") == 1
        t4 = next(i for i, ln in enumerate(after) if ln.startswith("## Table IV"))
        nxt = next(i for i, ln in enumerate(after) if i > t4 and ln.startswith("## "))
        assert after[nxt - 4 : nxt] == note
        assert after[-5:] == ["## Table V: not generated", "", "### An old probe", "kept", ""]


def test_report_bad_dir(tmp_path, repro, capsys):
    md = tmp_path / "RESULTS.md"
    assert repro.write_report([str(tmp_path / "missing")], md) == 2
    assert not md.exists()
    assert "neither results.json nor metrics.json" in capsys.readouterr().err


def test_report_says_when_the_crossing_was_not_measured(tmp_path, repro):
    """A main run that never crossed the target says "never reached" only when its curve had a
    running completion over episodes begun after the warm-up; with none, "was not measured"."""
    res = _results(tmp_path)
    data = json.loads((res / "results.json").read_text())
    data["runs"] = {"main": {**data["runs"]["main"], "crossed_target_s": None}}
    (res / "results.json").write_text(json.dumps(data))
    head = "part,run,gamma,interval,pushes,seconds_from_launch,completion,completion_policy,"
    head += "reward_per_push\n"
    texts = []
    for pol in ("nan", "0.91"):
        (res / "curves.csv").write_text(
            head + f"main,0,0.5,1,100,80,0.99,nan,0.1\nmain,0,0.5,2,200,90,0.9,{pol},0.3\n"
        )
        md = tmp_path / f"RESULTS_{pol}.md"
        assert repro.write_report([str(res)], md) == 0
        texts.append(md.read_text())
    assert "was not measured: training ended before an episode begun" in texts[0]
    assert "never reached 0.94" not in texts[0]
    assert "never reached 0.94" in texts[1] and "was not measured" not in texts[1]


@pytest.mark.parametrize(
    "args,why",
    [
        (["--parts", "main,tables"], "--parts"),
        (["--seconds", "0"], "--seconds"),
        (["--worlds", "many"], "--worlds"),
        (["--env.pack-fraction", "2"], "--env.pack-fraction"),
        (["--lost-push-reward", "1.5"], "--lost-push-reward"),
        (["--decision-steps", "0"], "--decision-steps"),
        (["--settle-decisions", "0"], "--settle-decisions"),
        (["--push-zone", "1.5"], "--push-zone"),
        (["--td3.critic-patch", "8"], "--td3.critic-patch"),
        (["--td3.batch-size", "128", "--td3.buffer-size", "256"], "--td3.buffer-size"),
        (["--inputs", "rgb,lidar"], "--inputs"),
        (["--td3.gamma", "0.9"], "--td3.gamma"),  # the parts set it
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, repro, capsys, args, why):
    out = tmp_path / "run"
    assert repro.main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and not out.exists()


def test_config_is_the_tree_under_preset_and_flags(repro):
    """The config every run trains with: this script's run sizes (BASE), then --preset, then
    the tree flags given; the patch critics' zone follows the env's push zone; --quick adds its
    tiny sizes under the flags."""
    args, cfg = repro.parse(["--preset", "recommended", "--candidates", "32"])
    env, td3 = cfg.env, cfg.td3
    assert (env.pack_fraction, env.strand_push_reward) == (0.5, 0.0)
    assert (env.decision_steps, env.settle_decisions, env.push_edge_guard) == (80, 2, True)
    assert (env.push_zone, td3.critic_patch, td3.augment) == (1.0, 40, "d4")
    assert (td3.candidates, cfg.chooser.select, td3.critic_patch_zone) == (32, 64, 1.0)
    assert (td3.updates_per_step, td3.warmup_pushes, td3.buffer_size) == (0.5, 2048, 200_000)
    args, cfg = repro.parse([])  # the paper's method by default
    assert cfg.env == EnvConfig() and cfg.chooser == ChooserConfig()
    assert (cfg.td3.candidates, cfg.td3.steps_per_interval, args.worlds) == (0, 4, 1024)
    args, cfg = repro.parse(["--quick", "--td3.hidden", "8"])
    assert (args.worlds, args.seeds, cfg.td3.trunk_channels, cfg.td3.hidden) == (2, 1, (8, 16), 8)


def test_eval_only_chooser_is_the_saved_one_under_its_flags(repro):
    """--eval-only evaluates by the chooser saved with the runs (for results written before the
    config tree: the candidates they trained with), with the chooser flags given applied."""
    new = {"config": to_dict(Config(chooser=ChooserConfig(select=64)))}
    assert repro._eval_only_chooser(new, ["--eval-only"]) == ChooserConfig(select=64)
    got = repro._eval_only_chooser(new, ["--eval-only", "--symmetries", "d4", "--candidates", "8"])
    assert got == ChooserConfig(select=64, symmetries="d4")
    old = {"args": {"candidates": 32}}
    assert repro._eval_only_chooser(old, ["--eval-only"]) == ChooserConfig(select=32)
    with pytest.raises(ValueError, match="--select"):
        repro._eval_only_chooser(old, ["--eval-only", "--select", "-1"])


def test_eval_flags_name_what_changes_the_episodes(repro):
    """A report's eval.py command carries the flags that changed its episodes, the push zone
    only where it is not the paper's (eval.py saves None for the checkpoint's own)."""
    flags = repro._eval_flags
    want = " --select 64 --push-edge-guard --push-zone 0.8"
    assert flags({"select": 64, "push_edge_guard": True, "push_zone": 0.8}) == want
    assert flags({"select": 0, "push_edge_guard": False, "push_zone": None}) == ""
    assert flags({"push_zone": 0.6}) == ""
    # The chooser's other flags: turned images, more runs' critics, the guard's margin.
    ens = {"select": 64, "symmetries": "d4", "ensemble": ["a/b", "c"], "push_edge_margin": 0.03}
    assert flags(ens) == " --select 64 --symmetries d4 --ensemble a/b c --push-edge-margin 0.03"
    assert flags({"symmetries": "none", "ensemble": None}) == ""


def test_actor_metrics_are_saved_before_the_critic_scored_pass(tmp_path, repro, monkeypatch):
    """evaluate_saved writes the actor's metrics before the critic-scored evaluation by the
    chooser, so a failure there (out of memory on a shared card) keeps them; as strict JSON
    (a NaN metric, no grasp to count, is null), which the report reads as a blank cell."""
    shipped = pathlib.Path(repro.ROOT) / "mjx_clutter" / "policies" / "recommended"
    out = tmp_path / "run"
    shutil.copytree(shipped, out / "policies" / "main")
    results = {"runs": {"main": {"input": "depth"}}}
    calls = []

    def fake_runs(env, cfg, actor_r, args, record, critic_r=None, chooser=None):
        calls.append(None if critic_r is None else chooser)
        if critic_r is not None:
            raise RuntimeError("RESOURCE_EXHAUSTED")
        return [{"random": _metrics(0.9, math.nan, 0.1, 0.5, 50)}], None, 1.0

    monkeypatch.setattr(repro, "evaluate_runs", fake_runs)
    monkeypatch.setattr(repro, "eval_env", lambda policy_dir: None)  # fake_runs needs none
    chooser = ChooserConfig(select=64)
    with pytest.raises(RuntimeError):
        repro.evaluate_saved(out, results, repro.Args(), chooser)
    assert calls == [None, chooser]
    text = (out / "results.json").read_text()
    saved = json.loads(text)["runs"]["main"]
    assert saved["eval"]["random"]["completion"] == 0.9 and "eval_select" not in saved
    assert saved["eval"]["random"]["grasp_rate"] is None and "NaN" not in text
    assert repro._cells(saved["eval"]["random"]).split(" | ")[1] == "-"


def test_training_curve_and_target_use_the_running_completion(repro, monkeypatch):
    """train_runs' curve and time to target come from `metrics.RunningCompletion` over whole
    intervals of random-drop episodes (pack episodes left out); the target counts once the
    window spans --window episodes begun after the warm-up. Faked program: no JAX work."""
    from typing import NamedTuple

    import numpy as np

    from mjx_clutter import env as env_lib
    from mjx_clutter import td3

    class TS(NamedTuple):
        actor_params: dict
        critic_params: dict
        critic_batch_stats: dict
        pushes: np.ndarray
        critic_steps: np.ndarray

    class Carry(NamedTuple):
        train_state: TS
        k: int

    # Per interval: episodes begun after the warm-up that ended and were cleared, and of them
    # those that began with a pack.
    policy = [(0, 0, 0, 0), (3, 3, 0, 0), (3, 1, 1, 0), (5, 5, 1, 1)]

    def interval(c):
        ended, cleared, packed, packed_cleared = policy[c.k]
        ts = c.train_state._replace(pushes=np.asarray(10 * (c.k + 1)))
        m = {"episodes": 4, "episode/cleared": 2, "policy_episodes": ended,
             "policy_episode/cleared": cleared, "policy_episode/packed": packed,
             "policy_episode/packed_cleared": packed_cleared, "total_pushes": 10 * (c.k + 1),
             "push_reward_mean": 0.5, "critic_loss": 0.1, "q_mean": 0.2, "updates": 3}  # fmt: skip
        return Carry(ts, c.k + 1), m

    def make_train(benv, cfg):
        z = {"w": np.zeros(2)}
        return (lambda key: Carry(TS(z, z, z, np.asarray(0), np.asarray(0)), 0)), interval

    monkeypatch.setattr(td3, "make_train", make_train)
    monkeypatch.setattr(env_lib, "ClutterEnv", lambda cfg: None)
    monkeypatch.setattr(env_lib, "BatchedEnv", lambda env, n: None)
    args, cfg = repro.parse(["--window", "4", "--target", "0.9"])
    curves = []
    *_, summary, _ = repro.train_runs(
        "main", cfg.env, cfg.td3, [None], [0.5], 1e9, 40, args, curves
    )
    got = [c["completion_policy"] for c in curves]
    # 3/3 spans 3 < 4 episodes; then (3, 3) + (2, 1) = 4/5; then (4, 4) alone spans 4: 1.0.
    assert math.isnan(got[0]) and got[1:] == [1.0, 0.8, 1.0]
    assert [c["completion"] for c in curves] == [0.5] * 4  # 2 of 4 every interval
    assert summary[0]["crossed_target_pushes"] == 40 and summary[0]["pushes"] == 40
