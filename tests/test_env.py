"""ClutterEnv: decisions, physics outcomes, rewards and episode rules.

Every test drives the same jitted, batched step (4 worlds, through brax's VmapWrapper and
EpisodeWrapper, unmodified); arrangements and counters are state, so nothing recompiles.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from brax.envs.wrappers.training import EpisodeWrapper, VmapWrapper

from mjx_clutter import grasp as grasp_lib
from mjx_clutter import primitives as prim
from mjx_clutter.config import EnvConfig
from mjx_clutter.env import EPISODE_KEYS, ClutterEnv, replace_world, world_info

N = 4
LONG_GAP = 0.0405  # centre spacing of long blocks side by side, 0.5 mm apart
CUBE = lambda x, y, yaw=0.0: {"size": "cube", "x": x, "y": y, "yaw": yaw}  # noqa: E731
LONG = lambda x, y, yaw=0.0: {"size": "long", "x": x, "y": y, "yaw": yaw}  # noqa: E731
PAIR = [LONG(0.0, -LONG_GAP / 2), LONG(0.0, LONG_GAP / 2)]
SLAB = [LONG(0.0, (k - 1.5) * LONG_GAP) for k in range(4)]


class CountingEnv(ClutterEnv):
    traces = 0

    def step(self, state, action):
        CountingEnv.traces += 1
        return super().step(state, action)


@pytest.fixture(scope="module")
def sim():
    # Random resets place packs (pack_fraction 1): every other test fixes its worlds' layouts,
    # which the packs leave alone, and the pack test then shares this one compiled step.
    # strand_push_reward off its default (0.5, the change term's) so the stranding test sees it.
    env = CountingEnv(EnvConfig(pack_fraction=1.0, pack_bank=4, strand_push_reward=-0.25))
    wrapped = VmapWrapper(EpisodeWrapper(env, episode_length=1000, action_repeat=1))
    jitted = jax.jit(wrapped.step)
    dev = jax.devices()[0]

    def step(s, a):
        # Inputs committed to the device: fresh states and literal actions are uncommitted, and
        # each mix of committed and uncommitted arguments lowers to another program (a compile).
        return jitted(*jax.device_put((s, a), dev))

    step.jitted = jitted

    def init(layouts, grasp_only=False):
        keys = jax.random.split(jax.random.PRNGKey(7), len(layouts))
        states = [env.init_state(k, o, grasp_only) for k, o in zip(keys, layouts, strict=True)]
        s = jax.tree.map(lambda *x: jnp.stack(x), *states)
        # What EpisodeWrapper.reset adds to info.
        z = jnp.zeros(len(layouts))
        s.info.update(
            steps=z, truncation=z, episode_done=z, episode_metrics={"sum_reward": z, "length": z}
        )
        return s

    return env, step, init


def np_(x):
    return np.asarray(x)


def test_grasps_rewards_and_clearing(sim):
    env, step, init = sim
    s = init([[CUBE(0.05, -0.03, 0.4)], [LONG(-0.06, 0.05, 1.0)], PAIR, PAIR])
    # World 1 also drops a cube (slot 0) past the table's edge: it falls off while settling, so
    # it was never in play (n_blocks 1, nothing lost).
    lq, la = world_info(s).layout_q, world_info(s).layout_active
    lq = lq.at[1, 0].set(jnp.array([0.25, 0.0, 0.03, 1.0, 0.0, 0.0, 0.0]))
    s = replace_world(s, layout_q=lq, layout_active=la.at[1, 0].set(True))
    s = step(s, jnp.zeros((N, 4)))  # reset step: the layouts settle
    i = world_info(s)
    assert not np_(s.done).any() and np_(i.n_blocks).tolist() == [1, 1, 2, 2]
    assert np_(i.lost).tolist() == [0, 0, 0, 0]
    assert not np_(i.is_push).any() and not np_(i.is_grasp).any()
    assert np_(i.active.sum(-1)).tolist() == [1, 1, 2, 2]
    # Lone blocks are graspable at their true width; side-by-side pairs (8 cm) are not.
    assert np_(i.grasp.found).tolist() == [True, True, False, False]
    width_m = np_(i.grasp.width) * 0.4 / 288
    np.testing.assert_allclose(width_m[:2], 0.04, atol=0.4 / 288)
    assert np_(i.grasp.n_regions)[2:].tolist() == [1, 1]

    actions = jnp.array(
        [
            [0.0, 0.0, 0.0, 0.0],  # unused: this world grasps
            [0.0, 0.0, 0.0, 0.0],  # unused: this world grasps
            # slide the upper long block of the pair out along +x: start 6 cm left of it
            [-0.06 / 0.12, (LONG_GAP / 2) / 0.12, 0.5, 0.0],
            # shove the whole pair along +y from 1.4 cm below its lower face: it stays one piece
            [0.0, -0.075 / 0.12, -0.5, -1.0],
        ]
    )
    s = step(s, actions)
    i = world_info(s)
    assert np_(i.is_grasp).tolist() == [True, True, False, False]
    assert np_(i.is_push).tolist() == [False, False, True, True]
    assert np_(i.grasp_success)[:2].all()
    ep = {k: np_(getattr(i.episode, k)) for k in EPISODE_KEYS}
    # Lone blocks: grasped off, table clear, episode over and counted as cleared.
    assert np_(s.done)[:2].tolist() == [1, 1] and ep["cleared"][:2].tolist() == [1, 1]
    assert ep["removed"][:2].tolist() == [1, 1] and ep["grasp_successes"][:2].tolist() == [1, 1]
    assert ep["n_blocks"][:2].tolist() == [1, 1] and ep["lost"][:2].tolist() == [0, 0]
    # Push rewards: a grasp appeared after the pair was split (1); the other pair moved but no
    # grasp exists on it (0.5).
    assert np_(s.reward)[2:].tolist() == [1.0, 0.5]
    assert np_(i.grasp.found)[2] and not np_(i.grasp.found)[3]

    # A push into empty space changes nothing and finds nothing: reward 0.
    s = step(s, jnp.array([[0.0] * 4, [0.0] * 4, [0.0] * 4, [-1.0, -1.0, -0.5, 0.0]]))
    assert not np_(world_info(s).is_push)[:2].any()  # worlds 0, 1 take their reset step
    assert np_(world_info(s).is_grasp)[2]  # the split-off block is grasped
    assert np_(world_info(s).is_push)[3] and np_(s.reward)[3] == 0.0


def test_a_push_that_strands_blocks_beyond_the_push_zone_earns_strand_push_reward(sim):
    """The same shove of a side-by-side pair along +y (it stays one piece, no grasp on it)
    earns 0.5 where the pair stays inside the push zone (|y| <= 12 cm) and
    strand_push_reward where it carries a block beyond it; a push that frees a grasp beyond the
    zone still earns 1, and one beyond the zone that strands nothing new earns 0.5."""
    env, step, init = sim
    zone = env.cfg.push_zone_half
    pair = lambda y, x=0.0: [LONG(x, y - LONG_GAP / 2), LONG(x, y + LONG_GAP / 2)]  # noqa: E731
    # World 3: a pair already beyond the zone (x 15 cm).
    # World 0's upper block ends about 2 cm inside the zone (its pair 2 cm below the centre).
    s = init([pair(-0.02), pair(0.04), pair(0.04, x=0.06), pair(0.0, x=0.15)])
    s = step(s, jnp.zeros((N, 4)))
    lower_face = lambda y: y - LONG_GAP / 2 - 0.02  # noqa: E731
    start = lambda y: (lower_face(y) - 0.014) / zone  # noqa: E731
    actions = jnp.array(
        [
            [0.0, start(-0.02), -0.5, -1.0],  # the pair moves, stays inside: 0.5
            [0.0, start(0.04), -0.5, -1.0],  # its upper block ends beyond the zone
            # slide the upper block out along +x, beyond the zone, from 6 cm left of its centre:
            # a grasp appears on it (1)
            [0.0, (0.04 + LONG_GAP / 2) / zone, 0.5, 0.0],
            # shove that pair along +y from the zone's edge: it moves, stays beyond, nothing new
            [1.0, start(0.0), -0.5, -1.0],
        ]
    )
    s = step(s, actions)
    i = world_info(s)
    pos = np_(jax.vmap(prim.block_positions, (0, None))(s.pipeline_state, env.layout))[..., :2]
    beyond = (np.abs(pos).max(-1) > zone) & np_(i.active)
    assert np_(i.is_push).all() and np_(i.lost).tolist() == [0] * N, pos
    assert beyond.sum(-1).tolist() == [0, 1, 1, 2], pos
    assert np_(i.grasp.found).tolist() == [False, False, True, False]
    assert np_(s.reward).tolist() == [0.5, env.cfg.strand_push_reward, 1.0, 0.5]


def test_rules_failures_push_limit_and_invalid_state(sim):
    env, step, init = sim
    # World 0's second cube lies in the path of its push (3.7 cm past the push's start).
    w0 = [CUBE(0.05, 0.05), CUBE(0.165, 0.108)]
    s = init([w0, [CUBE(-0.05, -0.05)], SLAB, [CUBE(0.0, 0.08)]])
    s = step(s, jnp.zeros((N, 4)))
    assert np_(world_info(s).grasp.found).tolist() == [True, True, False, True]
    # World 0: two failures in a row: it must push although a grasp is found; the push knocks
    # its second cube off the table, which earns lost_push_reward (0) although a grasp is still
    # detected after it (the paper's rule alone would pay 1).
    # World 1: a grasp aimed at an empty spot of the table: it lifts nothing and fails honestly.
    # World 2: 14 pushes already: its next push ends the episode, uncleared.
    # World 3: an earlier failure does not stop a good grasp, which resets the count.
    g = world_info(s).grasp
    s = replace_world(
        s,
        failed_in_row=jnp.array([2, 0, 0, 1], jnp.int32),
        grasp=g.replace(center=g.center.at[1].set(jnp.array([250.0, 250.0]))),
        pushes=jnp.array([0, 0, 14, 0], jnp.int32),
    )
    # World 2's push starts at the table centre, on top of its slab: counted as on an object.
    actions = jnp.tile(jnp.array([[0.9, 0.9, 0.5, 0.0]]), (N, 1)).at[2, :2].set(0.0)
    s = step(s, actions)
    i = world_info(s)
    assert np_(i.is_push).tolist() == [True, False, True, False]
    assert np_(i.is_grasp).tolist() == [False, True, False, True]
    assert np_(i.grasp_success).tolist() == [False, False, False, True]
    assert np_(i.failed_in_row).tolist() == [0, 1, 0, 0]
    assert np_(s.done).tolist() == [0, 0, 1, 1]
    assert np_(i.episode.pushes)[2] == 15 and np_(i.episode.cleared)[2] == 0
    assert np_(i.pushes_on_objects).tolist() == [0, 0, 1, 0]
    assert np_(i.episode.pushes_on_objects)[2] == 1
    assert np_(i.active.sum(-1))[1] == 1  # the failed grasp left the cube on the table
    assert np_(i.lost).tolist() == [1, 0, 0, 0] and np_(i.active.sum(-1))[0] == 1
    assert np_(i.grasp.found)[0] and np_(s.reward)[0] == env.cfg.lost_push_reward == 0.0

    # A world whose physics turned non-finite ends its episode, is counted, and is reset.
    ps = s.pipeline_state
    s = s.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[0, 10].set(jnp.nan)))
    s = step(s, jnp.zeros((N, 4)))
    assert np_(s.done)[0] == 1 and np_(world_info(s).episode.invalid_resets)[0] == 1
    assert np_(world_info(s).episode.cleared)[0] == 0
    s = step(s, jnp.zeros((N, 4)))
    assert np.isfinite(np_(s.pipeline_state.qvel)).all() and np.isfinite(np_(s.obs)).all()


def test_settle_steps_take_no_decision(sim):
    """A settle step (settle_decisions > 1: `settle_left` > 0 after a reset step) parks the
    gripper whatever the action, counts no decision, and a block that leaves the table during
    it was never in play (not lost; a table left empty ends the episode uncleared)."""
    env, step, init = sim
    s = init([[CUBE(0.05, -0.03)], [CUBE(-0.05, 0.05)], [CUBE(0.0, 0.06)], [CUBE(0.06, 0.0)]])
    s = step(s, jnp.zeros((N, 4)))  # reset step (settle_decisions 1: no settle step follows)
    assert np_(world_info(s).settle_left).tolist() == [0] * N
    assert np_(world_info(s).grasp.found).all()
    # Worlds 0 and 1 settle once more; world 0's cube is sent sliding off the table meanwhile.
    vadr = int(env.layout.block_vadr[0])
    ps = s.pipeline_state
    s = s.replace(pipeline_state=ps.replace(qvel=ps.qvel.at[0, vadr].set(4.0)))
    s = replace_world(s, settle_left=jnp.array([1, 1, 0, 0], jnp.int32))
    s = step(s, jnp.zeros((N, 4)))
    i = world_info(s)
    assert np_(i.is_grasp).tolist() == [False, False, True, True]
    assert not np_(i.is_push).any() and np_(i.decisions).tolist() == [0, 0, 1, 1]
    assert np_(i.settle_left).tolist() == [0] * N
    assert np_(s.done).tolist() == [1, 0, 1, 1]  # 0: its table emptied while settling
    ep = {k: np_(getattr(i.episode, k)) for k in EPISODE_KEYS}
    assert ep["cleared"].tolist() == [0, 0, 1, 1] and ep["lost"][0] == 0
    assert np_(i.lost)[0] == 0 and np_(i.n_blocks)[:2].tolist() == [0, 1]
    s = step(s, jnp.zeros((N, 4)))  # world 1's first decision: its grasp
    assert np_(world_info(s).is_grasp)[1] and np_(world_info(s).grasp_success)[1]
    assert np_(s.done)[1] == 1 and np_(world_info(s).episode.decisions)[1] == 1


def test_fixed_layouts_need_pushes(sim):
    env, step, init = sim
    from mjx_clutter import scene

    t1 = scene.fixed_arrangement("test1", env.cfg.scene)
    t2 = scene.fixed_arrangement("test2", env.cfg.scene)
    s = init([t1, t2, t1, t2], grasp_only=True)
    s = step(s, jnp.zeros((N, 4)))
    # Tight packs offer no grasp: a grasp-only policy ends every episode at once, uncleared.
    assert not np_(world_info(s).grasp.found).any()
    s = step(s, jnp.zeros((N, 4)))
    assert np_(s.done).all() and not np_(world_info(s).is_push).any()
    assert np_(world_info(s).episode.removed).sum() == 0
    # With pushes (random ones here) blocks come apart and grasps start removing them.
    s = init([t1, t2, t1, t2])
    rng = jax.random.PRNGKey(3)
    removed = np.zeros(N, int)
    for _ in range(16):
        rng, r = jax.random.split(rng)
        s = step(s, jax.random.uniform(r, (N, 4), minval=-1, maxval=1))
        removed += np_(world_info(s).grasp_success).astype(int)
    assert removed[0::2].sum() > 0 and removed[1::2].sum() > 0


def test_scripted_pushes_clear_test1(sim):
    """Test 1 can be cleared with the paper's push: four pushes placed by hand (each long block of
    the slab slid out along its length in turn, then one column of the cube square), with the
    detector's grasps in between, clear every world. Each push frees a grasp (reward 1)."""
    env, step, init = sim
    from mjx_clutter import scene

    cfg = env.cfg
    pushes = scene.TEST1_HAND_PUSHES
    acts = np.array(
        [prim.push_to_action(*p, cfg) for p in pushes] + [[0.0, 0.0, 0.5, 0.0]], np.float32
    )
    s = init([scene.fixed_arrangement("test1", cfg.scene)] * N)
    k = np.zeros(N, int)  # pushes made so far, per world: a grasp decision ignores its action
    ended = {}  # world -> its episode's (cleared, pushes, lost) at its first end
    for _ in range(14):
        s = step(s, jnp.asarray(acts[np.minimum(k, len(pushes))]))
        push = np_(world_info(s).is_push).astype(bool)
        assert (np_(s.reward)[push & (k < len(pushes))] == 1.0).all()  # each freed a grasp
        k += push
        ep = {
            key: np_(getattr(world_info(s).episode, key)) for key in ("cleared", "pushes", "lost")
        }
        for w in np.flatnonzero(np_(s.done)):
            ended.setdefault(int(w), tuple(float(ep[key][w]) for key in ep))
        if len(ended) == N:
            break
    assert ended == {w: (1.0, 4.0, 0.0) for w in range(N)}


def test_brax_wrappers_and_single_compile(sim):
    env, step, init = sim
    s = init([[CUBE(0.0, 0.0)]] * N)
    s = step(s, jnp.zeros((N, 4)))
    assert np_(s.info["steps"]).tolist() == [1] * N  # EpisodeWrapper counted the step
    assert s.obs.shape == (N, 84, 84, 1) and env.observation_size == (84, 84, 1)
    assert env.action_size == 4
    assert CountingEnv.traces == 1, "step retraced"
    assert step.jitted._cache_size() == 1, "step compiled again"


@pytest.fixture(scope="module")
def detect_and_depth(sim):
    """jit((h f32[288, 288]) -> (grasp, fingertip height m)): one compile for the two tests
    below (the detector run op by op is slow)."""
    env = sim[0]
    return jax.jit(lambda h: (g := grasp_lib.detect(h, env.cfg.grasp), env._grasp_depth(g, h)))


def test_finger_heights_used_for_descent(sim, detect_and_depth):
    env = sim[0]
    h = jnp.zeros((288, 288)).at[100:130, 100:130].set(0.04)
    g, z = detect_and_depth(h)
    assert bool(g.found)
    assert float(z) == pytest.approx(0.04 - env.cfg.grasp_depth, abs=1e-6)


def test_initial_grasp_equals_detect_on_empty_map(sim, detect_and_depth):
    """init_state builds the empty grasp without running the detector (so init programs hold
    none); it must be exactly what the detector says about an empty table."""
    env = sim[0]
    got = world_info(env.init_state(jax.random.PRNGKey(0))).grasp
    want = detect_and_depth(jnp.zeros((288, 288)))[0]
    assert jax.tree.structure(got) == jax.tree.structure(want)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)


def test_episodes_that_began_with_a_pack_are_counted(sim):
    """With pack_fraction 1 every random reset places a pack: its episode reports packed 1 (a
    grasp-only world on a pack with no grasp ends at once, uncleared: packed_cleared 0); a fixed
    layout is never counted as a pack."""
    from mjx_clutter import scene

    env, step, init = sim
    assert env.cfg.pack_fraction == 1.0
    test1 = scene.fixed_arrangement("test1", env.cfg.scene)
    s = init([None, None, None, test1], grasp_only=True)
    a = jnp.zeros((N, 4))
    s = step(s, a)
    assert np_(world_info(s).packed).tolist() == [True, True, True, False]
    ended = np.zeros(4, bool)
    got = {k: np.zeros(4, int) for k in ("packed", "packed_cleared", "cleared")}
    for _ in range(6):  # a pack may offer a grasp or two before the first push is wanted
        s = step(s, a)
        end = np_(world_info(s).episode_end) & ~ended
        for k in got:
            got[k][end] = np_(getattr(world_info(s).episode, k))[end]
        ended |= end
        if ended.all():
            break
    assert ended.all()
    assert got["packed"].tolist() == [1, 1, 1, 0]
    assert np.array_equal(got["packed_cleared"], got["packed"] * got["cleared"])
    assert got["cleared"][3] == 0  # Test 1 offers no grasp: grasp-only ends it uncleared
