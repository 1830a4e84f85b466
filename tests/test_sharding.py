"""Data-parallel training: `td3.make_train(..., mesh=...)` on 4 CPU devices against one device,
and train.py's --devices checks.

The device count is an XLA flag read when jax starts and this process has started it already,
so the comparison runs once in a subprocess (`sharded_probe.py`, which sets
`--xla_force_host_platform_device_count=4`; the compilation cache settings of conftest.py reach
it through the environment) and the tests below judge its measurements.

What "the same run" means here: everything that is data movement (worlds, stored observations,
counters, keys, which rows are sampled) is equal bit for bit; what the networks compute is
equal up to float rounding (means over 2-row blocks averaged over 4 devices instead of one mean
over 8 rows). Adam turns rounding-level gradient differences where a gradient is nearly zero
(e.g. a bias right before BatchNorm) into steps of about the learning rate, so parameters drift
apart slowly even though every update is right; the tolerances are set an order of magnitude
below what a wrong reduction gives (local gradients only, or per-device BatchNorm statistics:
actor parameters 1e-3 apart after the first interval, critic losses several % apart).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    wd = tmp_path_factory.mktemp("sharded")
    r = subprocess.run(
        [sys.executable, str(HERE / "sharded_probe.py"), str(wd)],
        env=dict(os.environ),
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr[-4000:]
    rep = json.loads(r.stdout.strip().splitlines()[-1])
    t = rep["train"]
    print(
        f"\nsharded probe: {rep['seconds']:.1f} s after {rep['seconds_import']:.1f} s of imports "
        f"(one device {t['seconds_one']:.1f} s, 4 devices {t['seconds_sharded']:.1f} s, "
        f"checkpoint {t['seconds_ckpt']:.1f} s; compiles included)"
    )
    return rep


def test_layout_and_one_compile(report):
    t = report["train"]
    assert report["devices"] == 4 and report["mesh"] == 4
    # 3 intervals, one trace of the env step and one compiled program each.
    assert t["step_traces_one"] == t["step_traces_sharded"] == 1
    assert t["interval_compiles_one"] == t["interval_compiles_sharded"] == 1
    assert t["world_rows_per_device"] == [2]  # 8 worlds
    assert t["buffer_rows_per_device"] == [8]  # 32 replay rows
    assert t["buffer_spec"] == "P('data',)"
    assert t["train_state_replicated"]  # every device holds the same bits


def test_data_path_is_exact(report):
    t = report["train"]
    for k, (one, sharded) in t["counts"].items():
        assert one == sharded, k
    assert t["counts"]["updates"][0] == [16, 16, 16]  # updates ran in every interval
    assert t["counts"]["buffer_size"][0][-1] == 32  # ... and the buffer wrapped around
    assert t["counters_equal"] and t["rng_equal"]
    assert t["env_state_equal"]
    assert t["buffer_obs_equal"] and t["buffer_done_equal"]
    assert t["buffer_pos_size"][0] == t["buffer_pos_size"][1]
    # Actions come from the actor (rounding), rewards from the actions.
    assert t["buffer_action_diff"] < 1e-2 and t["buffer_reward_diff"] < 1e-2


def test_learning_matches_one_device(report):
    t = report["train"]
    # The actor pull's candidate choices, same parameters: the same under the mesh.
    assert t["pull_choice_diff"] < 1e-5
    # Adam's moments after the first interval: the averaged gradients (and their squares).
    for k, m in t["moments"].items():
        assert m["diff"] <= 0.1 * m["scale"], (k, m)
    for k in ("actor_mu", "actor_nu"):
        assert t["moments"][k]["diff"] <= 0.01 * t["moments"][k]["scale"], k
    # After 16 updates (8 of the actor): Adam's normalised step moves a weight whose gradient is
    # near zero by up to lr (3e-4) whatever the gradient's rounding, so a few lr apart at most.
    assert t["actor_diff"][0] < 1e-3
    assert max(t["actor_diff"]) < 2e-3  # after 48
    assert t["target_actor_diff"] < 1e-3
    f = t["floats"]
    np.testing.assert_allclose(f["critic_loss"][1][0], f["critic_loss"][0][0], rtol=1e-3)
    np.testing.assert_allclose(f["critic_loss"][1], f["critic_loss"][0], rtol=2e-2)
    np.testing.assert_allclose(f["q_mean"][1], f["q_mean"][0], atol=1e-2)
    np.testing.assert_allclose(f["actor_loss"][1], f["actor_loss"][0], atol=1e-2)
    np.testing.assert_allclose(f["push_reward_sum"][1], f["push_reward_sum"][0], rtol=1e-3)
    np.testing.assert_allclose(f["episode/return"][1], f["episode/return"][0], rtol=1e-3)


def test_checkpoint_of_a_sharded_carry(report):
    t = report["train"]
    assert t["ckpt_step"] == 3
    # Restored into a one-device carry: the global arrays, gathered, bit for bit.
    assert t["ckpt_into_one_equal"] and t["ckpt_into_one_single_device"]
    # Restored into a sharded carry: laid out over the devices again.
    assert t["ckpt_into_sharded_equal"] and t["ckpt_into_sharded_spec"] == "P('data',)"


@pytest.mark.parametrize(
    "args,why",
    [
        (["--devices", "3"], "--num-envs 4 does not divide by --devices 3"),
        (["--devices", "2", "--batch-size", "9"], "--batch-size 9 does not divide"),
        (["--devices", "2"], "--devices 2: only 1 devices visible"),
        (["--devices", "-1"], "--devices must be >= 0"),
    ],
)
def test_train_devices_flag_errors(tmp_path, capsys, args, why):
    import train as train_cli

    wd = tmp_path / "run"
    assert train_cli.main(["--workdir", str(wd), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and err[0].startswith("error: ")
    assert not wd.exists()


def test_no_distributed_start_without_its_environment():
    from mjx_clutter import sharding

    assert not sharding.maybe_initialize_distributed({})
    assert not sharding.maybe_initialize_distributed({"JAX_COORDINATOR_ADDRESS": "h:1"})
    assert not sharding.maybe_initialize_distributed({"SLURM_STEP_NUM_TASKS": "1"})
