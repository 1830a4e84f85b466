"""The table's symmetries (`symmetry`): images against C MuJoCo's mj_ray on turned clutter,
actions against hand-computed pushes, the minibatch augmentation, and the choosers that score
the actor's pushes on turned images."""

import math

import jax
import jax.numpy as jnp
import mujoco
import np_init as npi
import numpy as np
import pytest
from test_render import _c_image

from mjx_clutter import choosers, networks, replay, scene, symmetry
from mjx_clutter import primitives as prim
from mjx_clutter.config import SYMMETRY_GROUPS, EnvConfig, TD3Config

CFG = EnvConfig()
RES = 84
# An arrangement with no symmetry of its own: a turned long block and two cubes.
OBJECTS = [
    {"size": "long", "x": 0.07, "y": 0.03, "yaw": 0.3},
    {"size": "cube", "x": -0.05, "y": -0.08, "yaw": 0.1},
    {"size": "cube", "x": -0.10, "y": 0.06, "yaw": 0.0},
]
ELEMENTS = [(k, m) for m in (False, True) for k in range(4)]


def _turned(objs, k, mirror):
    """The arrangement under (k quarter turns CCW, mirror x -> -x first), by hand."""
    out = []
    for o in objs:
        x, y, yaw = o["x"], o["y"], o["yaw"]
        if mirror:
            x, yaw = -x, math.pi - yaw
        for _ in range(k):
            x, y = -y, x
        out.append({**o, "x": x, "y": y, "yaw": yaw + k * math.pi / 2})
    return out


@pytest.fixture(scope="module")
def model():
    return scene.build_model(CFG.scene)


def _mj_ray_heights(m, objs):
    """84x84 heights (m) by C MuJoCo's mj_ray (test_render's reference) of an arrangement."""
    lay = scene.layout(m, CFG.scene)
    d = mujoco.MjData(m)
    q = scene.arrangement_qpos(objs, lay, CFG.scene)
    for i, a in enumerate(lay.block_qadr):
        d.qpos[a : a + scene.BLOCK_NQ] = q[i]
    mujoco.mj_forward(m, d)
    return _c_image(m, d, RES)[0]


def test_turned_image_is_the_image_of_the_turned_clutter(model):
    """For each of the 8 symmetries, the permuted mj_ray image of the clutter equals the mj_ray
    image of the clutter turned by hand (up to pixels on a block's edge)."""
    base = _mj_ray_heights(model, OBJECTS)
    assert base.max() == pytest.approx(0.04, abs=1e-3)  # the blocks are seen
    for k, m in ELEMENTS:
        want = _mj_ray_heights(model, _turned(OBJECTS, k, m))
        got = base.reshape(-1)[symmetry.pixel_permutation(RES, RES, k, m)].reshape(RES, RES)
        off = np.abs(got - want) > 1e-3
        assert off.mean() < 0.01, (k, m, off.sum())
        if (k, m) != (0, False):
            assert np.mean(np.abs(base - want) > 1e-3) > 0.02  # the turn does change the image


@pytest.mark.parametrize(
    "start, theta, k, mirror, want_start, want_theta",
    [
        # A quarter turn: (0.06, 0.03) -> (-0.03, 0.06); east -> north.
        ((0.06, 0.03), 0.0, 1, False, (-0.03, 0.06), math.pi / 2),
        # A half turn: south-west -> north-east.
        ((0.02, -0.05), -3 * math.pi / 4, 2, False, (-0.02, 0.05), math.pi / 4),
        # The mirror: 30 deg -> 150 deg, the side swaps.
        ((0.06, 0.03), math.pi / 6, 0, True, (-0.06, 0.03), 5 * math.pi / 6),
        # Mirror, then three quarter turns: (x, y) -> (-x, y) -> (y, x); 100 deg -> 80 -> 350.
        ((0.1, -0.04), math.radians(100), 3, True, (-0.04, 0.1), math.radians(-10)),
    ],
)
def test_turned_action_is_the_turned_push(start, theta, k, mirror, want_start, want_theta):
    """action_to_push of the turned action is the push turned by hand."""
    a = jnp.asarray(prim.push_to_action(*start, theta, CFG), jnp.float32)
    a = a.at[2].multiply(1.4)  # a3's magnitude is kept, only its sign follows the side
    got = symmetry.transform_action(a, jnp.int32(k), jnp.bool_(mirror))
    s, th = prim.action_to_push(got, CFG)
    assert np.asarray(s) == pytest.approx(want_start, abs=1e-6)
    assert math.remainder(float(th) - want_theta, 2 * math.pi) == pytest.approx(0, abs=1e-5)
    assert abs(float(got[2])) == pytest.approx(0.7, abs=1e-6)


def test_augment_turns_rows_alike_and_keeps_rewards():
    """augment("d4") gives every row one element for obs, next_obs and action; rewards and ends
    stay; "none" returns the batch itself; each of the 8 elements is drawn."""
    rng = np.random.default_rng(0)
    b = 256
    obs = jnp.asarray(rng.random((b, 6, 6, 2)), jnp.float32)
    batch = replay.Transition(
        obs=obs,
        action=jnp.asarray(rng.uniform(-1, 1, (b, 4)), jnp.float32),
        reward=jnp.asarray(rng.random(b), jnp.float32),
        next_obs=obs + 1.0,
        done=jnp.asarray(rng.random(b) < 0.5),
    )
    assert symmetry.augment(batch, jax.random.PRNGKey(0), "none") is batch
    out = jax.jit(lambda bt, r: symmetry.augment(bt, r, "d4"))(batch, jax.random.PRNGKey(1))
    np.testing.assert_array_equal(out.reward, batch.reward)
    np.testing.assert_array_equal(out.done, batch.done)
    np.testing.assert_allclose(out.next_obs, out.obs + 1.0, atol=1e-6)
    seen = set()
    for r in range(b):
        o = np.asarray(batch.obs[r])
        for k, m in ELEMENTS:
            p = symmetry.pixel_permutation(6, 6, k, m)
            img = o.reshape(36, 2)[p].reshape(6, 6, 2)
            if np.array_equal(img, np.asarray(out.obs[r])):
                want = symmetry.transform_action(batch.action[r], jnp.int32(k), jnp.bool_(m))
                np.testing.assert_allclose(out.action[r], want, atol=1e-6)
                seen.add((k, m))
                break
        else:
            raise AssertionError(f"row {r} is no symmetry of its source")
    assert len(seen) == 8
    with pytest.raises(ValueError, match="augment"):
        symmetry.augment(batch, jax.random.PRNGKey(0), "rot45")


def test_the_configs_name_the_groups_symmetry_holds():
    """TD3Config checks `augment` against config.SYMMETRY_GROUPS without importing jax; those
    names are the groups whose elements `symmetry.GROUPS` holds, each led by the identity."""
    assert tuple(symmetry.GROUPS) == SYMMETRY_GROUPS
    assert all(els[0] == (0, False) for els in symmetry.GROUPS.values())
    with pytest.raises(ValueError, match="augment"):
        TD3Config(augment="rot45")


def test_inverse_undoes_each_element():
    """transform_action by an element, then by `inverse` of it, gives the action back (a3 by
    its sign and magnitude), for random actions of both sides and all 8 elements."""
    rng = np.random.default_rng(1)
    a = rng.uniform(-0.95, 0.95, (64, 4)).astype(np.float32)
    a[:, 2] = np.where(np.abs(a[:, 2]) < 0.05, 0.5, a[:, 2])  # a3 clear of the side boundary
    a = jnp.asarray(a)
    for k, m in ELEMENTS:
        ik, im = symmetry.inverse(k, m)
        there = jax.vmap(symmetry.transform_action, (0, None, None))(a, k, m)
        back = jax.vmap(symmetry.transform_action, (0, None, None))(there, ik, im)
        np.testing.assert_allclose(back, a, atol=2e-6, err_msg=f"element {(k, m)}")


@pytest.fixture(scope="module")
def small_policy():
    cfg = TD3Config(trunk_channels=(2,), hidden=8, batch_size=4, buffer_size=8)
    ts = npi.train_state(cfg, 3, (36, 36, 1))
    cv = {"params": ts.critic_params, "batch_stats": ts.critic_batch_stats}
    return cfg, ts.actor_params, cv


def test_turned_select_is_equivariant(small_policy):
    """The orientation-picking policy (`choosers.make_turned_select`, d4) on an image turned by h
    pushes as on the image itself, turned by h: the 8 proposals and their scores are the same
    set, reordered. Catches a wrong inverse or an image and action turned apart. With the
    identity group alone it is the actor."""
    cfg, actor_params, cv = small_policy
    obs = npi.uniform(4, (5, 36, 36, 1))
    sel = jax.jit(choosers.make_turned_select(cfg, "d4"))
    key = jax.random.PRNGKey(0)
    base = sel(actor_params, cv, obs, key, 0.0)
    turned = symmetry.turned_images(obs, "d4")
    for g, (k, m) in enumerate(ELEMENTS):
        got = sel(actor_params, cv, turned[g], key, 0.0)
        want = jax.vmap(symmetry.transform_action, (0, None, None))(base, k, m)
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=f"element {(k, m)}")
    actor, _ = networks.make_networks(cfg, 4)
    ident = choosers.make_turned_select(cfg, "none")(actor_params, cv, obs, key, 0.0)
    np.testing.assert_allclose(ident, actor.apply({"params": actor_params}, obs), atol=1e-6)
    with pytest.raises(ValueError, match="group"):
        choosers.make_turned_select(cfg, "rot45")


def test_select_with_a_group_scores_the_turned_pushes_and_random_ones_together(small_policy):
    """`choosers.make_select(group="d4")` with no random candidates picks, of the 8 turned-back
    pushes `make_turned_select` proposes, the one with the highest min(Q1, Q2) on the image
    itself (computed here by hand); with random candidates its pick scores at least that. The
    "none" group is the plain critic-scored policy."""
    cfg, actor_params, cv = small_policy
    obs = npi.uniform(5, (5, 36, 36, 1))
    key = jax.random.PRNGKey(1)
    actor, critic = networks.make_networks(cfg, 4)
    turned = symmetry.turned_images(obs, "d4")
    props = jnp.stack([actor.apply({"params": actor_params}, t) for t in turned])  # [8, B, 4]
    props = jnp.swapaxes(symmetry.untransform_actions(props, "d4"), 0, 1)  # [B, 8, 4]

    def score(a):  # f32[B, K, 4] -> min(Q1, Q2) f32[B, K] on the untouched image
        q1, q2 = critic.apply(cv, obs, a, train=False)
        return np.minimum(np.asarray(q1), np.asarray(q2))

    q = score(props)
    want = np.asarray(props)[np.arange(5), q.argmax(1)]
    sel = jax.jit(choosers.make_select(cfg, group="d4"), static_argnums=4)
    np.testing.assert_allclose(sel(actor_params, cv, obs, key, 0, 0.0), want, atol=1e-5)
    with_random = sel(actor_params, cv, obs, key, 16, 0.0)
    assert (score(with_random[:, None])[:, 0] >= q.max(1) - 1e-5).all()
    plain = choosers.make_select(cfg)(actor_params, cv, obs, key, 16, 0.0)
    np.testing.assert_array_equal(
        choosers.make_select(cfg, group="none")(actor_params, cv, obs, key, 16, 0.0), plain
    )
    with pytest.raises(ValueError, match="group"):
        choosers.make_select(cfg, group="rot45")
