"""TD3: networks, replay buffer, targets, the jitted loop on a probe env, checkpoints (CPU).

The learning probe (`probe_envs.ContextBandit`) has a known Q: a one-push episode whose reward
is a quadratic in the action with its maximum at an action that depends on the image. It runs
at 36x36 pixels, the smallest the trunk takes (8x8/4 -> 8, 4x4/2 -> 3, 3x3/1 -> 1): on this CPU
an update at 84x84 costs about 9x more. Every other test uses 84x84.
"""

from __future__ import annotations

import dataclasses
import os
import time

import jax
import jax.numpy as jnp
import np_init as npi
import numpy as np
import probe_envs as pe
import pytest
from brax.envs.wrappers.training import VmapWrapper

from mjx_clutter import checkpoint, choosers, losses, networks, replay, td3
from mjx_clutter.config import TD3Config

SMALL = dict(trunk_channels=(4, 8), hidden=16)


def _shapes(tree):
    """The tree with each array (or ShapeDtypeStruct) replaced by its shape."""
    return jax.tree.map(lambda a: a.shape, tree)


def _obs(seed: int, b, c, side=84):
    """f32[b, side, side, c] heights in [0, 0.1) m (NumPy's draw, see np_init)."""
    return npi.uniform(seed, (b, side, side, c), 0.0, 0.1)


# --------------------------------------------------------------------------- networks


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_network_shapes(channels):
    cfg = TD3Config(**SMALL)
    actor, critic = networks.make_networks(cfg)
    obs = _obs(0, 3, channels)
    act = jnp.zeros((3, 4))

    @jax.jit  # one compile (op by op, each op compiles on its own)
    def build(obs, act):
        ap = actor.init(jax.random.PRNGKey(1), obs)
        cv = critic.init(jax.random.PRNGKey(2), obs, act)
        return cv, actor.apply(ap, obs), critic.apply(cv, obs, act)

    # Shapes alone for RGB and RGB-D, which differ only in the input's channels: abstract
    # evaluation, no compile (each costs tens of seconds on a small CPU).
    cv, a, q = build(obs, act) if channels == 1 else jax.eval_shape(build, obs, act)
    assert a.shape == (3, 4) and q.shape == (2, 3)
    assert set(cv) == {"params", "batch_stats"}
    assert set(cv["params"]) == {"q1", "q2"}
    assert cv["params"]["q1"]["Trunk_0"]["Conv_0"]["kernel"].shape[2] == channels
    if channels == 1:
        assert bool(jnp.all(jnp.abs(a) < 1))
        # The twins are independent: different initial weights, different outputs.
        assert not np.allclose(q[0], q[1])


@pytest.mark.parametrize(
    "module,k,s,c",
    [
        ("PatchConv", 8, 4, 4),
        ("PatchConv", 4, 2, 32),
        ("PatchConv", 3, 1, 64),
        ("SpaceToDepthConv", 8, 4, 1),
        ("SpaceToDepthConv", 4, 2, 3),
    ],
)
def test_patch_conv_matches_xla_convolution(module, k, s, c):
    """`PatchConv` and `SpaceToDepthConv` are `nn.Conv` (XLA's convolution, VALID, strided) on
    the same parameters, for the trunk's kernels, values and input gradients; the parameter
    trees are the same."""
    import flax.linen as nn

    side = {8: 84, 4: 20, 3: 9}[k]  # the trunk's input side at that layer
    x = npi.uniform(0, (2, side, side, c), -2.0, 2.0)
    ref = nn.Conv(16, (k, k), strides=(s, s), padding="VALID")
    ours = getattr(networks, module)(16, k, s)
    params = npi.variables(ref, 1, x)
    assert _shapes(jax.eval_shape(ours.init, jax.random.PRNGKey(1), x)) == _shapes(params)

    @jax.jit  # one compile (op by op, each op compiles on its own)
    def values_and_grads(params, x):
        out = lambda m, v: m.apply(params, v)  # noqa: E731
        grad = lambda m: jax.grad(lambda v: jnp.sum(jnp.sin(out(m, v))))(x)  # noqa: E731
        return out(ref, x), out(ours, x), grad(ref), grad(ours)

    with jax.default_matmul_precision("highest"):
        want, got, gw, gg = values_and_grads(params, x)
    assert got.shape == want.shape == (2, (side - k) // s + 1, (side - k) // s + 1, 16)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(gg, gw, rtol=1e-5, atol=1e-5)


def test_trunk_parameters_do_not_depend_on_the_convolution():
    """The trunk names its layers as `nn.Conv` does, so the update's networks (patch
    convolutions on a CPU) and the acting ones (XLA's) share parameters and give the same
    features."""
    assert networks.use_patch_conv() == (jax.default_backend() == "cpu")
    obs = npi.uniform(1, (2, 84, 84, 1), 0.0, 0.08)
    trunks = [
        networks.Trunk((8, 8, 8), 16),
        networks.Trunk((8, 8, 8), 16, patch_conv=True),
        networks.Trunk((8, 8, 8), 16, space_to_depth=True),
    ]
    params = npi.variables(trunks[0], 0, obs)
    for other in trunks[1:]:
        assert _shapes(jax.eval_shape(other.init, jax.random.PRNGKey(0), obs)) == _shapes(params)
    assert sorted(params["params"]) == ["Conv_0", "Conv_1", "Conv_2", "Dense_0"]
    with jax.default_matmul_precision("highest"):  # one compile for the three
        a, *rest = jax.jit(lambda p, o: [t.apply(p, o) for t in trunks])(params, obs)
    for b in rest:
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-5)


def test_make_networks_picks_the_first_layer_by_backend():
    """The actor regroups its first layer on a GPU only (`use_space_to_depth`), and an
    explicit choice overrides it."""
    cfg = TD3Config()
    assert networks.use_space_to_depth() == (jax.default_backend() == "gpu")
    assert networks.make_networks(cfg)[0].space_to_depth == networks.use_space_to_depth()
    assert networks.make_networks(cfg, space_to_depth=True)[0].space_to_depth
    assert not networks.make_networks(cfg, space_to_depth=False)[0].space_to_depth
    # Trunk convolves by PatchConv first whatever space_to_depth says (its own test above).
    assert networks.make_networks(cfg, patch_conv=True)[0].patch_conv


def test_preprocess_scales_heights_and_centres_rgb():
    h = jnp.full((1, 2, 2, 1), 0.05)
    np.testing.assert_allclose(networks.preprocess(h), 0.5, rtol=1e-6)
    rgbd = jnp.concatenate([jnp.ones((1, 2, 2, 3)), h], -1)
    out = networks.preprocess(rgbd)
    np.testing.assert_allclose(out[..., :3], 0.5, rtol=1e-6)
    np.testing.assert_allclose(out[..., 3], 0.5, rtol=1e-6)


def test_batchnorm_train_vs_inference():
    cfg = TD3Config(**SMALL)
    _, critic = networks.make_networks(cfg)
    obs = _obs(0, 8, 1)
    act = npi.uniform(1, (8, 4), -1.0, 1.0) * 3 + 1
    v = npi.variables(critic, 2, obs, act)
    q_inf = critic.apply(v, obs, act, train=False)
    q_tr, upd = critic.apply(v, obs, act, train=True, mutable=["batch_stats"])
    assert not np.allclose(q_inf, q_tr, atol=1e-4)
    before = jax.tree.leaves(v["batch_stats"])
    after = jax.tree.leaves(upd["batch_stats"])
    assert len(before) == len(after) == 8  # 2 critics x 2 BatchNorms x (mean, var)
    assert all(not np.allclose(b, a) for b, a in zip(before, after, strict=True))
    # Inference mode neither needs nor changes the statistics.
    q_inf2 = critic.apply({"params": v["params"], "batch_stats": upd["batch_stats"]}, obs, act)
    assert not np.allclose(q_inf, q_inf2)


# --------------------------------------------------------------------------- replay


def _batch(ids, obs_shape=(84, 84, 1), seed=None):
    ids = np.asarray(ids, np.float32)
    b = len(ids)
    obs = npi.uniform(int(ids.sum()) if seed is None else seed, (b, *obs_shape), 0.0, 0.1)
    return replay.Transition(
        obs=obs,
        action=jnp.tile(jnp.asarray(ids)[:, None], (1, 4)),
        reward=jnp.asarray(ids) * 10,
        next_obs=obs[::-1],
        done=jnp.asarray(ids) % 2 == 1,
    )


def test_replay_masked_insert_and_wraparound():
    buf = replay.init(5, (84, 84, 1))
    ins = jax.jit(replay.insert)
    buf = ins(buf, _batch([1, 2, 3, 4]), jnp.array([True, False, True, True]))
    assert int(buf.pos) == 3 and int(buf.size) == 3
    np.testing.assert_array_equal(buf.action[:, 0], [1, 3, 4, 0, 0])
    buf = ins(buf, _batch([5, 6, 7, 8]), jnp.array([True, True, False, True]))
    assert int(buf.pos) == 1 and int(buf.size) == 5
    np.testing.assert_array_equal(buf.action[:, 0], [8, 3, 4, 5, 6])  # 8 wrapped to row 0
    np.testing.assert_array_equal(buf.reward, [80, 30, 40, 50, 60])
    np.testing.assert_array_equal(buf.done, [False, True, False, True, False])
    buf = ins(buf, _batch([9, 10, 11, 12]), jnp.zeros(4, bool))  # nothing stored
    assert int(buf.pos) == 1 and int(buf.size) == 5
    np.testing.assert_array_equal(buf.action[:, 0], [8, 3, 4, 5, 6])
    assert ins._cache_size() == 1  # one compilation for every mask


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_replay_compact_round_trip(channels):
    shape = (84, 84, channels)
    buf = replay.init(10, shape)
    rgb_parts = {1: [], 3: ["rgb"], 4: ["rgb"]}[channels]
    h_parts = {1: ["height"], 3: [], 4: ["height"]}[channels]
    for k in rgb_parts:
        assert buf.obs[k].dtype == jnp.uint8
    for k in h_parts:
        assert buf.obs[k].dtype == jnp.uint16
    b = _batch([1, 2, 3, 4], shape, 7)
    if channels >= 3:  # RGB channels in [0, 1]
        obs = b.obs.at[..., :3].set(npi.uniform(8, (4, 84, 84, 3)))
        b = b.replace(obs=obs, next_obs=obs[::-1])
    buf = replay.insert(buf, b, jnp.array([True, True, False, True]))
    s = replay.sample(buf, jax.random.PRNGKey(3), 64)
    ids = np.asarray(s.action[:, 0]).astype(int)
    assert set(ids) == {1, 2, 4}  # uniform over the filled part only, all rows drawn
    src = {int(i): j for j, i in enumerate(np.asarray(b.action[:, 0]))}
    rows = np.array([src[i] for i in ids])
    tol = np.zeros(channels)
    if channels == 1:
        tol[:] = replay.HEIGHT_UNIT / 2
    else:
        tol[:3] = 0.5 / 255
        tol[3:] = replay.HEIGHT_UNIT / 2
    for got, want in ((s.obs, b.obs), (s.next_obs, b.next_obs)):
        err = np.abs(np.asarray(got) - np.asarray(want)[rows]).max(axis=(0, 1, 2))
        assert np.all(err <= tol + 1e-6), (err, tol)
    np.testing.assert_array_equal(s.reward, np.asarray(b.reward)[rows])
    np.testing.assert_array_equal(s.done, np.asarray(b.done)[rows])


def test_bytes_per_transition():
    assert replay.bytes_per_transition((84, 84, 1)) == 28_245
    assert replay.bytes_per_transition((84, 84, 3)) == 42_357
    assert replay.bytes_per_transition((84, 84, 4)) == 70_581
    buf = replay.init(3, (84, 84, 1))
    stored = sum(x.nbytes for x in jax.tree.leaves(buf)) - buf.pos.nbytes - buf.size.nbytes
    assert stored == 3 * 28_245


# --------------------------------------------------------------------------- targets, acting


def test_td3_target_by_hand():
    gamma, std, clip = 0.5, 1.0, 0.25  # std 1 so that the clip is active
    reward = jnp.array([1.0, 0.5, -1.0])
    done = jnp.array([False, True, False])
    next_obs = jnp.zeros((3, 2))
    pi = np.array([[0.1, -0.2, 0.3, 0.9], [0.0, 0.0, -0.5, 0.0], [-0.95, 0.5, 0.7, -0.1]])
    rng = jax.random.PRNGKey(42)

    def q_fn(o, a):  # Q1 = sum(a), Q2 = a0 - a1 + 2 a3
        return jnp.stack([a.sum(-1), a[:, 0] - a[:, 1] + 2 * a[:, 3]])

    y = losses.td3_target(
        reward, done, next_obs, rng, lambda o: jnp.asarray(pi, jnp.float32), q_fn,
        gamma=gamma, noise_std=std, noise_clip=clip,
    )  # fmt: skip
    eps = np.clip(std * np.asarray(jax.random.normal(rng, (3, 4))), -clip, clip)
    eps[:, 2] = 0.0  # no smoothing noise on a3
    a = np.clip(pi + eps, -1, 1)
    q1, q2 = a.sum(-1), a[:, 0] - a[:, 1] + 2 * a[:, 3]
    want = np.asarray(reward) + gamma * (1 - np.asarray(done)) * np.minimum(q1, q2)
    np.testing.assert_allclose(y, want, rtol=1e-6, atol=1e-6)
    assert float(y[1]) == 0.5  # done: the reward alone
    assert np.any(np.abs(eps[:, [0, 1, 3]]) == clip)  # the clip was exercised

    # a3 passes without noise: a critic that reads only a3 gives r + gamma * pi(s')_3 exactly.
    y3 = losses.td3_target(
        reward, jnp.zeros(3, bool), next_obs, rng, lambda o: jnp.asarray(pi, jnp.float32),
        lambda o, a: jnp.stack([a[:, 2], a[:, 2]]), gamma=gamma, noise_std=std, noise_clip=clip,
    )  # fmt: skip
    np.testing.assert_allclose(y3, np.asarray(reward) + gamma * pi[:, 2], rtol=1e-6)


def test_act_noise_rules():
    cfg = TD3Config(**SMALL)
    act = choosers.make_act(cfg)
    ts = npi.train_state(cfg, 0, (84, 84, 1))
    obs = _obs(1, 16, 1)
    clean = act(ts.actor_params, obs, jax.random.PRNGKey(2), 0.0)
    ev = act(ts.actor_params, obs, jax.random.PRNGKey(2), 0.1)
    tr = act(ts.actor_params, obs, jax.random.PRNGKey(2), 0.2, noise_a3=True)
    np.testing.assert_array_equal(ev[:, 2], clean[:, 2])  # evaluation: a3 exact
    assert np.all(np.abs(np.asarray(ev - clean)[:, [0, 1, 3]]) > 0)
    assert np.all(np.abs(np.asarray(tr - clean)) > 0)  # training: noise on all
    assert float(jnp.abs(ev).max()) <= 1.0 and float(jnp.abs(tr).max()) <= 1.0


# --------------------------------------------------------------------------- learning probe

PROBE_SIDE = 36
PROBE_INTERVALS = 14
PROBE_CFG = TD3Config(
    num_envs=16,
    steps_per_interval=16,
    trunk_channels=(4, 8),
    hidden=64,
    batch_size=64,
    buffer_size=4096,
    warmup_pushes=512,
    updates_per_step=1.0,
    tau=0.05,
    bn_momentum=0.9,
    actor_lr=1e-3,
    critic_lr=1e-3,
)


@pytest.fixture(scope="module")
def probe_run():
    env = pe.ContextBandit(side=PROBE_SIDE)
    init, train_interval = td3.make_train(
        VmapWrapper(env, batch_size=PROBE_CFG.num_envs), PROBE_CFG
    )
    carry = init(jax.random.PRNGKey(0))
    t0 = time.perf_counter()
    history = []
    for _ in range(PROBE_INTERVALS):
        carry, m = train_interval(carry)
        history.append(jax.device_get(m))
    jax.block_until_ready(carry)
    wall = time.perf_counter() - t0
    return {"env": env, "carry": carry, "history": history, "wall": wall, "init": init}


def test_probe_compiles_once(probe_run):
    # env.step is traced once per trace of train_interval: 14 calls, one compilation.
    assert probe_run["env"].step_traces == 1


def test_init_compiler_options_keep_the_networks_bit_for_bit(probe_run):
    # make_train compiles its learner's init with init_compiler_options (on a CPU, LLVM level 1,
    # to compile faster): the same state as XLA's default compile of the same function.
    assert td3.init_compiler_options("cpu") == {"xla_backend_optimization_level": 1}
    assert td3.init_compiler_options("gpu") is None
    init = probe_run["init"]
    key = jax.random.PRNGKey(0)
    carry = init(key)  # compiled already
    _, k_learner = init.worlds(key)
    default, _ = jax.jit(init.learner.__wrapped__)(k_learner, carry.env_state.obs)
    leaves = jax.tree.leaves(carry.train_state)
    assert len(leaves) > 50  # networks, targets, optimiser states
    for a, b in zip(leaves, jax.tree.leaves(default), strict=True):
        np.testing.assert_array_equal(a, b)
    assert not any(np.any(np.asarray(x)) for x in jax.tree.leaves(carry.buffer))  # empty


def test_probe_loop_bookkeeping(probe_run):
    h = probe_run["history"]
    n = PROBE_CFG.num_envs * PROBE_CFG.steps_per_interval
    for m in h:
        # Every other decision is the env's reset step (not a push, not stored).
        assert int(m["pushes"]) == n // 2
        assert int(m["episodes"]) == n // 2  # one-push episodes
        np.testing.assert_allclose(m["episode/return"], m["push_reward_sum"], rtol=1e-5)
        assert float(m["episode/pushes"]) == n // 2
    # Episodes that began once the warm-up was over: 16 worlds push together every other
    # decision (8 push steps an interval), so the 512 warm-up pushes end at push step 32, the
    # end of interval 4; an episode ending at push step j began after push step j - 1, and
    # counts when 16 (j - 1) >= 512: none in intervals 1-4, all 128 from interval 5.
    assert [int(m["policy_episodes"]) for m in h] == [0] * 4 + [n // 2] * (len(h) - 4)
    # (interval 4's last decision, a reset step, already comes after the 512th push)
    assert [float(m["warmup_fraction"]) for m in h[3:5]] == [15 / 16, 0.0]
    for m in h[4:]:
        assert float(m["policy_episode/return"]) == float(m["episode/return"])
    assert float(h[0]["warmup_fraction"]) == 1.0 and float(h[-1]["warmup_fraction"]) == 0.0
    # Update-to-data ratio 1: one update per stored push once the buffer holds a batch.
    for m in h[1:]:
        assert int(m["updates"]) == int(m["pushes"])
        assert int(m["actor_updates"]) == int(m["updates"]) // PROBE_CFG.policy_delay
    ts = probe_run["carry"].train_state
    assert int(ts.pushes) == PROBE_INTERVALS * n // 2
    assert int(probe_run["carry"].buffer.size) == min(int(ts.pushes), PROBE_CFG.buffer_size)


def test_probe_learns_known_q_and_optimum(probe_run):
    cfg = PROBE_CFG
    ts = probe_run["carry"].train_state
    actor, critic = networks.make_networks(cfg)
    ctx = jnp.array([0, 0, 0, 0, 1, 1, 1, 1])
    obs = jax.vmap(lambda k, c: pe.probe_obs(k, c, PROBE_SIDE))(
        jax.random.split(jax.random.PRNGKey(123), 8), ctx
    )
    a_star = jnp.asarray(pe.A_STAR)[ctx]
    online = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
    target = {"params": ts.target_critic_params, "batch_stats": ts.target_critic_batch_stats}
    q_fn = jax.jit(critic.apply)  # inference mode: running averages
    errs, errs_online = [], []
    for off in ([0, 0, 0, 0], [0.2, 0, -0.2, 0], [0, -0.2, 0, 0.2]):
        a = a_star + jnp.asarray(off)
        q_true = pe.reward(a, ctx)
        # f32[2, 8]: both twins, 4 observations of each context
        errs.append(float(jnp.abs(q_fn(target, obs, a) - q_true).max()))
        errs_online.append(float(jnp.abs(q_fn(online, obs, a) - q_true).max()))
    pi = jax.jit(actor.apply)({"params": ts.actor_params}, obs)
    pi_err = float(jnp.abs(pi - a_star).max())
    r_pi = pe.reward(pi, ctx)
    last = probe_run["history"][-1]
    print(
        f"\nprobe: {int(ts.critic_steps)} updates in {probe_run['wall']:.1f} s; "
        f"|Q - Q*| max at a*, a*+d1, a*+d2: target critics {np.round(errs, 3).tolist()}, "
        f"online {np.round(errs_online, 3).tolist()}; "
        f"|pi - a*| max {pi_err:.3f}; r(pi) min {float(r_pi.min()):.3f}; "
        f"last interval push reward (with expl noise) {float(last['push_reward_mean']):.3f}"
    )
    # The target critics (Polyak averages) are the Q that TD3 bootstraps from; the online ones
    # fluctuate more from update to update (Adam at lr 1e-3, batch statistics).
    assert max(errs) < 0.1
    assert max(errs_online) < 0.15
    assert pi_err < 0.25
    assert bool(jnp.all(jnp.sign(pi[:, 0]) == jnp.where(ctx == 0, 1.0, -1.0)))  # reads the image
    assert float(r_pi.min()) > 0.95
    # Random pushes earn about -0.7 on average here; the trained, noisy policy nearly 0.92 (max).
    assert float(last["push_reward_mean"]) > 0.85


# --------------------------------------------------------------------------- checkpoints


def _tree_equal(a, b):
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    return len(la) == len(lb) and all(
        np.asarray(x).dtype == np.asarray(y).dtype and np.array_equal(x, y)
        for x, y in zip(la, lb, strict=True)
    )


def test_checkpoint_round_trip(probe_run, tmp_path):
    ts = probe_run["carry"].train_state
    buf = probe_run["carry"].buffer
    shape = (PROBE_SIDE, PROBE_SIDE, 1)
    wd = str(tmp_path / "run")
    checkpoint.save(wd, 3, ts, PROBE_CFG, obs_shape=shape, buffer=buf)
    checkpoint.save(wd, 7, ts, PROBE_CFG, obs_shape=shape)
    assert os.path.isfile(os.path.join(wd, "config.json"))
    assert checkpoint.latest_step(wd) == 7
    ts2, cfg2, meta, none = checkpoint.restore(wd)
    assert cfg2 == PROBE_CFG and meta["obs_shape"] == shape and none is None
    assert _tree_equal(ts, ts2)
    assert jax.tree.structure(ts) == jax.tree.structure(ts2)
    _, _, _, buf2 = checkpoint.restore(wd, 3, with_buffer=True)
    assert _tree_equal(buf, buf2)
    with pytest.raises(FileNotFoundError, match="no saved buffer"):
        checkpoint.restore(wd, 7, with_buffer=True)

    pol = checkpoint.restore_policy(wd)
    assert pol.step == 7 and pol.obs_shape == shape
    obs = jax.vmap(lambda k, c: pe.probe_obs(k, c, PROBE_SIDE))(
        jax.random.split(jax.random.PRNGKey(5), 4), jnp.array([0, 1, 0, 1])
    )
    want = jax.jit(choosers.make_act(PROBE_CFG))(ts.actor_params, obs, jax.random.PRNGKey(9), 0.1)
    np.testing.assert_array_equal(pol.act(obs, jax.random.PRNGKey(9)), want)

    # A policy-only checkpoint acts the same and holds a fraction of the bytes.
    pd = str(tmp_path / "policy")
    checkpoint.save_policy(pd, 11, ts.actor_params, PROBE_CFG, obs_shape=shape)
    pol2 = checkpoint.restore_policy(pd)
    assert pol2.step == 11 and pol2.obs_shape == shape
    np.testing.assert_array_equal(pol2.act(obs, jax.random.PRNGKey(9)), want)

    def size(d):
        return sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(d) for f in fs)

    assert size(os.path.join(pd, "11")) < size(os.path.join(wd, "7")) / 4
    with pytest.raises(ValueError, match="cannot restore"):
        checkpoint.restore(pd)  # no train state in a policy checkpoint

    # With the critics saved beside the actor, `select` scores candidates as training does:
    # noise-free, the best of the actor's action and n random ones by min(Q1, Q2).
    assert pol2.select is None
    # Freshly initialised critics, so that random candidates beat the trained actor's action.
    fresh = npi.train_state(PROBE_CFG, 3, shape, 4)
    cv = {"params": fresh.critic_params, "batch_stats": fresh.critic_batch_stats}
    pc = str(tmp_path / "policy_critic")
    checkpoint.save_policy(pc, 12, ts.actor_params, PROBE_CFG, obs_shape=shape, critic_vars=cv)
    pol3 = checkpoint.restore_policy(pc)
    _, critic = networks.make_networks(PROBE_CFG)
    key = jax.random.PRNGKey(4)
    trained = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}

    @jax.jit  # one compile for the references (op by op, each op compiles on its own)
    def references(ts, cv, obs):
        a = choosers.make_act(PROBE_CFG)(ts.actor_params, obs, jax.random.PRNGKey(0), 0.0)
        best = [
            choosers.best_candidate(
                obs, a[:, None], jax.random.fold_in(key, 1), 8,
                lambda o, c, v=v: critic.apply(v, o, c, train=False),
            )
            for v in (cv, trained)
        ]  # fmt: skip
        want = choosers.make_turned_select(PROBE_CFG, "mirror")(ts.actor_params, cv, obs, key, 0.0)
        return a, best[0], best[1][0], want

    a, (best, q_best, q_pi), best_trained, want = references(ts, cv, obs)
    np.testing.assert_allclose(pol3.select(obs, key, 8, 0.0), best, rtol=1e-6, atol=1e-6)
    assert bool(jnp.all(q_best >= q_pi)) and not np.allclose(best, a)
    np.testing.assert_allclose(pol.select(obs, key, 8, 0.0), best_trained, rtol=1e-6, atol=1e-6)
    noisy = pol3.select(obs, key, 8)  # evaluation noise on every component but a3
    np.testing.assert_array_equal(noisy[:, choosers.A3], best[:, choosers.A3])
    assert not np.allclose(noisy, best)
    # `turned` is the orientation-picking policy on the saved critics; none without them.
    assert pol2.turned is None
    np.testing.assert_allclose(pol3.turned(obs, key, "mirror", 0.0), want, atol=1e-6)


def test_vmapped_runs_match_separate_runs():
    """make_train_runs: two runs (own keys, own gammas) in one program give the runs that
    make_train gives one at a time, and the vmapped interval compiles once."""
    cfg = TD3Config(
        num_envs=4, steps_per_interval=4, trunk_channels=(2,), hidden=8, batch_size=8,
        buffer_size=64, warmup_pushes=8, updates_per_step=1.0,
    )  # fmt: skip
    env = pe.ContextBandit(side=PROBE_SIDE)
    benv = VmapWrapper(env, batch_size=cfg.num_envs)
    keys = [jax.random.PRNGKey(3), jax.random.PRNGKey(4)]
    gammas = [0.5, 0.9]
    init_r, interval_r = td3.make_train_runs(benv, cfg, 2)
    carry = init_r(jnp.stack(keys), jnp.asarray(gammas))
    for _ in range(3):
        carry, m = interval_r(carry)
    assert env.step_traces == 1
    assert m["updates"].shape == (2,) and np.all(np.asarray(m["updates"]) > 0)
    init, interval = td3.make_train(benv, cfg)  # gamma is data: one program for both runs
    for r, (k, g) in enumerate(zip(keys, gammas, strict=True)):
        c1 = init(k)
        # Committed as init's carry is: an uncommitted gamma would lower another program.
        gamma = jax.device_put(jnp.float32(g), c1.train_state.gamma.sharding)
        c1 = c1.replace(train_state=c1.train_state.replace(gamma=gamma))
        for _ in range(3):
            c1, _ = interval(c1)
        ts1 = c1.train_state
        tsr = jax.tree.map(lambda x, r=r: x[r], carry.train_state)
        assert float(tsr.gamma) == pytest.approx(g)
        assert int(tsr.critic_steps) == int(ts1.critic_steps)
        for a, b in zip(jax.tree.leaves(tsr.actor_params), jax.tree.leaves(ts1.actor_params),
                        strict=True):  # fmt: skip
            # Rounding only: Adam's normalised step moves a weight whose gradient is near zero
            # by up to lr (3e-4) whatever the gradient's rounding, so the runs part by a few lr.
            np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-3)
    with pytest.raises(ValueError, match="3 keys for 2 runs"):
        init_r(jax.random.split(jax.random.PRNGKey(0), 3))


# A failed read of the garbled files can leave a tensorstore callback to an asyncio loop that
# orbax has closed; Python reports it as "unraisable" (harmless, intermittent).
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_checkpoint_missing_and_corrupt(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        checkpoint.restore(str(tmp_path / "nothing"))
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no checkpoint steps"):
        checkpoint.restore_policy(str(tmp_path / "empty"))

    cfg = TD3Config(trunk_channels=(2,), hidden=4, batch_size=4, buffer_size=8)
    ts = losses.create_train_state(cfg, jax.random.PRNGKey(0), (36, 36, 1))
    wd = tmp_path / "run"
    checkpoint.save(str(wd), 1, ts, cfg, obs_shape=(36, 36, 1))
    with pytest.raises(FileNotFoundError, match="step 2 not in"):
        checkpoint.restore(str(wd), 2)
    # Corrupt array data: every data file of the state item overwritten with garbage.
    for root, _, files in os.walk(wd / "1" / "state"):
        for f in files:
            if "ocdbt" in root or f.endswith(".ocdbt") or root.endswith("/d"):
                with open(os.path.join(root, f), "wb") as fh:
                    fh.write(b"\x00garbage")
    with pytest.raises(ValueError, match="checksum mismatch"):  # its manifest names the file
        checkpoint.restore(str(wd))
    (wd / "1" / checkpoint.MANIFEST_FILE).unlink()  # a save a kill cut short
    with pytest.raises(ValueError, match="incomplete save"):
        checkpoint.restore(str(wd))
    # Corrupt metadata (the config JSON inside the step).
    checkpoint.save(str(wd), 2, ts, cfg, obs_shape=(36, 36, 1))
    for root, _, files in os.walk(wd / "2" / "meta"):
        for f in files:
            with open(os.path.join(root, f), "w") as fh:
                fh.write("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        checkpoint.restore_policy(str(wd), 2)


# --------------------------------------------------------------------------- push-frame patch


_patch = jax.jit(networks.push_patch, static_argnums=(2, 3))  # one compile per patch side


def _pixel_centre(i: int, j: int, res: int, table: float) -> tuple[float, float]:
    """Table (x, y) in m of pixel (i, j)'s centre (the frame contract of DESIGN.md)."""
    return -table / 2 + (j + 0.5) * table / res, table / 2 - (i + 0.5) * table / res


@pytest.mark.parametrize(
    "dij, zone", [((3, 4), 0.6), ((-4, 3), 0.6), ((0, -5), 0.6), ((4, -3), 0.6), ((3, 4), 0.8)]
)
def test_push_patch_reads_pixels_along_and_beside_the_push(dij, zone):
    """A push from a pixel centre, along a direction that makes 5 pixel spacings a whole
    pixel step (3-4-5 triangles and a quarter turn): the patch reads the pixel 5 spacings
    ahead of the start and the one 5 spacings to its left exactly, from the start and
    direction `primitives.action_to_push` gives (not `push_patch`'s own formula), in the
    paper's push zone and in a wider one (`eval.py --push-zone`)."""
    from mjx_clutter import primitives as prim
    from mjx_clutter.config import EnvConfig

    env = EnvConfig(push_zone=zone)
    res, table, size = 84, env.scene.table_size, 40
    di, dj = dij  # image rows run along -y
    i0, j0 = 40, 45
    theta = np.arctan2(-di, dj)
    x, y = _pixel_centre(i0, j0, res, table)
    action = jnp.asarray(prim.push_to_action(x, y, float(theta), env), jnp.float32)
    start, th = prim.action_to_push(action, env)
    np.testing.assert_allclose(start, [x, y], atol=1e-6)
    img = np.zeros((res, res, 1), np.float32)
    img[i0 + di, j0 + dj] = 1.0  # ahead
    img[i0 - dj, j0 + di] = 2.0  # to the left: (dx, dy) turned +90 degrees
    img[i0, j0] = 3.0  # the start
    p = np.asarray(_patch(jnp.asarray(img), action, size, env.push_zone))[..., 0]
    r0, c0 = size // 2, size // 4
    assert p.shape == (size, size)
    assert p[r0, c0] == pytest.approx(3.0, abs=1e-5)
    assert p[r0, c0 + 5] == pytest.approx(1.0, abs=1e-5)
    assert p[r0 - 5, c0] == pytest.approx(2.0, abs=1e-5)
    assert np.cos(float(th) - theta) == pytest.approx(1.0, abs=1e-6)


def test_push_patch_is_a_plain_crop_at_zero_degrees_and_fills_off_the_table():
    """At 0 degrees the patch is the map's own pixels (an odd side puts the start on a pixel
    row of the grid); pushing off the map's east edge, the columns past it read `PATCH_FILL`."""
    from mjx_clutter import primitives as prim
    from mjx_clutter.config import EnvConfig

    env = EnvConfig()
    res, table, size = 84, env.scene.table_size, 41
    img = np.asarray(_obs(3, 1, 1)[0])
    i0, j0 = 42, 66  # near the east end of the push zone
    x, y = _pixel_centre(i0, j0, res, table)
    action = jnp.asarray(prim.push_to_action(x, y, 0.0, env), jnp.float32)
    p = np.asarray(_patch(jnp.asarray(img), action, size, env.push_zone))[..., 0]
    c0, r0 = size // 4, size // 2
    cols = res - (j0 - c0)  # patch columns still on the map
    crop = img[i0 - r0 : i0 - r0 + size, j0 - c0 :, 0]
    np.testing.assert_allclose(p[:, :cols], crop, atol=1e-6)
    np.testing.assert_allclose(p[:, cols:], networks.PATCH_FILL, atol=1e-6)
    with pytest.raises(ValueError, match="square"):
        networks.push_patch(jnp.zeros((84, 80, 1)), action, size, env.push_zone)
    with pytest.raises(ValueError, match="critic_patch"):
        networks.make_networks(TD3Config(critic_patch=40), action_dim=2)


def test_patch_critic_gives_the_same_q_on_a_turned_table():
    """Turning the table by quarter turns (image and action, `symmetry`) leaves the patch
    critics' Q unchanged: the value depends on the blocks around the push, not on where the
    table's axes are. The paper's critics do not have this property (checked beside it)."""
    from mjx_clutter import symmetry

    obs = _obs(0, 4, 1)
    acts = npi.uniform(1, (4, 4), -1.0, 1.0)
    qs = {}
    for patch in (40, 0):
        _, critic = networks.make_networks(TD3Config(**SMALL, critic_patch=patch))
        v = npi.variables(critic, 2, obs, acts)
        q_fn = jax.jit(critic.apply)
        rows = []
        for k in range(4):
            perm = symmetry.pixel_permutation(84, 84, k, False)
            o = obs.reshape(4, -1, 1)[:, perm].reshape(obs.shape)
            turn = jax.vmap(symmetry.transform_action, in_axes=(0, None, None))
            a = turn(acts, jnp.int32(k), jnp.bool_(False))
            rows.append(q_fn(v, o, a))
        qs[patch] = np.stack(rows)
    for k in range(1, 4):
        np.testing.assert_allclose(qs[40][k], qs[40][0], atol=1e-4)
    assert np.abs(qs[0][1:] - qs[0][0]).max() > 1e-3


def test_patch_critic_update_trains_and_keeps_shapes():
    """One jitted TD3 update with patch critics (84x84 depth, candidates 4): finite losses,
    changed critic and actor parameters of the shapes `create_train_state` made."""
    cfg = TD3Config(**SMALL, critic_patch=24, candidates=4, batch_size=8, policy_delay=1)
    ts = npi.train_state(cfg, 0, (84, 84, 1), 4)
    b = 8
    batch = replay.Transition(
        obs=_obs(1, b, 1),
        action=npi.uniform(2, (b, 4), -1.0, 1.0),
        reward=jnp.linspace(0.0, 1.0, b),
        next_obs=_obs(3, b, 1),
        done=jnp.zeros((b,), bool),
    )
    ts2, m = jax.jit(losses.make_update(cfg, 4))(ts, batch)
    assert np.isfinite(float(m["critic_loss"])) and np.isfinite(float(m["actor_loss"]))
    assert _shapes(ts2.critic_params) == _shapes(ts.critic_params)
    moved = jax.tree.map(
        lambda a, c: float(jnp.abs(a - c).max()), ts.critic_params, ts2.critic_params
    )
    assert max(jax.tree.leaves(moved)) > 0
    moved = jax.tree.map(
        lambda a, c: float(jnp.abs(a - c).max()), ts.actor_params, ts2.actor_params
    )
    assert max(jax.tree.leaves(moved)) > 0
    assert "Trunk_0" in ts.critic_params["q1"]  # the patch trunk, not the paper's critic


# --------------------------------------------------------------------------- candidates


def test_critic_scores_candidates_in_one_pass():
    cfg = TD3Config(**SMALL)
    _, critic = networks.make_networks(cfg)
    obs = _obs(0, 3, 1)
    cands = npi.uniform(1, (3, 5, 4), -1.0, 1.0)
    v = npi.variables(critic, 2, obs, cands[:, 0])
    q = critic.apply(v, obs, cands)
    assert q.shape == (2, 3, 5)
    for k in range(5):  # the same Q as one action per observation
        np.testing.assert_allclose(q[:, :, k], critic.apply(v, obs, cands[:, k]), atol=1e-5)


def test_best_candidate_by_hand():
    t = np.array([0.3, -0.6, 0.5, 0.1], np.float32)

    def q_fn(o, a):  # Q1 = -|a - t|^2, Q2 = Q1 - 0.2 a0: the min decides
        q1 = -jnp.sum((a - t) ** 2, axis=-1)
        return jnp.stack([q1, q1 - 0.2 * a[..., 0]])

    fixed = jnp.asarray([[[0.0, 0.0, 0.0, 0.0], [0.3, -0.6, 0.5, 0.1]], [[0.9] * 4, [-0.9] * 4]])
    rng = jax.random.PRNGKey(7)
    best, q_best, q_first = choosers.best_candidate(jnp.zeros((2, 1)), fixed, rng, 6, q_fn)
    rand = np.asarray(jax.random.uniform(rng, (2, 6, 4), jnp.float32, -1.0, 1.0))
    cands = np.concatenate([np.asarray(fixed), rand], axis=1)
    q1 = -np.sum((cands - t) ** 2, -1)
    score = np.minimum(q1, q1 - 0.2 * cands[..., 0])
    k = score.argmax(1)
    np.testing.assert_allclose(best, cands[np.arange(2), k], atol=1e-6)
    np.testing.assert_allclose(q_best, score.max(1), atol=1e-5)
    np.testing.assert_allclose(q_first, score[:, 0], atol=1e-5)
    assert k[0] == 1  # world 0's second fixed action is t itself, the maximum of Q1 and Q2
    # Equal scores: the first fixed action (the actor's) is kept.
    flat = lambda o, a: jnp.zeros((2, *a.shape[:-1]))  # noqa: E731
    kept, _, _ = choosers.best_candidate(jnp.zeros((2, 1)), fixed, rng, 6, flat)
    np.testing.assert_array_equal(kept, fixed[:, 0])


# With 32-row minibatches the actor's worst reward over the test's 8 images crossed 0.9 by
# interval 16 of seed 1 and stayed above 0.98 to 36 (seed 2: by 24), and the critics' value of the
# peak was within 0.2 of 1 from interval 20 (seed 2: from 32). With a cone of radius 0.25 the
# critics did not learn it in 48 intervals (seed 1); they did with the Fourier features of the
# action that were retired. 26 keeps a margin for seed 1.
CANDIDATE_INTERVALS = 26


@pytest.fixture(scope="module")
def candidate_run():
    """The probe's loop on the two-peak bandit, with critic-scored candidates: the actor has to
    leave the broad hill's slope for the narrow cone."""
    cfg = dataclasses.replace(PROBE_CFG, candidates=64, batch_size=32)
    env = pe.TwoPeakBandit(side=PROBE_SIDE)
    init, train_interval = td3.make_train(VmapWrapper(env, batch_size=cfg.num_envs), cfg)
    carry = init(jax.random.PRNGKey(1))
    for _ in range(CANDIDATE_INTERVALS):
        carry, _ = train_interval(carry)
    return cfg, env, carry


def test_candidates_find_the_narrow_peak(candidate_run):
    # Without candidates (the paper's TD3) the same loop ended on the broad hill (reward 0.5;
    # seed 1, 32 intervals).
    cfg, env, carry = candidate_run
    assert env.step_traces == 1
    ts = carry.train_state
    actor, critic = networks.make_networks(cfg)
    obs = jax.vmap(lambda k, c: pe.probe_obs(k, c, PROBE_SIDE))(
        jax.random.split(jax.random.PRNGKey(123), 8), jnp.array([0, 1] * 4)
    )
    explore = choosers.make_explore(dataclasses.replace(cfg, expl_noise=0.0))
    peak = jnp.tile(jnp.asarray([*pe.NARROW, 0.0, 0.0]), (8, 1))

    @jax.jit  # one compile for all the figures (op by op, each op compiles on its own)
    def figures(ts, obs):
        pi = actor.apply({"params": ts.actor_params}, obs)
        online = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
        q = lambda x: critic.apply(online, obs, x)  # noqa: E731
        # `make_explore` without noise: the critic-scored action
        a = explore(ts, obs, jax.random.PRNGKey(5))
        return pe.two_peak_reward(pi), q(peak), q(a).min(0), q(pi).min(0)

    r_pi, q_peak, q_a, q_pi = figures(ts, obs)
    assert float(r_pi.min()) > 0.9
    assert float(jnp.abs(q_peak - 1.0).max()) < 0.2  # the critic has the cone's height
    assert bool(jnp.all(q_a >= q_pi - 1e-5))  # it scores at least the actor's action
