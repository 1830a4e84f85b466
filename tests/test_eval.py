"""Evaluation: metric definitions by hand, baselines, eval.py on the shipped recommended policy
(acting with its saved chooser), and eval.py's handling of bad input. Every episode here runs on
the config eval.py gives that policy, in 2 worlds: the baselines, eval.py's random-push run and
its checkpoint runs share one compiled step (asserted). That policy trained at 80-step
decisions, so each episode here costs half the physics that the default 160 steps would."""

import dataclasses
import json
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import np_init as npi
import numpy as np
import pytest

import eval as eval_cli
from mjx_clutter import checkpoint as ckpt
from mjx_clutter import evaluate, metrics, scene
from mjx_clutter.config import EnvConfig
from mjx_clutter.env import EPISODE_KEYS, ClutterEnv


def _row(**kw):
    r = {k: 0 for k in EPISODE_KEYS}
    r.update(kw)
    return r


def test_metrics_by_hand():
    rows = [
        # 3 blocks: 1 push (reward 1), 3 grasps all good: cleared.
        _row(
            cleared=1,
            pushes=1,
            grasp_attempts=3,
            grasp_successes=3,
            removed=3,
            total_reward=1.0,
            decisions=4,
            n_blocks=3,
        ),
        # 4 blocks: 15 pushes earning 0.5 x 4, 5 grasps of which 2 good, 2 removed: not cleared.
        _row(
            cleared=0,
            pushes=15,
            grasp_attempts=5,
            grasp_successes=2,
            removed=2,
            total_reward=2.0,
            decisions=20,
            n_blocks=4,
        ),
    ]
    m = evaluate.metrics_from_episodes(rows)
    assert m["episodes"] == 2
    assert m["completion"] == pytest.approx(0.5)
    assert m["grasp_rate"] == pytest.approx(5 / 8)
    assert m["reward_per_step"] == pytest.approx(3.0 / 16)
    assert m["action_efficiency"] == pytest.approx(5 / 24)
    assert m["cleared_without_push"] == 0.0  # the cleared episode pushed once
    empty = evaluate.metrics_from_episodes([_row(cleared=0, decisions=0)])
    assert math.isnan(empty["grasp_rate"]) and math.isnan(empty["reward_per_step"])


def test_report_table():
    m = {
        "episodes": 2,
        "completion": 0.5,
        "grasp_rate": 0.625,
        "reward_per_step": 0.1875,
        "action_efficiency": float("nan"),
    }
    text = evaluate.format_report("t", [("ours", m)], {"random": {"completion": 0.94}})
    # Wilson's 95% interval of 1 in 2 by hand: (0.5 + 0.9604 -+ 1.96 sqrt(0.125 + 0.2401)) / 2.9208
    assert "| ours | 2 | 0.500 | 0.095-0.905 | 0.625 | 0.188 | n/a |" in text
    assert "| random (paper) |" in text


@pytest.mark.parametrize(
    "content,why",
    [
        ("{broken", "not valid JSON"),
        ('{"objects": [{"size": "cube", "x": 0.5, "y": 0.0}]}', "off the table"),
        (
            '{"objects": [{"size": "cube", "x": 0.0, "y": 0.0}, {"size": "cube", "x": 0.01, '
            '"y": 0.0}]}',
            "overlap",
        ),
        ('{"blocks": []}', "objects"),
    ],
)
def test_bad_arrangement_exits_2_and_writes_nothing(tmp_path, capsys, content, why):
    f = tmp_path / "a.json"
    f.write_text(content)
    out = tmp_path / "out"
    rc = eval_cli.main(["--policy", "random-push", "--arrangement", str(f), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and why in err[0] and not out.exists()


@pytest.mark.parametrize(
    "flag, value, why",
    [
        ("--decision-steps", "0", "--decision-steps: must be >= 1"),
        ("--settle-decisions", "0", "--settle-decisions"),
        ("--push-zone", "1.2", "--push-zone"),
        ("--push-zone", "0", "--push-zone"),
        ("--env.grasp.mode", "best", "--env.grasp.mode"),
        ("--select", "-1", "--select"),
        ("--symmetries", "c3", "--symmetries"),
        ("--episodes", "0", "--episodes"),
    ],
)
def test_bad_env_flag_exits_2_and_writes_nothing(tmp_path, capsys, flag, value, why):
    out = tmp_path / "out"
    rc = eval_cli.main(["--policy", "grasp-only", flag, value, "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and why in err[0] and not out.exists()


def test_protocol_config_restores_the_papers_drops():
    """A policy trained on random packs and lost- and strand-push penalties is evaluated on the
    protocol's drops and rewards."""
    trained = EnvConfig(
        pack_fraction=0.5, lost_push_reward=-1.0, strand_push_reward=0.0, scenario="test1"
    )
    assert evaluate.protocol_config(trained) == EnvConfig(scenario="test1")


def test_missing_and_corrupt_checkpoint_exit_2(tmp_path, capsys):
    out = tmp_path / "out"
    assert eval_cli.main(["--checkpoint", str(tmp_path / "nope"), "--out", str(out)]) == 2
    bad = tmp_path / "bad"
    (bad / "3").mkdir(parents=True)
    (bad / "3" / "meta").write_text("garbage")
    assert eval_cli.main(["--checkpoint", str(bad), "--out", str(out)]) == 2
    assert eval_cli.main(["--out", str(out)]) == 2  # neither a checkpoint nor a baseline
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 3 and all(e.startswith("error: ") for e in err) and not out.exists()


def test_out_that_is_a_file_or_holds_results_exits_2_before_any_episode(tmp_path, capsys):
    f = tmp_path / "afile"
    f.write_text("keep")
    assert eval_cli.main(["--policy", "grasp-only", "--out", str(f)]) == 2
    held = tmp_path / "held"
    held.mkdir()
    (held / "metrics.json").write_text("{}")
    assert eval_cli.main(["--policy", "grasp-only", "--out", str(held)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "not a folder" in err[0] and "--overwrite" in err[1]
    assert f.read_text() == "keep" and (held / "metrics.json").read_text() == "{}"


def test_flipped_bytes_in_a_policy_exit_2_naming_the_file(tmp_path, capsys):
    """64 bytes XORed in the largest array file of a shipped policy: its manifest refuses it
    in one line naming the file, before any episode."""
    import shutil

    bad = tmp_path / "flipped"
    shutil.copytree(PAPER, bad)
    big = max((f for f in bad.rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data = bytearray(big.read_bytes())
    data[100:164] = bytes(b ^ 0x5A for b in data[100:164])
    big.write_bytes(bytes(data))
    out = tmp_path / "out"
    assert eval_cli.main(["--checkpoint", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "checksum mismatch" in err[0] and big.name in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("flag", [["--select", "8"], ["--symmetries", "d4"]])
def test_critic_choosers_need_critics_exit_2(tmp_path, capsys, flag):
    """--select and --symmetries score pushes by the checkpoint's critics: on a policy that
    ships its actor alone they stop with one line naming the flag, and write nothing."""
    out = tmp_path / "out"
    assert eval_cli.main(["--checkpoint", PAPER, *flag, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"error: {flag[0]}: ") and "no critics" in err[0]
    assert not out.exists()


POLICIES = Path(__file__).resolve().parent.parent / "mjx_clutter" / "policies"
POLICY = str(POLICIES / "recommended")  # critic-scored (chooser.json: 64 candidates)
PAPER = str(POLICIES / "paper")  # the paper's actor alone, no critics
assert ckpt.restore_env_config(POLICY).decision_steps == 80
# A lone cube (grasped at once) and a pair of long blocks side by side (no grasp until a push
# splits it): short episodes that consult the policy.
OBJECTS = [
    {"size": "cube", "x": 0.1, "y": 0.1, "yaw": 0.0},
    {"size": "long", "x": -0.05, "y": -0.02025, "yaw": 0.0},
    {"size": "long", "x": -0.05, "y": 0.02025, "yaw": 0.0},
]
# What eval.py runs the shipped policy on: its training config (whose physics settings may differ
# from EnvConfig's defaults) with the protocol's drops.
EVAL_CFG = evaluate.protocol_config(ckpt.restore_env_config(POLICY))


@pytest.fixture(scope="module")
def layout_file(tmp_path_factory):
    f = tmp_path_factory.mktemp("layout") / "layout.json"
    f.write_text(json.dumps({"objects": OBJECTS}))
    return str(f)


@pytest.fixture(scope="module")
def baseline_runs():
    env = ClutterEnv(EVAL_CFG)
    kw = dict(episodes=2, num_envs=2, seed=5, record=1, objects=OBJECTS)
    rand = evaluate.run_episodes(env, None, **kw)
    only = evaluate.run_episodes(env, None, grasp_only=True, **kw)
    # Random clutter, two rounds of the two worlds (seed 41 drops 1, 5, 3 and 3 blocks: short
    # episodes, of which grasps alone clear all but the third), grasp-only and random pushes.
    drops = evaluate.run_episodes(env, None, episodes=4, num_envs=2, seed=41, grasp_only=True)
    seen = []  # observe's calls: the states before and after each step, and its actions
    pushed = evaluate.run_episodes(
        env, None, episodes=4, num_envs=2, seed=41,
        observe=lambda a, act, b: seen.append((id(a), id(b), act.shape, a.info["world"].decisions)),
    )  # fmt: skip
    pushed.observed = seen
    # A mixed batch (bench/reproduce.py's): a fixed layout beside a random world that runs
    # episode 2 of the seed.
    mixed = evaluate.run_episodes(
        env, None, episodes=2, num_envs=2, seed=41, grasp_only=True,
        world_objects=[OBJECTS, None], world_episodes=[0, 2],
    )  # fmt: skip
    return rand, only, drops, pushed, mixed


def test_episode_arrangements_follow_the_seed_alone(baseline_runs):
    """Episode e of a run with seed s is the random drop of fold_in(split(PRNGKey(s))[0], e),
    whatever the world count: its block count matches that drop's."""
    env = ClutterEnv(EVAL_CFG)
    world_rng = jax.random.split(jax.random.PRNGKey(41))[0]
    rows = baseline_runs[2].rows
    assert [r["episode"] for r in rows] == [0, 1, 2, 3]
    want = [
        int(scene.random_drop(jax.random.fold_in(world_rng, e), env.layout, env.cfg)[1].sum())
        for e in range(4)
    ]
    assert [r["n_blocks"] for r in rows] == want
    assert len(set(want)) > 1  # the seed draws different arrangements


def test_settled_worlds_are_at_rest_and_say_which_need_a_push(baseline_runs):
    """evaluate.settled_worlds (the probes' first states): past the reset and its settle
    decisions, every placed block rests on the table (centre 2 cm up, as the 4 cm blocks are
    tall), and a push is needed where no grasp exists: not beside OBJECTS' lone cube, but on
    EDGE_PAIR's two long blocks side by side (8 x 8 cm, wider than the 6 cm opening)."""
    from mjx_clutter.primitives import block_positions

    env = ClutterEnv(EVAL_CFG)  # evaluation's compiled step, which baseline_runs built
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    st, need = evaluate.settled_worlds(env, keys, [OBJECTS, EDGE_PAIR])
    assert need.tolist() == [False, True]
    assert np.all(np.asarray(st.info["world"].settle_left) == 0)
    assert not np.asarray(st.info["world"].needs_reset).any()
    pos = np.asarray(jax.vmap(lambda d: block_positions(d, env.layout))(st.pipeline_state))
    active = np.asarray(st.info["world"].active)
    assert active.sum(1).tolist() == [3, 2]
    np.testing.assert_allclose(pos[active][:, 2], 0.02, atol=0.002)


def test_init_worlds_is_init_state_per_world_in_one_program():
    """evaluate.init_worlds of mixed arrangements (two packs, a fixed layout, random drops) is
    env.init_state world by world, to the bit, from one trace whatever the arrangements."""
    env = ClutterEnv(EVAL_CFG)
    objs = [OBJECTS, EDGE_PAIR, None, scene.fixed_arrangement("test1", env.cfg.scene)]
    keys = jax.random.split(jax.random.PRNGKey(3), len(objs))
    fn = evaluate._init_fn(env)
    before = fn._cache_size()
    st = evaluate.init_worlds(env, keys, objs)
    evaluate.init_worlds(env, keys[::-1], objs[::-1])
    assert fn._cache_size() - before <= 1
    for i, o in enumerate(objs):
        want = env.init_state(keys[i], o, False)
        for a, b in zip(jax.tree.leaves(want), jax.tree.leaves(st), strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])


def test_cleared_without_push_is_the_grasp_only_completion(baseline_runs):
    """On the same episodes, random pushes and no pushes go alike until the first push: an
    episode is cleared by grasp-only exactly when the pushing run cleared it without a push."""
    _, _, only, pushed, _ = baseline_runs
    assert [r["episode"] for r in pushed.rows] == [r["episode"] for r in only.rows]
    for a, b in zip(only.rows, pushed.rows, strict=True):
        assert a["cleared"] == (b["cleared"] and b["pushes"] == 0), (a, b)
    assert [r["cleared"] for r in only.rows] == [1, 1, 0, 1]  # one episode needs a push
    assert pushed.rows[2]["pushes"] > 0
    m = pushed.metrics
    assert (
        m["cleared_without_push"]
        == only.metrics["completion"]
        == only.metrics["cleared_without_push"]
    )


def test_observe_sees_every_step_in_order(baseline_runs):
    """run_episodes' observe hook gets each step's states in sequence (the state after one step
    is the one before the next) with the batch's actions f32[2, 4], and the episodes' decision
    counters move on between its calls."""
    seen = baseline_runs[3].observed
    assert len(seen) > 10
    for (_, after, shape, _), (before, _, _, _) in zip(seen[:-1], seen[1:], strict=True):
        assert after == before and shape == (2, 4)
    decisions = np.stack([np.asarray(d) for *_, d in seen])
    assert decisions.max() > 0 and (np.diff(decisions, axis=0) != 0).any()


def test_mixed_batch_runs_the_episodes_it_is_given(baseline_runs):
    """With world_objects, world_episodes picks each world's episode: the random world given
    episode 2 plays it as the run of random drops alone did (same blocks, same outcome)."""
    _, _, drops, _, mixed = baseline_runs
    row = next(r for r in mixed.rows if r["world"] == 1)
    want = drops.rows[2]
    assert row["episode"] == 2 and want["episode"] == 2
    for k in ("n_blocks", "cleared", "decisions", "removed", "grasp_attempts"):
        assert row[k] == want[k], k
    assert next(r for r in mixed.rows if r["world"] == 0)["n_blocks"] == len(OBJECTS)


def test_baselines_rows_add_up_and_repeat(baseline_runs):
    rand, only, *_ = baseline_runs
    assert [r["episode"] for r in rand.rows] == [0, 1]
    for res in (rand, only):
        m = res.metrics
        assert m["episodes"] == 2 and 0 <= m["completion"] <= 1
        assert json.dumps(m) == json.dumps(evaluate.metrics_from_episodes(res.rows))
        for r in res.rows:
            assert r["decisions"] == r["pushes"] + r["grasp_attempts"]
            assert (
                r["removed"] + r["lost"] <= r["n_blocks"] and r["grasp_successes"] <= r["removed"]
            )
            assert 0 <= r["total_reward"] <= r["pushes"]
    # Grasp-only never pushes; its episodes end uncleared where a push would be needed.
    assert all(r["pushes"] == 0 for r in only.rows)
    assert all(r["cleared"] == (r["removed"] == r["n_blocks"]) for r in only.rows)
    assert all(r["n_blocks"] == 3 for r in rand.rows + only.rows)
    # Grasp-only takes the lone cube and stops at the pair, which needs a push.
    assert all(r["removed"] == 1 and r["cleared"] == 0 for r in only.rows)


def test_recorded_frames_make_a_strip(baseline_runs):
    from mjx_clutter import viz

    rand = baseline_runs[0]
    frames = viz.frames_from_trajectory(rand.trajectories, 0)
    assert frames and frames[0]["height"].shape == (288, 288)
    img = viz.episode_strip(frames, EnvConfig())
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] >= 288


def _no_constant(name):
    raise AssertionError(f"non-JSON constant {name}")


def _eval(args):
    assert eval_cli.main(args) == 0
    return json.loads((Path(args[args.index("--out") + 1]) / "metrics.json").read_text())


def test_eval_on_a_trained_checkpoint(baseline_runs, tmp_path, layout_file):
    """eval.py on the shipped recommended policy with no chooser flag acts as trained: episode
    for episode what `--select 64 --push-edge-guard` gives; metrics (strict JSON), report
    (naming the chooser) and config written."""
    args = ["--checkpoint", POLICY, "--episodes", "2", "--num-envs", "2", "--seed", "1"]
    args += ["--arrangement", layout_file]
    explicit = ["--select", "64", "--push-edge-guard"]
    outs = [_eval([*args, *flags, "--out", str(tmp_path / f"eval{k}")])
            for k, flags in enumerate(([], explicit))]  # fmt: skip
    m = outs[0]
    assert m["chooser"] == {"select": 64, "symmetries": "none"}
    assert "64 random candidates" in (tmp_path / "eval0" / "report.md").read_text()
    for k in ("completion", "grasp_rate", "reward_per_step", "action_efficiency", "episodes"):
        assert k in m
    assert m["episodes"] == 2 and len(m["rows"]) == 2 and 0 <= m["completion"] <= 1
    assert m["completion"] == sum(r["cleared"] for r in m["rows"]) / 2
    assert sum(r["pushes"] for r in m["rows"]) > 0  # the pair needs the policy's pushes
    assert json.dumps(outs[0]["rows"]) == json.dumps(outs[1]["rows"])  # same seed, same numbers
    assert (tmp_path / "eval0" / "report.md").read_text().startswith("# ")
    # The report names the versions that produced it.
    assert f"jax {jax.__version__}, mujoco " in (tmp_path / "eval0" / "report.md").read_text()
    assert m["versions"]["jax"] == jax.__version__
    assert json.loads((tmp_path / "eval0" / "config.json").read_text())["args"]["seed"] == 1
    for f in ("metrics.json", "failures.json", "config.json"):  # strict JSON: no NaN
        json.loads((tmp_path / "eval0" / f).read_text(), parse_constant=_no_constant)
    # Every episode's outcome, counted in the report and drawn.
    fails = json.loads((tmp_path / "eval0" / "failures.json").read_text())
    assert [f["episode"] for f in fails] == [r["episode"] for r in m["rows"]]
    for f, r in zip(fails, m["rows"], strict=True):
        assert (f["outcome"] == "cleared") == bool(r["cleared"])
    assert sum(m["failures"]["outcomes"].values()) == 2
    assert "## Failure modes" in (tmp_path / "eval0" / "report.md").read_text()
    assert (tmp_path / "eval0" / "failures.png").stat().st_size > 0
    # Random actions (the baselines) and the actor's run one compiled step: a step returns a
    # state with its input's avals, and every input is committed to the device.
    assert evaluate._step_fn(ClutterEnv(EVAL_CFG))._cache_size() == 1


def test_random_push_never_consults_the_policy(baseline_runs, tmp_path, monkeypatch, layout_file):
    """With --policy random-push the checkpoint's actor is loaded (its config is used) but never
    called: an actor that raises when called changes nothing."""
    real = ckpt.restore_policy

    def booby_trapped(*args, **kwargs):  # restore_policy's arguments, whatever they are
        pol = real(*args, **kwargs)

        def act(*a, **k):
            raise AssertionError("the policy was consulted")

        return ckpt.Policy(pol.params, act, pol.cfg, pol.obs_shape, pol.action_dim, pol.step)

    monkeypatch.setattr(ckpt, "restore_policy", booby_trapped)
    args = ["--checkpoint", POLICY, "--policy", "random-push", "--episodes", "2"]
    args += ["--num-envs", "2", "--arrangement", layout_file, "--out", str(tmp_path / "rp")]
    assert _eval(args)["policy"] == "random-push"


def test_packs_picture(tmp_path):
    """viz --packs draws the training packs' footprints; a negative count exits 2, writing
    nothing."""
    import cv2

    from mjx_clutter import viz

    out = tmp_path / "packs.png"
    assert viz.main(["--packs", "3", "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape == (222, 800, 3)  # one row of 4 panels (the last blank), 22 px captions
    packs = scene.random_packs(3, EnvConfig())
    for k, objs in enumerate(packs):  # each panel shows as many blocks as its pack holds
        panel = img[22:, 200 * k : 200 * (k + 1)]
        fill = np.all(panel == (60, 180, 230), -1) | np.all(panel == (90, 200, 120), -1)
        n, _ = cv2.connectedComponents(cv2.erode(fill.astype(np.uint8), np.ones((3, 3))))
        assert n - 1 == len(objs)
    bad = tmp_path / "bad.png"
    assert viz.main(["--packs", "-1", "--out", str(bad)]) == 2 and not bad.exists()


def test_a_wider_push_zone_moves_where_patch_critics_read(tmp_path):
    """`restore_policy(..., push_zone=z)` (eval.py --push-zone): patch critics place a push's
    start in the zone of side z; the paper's critics, which read (a1, a2) as numbers, and the
    actor keep the trained config."""
    from mjx_clutter.config import TD3Config

    cfg = TD3Config(trunk_channels=(4,), hidden=8, critic_patch=16, critic_patch_zone=0.6)
    fresh = npi.train_state(cfg, 0, (84, 84, 1), 4)
    wd = str(tmp_path / "patch")
    ckpt.save_policy(
        wd, 1, fresh.actor_params, cfg, obs_shape=(84, 84, 1),
        critic_vars={"params": fresh.critic_params, "batch_stats": fresh.critic_batch_stats},
    )  # fmt: skip
    assert ckpt.restore_policy(wd).cfg.critic_patch_zone == 0.6
    assert ckpt.restore_policy(wd, push_zone=0.8).cfg == dataclasses.replace(
        cfg, critic_patch_zone=0.8
    )
    assert ckpt.restore_policy(PAPER, push_zone=0.8).cfg == ckpt.restore_policy(PAPER).cfg


def test_select_scores_candidates_with_saved_critics(
    baseline_runs, tmp_path, monkeypatch, layout_file
):
    """--select N (here with --symmetries) pushes with the checkpoint's critic-scored choice
    (`Policy.select`, the group passed on), never the bare actor; a checkpoint without
    critics, or no checkpoint, exits 2 writing nothing, for --select and --symmetries alike."""
    out = tmp_path / "none"
    assert eval_cli.main(["--checkpoint", PAPER, "--select", "4", "--out", str(out)]) == 2
    assert eval_cli.main(["--policy", "random-push", "--select", "4", "--out", str(out)]) == 2
    rp = ["--checkpoint", PAPER, "--policy", "random-push", "--select", "4", "--out", str(out)]
    assert eval_cli.main(rp) == 2  # random pushes have nothing to score
    for bad in (  # --symmetries needs critics too, beside --select or alone
        ["--checkpoint", PAPER, "--symmetries", "d4"],
        ["--policy", "grasp-only", "--symmetries", "mirror"],
        ["--checkpoint", PAPER, "--symmetries", "d4", "--select", "4"],
    ):
        assert eval_cli.main([*bad, "--out", str(out)]) == 2
    assert not out.exists()

    # The shipped actor with freshly initialised critics beside it.
    pol = ckpt.restore_policy(PAPER)
    fresh = npi.train_state(pol.cfg, 0, pol.obs_shape, pol.action_dim)
    pc = str(tmp_path / "with_critics")
    ckpt.save_policy(
        pc, pol.step, pol.params, pol.cfg, obs_shape=pol.obs_shape, env_cfg=EVAL_CFG,
        critic_vars={"params": fresh.critic_params, "batch_stats": fresh.critic_batch_stats},
    )  # fmt: skip
    real = ckpt.restore_policy
    calls = []

    def watched(*args, **kwargs):  # restore_policy's arguments, whatever they are
        p = real(*args, **kwargs)

        def act(*a, **k):
            raise AssertionError("the bare actor was consulted")

        def select(obs, rng, n, noise_std=None, group="none"):
            calls.append((n, group))
            return p.select(obs, rng, n, noise_std, group=group)

        return dataclasses.replace(p, act=act, select=select)

    monkeypatch.setattr(ckpt, "restore_policy", watched)
    # With --symmetries beside it, the critics also score the actor's mirrored push.
    args = ["--checkpoint", pc, "--select", "4", "--symmetries", "mirror", "--episodes", "2"]
    args += ["--num-envs", "2", "--arrangement", layout_file, "--out", str(tmp_path / "sel")]
    m = _eval(args)
    assert m["chooser"] == {"select": 4, "symmetries": "mirror"} and set(calls) == {(4, "mirror")}
    assert sum(r["pushes"] for r in m["rows"]) > 0


def test_footprint_gap_matches_opencv():
    """failures.gap against OpenCV: 0 where cv2.rotatedRectangleIntersection finds an
    overlap, else the largest (negated) cv2.pointPolygonTest distance of a vertex of one
    footprint (scene's block corners) to the other, over 300 random pairs of a long block and a
    cube."""
    import cv2

    from mjx_clutter import failures

    rng = np.random.default_rng(0)
    sc = EnvConfig().scene
    apart = 0
    for _ in range(300):
        a = scene._corners({"size": "long", "x": 0.0, "y": 0.0, "yaw": rng.uniform(0, np.pi)}, sc)
        pose = {"x": rng.uniform(-0.1, 0.1), "y": rng.uniform(-0.1, 0.1), "yaw": rng.uniform(0, 3)}
        b = scene._corners({"size": "cube", **pose}, sc)
        ca, cb = (p.astype(np.float32).reshape(-1, 1, 2) for p in (a, b))
        hit, _ = cv2.rotatedRectangleIntersection(cv2.minAreaRect(ca), cv2.minAreaRect(cb))
        d = [cv2.pointPolygonTest(cb, tuple(map(float, p)), True) for p in a]
        d += [cv2.pointPolygonTest(ca, tuple(map(float, p)), True) for p in b]
        want = 0.0 if hit != cv2.INTERSECT_NONE else -max(d)
        apart += want > 0
        assert failures.gap(a, b) == pytest.approx(want, abs=1e-6)
    assert 100 < apart < 300  # both cases occur


# Two long blocks side by side at the east edge (no grasp: the pair is 8 cm across) and a push
# from 6 cm west of them heading east for the full stroke, which ends 2 cm from the edge with
# the blocks ahead of the fingers: at least one goes over.
EDGE_PAIR = [
    {"size": "long", "x": 0.14, "y": -0.02025, "yaw": 0.0},
    {"size": "long", "x": 0.14, "y": 0.02025, "yaw": 0.0},
]


EDGE_PUSH = (0.08, 0.0, 0.0)  # start x, y (m), theta (rad): east, toward the pair
EDGE_CFG = dataclasses.replace(EVAL_CFG, push_edge_guard=False)  # the paper's full stroke


@pytest.fixture(scope="module")
def edge_run():
    """Two tracked episodes of EDGE_PAIR (the first world recorded), every push EDGE_PUSH."""
    from mjx_clutter import primitives as prim

    env = ClutterEnv(EDGE_CFG)
    act = jnp.asarray(prim.push_to_action(*EDGE_PUSH, EDGE_CFG), jnp.float32)
    policy = jax.jit(lambda obs, r: jnp.broadcast_to(act, (obs.shape[0], 4)))
    res = evaluate.run_episodes(
        env, policy, episodes=2, num_envs=2, seed=3, objects=EDGE_PAIR, track=True, record=1
    )
    return env, res


def test_edge_guard_shortens_the_envs_push_at_the_edge_pair(edge_run):
    """The env with the edge guard decides the east push on the settled pair's own image (the
    unguarded run's first pushed map) with a stroke that stops where the pair's far end (0.18 m)
    reaches the edge: 0.2 - 0.08 (start) - 0.01 (finger face) - 0.08 (pair) = 0.03 m, by hand;
    the env without it takes the full 0.1 m. (That a guarded stroke keeps pushed blocks on the
    table, in MJX, is test_primitives'; one env program serves this module.)"""
    from mjx_clutter import primitives as prim

    env, res = edge_run
    t = res.trajectories
    first = int(np.argmax(t["is_push"][:, 0]))
    assert t["is_push"][first, 0] and t["push_stroke"][first, 0] == pytest.approx(0.1)
    guarded = ClutterEnv(EVAL_CFG)  # the recommended policy's: the guard on
    assert EVAL_CFG.push_edge_guard
    act = jnp.asarray(prim.push_to_action(*EDGE_PUSH, EVAL_CFG), jnp.float32)
    w = guarded.init_state(jax.random.PRNGKey(0), EDGE_PAIR).info["world"]
    w = w.replace(height=jnp.asarray(t["height"][first, 0]))
    stroke = jax.jit(lambda i, a: guarded.decision_schedule(i, a).stroke)
    assert float(stroke(w, act)) == pytest.approx(0.03, abs=0.004)


def test_failures_name_the_lost_blocks_and_the_push(edge_run):
    """The east push knocks the edge pair over: failures.episode_failures calls each episode
    lost and names as many blocks as the env's own lost counter, each with its position before
    the push (one of the pair's), the push and the side it headed for."""
    from mjx_clutter import failures

    env, res = edge_run
    fails = failures.episode_failures(res.rows, res.tracks, 2, None, env.cfg, env.layout)
    assert all(r["lost"] >= 1 and r["pushes"] >= 1 for r in res.rows)
    lost = 0
    for f, r in zip(fails, res.rows, strict=True):
        assert f["outcome"] == "lost" and f["push_sides"] == {"east (+x)": r["pushes"]}
        assert sorted(round(b["y"], 2) for b in f["start"]) == [-0.02, 0.02]
        assert len(f["lost"]) == r["lost"] and {b["by"] for b in f["lost"]} == {"push"}
        for b in f["lost"]:
            assert b["x"] == pytest.approx(0.14, abs=0.005) and b["side"] == "east (+x)"
            assert abs(b["y"]) == pytest.approx(0.02025, abs=0.005)
            assert b["push_start"] == pytest.approx([0.08, 0.0], abs=1e-6)
            assert b["push_stroke"] == pytest.approx(0.1)  # no guard: the full stroke
        lost += r["lost"]
    s = failures.summary(fails)
    assert s["outcomes"] == {"lost": 2} and s["lost_by_side"] == {"east (+x)": lost}
    assert "| lost | 2 of 2 |" in failures.report(fails)
    img = failures.picture(fails, env.cfg)
    assert img.ndim == 3 and img.shape[1] == 360
    assert np.any(np.all(img == (60, 60, 230), -1))  # the lost blocks' crosses and arrows drawn


def _far_corner(obj: dict, cfg) -> tuple[float, float]:
    """max |x| and max |y| (m) over a block's four corners, by hand from its size and yaw."""
    ext = cfg.scene.long_size if obj["size"] == "long" else cfg.scene.cube_size
    hx, hy, c, s = ext[0] / 2, ext[1] / 2, math.cos(obj["yaw"]), math.sin(obj["yaw"])
    pts = [
        (obj["x"] + c * a - s * b, obj["y"] + s * a + c * b) for a in (hx, -hx) for b in (hy, -hy)
    ]
    return max(abs(p[0]) for p in pts), max(abs(p[1]) for p in pts)


def test_heldout_packs_reach_edges_and_corners():
    """The held-out packs: fixed, 2-8 blocks, inside the margin, a share with a corner on the
    margin on one side (edge) or on two (corner), none of them a training bank's pack."""
    cfg = EnvConfig()
    packs = evaluate.heldout_packs(200, cfg)
    assert packs == evaluate.heldout_packs(200, cfg)
    assert {len(p) for p in packs} <= set(range(2, 9)) and max(len(p) for p in packs) == 8
    edge = cfg.scene.table_size / 2 - cfg.pack_margin
    touching = []
    for p in packs:
        far = [_far_corner(o, cfg) for o in p]
        fx, fy = max(f[0] for f in far), max(f[1] for f in far)
        assert fx <= edge + 1e-6 and fy <= edge + 1e-6
        touching.append((fx > edge - 1e-4) + (fy > edge - 1e-4))
    assert 0.1 < np.mean([t >= 1 for t in touching]) < 0.9 and any(t == 2 for t in touching)
    bank = scene.random_packs(200, dataclasses.replace(cfg, pack_placement="table"), seed=0)
    assert not [p for p in packs if p in bank]


def test_validation_set_lays_out_four_sets():
    """Worlds of each set in VALIDATION_SETS order, numbered 0..N-1 within it, Test 1 and Test 2
    their fixed layouts, random ones None, the packs the held-out ones; protocol rules."""
    cfg = dataclasses.replace(EnvConfig(), pack_fraction=0.5, scenario="test1")
    vs = evaluate.validation_set(cfg, 3)
    assert vs.worlds == 12 and vs.names == [n for n in metrics.VALIDATION_SETS for _ in range(3)]
    assert vs.world_episodes == [0, 1, 2] * 4
    assert vs.world_objects[:3] == [scene.fixed_arrangement("test1", cfg.scene)] * 3
    assert vs.world_objects[6:9] == [None] * 3
    assert vs.world_objects[9:] == evaluate.heldout_packs(3, vs.env.cfg)
    assert vs.env.cfg.pack_fraction == 0.0 and vs.env.cfg.scenario == "random"
    # train.py's episodes a set: as given, else as many as the run's worlds, at most 50
    from mjx_clutter.config import TD3Config

    assert [TD3Config(num_envs=n).validation_episodes for n in (4, 1024)] == [4, 50]
    assert TD3Config(num_envs=4, validate_episodes=7).validation_episodes == 7
