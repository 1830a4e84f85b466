"""train.py end to end: bad input, checkpoints, exact resume after kill -9. The training runs
are train.py subprocesses, as users start them; the runs that must stop at a check (exit 2) call
its main() in this process, which spares them a process's imports. (eval.py on a train.py
checkpoint, the shipped policy, is in test_eval.py, where it shares the evaluation's compiled
step.)"""

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from mjx_clutter import checkpoint as ckpt

ROOT = Path(__file__).resolve().parent.parent
PUSHES = "16"
# test1 (tight packs) makes most decisions pushes: two intervals of 16 decisions (2 of them
# reset steps), the first checkpointed (11 pushes here, at least 4 needed), the second ending the
# run (20). td3.make_train's init commits its carry to the device as a restored one is, so the
# run resumed below finds the fresh run's compiled interval in the compile cache.
TINY = [
    "--scenario",
    "test1",
    "--num-envs",
    "2",
    "--pushes",
    PUSHES,
    "--warmup-pushes",
    "8",
    "--batch-size",
    "8",
    "--buffer-size",
    "64",
    "--checkpoint-every",
    "4",
    "--steps-per-interval",
    "8",
    "--seed",
    "3",
    "--trunk-channels",
    "8,16",
    "--hidden",
    "32",
    # Replay moved by up to 2 pixels (symmetry.shift): a resumed run must draw the same shifts.
    "--augment-shift",
    "2",
]
TIMING = {"pushes_per_s", "decisions_per_s", "seconds"}


def train(*args):
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
        timeout=900,
    )


def rows(workdir):
    with open(Path(workdir) / "metrics.csv") as f:
        return [{k: v for k, v in r.items() if k not in TIMING} for r in csv.DictReader(f)]


@pytest.mark.parametrize(
    "args,why",
    [
        (["--num-envs", "0"], "--num-envs"),
        (["--pushes", "-5"], "--pushes"),
        (["--input", "lidar"], "--input"),
        (["--drop-region-min", "0.3"], "drop_region_min"),
        (["--pack-fraction", "-0.1"], "pack_fraction"),
        (["--lost-push-reward", "-2"], "lost_push_reward"),
        (["--decision-steps", "0"], "decision_steps"),
        (["--settle-decisions", "0"], "settle_decisions"),
        (["--push-zone", "0"], "push_zone"),
        (["--resume"], "no checkpoint"),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, args, why):
    import train as train_cli

    wd = tmp_path / "run"
    assert train_cli.main(["--workdir", str(wd), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and err[0].startswith("error: ")
    assert not wd.exists()


def test_preset_sets_its_fields_and_other_flags_win(capsys):
    """--preset recommended gives train.py's configs the bundle's values (each field named in
    config.PRESETS, env and TD3 alike), a flag beside it overrides its value wherever it
    stands, and an unknown preset exits 2."""
    import train as train_cli
    from mjx_clutter.config import PRESETS

    want = PRESETS["recommended"]
    env_cfg, td3_cfg = train_cli.configs(*train_cli.parse(["--preset", "recommended"]))
    for key, value in want.items():
        assert getattr(env_cfg if hasattr(env_cfg, key) else td3_cfg, key) == value, key
    assert td3_cfg.critic_patch_zone == 1.0  # the patch critics follow the preset's zone
    for argv in (["--push-zone", "0.8", "--preset", "recommended"],
                 ["--preset", "recommended", "--push-zone", "0.8"]):  # fmt: skip
        env_cfg, _ = train_cli.configs(*train_cli.parse(argv))
        assert env_cfg.push_zone == 0.8 and env_cfg.pack_fraction == 0.5
    # Without it, the paper's defaults.
    env_cfg, td3_cfg = train_cli.configs(*train_cli.parse([]))
    assert env_cfg.pack_fraction == 0.0 and td3_cfg.critic_patch == 0
    with pytest.raises(SystemExit) as e:
        train_cli.parse(["--preset", "fastest"])
    assert e.value.code == 2 and "--preset" in capsys.readouterr().err


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("train")
    # A compile cache of these runs alone (through the flag, which overrides the suite's cache
    # in the environment): what they compiled is what it holds.
    cache = ("--compile-cache", str(base / "cache"))
    ref = base / "ref"
    train("--workdir", str(ref), *TINY, *cache)
    # The same run, killed with SIGKILL once its first checkpoint exists, then resumed.
    killed = base / "killed"
    p = subprocess.Popen(
        [sys.executable, str(ROOT / "train.py"), "--workdir", str(killed), *TINY, *cache],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    t0 = time.time()
    while ckpt.latest_step(str(killed)) is None and p.poll() is None and time.time() - t0 < 800:
        time.sleep(0.2)
    was_running = p.poll() is None
    if was_running:
        os.kill(p.pid, signal.SIGKILL)
    p.wait()
    first = ckpt.latest_step(str(killed))
    resumed = train("--workdir", str(killed), "--resume", "--pushes", PUSHES, *cache)
    return ref, killed, was_running, first, resumed, base / "cache"


def test_checkpoint_holds_config_and_restores(runs):
    ref = runs[0]
    cfg = json.loads((ref / "config.json").read_text())
    assert cfg["num_envs"] == 2 and cfg["gamma"] == 0.5 and cfg["augment_shift"] == 2
    assert json.loads((ref / "env_config.json").read_text())["input"] == "depth"
    pol = ckpt.restore_policy(str(ref))
    obs = np.zeros((3, 84, 84, 1), np.float32)
    a = np.asarray(pol.act(obs, jax.random.PRNGKey(0), 0.0))
    assert a.shape == (3, 4) and np.all(np.abs(a) <= 1)
    ts, _, _, _ = ckpt.restore(str(ref))
    jax.tree.map(np.testing.assert_array_equal, ts.actor_params, pol.params)
    r = rows(ref)
    assert int(float(r[-1]["pushes"])) >= int(PUSHES)


def test_resume_after_kill_matches_uninterrupted(runs):
    ref, killed, was_running, first, resumed, _ = runs
    assert was_running and first is not None, "the run ended before it could be killed"
    assert first < ckpt.latest_step(str(killed))
    a, _, _, _ = ckpt.restore(str(ref))
    b, _, _, _ = ckpt.restore(str(killed))
    jax.tree.map(np.testing.assert_array_equal, a, b)  # every parameter, bit for bit
    assert rows(ref) == rows(killed)  # same metrics, timing columns aside


def test_resumed_run_compiles_no_program_of_its_own(runs):
    """The fresh, killed and resumed runs all trained with one compiled interval: a restored
    carry that reached the interval committed otherwise than a fresh one would compile anew
    (tens of seconds on a CPU, minutes on a GPU) and miss the compile cache."""
    cache = runs[-1]
    assert len(list(cache.glob("jit_train_interval-*"))) == 1


def test_existing_run_is_not_overwritten(runs, capsys):
    import train as train_cli

    ref = runs[0]
    before = (ref / "metrics.csv").read_text()
    assert train_cli.main(["--workdir", str(ref), *TINY]) == 2
    assert "--resume" in capsys.readouterr().err
    assert (ref / "metrics.csv").read_text() == before


# A failed read of the garbled files can leave a tensorstore callback to an asyncio loop that
# orbax has closed; Python reports it as "unraisable" (harmless, intermittent).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_corrupt_checkpoint_on_resume(tmp_path, runs, capsys):
    import shutil

    import train as train_cli

    wd = tmp_path / "corrupt"
    shutil.copytree(runs[0], wd)
    step = ckpt.latest_step(str(wd))
    for f in (wd / str(step) / "state").rglob("*"):
        if f.is_file() and f.stat().st_size > 64:
            f.write_bytes(b"\0" * 16)
    assert train_cli.main(["--workdir", str(wd), "--resume", "--pushes", "40"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ")
