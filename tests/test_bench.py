"""bench/run.py's helpers, without compiling an env: the CPU baselines do the same work as the
JAX side (set-points per physics step, ray-cast height maps), the host replay buffer, the levers
stage's variants, the report from a small fake results file (strict JSON), and the command
line's bad-input handling."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import math
import pathlib
import sys

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_clutter import primitives as prim
from mjx_clutter import scene
from mjx_clutter.config import EnvConfig

BENCH = pathlib.Path(__file__).resolve().parent.parent / "bench"
sys.path.insert(0, str(BENCH))

import bench_cpu  # noqa: E402
import bench_report  # noqa: E402

CFG = EnvConfig()


def test_schedule_ctrl_matches_rollout_setpoints():
    """The numpy set-points fed to mujoco.rollout equal those prim.rollout applies at every step
    (push, grasp and park schedules, batched)."""
    n = CFG.decision_steps

    @jax.jit
    def schedules_and_setpoints():
        h = jnp.zeros((288, 288)).at[100:140, 100:140].set(0.04)
        scheds = [
            prim.push_schedule(jnp.array([0.3, -0.2, 0.5, 0.25]), h, CFG),
            prim.push_schedule(jnp.array([-0.9, 0.7, -0.5, -1.0]), h, CFG),
            prim.grasp_schedule(jnp.array([0.02, -0.05]), jnp.array(0.4), 0.04, 0.02, CFG),
            prim.park_schedule(),
        ]
        batch = jax.tree.map(lambda *x: jnp.stack(x), *scheds)
        frac = (jnp.arange(n, dtype=jnp.float32) + 1.0) / n
        return batch, jax.vmap(lambda s: jax.vmap(lambda f: prim.setpoint(s, f))(frac))(batch)

    batch, want = schedules_and_setpoints()
    got = bench_cpu.schedule_ctrl(np.asarray(batch.times), np.asarray(batch.values), n)
    assert got.shape == (4, n, 5)
    np.testing.assert_allclose(got, np.asarray(want), atol=2e-6)


def test_initial_state_places_gripper():
    m = scene.build_model(CFG.scene)
    d = mujoco.MjData(m)
    qpos = np.tile(d.qpos, (2, 1))
    qvel = np.ones((2, m.nv))
    first = np.array([[0.1, -0.1, 0.2, 0.3, 0.02], [0.0, 0.0, 0.7, 0.0, 0.0]])
    st = bench_cpu.initial_states(m, qpos, qvel, first)
    assert bench_cpu.GRIPPER_NQ == scene.GRIPPER_NQ
    # FULLPHYSICS: time, then qpos, then qvel.
    q, v = st[:, 1 : 1 + m.nq], st[:, 1 + m.nq : 1 + m.nq + m.nv]
    np.testing.assert_allclose(q[0, :6], [0.1, -0.1, 0.2, 0.3, 0.02, 0.02])
    np.testing.assert_array_equal(v[:, :6], 0.0)
    np.testing.assert_array_equal(v[:, 6:], 1.0)


def test_c_height_map_equals_vertical_mj_ray():
    """mj_multiRay from far above, parked blocks hidden, gives the orthographic heights of
    vertical mj_ray calls (which tests/test_render.py ties to the JAX renderer)."""
    m = scene.build_model(CFG.scene)
    lay = scene.layout(m, CFG.scene)
    d = mujoco.MjData(m)
    objs = scene.fixed_arrangement("test2", CFG.scene)[:6]  # two slots stay parked
    q = scene.arrangement_qpos(objs, lay, CFG.scene)
    d.qpos[: scene.GRIPPER_NQ] = scene.GRIPPER_PARK
    for i in range(lay.n_blocks):
        d.qpos[lay.block_qadr[i] : lay.block_qadr[i] + 7] = q[i]
    mujoco.mj_kinematics(m, d)
    parked = q[:, 2] > 0.5
    assert parked.any()
    d.geom_xpos[lay.block_geom[parked]] = bench_cpu.HIDDEN_XPOS
    res, size = 84, CFG.render.table_size
    group = np.array([1, 1, 0, 0, 0, 0], np.uint8)
    h = bench_cpu.c_height_map(m, d, bench_cpu.ray_directions(res, size), res, group)
    c = -size / 2 + (np.arange(res) + 0.5) * size / res
    gid = np.zeros(1, np.int32)
    z0 = CFG.render.ray_origin_z
    down = np.array([0.0, 0.0, -1.0])
    ray = lambda x, y: z0 - mujoco.mj_ray(m, d, np.array([x, y, z0]), down, group, 1, -1, gid)  # noqa: E731
    want = np.array([[ray(x, y) for x in c] for y in -c])
    assert want.max() > 0.03  # blocks are seen
    np.testing.assert_allclose(h, want, atol=1e-9)


def test_host_replay_wraps_and_samples_filled_rows(bench_script):
    run = bench_script("run")
    buf = run.HostReplay(5, (2, 2, 1), 4)
    for k in range(3):
        rows = {
            "obs": np.full((3, 2, 2, 1), k, np.float32),
            "action": np.full((3, 4), k, np.float32),
            "reward": np.arange(3, dtype=np.float32) + 10 * k,
            "next_obs": np.zeros((3, 2, 2, 1), np.float32),
            "done": np.zeros(3, bool),
        }
        assert buf.add(np.array([True, False, True]), **rows) == 2
    assert buf.size == 5 and buf.pos == 1
    np.testing.assert_array_equal(buf.data["reward"], [22, 2, 10, 12, 20])  # oldest overwritten
    s = buf.sample(64)
    assert set(s["reward"].tolist()) <= {22, 2, 10, 12, 20}


def _fake_results() -> dict:
    t = lambda s: {"median_s": s, "times_s": [s, s]}  # noqa: E731
    run = {
        "date": "2026-12-14",
        "device": "NVIDIA H200",
        "platform": "gpu",
        "jax": "0.11.2",
        "mujoco": "4.0.1",
        "mujoco_mjx": "3.17.0",
        "python": "3.11",
        "cpu_threads": 16,
        "baseline_threads": 16,
        "xla_flags": "",
        "argv": [],
    }
    comp = {"worlds": 4096, "lower_s": 1.0, "compile_s": 100.0, "cache_hit": False}
    comp["bytes"] = {"arguments": 1, "outputs": 1, "temp": 2**30, "alias": 0, "total": 2**31}
    return {
        "format": 1,
        "quick": False,
        "runs": {"r1": run, "r0": dict(run, device="NVIDIA H100 80GB HBM3")},
        "stages": {
            "physics": {
                "run": "r1",
                "steps": 160,
                "worlds": {"1024": t(0.2), "4096": t(0.3)},
                "c": {
                    "steps_per_s": 190e3,
                    "one_thread_steps_per_s": 20e3,
                    "threads": 16,
                    "worlds": 1024,
                    "times_s": [1.0],
                },
                "compile": {"physics@4096": comp},
            },
            "env": {
                "run": "r1",
                "worlds": {
                    "1024": t(0.2),
                    "4096": {
                        **t(0.5),
                        "parts": {
                            "physics": t(0.3),
                            "render288": t(2.8e-3),
                            "render84": t(1e-3),
                            "detect": t(0.015),
                        },
                    },
                },
                "cpu": {
                    "worlds": 256,
                    "procs": 16,
                    "wall_s": 0.4,
                    "decisions_per_s": 640.0,
                    "per_decision_s": {"physics": 8e-3, "rays": 1e-2, "detect": 2e-3},
                    "found_fraction": 0.5,
                    "ours_found_fraction": 0.55,
                },
                "compile": {"env_step@4096": dict(comp, cache_hit=True)},
                "peak_bytes_in_use": 2**33,
                "peak_worlds": 4096,
            },
            "detect": {"run": "r1", "worlds": {"1024": t(0.01), "4096": t(0.015)}},
            "depth": {
                "run": "r1",
                "worlds": {
                    "1024": {"r84": t(3e-4), "r288": t(1.4e-3)},
                    "4096": {"r84": t(1e-3), "r288": t(2.8e-3)},
                },
                "mjx_ray_84": {"worlds": 4096, **t(1.1e-2)},
                "mjx_ray_288": {"worlds": 1024, **t(2.9e-2)},
            },
            "policy": {
                "run": "r1",
                "batch": 4096,
                "batch_t": t(8e-4),
                "single_t": t(2e-4),
                "variants": {"space_to_depth": {**t(1.6e-3), "max_abs_action_diff": 1e-7}},
            },
            "train": {
                "run": "r0",
                "steps_per_interval": 4,
                "worlds": {
                    str(n): {
                        "interval_s": 4 * s,
                        "decisions_per_s": n / s,
                        "pushes_per_s": n / s / 2,
                        "updates_per_s": n / s / 8,
                    }
                    for n, s in ((1024, 0.3), (4096, 0.9))
                },
            },
            "levers": {
                "run": "r1",
                "batch": 4096,
                "variants": {
                    "default": {**t(2.0), "steps_per_s": 327e3, "deepest_m": -1e-3, "finite": True},
                    "noise": {
                        **t(2.0),
                        "steps_per_s": 327e3,
                        "deepest_m": -1e-3,
                        "finite": True,
                        "block_diff_mm": {"median": 0.0, "p90": 5.9},
                    },
                    # A diverged variant: strict JSON holds its NaN depth as null.
                    "timestep 10 ms": {
                        **t(1.0),
                        "steps_per_s": 327e3,
                        "deepest_m": None,
                        "finite": False,
                        "block_diff_mm": {"median": None, "p90": None},
                    },
                },
            },
            "runs": {
                "run": "r0",
                "runs": 9,
                "images": 256,
                "batch": 128,
                "update_vmap": t(0.047),
                "update_map": t(0.06),
                "update_one": t(0.005),
                "act_vmap": t(4e-3),
                "act_map": t(5e-3),
                "act_one": t(4e-4),
                "update_max_diff": 6.5e-6,
                "act_max_diff": 0.0,
            },
            "cleanrl": {
                "run": "r0",
                "worlds": {
                    "1024": {
                        "steps": 12,
                        "wall_s": 6.0,
                        "decisions_per_s": 2048.0,
                        "pushes_per_s": 1000.0,
                        "updates_per_s": 250.0,
                    }
                },
            },
        },
    }


def test_report_rows_targets_and_markers(tmp_path):
    res = _fake_results()
    rows = {(r["stage"], str(r["batch"])): r for r in bench_report.rows(res)}
    assert rows[("depth 84x84", "4096")]["met"]  # 11x
    assert rows[("depth 288x288", "4096")]["target"] == ">= 10x; fits"
    phys = rows[("physics, one push (160 steps)", "4096")]
    assert phys["met"] and phys["ratio"] == pytest.approx(4096 * 160 / 0.3 / 190e3)
    assert not rows[("physics, one push (160 steps)", "1024")]["met"]  # 4.3x, but 819k steps/s
    assert rows[("grasp detect 288x288", "4096")]["met"]  # 273k maps/s; 102k at 1024
    assert not rows[("grasp detect 288x288", "1024")]["met"]
    assert rows[("policy inference", "4096")]["met"]
    s2d = rows[("policy inference [space_to_depth]", "4096")]
    assert not s2d["met"] and s2d["ratio"] == pytest.approx(0.5)  # twice the default's time
    assert rows[("env decision (physics + render + detect)", "4096")]["ratio"] == pytest.approx(
        4096 / 0.5 / 640
    )
    assert not rows[("training", "1024")]["met"]  # 1.67x CleanRL
    cpp = rows[("training, cost per push", "1024 -> 4096")]
    assert cpp["ratio"] == pytest.approx(0.75) and "(pushes 50% -> 50% of decisions)" in cpp["ours"]
    cpd = rows[("training, cost per decision", "1024 -> 4096")]
    assert cpd["ratio"] == pytest.approx((0.9 / 4096) / (0.3 / 1024)) and cpd["met"]
    split = {r["worlds"]: r for r in bench_report.split(res)}
    assert split[4096]["other"] == pytest.approx(0.5 - 0.3 - 3.8e-3 - 0.015)
    assert "learning" not in split[4096]  # train (H100) and env (H200) times are not mixed
    res["runs"]["r0"]["device"] = res["runs"]["r1"]["device"]
    split = {r["worlds"]: r for r in bench_report.split(res)}
    assert split[4096]["learning"] == pytest.approx(0.9 - 0.5)
    res["runs"]["r0"]["device"] = "NVIDIA H100 80GB HBM3"
    res["stages"]["train"]["worlds"]["4096"]["run"] = "r1"  # a later call on another card
    stages = {r["stage"] for r in bench_report.rows(res)}
    assert "training, cost per push" not in stages  # no two batches timed on one card
    del res["stages"]["train"]["worlds"]["4096"]["run"]

    md = tmp_path / "PERFORMANCE.md"
    B, E = bench_report.BEGIN, bench_report.END
    md.write_text(f"# Perf\n\nintro\n\n{B}\nold table\n{E}\n\n## Prose\nkept\n")
    bench_report.write_markdown(md, bench_report.render(res, "plot.png"))
    text = md.read_text()
    assert "old table" not in text and "intro" in text and "## Prose\nkept" in text
    assert text.count(bench_report.BEGIN) == 1 and "| stage | batch | ours |" in text
    assert "missed" in text and "persistent cache hit" in text and "NVIDIA H100" in text
    # The levers and runs stages' tables.
    assert "### Physics levers (4096 worlds, NVIDIA H200)" in text
    assert "| noise | 2.00 s | 327,000 | 1.00x | 1.00 mm | 0.00 / 5.90 |" in text
    assert (
        "| timestep 10 ms | 1.00 s | 327,000 | 2.00x | - | diverged: positions not finite |" in text
    )
    assert "| update | 47 ms | 60 ms | 45 ms | 6.5e-06 |" in text
    assert bench_report.plot(res, tmp_path / "plot.png")
    assert (tmp_path / "plot.png").read_bytes()[:4] == b"\x89PNG"


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, bench_script):
    run = bench_script("run")
    out = tmp_path / "r.md"
    for argv in (
        ["--stages", "physics,warp"],
        ["--worlds", "1024,-4"],
        ["--train-worlds", "0"],
        ["--cpu-worlds", "0"],
        ["--levers", "ls_iterations 8,warp"],
        ["--runs", "0"],
        ["--report-only", "--json", str(tmp_path / "none.json")],
    ):
        with pytest.raises(SystemExit) as e:
            run.main([*argv, "--out", str(out), "--json", str(tmp_path / "none.json")])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "error:" in err
    assert not any(tmp_path.iterdir())


def test_report_only_regenerates_from_json(tmp_path, bench_script):
    run = bench_script("run")
    j = tmp_path / "bench.json"
    j.write_text(json.dumps(_fake_results()))
    assert run.main(["--report-only", "--json", str(j), "--out", str(tmp_path / "p.md")]) == 0
    assert "| env decision" in (tmp_path / "p.md").read_text()
    assert (tmp_path / "bench_scaling.png").exists()


def test_run_record_writes_checkout_paths_relative(bench_script):
    """The committed results file names paths inside the checkout relative to it, others as
    given."""
    run = bench_script("run")
    assert run._relative(str(run.ROOT / "docs" / "bench.json")) == "docs/bench.json"
    assert run._relative("docs/bench.json") == "docs/bench.json"
    assert run._relative("/elsewhere/bench.json") == "/elsewhere/bench.json"
    assert run._relative("--stages") == "--stages"


def test_report_tolerates_incomplete_stages():
    res = _fake_results()
    res["stages"]["env"] = {"run": "r1", "error": "XlaRuntimeError: RESOURCE_EXHAUSTED"}
    del res["stages"]["physics"]["c"]
    del res["stages"]["detect"]["worlds"]["4096"]["median_s"]
    text = bench_report.render(res)
    assert "| env: error |" in text and "RESOURCE_EXHAUSTED" in text
    assert "| detect: error |" in text and "incomplete results" in text
    assert "| physics, one push (160 steps) | 4096 |" in text


def test_merge_keeps_batches_a_later_call_did_not_measure():
    t = {"median_s": 1.0, "times_s": [1.0]}
    old = {
        "run": "a",
        "worlds": {"256": dict(t), "1024": dict(t)},
        "compile": {"x@256": {}, "renamed@1024": {}},
    }
    new = {"worlds": {"1024": {"median_s": 0.5, "times_s": [0.5]}}, "compile": {"x@1024": {}}}
    m = bench_report.merge_stage(old, new, "b")
    # 1024 measured again: its records are the new call's alone (no stale "renamed@1024").
    assert m["run"] == "b" and set(m["compile"]) == {"x@256", "x@1024"}
    assert m["worlds"]["256"]["run"] == "a" and m["worlds"]["1024"] == {**new["worlds"]["1024"]}
    assert m["worlds"]["1024"]["run"] == "b"
    failed = bench_report.merge_stage(m, {"error": "cut", "compile": {}}, "c")
    assert failed["run"] == "b" and failed["last_error"] == "cut"
    res = {"runs": {}, "stages": {"train": m}}
    assert bench_report.used_runs(res) == {"a": ["train"], "b": ["train"]}


def test_levers_variants_differ_where_they_say(bench_script):
    """Every levers variant is a valid scene/env config that differs from the defaults in its
    named fields alone and keeps the decision's duration (0.8 s)."""
    run = bench_script("run")
    base = EnvConfig()
    for name, ov in run.LEVERS.items():
        sc, env = run.lever_configs(ov)
        changed = {k for k, v in dataclasses.asdict(sc).items() if v != getattr(base.scene, k)}
        changed |= {k for k in run.LEVER_ENV_FIELDS if getattr(env, k) != getattr(base, k)}
        assert changed == set(ov) and env.scene == sc and "," not in name, name
        assert env.decision_steps * sc.timestep == pytest.approx(0.8), name
    a = run.parse_args(["--stages", "runs,levers", "--levers", "CG solver"])
    assert a.stage_list == ["levers", "runs"] and a.lever_list == ["CG solver"]
    assert run.parse_args([]).stage_list == list(run.DEFAULT_STAGES)  # levers, runs: when named


def test_results_file_is_strict_json(tmp_path):
    """NaN and inf figures are written as null (`metrics.write_json`), never as bare NaN."""
    res = _fake_results()
    res["stages"]["physics"]["worlds"]["1024"]["median_s"] = math.nan
    res["stages"]["policy"]["variants"]["space_to_depth"]["max_abs_action_diff"] = math.inf
    path = tmp_path / "bench.json"
    bench_report.save(res, path)
    text = path.read_text()
    assert "NaN" not in text and "Infinity" not in text
    back = json.loads(text)
    assert back["stages"]["physics"]["worlds"]["1024"]["median_s"] is None
    assert back["stages"]["policy"]["variants"]["space_to_depth"]["max_abs_action_diff"] is None


def _with_warp(res: dict) -> dict:
    """The fake results with warp figures beside jax's in the physics, env and train stages."""
    t = lambda s: {"median_s": s, "times_s": [s, s]}  # noqa: E731
    S = res["stages"]
    for name in ("physics", "env", "train"):
        S[name]["backends"] = ["jax", "warp"]
        S[name]["run"] = "r1"
    res["runs"]["r1"]["warp"] = "1.20.0"
    S["physics"]["worlds"]["4096"]["warp"] = {**t(0.05), "graph_alone": {"steps_per_s": 2e7}}
    S["physics"]["worlds"]["1024"]["warp"] = {"error": "RuntimeError: out of memory"}
    S["env"]["worlds"]["4096"]["warp"] = {
        **t(0.25),
        "parts": {
            "physics": t(0.05),
            "render288": t(2.8e-3),
            "render84": t(1e-3),
            "detect": t(0.015),
        },
    }
    for n, v in S["train"]["worlds"].items():
        v.pop("run", None)
        v["updates_per_interval"] = 4 * int(n) / 8 * 0.3
        v["warp"] = {**v, "interval_s": v["interval_s"] / 2, "pushes_per_s": v["pushes_per_s"] * 2}
        v["learner"] = {"update": {**t(1e-3), "scan": 16}, "explore": t(2e-3)}
    return res


def test_report_backends_ratios_and_profile():
    """Per-backend tables: a column per backend, warp/jax, warp/C, warp/CPU and jax/CPU ratios;
    the decision and interval profile names its bound; a failed backend is an error row."""
    res = _with_warp(_fake_results())
    tabs = {title.split(" (")[0]: (head, rows) for title, head, rows in bench_report.tables(res)}
    head, rows = tabs["Physics, one push"]
    row = dict(zip(head, rows[1], strict=True))  # 4096 worlds
    assert row["warp/jax"] == "6.0x" and row["warp steps/s"] == "13,110,000"
    assert row["warp/C"] == f"{4096 * 160 / 0.05 / 190e3:.1f}x" and row["jax/C"] == "11.5x"
    assert dict(zip(head, rows[0], strict=True))["warp steps/s"] == "n/a"  # failed at 1024
    head, rows = tabs["Env decisions"]
    row = dict(zip(head, rows[1], strict=True))
    assert row["warp/jax"] == "2.0x" and row["warp/CPU pipeline"] == f"{4096 / 0.25 / 640:.1f}x"
    assert row["jax/CPU pipeline"] == f"{4096 / 0.5 / 640:.1f}x"
    head, rows = tabs["Training"]
    assert dict(zip(head, rows[0], strict=True))["warp/jax (pushes/s)"] == "2.0x"
    prof = {(r["backend"], r["worlds"]): r for r in bench_report.split(res)}
    assert prof[("jax", 4096)]["bound"] == "physics"
    w = prof[("warp", 4096)]
    assert w["learning"] == pytest.approx(4 * 0.9 / 2 / 4 - 0.25)  # interval per decision - env
    assert w["update"] == pytest.approx(4 * 4096 / 8 * 0.3 / 4 * 1e-3)
    assert w["bound"] == max(
        ("physics", "render", "detect", "other", "update", "act", "learning_other"),
        key=lambda k: w[k],
    )
    text = bench_report.render(res)
    assert "warp-lang 1.20.0" in text and "| physics, one push (160 steps) [warp] | 4096 |" in text
    assert "| physics [warp]: error | 1024 | RuntimeError: out of memory |" in text
    assert "### Physics backends and where a decision's time goes" in text
    assert "| backend | worlds | env decision | physics |" in text
    lines = bench_report.profile_text(res, "train")
    assert lines[0].startswith("Training") and any("bound" in ln for ln in lines)
    # The warp rows are judged by MuJoCo Warp's targets: ratios to jax measured in the same call.
    met = {(r["stage"], r["batch"]): r["met"] for r in bench_report.rows(res)}
    env = "env decision (physics + render + detect)"
    assert met[(env, 4096)] is True and met[(env + " [warp]", 4096)] is True  # 12.8x, 25.6x
    assert met[("training [warp]", 4096)] is False  # 2.0x jax
    phys = [r for r in bench_report.rows(res) if r["stage"].endswith("[warp]")][0]
    assert phys["met"] and phys["target"] == ">= 1.5M steps/s, >= 6x jax and >= 3.5x C"
    v = res["stages"]["physics"]["worlds"]["4096"]["warp"]
    v["median_s"] *= 1.01  # 5.94x jax: missed
    phys = [r for r in bench_report.rows(res) if r["stage"].endswith("[warp]")][0]
    assert phys["met"] is False
    # An update timed one call at a time (older results) also timed its dispatch: no split.
    res["stages"]["train"]["worlds"]["4096"]["learner"]["update"].pop("scan")
    w = {(r["backend"], r["worlds"]): r for r in bench_report.split(res)}[("warp", 4096)]
    assert "update" not in w and w["bound"] == max(
        ("physics", "render", "detect", "other", "learning"), key=lambda k: w[k]
    )
    assert "training, per decision (MuJoCo Warp)" in bench_report.series(res)


def test_physics_flag(bench_script, capsys):
    """--physics takes jax and warp in a fixed order; anything else exits 2 in one line."""
    run = bench_script("run")
    assert run.parse_args(["--physics", "jax"]).physics_list == ["jax"]
    for argv in (["--physics", "bullet"], ["--physics", ","]):
        with pytest.raises(SystemExit) as e:
            run.parse_args(argv)
        assert e.value.code == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "--physics" in err


def _quick(run, tmp_path, physics: str, stages: str) -> dict:
    j = tmp_path / "bench.json"
    argv = ["--quick", "--physics", physics, "--stages", stages, "--reps", "1"]
    assert (
        run.main([*argv, "--train-reps", "1", "--json", str(j), "--out", str(tmp_path / "p.md")])
        == 0
    )
    return json.loads(j.read_text())


def test_quick_jax_physics_keys(tmp_path, bench_script):
    """`--quick --physics jax` on the CPU: the physics stage's figures where the report reads
    them, the backends listed, MuJoCo C's agreement per backend."""
    res = _quick(bench_script("run"), tmp_path, "jax", "physics")
    p = res["stages"]["physics"]
    assert p["backends"] == ["jax"] and "error" not in p
    assert {"median_s", "times_s", "run"} <= set(p["worlds"]["4"]) and "warp" not in p["worlds"][
        "4"
    ]
    assert set(p["c"]["by_backend"]) == {"jax"} and "block_diff_m" in p["c"]
    assert "| physics, one push (160 steps) | 4 |" in (tmp_path / "p.md").read_text()


@pytest.mark.slow
def test_quick_jax_env_train_keys(tmp_path, bench_script):
    """`--quick --physics jax` env and train stages (about 4 minutes cold on 2 cores): the
    decision's parts, the CPU pipeline, the learner's parts and the profile."""
    res = _quick(bench_script("run"), tmp_path, "jax", "env,train")
    e, t = res["stages"]["env"], res["stages"]["train"]
    assert "error" not in e and "error" not in t
    assert set(e["worlds"]["4"]["parts"]) == {"physics", "render288", "render84", "detect"}
    assert e["cpu"]["decisions_per_s"] > 0
    v = t["worlds"]["4"]
    assert {"interval_s", "pushes_per_s", "updates_per_interval", "learner"} <= set(v)
    assert set(v["learner"]) == {"update", "explore"}
    assert bench_report.split(res)[0]["bound"]


@pytest.mark.slow  # 66 s on two cores; CI's warp parity tests are tests/test_warp.py
@pytest.mark.skipif(not importlib.util.find_spec("warp"), reason="warp is not installed")
def test_quick_warp_physics_keys(tmp_path, bench_script):
    """`--quick --physics jax,warp` physics stage on warp's CPU device (MuJoCo Warp's kernels
    compile in about 90 s the first time): warp's figures beside jax's, and their ratios."""
    res = _quick(bench_script("run"), tmp_path, "jax,warp", "physics")
    p = res["stages"]["physics"]
    w = p["worlds"]["4"]["warp"]
    assert "error" not in w and w["median_s"] > 0 and w["overflow_worlds"] == 0
    assert set(p["c"]["by_backend"]) == {"jax", "warp"}
    assert "warp_rollout@4" in p["compile"] and "physics[warp]@4" in p["compile"]
    text = (tmp_path / "p.md").read_text()
    assert "| physics, one push (160 steps) [warp] | 4 |" in text and "warp/jax" in text
