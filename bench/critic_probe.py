"""Does a critic's value of a push carry over to a layout it never saw? Fitted offline, ranked
on Test 1 and Test 2.

    python bench/critic_probe.py --out docs/critic_probe                  # paper's and patch
    python bench/critic_probe.py --critic-patch 0 --critic-patch 40 --augment d4 --out /tmp/cp

The question behind the trained runs' Test 1 / Test 2 misses (docs/RESULTS.md): a policy needs
a few grasp-freeing pushes per episode on layouts it never trained on, and the critic that
picks them (in training with candidates, at evaluation with `eval.py --select`) has to rank
pushes on those layouts. This probe asks it without the rest of TD3:

1. Data: settled random packs that need a push (`scene.random_packs`, as training's packs),
   each pushed by `--pushes-per-scene` uniform random actions from the same state, one
   decision of physics each: (image, action, reward) rows, reward the env's (1 frees a grasp,
   0.5 only moves blocks, 0 nothing or a block lost).
2. Fit: each critic (`--critic-patch`, 0 the paper's) regressed on the reward (one-step
   targets, gamma 0) by Adam at TD3's critic learning rate and batch size, BatchNorm in
   training mode, replay turned by `--augment` as training would.
3. Test: `--test-pushes` uniform random pushes on the first image of Test 1 and of Test 2 and
   on held-out random packs. For each: the AUC of min(Q1, Q2) for "frees a grasp" against the
   rest (0.5 is chance), the share of grasp-freeing pushes among the critic's top
   `--top` against the base rate, and the mean squared error.

Writes OUT/critic_probe.json (every figure, the config, the timings). Runs on a CPU in about
20 minutes at the defaults; nothing is saved but the figures.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import mjx_clutter  # noqa: E402, F401  (before jax starts: sets XLA's CPU scheduler flag)
from mjx_clutter.config import SYMMETRY_GROUPS  # noqa: E402  (pure Python)


@dataclasses.dataclass
class Args:
    """Command-line arguments of bench/critic_probe.py."""

    critic_patch: list[int] = dataclasses.field(default_factory=list)
    """Critic to fit (TD3Config.critic_patch: 0 the paper's, N a patch of N pixels); repeat for
    several, each fitted on the same rows. Default: 0 and 40."""
    train_scenes: int = 64
    """Random-pack arrangements drawn for the training rows (those with a grasp are dropped)."""
    pushes_per_scene: int = 32
    """Uniform random pushes from each training scene's first image."""
    test_pushes: int = 256
    """Uniform random pushes on the first image of each test layout (Test 1, Test 2, and as
    many held-out random-pack scenes as rows allow, `test_pushes` rows in all)."""
    updates: int = 1500
    """Adam updates of each critic."""
    batch_size: int = 128
    """Rows per update (TD3Config.batch_size's default)."""
    augment: str = "d4"
    """Rows turned by the table's symmetries in each update (TD3Config.augment)."""
    top: int = 16
    """The critic's top pushes a layout whose share of grasp-freeing ones is reported."""
    decision_steps: int = 80
    """Physics steps of a push decision (EnvConfig.decision_steps; the trained runs' 80)."""
    settle_decisions: int = 2
    """EnvConfig.settle_decisions (2 with 80-step decisions)."""
    seed: int = 0
    """Seed of the arrangements, pushes and fits."""
    out: str = "results/critic_probe"
    """Output directory (critic_probe.json)."""


def parse(argv=None) -> Args:
    from mjx_clutter.config import field_docs

    docs = field_docs(Args)
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    for f in dataclasses.fields(Args):
        flag = "--" + f.name.replace("_", "-")
        if f.name == "critic_patch":
            p.add_argument(flag, type=int, action="append", default=None, help=docs[f.name])
            continue
        default = getattr(Args(), f.name)
        p.add_argument(flag, type=type(default), default=default,
                       help=f"{docs[f.name]} (default {default})")  # fmt: skip
    ns = vars(p.parse_args(argv))
    ns["critic_patch"] = ns["critic_patch"] or [0, 40]
    return Args(**ns)


def fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


def auc(score: np.ndarray, positive: np.ndarray) -> float:
    """Area under the ROC curve of `score` f32[N] for `positive` bool[N] (ties count half);
    NaN without both classes."""
    pos, neg = score[positive], score[~positive]
    if len(pos) == 0 or len(neg) == 0:
        return float("nan")
    wins = (pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()
    return float(wins / (len(pos) * len(neg)))


def _first_images(env, world_objects: list, seed: int):
    """`evaluate.settled_worlds` of `world_objects` (one arrangement or None each: the env's
    own reset), keyed from `seed`: (state, need)."""
    import jax

    from mjx_clutter import evaluate

    keys = jax.random.split(jax.random.PRNGKey(seed), len(world_objects))
    return evaluate.settled_worlds(env, keys, world_objects)


def _push_rows(env, st, rows: np.ndarray, per: int, rng: np.random.Generator, chunk: int = 256):
    """`per` uniform random pushes from each state `rows` of batch `st`: (obs f32[R, H, W, C],
    action f32[R, 4], reward f32[R]), R = len(rows) * per, in chunks of `chunk` worlds."""
    import jax

    from mjx_clutter import evaluate

    step = evaluate._step_fn(env)
    src = np.repeat(rows, per)
    acts = rng.uniform(-1, 1, (len(src), 4)).astype(np.float32)
    rewards = []
    for a in range(0, len(src), chunk):
        idx = src[a : a + chunk]
        pad = np.concatenate([idx, np.repeat(idx[-1:], chunk - len(idx))])  # one compile
        act = np.concatenate([acts[a : a + chunk], np.zeros((chunk - len(idx), 4), np.float32)])
        nxt = step(jax.tree.map(lambda x, i=pad: x[i], st), act)
        if not np.asarray(nxt.info["is_push"])[: len(idx)].all():
            raise RuntimeError("critic_probe: a scene that needed a push did not push")
        rewards.append(np.asarray(nxt.reward)[: len(idx)])
    return np.asarray(st.obs)[src], acts, np.concatenate(rewards)


def fit_critic(cfg, obs, act, rew, args: Args):
    """The twin critic of `cfg` regressed on (obs, act) -> rew: (apply(obs, act) -> f32[2, N],
    seconds)."""
    import jax
    import jax.numpy as jnp
    import optax

    from mjx_clutter import networks, replay, symmetry

    _, critic = networks.make_networks(cfg, 4, patch_conv=networks.use_patch_conv())
    k0 = jax.random.PRNGKey(args.seed)
    v = critic.init(k0, jnp.asarray(obs[:2]), jnp.asarray(act[:2]))
    opt = optax.adam(cfg.critic_lr)
    state = (v["params"], v["batch_stats"], opt.init(v["params"]))
    obs_d, act_d, rew_d = jnp.asarray(obs), jnp.asarray(act), jnp.asarray(rew)

    @jax.jit
    def update(state, k):
        params, stats, ostate = state
        idx = jax.random.randint(k, (args.batch_size,), 0, len(rew_d))
        o = obs_d[idx]
        done = jnp.ones(args.batch_size, bool)
        b = replay.Transition(obs=o, action=act_d[idx], reward=rew_d[idx], next_obs=o, done=done)
        b = symmetry.augment(b, jax.random.fold_in(k, 1), args.augment)

        def loss(p):
            q, upd = critic.apply({"params": p, "batch_stats": stats}, b.obs, b.action,
                                  train=True, mutable=["batch_stats"])  # fmt: skip
            return jnp.mean((q - b.reward[None]) ** 2), upd["batch_stats"]

        (lv, stats), g = jax.value_and_grad(loss, has_aux=True)(params)
        u, ostate = opt.update(g, ostate, params)
        return (optax.apply_updates(params, u), stats, ostate), lv

    t0 = time.perf_counter()
    for i in range(args.updates):
        state, lv = update(state, jax.random.fold_in(k0, i + 1))
    jax.block_until_ready(lv)
    secs = time.perf_counter() - t0
    _, acting = networks.make_networks(cfg, 4)  # inference: XLA's convolution, as acting uses
    cv = {"params": state[0], "batch_stats": state[1]}
    q = jax.jit(lambda o, a: acting.apply(cv, o, a))

    def apply(o, a):
        return np.concatenate(
            [np.asarray(q(jnp.asarray(o[s : s + 256]), jnp.asarray(a[s : s + 256])))
             for s in range(0, len(a), 256)], axis=1,
        )  # fmt: skip

    return apply, secs


def scores(q: np.ndarray, rew: np.ndarray, top: int) -> dict:
    """Ranking figures of min(Q1, Q2) `q` f32[2, N] against rewards f32[N]."""
    s = q.min(axis=0)
    frees = rew >= 1.0
    best = np.argsort(-s)[:top]
    return {
        "pushes": len(rew),
        "frees_a_grasp": float(frees.mean()),
        "auc_frees": auc(s, frees),
        "top_frees": float(frees[best].mean()),
        "top_mean_reward": float(rew[best].mean()),
        "mean_reward": float(rew.mean()),
        "mse": float(np.mean((q - rew[None]) ** 2)),
    }


def main(argv=None) -> int:
    args = parse(argv)
    if min(args.train_scenes, args.pushes_per_scene, args.test_pushes, args.updates) < 1:
        return fail("--train-scenes, --pushes-per-scene, --test-pushes and --updates must be >= 1")
    if args.augment not in SYMMETRY_GROUPS:
        return fail(f"--augment must be one of {SYMMETRY_GROUPS}, got {args.augment!r}")
    if not 1 <= args.top <= args.test_pushes:
        return fail("--top must be in [1, --test-pushes]")
    from mjx_clutter.config import EnvConfig, TD3Config, to_dict

    try:
        env_cfg = EnvConfig(decision_steps=args.decision_steps,
                            settle_decisions=args.settle_decisions)  # fmt: skip
        cfgs = {p: TD3Config(critic_patch=p, critic_patch_zone=env_cfg.push_zone)
                for p in args.critic_patch}  # fmt: skip
    except ValueError as e:
        return fail(str(e))
    out = pathlib.Path(args.out)
    if (out / "critic_probe.json").exists():
        return fail(f"{out} already holds a probe: choose another --out")

    from mjx_clutter import scene, use_compile_cache
    from mjx_clutter.env import ClutterEnv

    use_compile_cache("auto")
    t0 = time.perf_counter()
    rng = np.random.default_rng(args.seed)
    # Training scenes: the env's own bank of random packs (packs 0 .. pack_bank - 1, one drawn
    # per world by its key), so one compiled reset serves every scene. Held-out scenes: packs
    # the bank does not hold (random_packs numbers pack p alike whatever their count).
    pack_env = dataclasses.replace(env_cfg, pack_fraction=1.0)
    env = ClutterEnv(pack_env)
    st, need = _first_images(env, [None] * args.train_scenes, args.seed)
    train_rows = np.flatnonzero(need)
    obs, act, rew = _push_rows(env, st, train_rows, args.pushes_per_scene, rng)
    print(f"[{time.perf_counter() - t0:6.1f} s] {len(rew)} training pushes on {len(train_rows)} "
          f"packs: frees a grasp {np.mean(rew >= 1):.1%}, only moves "
          f"{np.mean(rew == 0.5):.1%}")  # fmt: skip
    n_held = max(1, args.test_pushes // args.pushes_per_scene)
    held_env = ClutterEnv(pack_env)
    new = scene.random_packs(pack_env.pack_bank + n_held, pack_env, seed=0)[-n_held:]
    q = np.stack([scene.arrangement_qpos(o, held_env.layout, pack_env.scene) for o in new])
    held_env._packs = (q, q[..., 2] < pack_env.scene.park_height / 2)  # as scene.pack_bank
    hs, hneed = _first_images(held_env, [None] * 2 * n_held, args.seed + 1)
    held = np.flatnonzero(hneed)
    per_held = max(1, args.test_pushes // max(len(held), 1))
    tests = {"held-out packs": _push_rows(held_env, hs, held, per_held, rng)}
    for name in ("test1", "test2"):
        objs = scene.fixed_arrangement(name, env_cfg.scene)
        s, nd = _first_images(env, [objs], args.seed)
        if not nd[0]:
            return fail(f"{name}: the first image has a grasp; nothing to rank")
        tests[name] = _push_rows(env, s, np.zeros(1, int), args.test_pushes, rng)
    for name, (_, _, r) in tests.items():
        print(f"  {name}: {len(r)} pushes, frees a grasp {np.mean(r >= 1):.1%}")
    results = {}
    for p, cfg in cfgs.items():
        apply, secs = fit_critic(cfg, obs, act, rew, args)
        label = "paper" if p == 0 else f"patch{p}"
        row = {"fit_seconds": secs, "train": scores(apply(obs, act), rew, args.top)}
        for name, (o, a, r) in tests.items():
            row[name] = scores(apply(o, a), r, min(args.top, len(r)))
        results[label] = row
        print(f"[{time.perf_counter() - t0:6.1f} s] {label}: fit {secs:.0f} s, train MSE "
              f"{row['train']['mse']:.3f}")  # fmt: skip
        for name in tests:
            x = row[name]
            print(
                f"    {name}: AUC {x['auc_frees']:.2f}, top-{args.top} frees "
                f"{x['top_frees']:.0%} (base {x['frees_a_grasp']:.0%}), MSE {x['mse']:.3f}"
            )
    out.mkdir(parents=True, exist_ok=True)
    (out / "critic_probe.json").write_text(json.dumps({
        "args": dataclasses.asdict(args),
        "env": to_dict(env_cfg),
        "train_pushes": len(rew),
        "seconds": time.perf_counter() - t0,
        "results": results,
    }, indent=2))  # fmt: skip
    print(f"wrote {out / 'critic_probe.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
