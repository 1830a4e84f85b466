"""train.py end to end: bad input, the generated command line, checkpoints, and kills at
several points (inside a save, between a save and the CSV write, during an interval) that lose
nothing. The training runs are train.py subprocesses, as users start them; the runs that must
stop at a check (exit 2) call its main() in this process. (eval.py on a train.py checkpoint is
in test_eval.py.)"""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_clutter import checkpoint as ckpt
from mjx_clutter import metrics

ROOT = Path(__file__).resolve().parent.parent
PUSHES = "16"
# The paper's method (its programs compile fastest) on test1's tight packs, where most decisions
# are pushes: 2 worlds, 4 decisions an interval, a checkpoint after every interval (about 5
# pushes each), 4 intervals. The replay turned by the table's symmetries: a resumed run must
# draw the same turns.
TINY = [
    "--preset", "paper", "--scenario", "test1", "--num-envs", "2", "--total-pushes", PUSHES,
    "--warmup-pushes", "8", "--batch-size", "8", "--buffer-size", "64",
    "--checkpoint-every", "1", "--steps-per-interval", "4", "--seed", "3",
    "--trunk-channels", "8,16", "--hidden", "32", "--augment", "d4", "--max-decisions", "6",
    "--validate-every", "8", "--validate-episodes", "1",
]  # fmt: skip
RUN_CONFIGS = ("config.json", "env_config.json", "chooser.json")
TIMING = {"pushes_per_s", "decisions_per_s", "seconds", "wall_s"}


def train(*args, env=None, check=True):
    return subprocess.run(
        [sys.executable, str(ROOT / "tests" / "kill_train.py"), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=check,
        timeout=900,
        env={**os.environ, **(env or {})},
    )


def rows(workdir):
    with open(Path(workdir) / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


def tb_scalars(workdir) -> dict[str, set[int]]:
    """{tag: steps} of every scalar in a run's TensorBoard event files."""
    from tensorboardX.proto import event_pb2

    out: dict[str, set[int]] = {}
    for path in (Path(workdir) / "tb").glob("events.*"):
        data = path.read_bytes()
        i = 0
        while i + 12 <= len(data):
            n = int.from_bytes(data[i : i + 8], "little")
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            for v in ev.summary.value:
                out.setdefault(v.tag, set()).add(ev.step)
            i += 12 + n + 4
    return out


def test_scalars_are_on_disk_when_flush_returns(tmp_path):
    """metrics.Scalars.flush leaves every added scalar in the file with the writer still open
    (what a kill right after a checkpoint finds); a resumed writer marks its purge step."""
    from tensorboardX.proto import event_pb2

    tb = metrics.Scalars(tmp_path / "tb")
    for step in range(1, 40):
        for tag in ("pushes", "critic_loss"):
            tb.add(tag, step * 0.5, step)
    tb.flush()
    assert tb_scalars(tmp_path) == {t: set(range(1, 40)) for t in ("pushes", "critic_loss")}
    metrics.Scalars(tmp_path / "tb", purge_step=7).flush()
    starts = []
    for path in (tmp_path / "tb").glob("events.*"):
        data, i = path.read_bytes(), 0
        while i + 12 <= len(data):
            n = int.from_bytes(data[i : i + 8], "little")
            ev = event_pb2.Event.FromString(data[i + 12 : i + 12 + n])
            if ev.session_log.status == event_pb2.SessionLog.START:
                starts.append(ev.step)
            i += 12 + n + 4
    assert starts == [7]


@pytest.mark.parametrize(
    "args,why",
    [
        (["--num-envs", "0"], "--num-envs: must be >= 1"),
        (["--total-pushes", "-5"], "--total-pushes"),
        (["--input", "lidar"], "--input"),
        (["--pack-fraction", "-0.1"], "--pack-fraction"),
        (["--env.scene.n-blocks", "17"], "--env.scene.n-blocks"),
        (["--td3.tau", "0"], "--td3.tau"),
        (["--decision-steps", "0"], "--decision-steps"),
        (["--push-zone", "0"], "--push-zone"),
        (
            ["--num-envs", "100", "--buffer-size", "64", "--batch-size", "8"],
            "--buffer-size 64 must be >= --num-envs",
        ),
        (["--buffer-size", "64"], "--buffer-size: must be >= --batch-size"),
        (["--resume"], "no intact checkpoint"),
        (["--resume", "--overwrite"], "exclude each other"),
        (["--checkpoint-every", "-1"], "--checkpoint-every"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, why):
    import train as train_cli

    wd = tmp_path / "run"
    assert train_cli.main(["--workdir", str(wd), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and err[0].startswith("error: "), err
    assert not wd.exists()


def test_workdir_that_is_a_file_exits_2(tmp_path, capsys):
    import train as train_cli

    f = tmp_path / "afile"
    f.write_text("keep")
    assert train_cli.main(["--workdir", str(f)]) == 2
    assert "not a folder" in capsys.readouterr().err and f.read_text() == "keep"


def test_worlds_beyond_memory_exit_2_before_allocating(tmp_path, capsys):
    """A billion worlds: the estimate refuses them in one line, in seconds (eval_shape)."""
    import train as train_cli

    t0 = time.perf_counter()
    argv = ["--workdir", str(tmp_path / "big"), "--num-envs", "1000000000",
            "--buffer-size", "1000000000"]  # fmt: skip
    assert train_cli.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "GiB" in err[0] and "--buffer-size" in err[0], err
    assert time.perf_counter() - t0 < 120 and not (tmp_path / "big").exists()


def test_folder_of_another_run_is_refused_unless_overwrite(tmp_path):
    import train as train_cli

    wd = tmp_path / "other"
    wd.mkdir()
    (wd / "config.json").write_text("{}")
    (wd / "metrics.csv").write_text("interval\n")
    why = train_cli.check_run_folder(wd, train_cli.Args(workdir=str(wd)))
    assert "--resume" in why and "--overwrite" in why and "config.json" in why
    assert train_cli.check_run_folder(wd, train_cli.Args(workdir=str(wd), overwrite=True)) is None
    (tmp_path / "empty").mkdir()
    assert train_cli.check_run_folder(tmp_path / "empty", train_cli.Args()) is None


def test_default_is_the_recommended_recipe_and_flags_override(capsys):
    """No flag: config.PRESETS["recommended"] field by field; --preset paper: the dataclass
    defaults; a flag overrides its preset value wherever it stands; an unknown preset exits 2."""
    import train as train_cli
    from mjx_clutter import cli
    from mjx_clutter.config import PRESETS, Config

    cl = train_cli.command_line()
    cfg = train_cli.build_config(cl, *cl.parse([])[1:])
    for path, value in PRESETS["recommended"].items():
        part, name = path.split(".")
        assert getattr(getattr(cfg, part), name) == value, path
    assert cfg.td3.critic_patch_zone == cfg.env.push_zone == 1.0
    assert cfg.chooser.select == 64
    paper = train_cli.build_config(cl, *cl.parse(["--preset", "paper"])[1:])
    assert paper == cli.apply(Config(), {"td3.critic_patch_zone": Config().env.push_zone})
    for argv in (["--push-zone", "0.8", "--preset", "recommended"],
                 ["--preset", "recommended", "--env.push-zone", "0.8"]):  # fmt: skip
        cfg = train_cli.build_config(cl, *cl.parse(argv)[1:])
        assert cfg.env.push_zone == 0.8 and cfg.env.pack_fraction == 0.5
    with pytest.raises(SystemExit) as e:
        cl.parse(["--preset", "fastest"])
    assert e.value.code == 2 and "--preset" in capsys.readouterr().err


def test_help_comes_from_the_dataclasses():
    """Every config field is a flag with its field doc as help, none written by hand; at most
    30 flags outside the config groups."""
    import dataclasses

    import train as train_cli
    from mjx_clutter import cli
    from mjx_clutter.config import EnvConfig, TD3Config

    text = train_cli.command_line().p.format_help()
    top = text.split("\nenv (EnvConfig)")[0]
    assert top.count("\n  --") <= 30
    for cls, prefix in ((TD3Config, "td3"), (EnvConfig, "env")):
        docs = cli.field_docs(cls)
        for f in dataclasses.fields(cls):
            if f.name in ("scene", "render", "grasp"):
                continue
            assert f"--{prefix}.{f.name.replace('_', '-')}" in text, f.name
            assert docs[f.name].split()[0] in text


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """An uninterrupted run, and the same run killed three times and resumed: inside its second
    save (before the manifest), beside a save a kill left half-written, between a save and its
    CSV write, and during an interval."""
    base = tmp_path_factory.mktemp("train")
    # A compile cache of these runs alone (the flag overrides the suite's cache).
    cache = ("--compile-cache", str(base / "cache"), "--checkpoint-every", "1")
    ref = base / "ref"
    train("--workdir", str(ref), *TINY, *cache)
    killed = base / "killed"
    out = {}
    p = train("--workdir", str(killed), *TINY, *cache, env={"KILL_AT": "manifest:2"}, check=False)
    out["manifest"] = (p.returncode, sorted(os.listdir(killed)))
    (killed / "7.orbax-checkpoint-tmp-1").mkdir()  # what a kill inside orbax's write leaves
    p = train("--workdir", str(killed), "--resume", *cache, env={"KILL_AT": "csv:2"}, check=False)
    out["csv"] = (p.returncode, p.stderr)
    out["csv_rows"] = rows(killed)

    # During an interval: killed as soon as the resumed run saved a step beyond the restored one.
    def newest():
        return max((int(n) for n in os.listdir(killed) if n.isdigit()), default=0)

    start = newest()
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "--workdir", str(killed), "--resume", *cache],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    t0 = time.time()
    while newest() == start and proc.poll() is None and time.time() - t0 < 800:
        time.sleep(0.005)
    out["interval_running"] = proc.poll() is None
    proc.kill()
    proc.wait()
    resumed = train("--workdir", str(killed), "--resume", *cache)
    return ref, killed, out, resumed, base / "cache"


def test_checkpoint_holds_config_and_restores(runs):
    ref = runs[0]
    cfg = json.loads((ref / "config.json").read_text())
    assert cfg["num_envs"] == 2 and cfg["gamma"] == 0.5 and cfg["augment"] == "d4"
    assert json.loads((ref / "env_config.json").read_text())["input"] == "depth"
    assert json.loads((ref / "chooser.json").read_text()) == {"select": 0, "symmetries": "none"}
    pol = ckpt.restore_policy(str(ref), step=ckpt.latest_step(str(ref)))
    obs = np.zeros((3, 84, 84, 1), np.float32)
    a = np.asarray(pol.act(obs, jax.random.PRNGKey(0), 0.0))
    assert a.shape == (3, 4) and np.all(np.abs(a) <= 1)
    ts, _, _, _ = ckpt.restore(str(ref))
    jax.tree.map(np.testing.assert_array_equal, ts.actor_params, pol.params)
    r = rows(ref)
    assert int(float(r[-1]["pushes"])) >= int(PUSHES) and len(r) >= 3
    # Per interval: cleared / ended of that interval alone.
    for row in r:
        ended, cleared = float(row["episodes"]), float(row["cleared"])
        if ended:
            assert float(row["completion"]) == pytest.approx(cleared / ended)


def test_kills_lose_nothing(runs):
    """After the three kills the resumed run's rows, parameters and scalars are the
    uninterrupted run's; the half-written save was skipped (one warning line) and cleaned."""
    ref, killed, out, _, _ = runs
    assert out["manifest"][0] == -signal.SIGKILL
    assert out["csv"][0] == -signal.SIGKILL
    warn = [ln for ln in out["csv"][1].splitlines() if ln.startswith("warning: skipping")]
    assert len(warn) == 1 and "incomplete save" in warn[0]
    assert out["interval_running"], "the run ended before it could be killed"
    a, _, _, _ = ckpt.restore(str(ref))
    b, _, _, _ = ckpt.restore(str(killed))
    jax.tree.map(np.testing.assert_array_equal, a, b)  # every parameter, bit for bit
    assert rows(ref) == rows(killed)  # same metrics, timing columns aside
    want = {int(r["interval"]) for r in rows(ref)}
    for tag in ("pushes", "critic_loss"):
        assert want <= tb_scalars(killed)[tag], tag


def test_validation_keeps_the_best_policy(runs):
    """Validation rows at every 8 pushes and at the end, each set's rate a share of its one
    episode; best/ holds the first row of the highest score, and it is what restore_policy and
    export_policy take; the killed and resumed run kept the same best, bit for bit."""
    ref, killed = runs[0], runs[1]
    r = [row for row in rows(ref) if row["val_score"] != "nan"]
    assert len(r) >= 2 and r[-1]["pushes"] == rows(ref)[-1]["pushes"]
    sets = ("test1", "test2", "random", "packs")
    for row in r:
        rates = [float(row[f"val_{k}"]) for k in sets]
        assert set(rates) <= {0.0, 1.0}
        assert float(row["val_score"]) == pytest.approx(np.mean(rates))
    want = max(r, key=lambda row: float(row["val_score"]))
    best = ckpt.best_dir(str(ref))
    assert best == str(ref / "best") and ckpt.latest_step(best) == int(want["interval"])
    assert ckpt.best_row(str(ref))["val_score"] == float(want["val_score"])
    pol = ckpt.restore_policy(str(ref))
    assert pol.step == int(want["interval"]) and pol.chooser == ckpt.restore_chooser(str(ref))
    ts = ckpt.restore(str(ref))[0]
    kept = ckpt.restore_policy(str(killed))
    jax.tree.map(np.testing.assert_array_equal, pol.params, kept.params)
    assert kept.step == pol.step
    if pol.step != ckpt.latest_step(str(ref)):
        differs = jax.tree.map(lambda a, b: bool(np.any(a != b)), pol.params, ts.actor_params)
        assert any(jax.tree.leaves(differs))


def test_a_cut_best_save_is_skipped_and_cleared(runs, tmp_path):
    """A best/ step that a kill left without its manifest is passed over by restore_policy and
    removed by the next save_best, which keeps one whole step."""
    ref = runs[0]
    work = tmp_path / "run"
    shutil.copytree(ref / "best", work / "best")
    kept = ckpt.latest_step(str(work / "best"))
    cut = work / "best" / str(kept + 50)
    shutil.copytree(work / "best" / str(kept), cut)
    (cut / "sha256.json").unlink()
    assert ckpt.restore_policy(str(work)).step == kept
    ts, cfg, _, _ = ckpt.restore(str(ref))
    row = {"val_score": 1.0}
    env_cfg, chooser = ckpt.restore_env_config(str(ref)), ckpt.restore_chooser(str(ref))
    ckpt.save_best(
        str(work), kept + 60, ts, cfg, env_cfg, obs_shape=(84, 84, 1), chooser=chooser, row=row
    )
    assert sorted(os.listdir(work / "best")) == sorted([str(kept + 60), *RUN_CONFIGS])
    assert ckpt.best_row(str(work)) == row and ckpt.restore_policy(str(work)).step == kept + 60


def test_compile_is_announced_and_timed_apart(runs):
    """A line says the program is compiling before the wait, and the progress bar starts after
    the compile, so its rate and ETA are the training's alone."""
    err = runs[3].stderr
    assert "compiling the training program" in err and "compiled in" in err
    assert err.index("compiled in") < err.index("train:")


def test_retention_and_no_partial_saves_after_resumes(runs):
    killed = runs[1]
    names = os.listdir(killed)
    assert not [n for n in names if "tmp" in n], names
    assert len([n for n in names if n.isdigit()]) <= 2  # save_carry's max_to_keep
    for s in ckpt.intact_steps(str(killed)):
        ckpt.verify(str(killed / str(s)))


def test_resumed_run_compiles_no_program_of_its_own(runs):
    cache = runs[-1]
    assert len(list(cache.glob("jit_train_interval-*"))) == 1


def test_resume_refuses_config_flags_and_keeps_the_saved_length(runs, capsys):
    """Config flags beside --resume are refused in one line naming the flag; the resumes above
    passed no --total-pushes and stopped at the saved 16 (TD3Config's default is 400)."""
    import train as train_cli

    ref, killed = runs[0], runs[1]
    before = (killed / "metrics.csv").read_text()
    for flag in (["--hidden", "64"], ["--num-envs", "8"], ["--preset", "paper"]):
        assert train_cli.main(["--workdir", str(killed), "--resume", *flag]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and flag[0] in err[0], err
    assert (killed / "metrics.csv").read_text() == before
    assert rows(killed)[-1]["pushes"] == rows(ref)[-1]["pushes"]
    assert int(float(rows(killed)[-1]["pushes"])) < 40


def test_existing_run_is_not_overwritten(runs, capsys):
    import train as train_cli

    ref = runs[0]
    before = (ref / "metrics.csv").read_text()
    assert train_cli.main(["--workdir", str(ref), *TINY]) == 2
    assert "--resume" in capsys.readouterr().err
    assert (ref / "metrics.csv").read_text() == before


def test_empty_config_json_does_not_block_resume(tmp_path, runs):
    """Resume reads the step's own metadata; the configs beside it are copies."""
    wd = tmp_path / "empty_cfg"
    shutil.copytree(runs[0], wd)
    (wd / "config.json").write_text("")
    step = ckpt.intact_steps(str(wd))[0]
    meta = ckpt.step_meta(str(wd), step)
    assert meta["cfg"].num_envs == 2 and meta["extra"]["rows"]


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_newest_step_is_skipped_for_the_one_before(tmp_path, runs, capsys):
    wd = tmp_path / "corrupt"
    shutil.copytree(runs[0], wd)
    steps = ckpt.intact_steps(str(wd))
    assert len(steps) == 2
    big = max((f for f in (wd / str(steps[0])).rglob("*") if f.is_file()),
              key=lambda f: f.stat().st_size)  # fmt: skip
    data = bytearray(big.read_bytes())
    data[:64] = bytes(b ^ 0xFF for b in data[:64])
    big.write_bytes(bytes(data))
    assert ckpt.intact_steps(str(wd)) == steps[1:]
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checksum mismatch" in err[0] and big.name in err[0], err
    with pytest.raises(ValueError, match="checksum mismatch"):
        ckpt.restore(str(wd), steps[0])
