"""Does a push policy look at the image? Its pushes on many scenes that need one.

    python bench/policy_probe.py --checkpoint mjx_clutter/policies/depth --out docs/probe_depth
    python bench/policy_probe.py --checkpoint A --checkpoint B --scenes 64 --out /tmp/probe

Each scene is a settled arrangement on which the detector finds no grasp, so the env would
push: random tight packs (`scene.random_packs`, the kind Test 1 and Test 2 are) and random drops
(the paper's protocol) that happen to need a push. For every scene the policy's push without
noise is mapped to its start point and direction (`primitives.action_to_push`) and compared
with what uniform random actions do on the same scenes:

- start spread: the standard deviation of the start points over scenes (cm, the root of the
  summed per-axis variances). A policy that reads the image moves its start with the blocks; a
  collapsed one pushes from about the same point whatever the scene.
- distance to the nearest block: from the start point to the closest block centre (cm, median
  over scenes), against the same for uniform random starts.
- starts on a block: the share of starts where the fingers' footprint is over a block (their
  descent stops on its top and the push skims over it; `pushes_on_objects` in the env).
- starts on the zone edge: the share with |a1| or |a2| >= `EDGE` (the actor's tanh saturated),
  so the start sits on the push zone's border whatever the blocks.
- with `--outcomes`, what the pushes do (one decision of physics each): the share that frees a
  grasp (reward 1), only moves blocks (0.5), or changes nothing. On Test 1, four grasp-freeing
  pushes are needed within 15 (docs/RESULTS.md), so the first share is the one that matters.

Writes OUT/probe.json (every figure, the checkpoints, the scene counts, the config) and
OUT/probe.png (each policy's start points and directions over the scenes, beside random's).
Runs on a CPU in a few minutes; nothing is learned or changed.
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


@dataclasses.dataclass
class Args:
    """Command-line arguments of bench/policy_probe.py."""

    checkpoint: list[str] = dataclasses.field(default_factory=list)
    """Policy checkpoint directory (train.py workdir or a policy-only one); repeat for several."""
    scenes: int = 48
    """Candidate scenes of each kind (packs, drops); those with a grasp on the image are dropped."""
    seed: int = 0
    """Seed of the arrangements and of the random actions."""
    out: str = "results/probe"
    """Output directory (probe.json, probe.png)."""
    outcomes: bool = False
    """Also run each push (one decision of physics per scene) and report its reward: the share
    that frees a grasp (1), only moves blocks (0.5) or changes nothing (0)."""


def parse(argv=None) -> Args:
    from mjx_clutter.config import field_docs

    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0].splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("\n\n", 1)[1],
    )
    docs = field_docs(Args)
    p.add_argument("--checkpoint", action="append", required=True, help=docs["checkpoint"])
    for f in dataclasses.fields(Args)[1:]:
        if f.type == "bool":
            p.add_argument(f"--{f.name}", action="store_true", help=docs[f.name])
            continue
        kind = {"int": int, "str": str}[f.type]
        p.add_argument(
            f"--{f.name}",
            type=kind,
            default=f.default,
            help=f"{docs[f.name]} (default {f.default})",
        )
    return Args(**vars(p.parse_args(argv)))


def fail(msg: str) -> int:
    print(f"error: {msg}", file=sys.stderr)
    return 2


EDGE = 0.98
"""|a1| or |a2| at least this puts a push start on the push zone's border (within 1%)."""


def push_geometry(actions: np.ndarray, blocks_xy: list[np.ndarray], cfg) -> dict:
    """Start points, directions and distances to blocks of push actions on their scenes.

    Args:
      actions: f32[S, 4] in [-1, 1], one per scene.
      blocks_xy: S arrays f32[n_s, 2], the centres (m) of the blocks on the table in scene s.
      cfg: the EnvConfig of the actions' mapping.
    Returns:
      dict: start f32[S, 2] (m), theta f32[S] (rad), nearest f32[S] (m, start to the closest
      block centre), spread (m, root of the summed per-axis variances of the starts).
    """
    import jax
    import jax.numpy as jnp

    from mjx_clutter import primitives as prim

    start, theta = jax.vmap(lambda a: prim.action_to_push(a, cfg))(jnp.asarray(actions))
    start, theta = np.asarray(start), np.asarray(theta)
    nearest = np.array(
        [np.min(np.linalg.norm(b - s, axis=1)) for s, b in zip(start, blocks_xy, strict=True)]
    )
    return {
        "start": start,
        "theta": theta,
        "nearest": nearest,
        "spread": _spread(start),
    }


def outcome_shares(reward: np.ndarray) -> dict:
    """Shares of push rewards f32[S] (the env's 1 / 0.5 / 0; a push that loses a block earns
    `lost_push_reward`, 0 by default, and counts as changing nothing useful)."""
    r = np.asarray(reward, np.float64)
    return {
        "frees_a_grasp": float(np.mean(r == 1.0)),
        "only_moves_blocks": float(np.mean(r == 0.5)),
        "changes_nothing": float(np.mean((r != 1.0) & (r != 0.5))),
    }


def _spread(start: np.ndarray) -> float:
    """Root of the summed per-axis variances of start points f32[S, 2] (m)."""
    return float(np.sqrt(np.sum(np.var(start, axis=0))))


def _scenes(env_cfg, n: int, seed: int):
    """Settled scenes that need a push: (obs f32[S, 84, 84, C], h84 f32[S, 84, 84] (m), blocks
    centres list of f32[n_s, 2] (m), kind list of str, push) where `push(actions f32[S, 4])`
    steps every scene once with its action and returns the rewards f32[S]."""
    import jax

    from mjx_clutter import evaluate
    from mjx_clutter.env import ClutterEnv
    from mjx_clutter.primitives import block_positions

    out, batches = [], []
    for kind, frac in (("packs", 1.0), ("drops", 0.0)):
        # A bank of n packs is enough for n scenes (the default bank holds 1024).
        env = ClutterEnv(dataclasses.replace(env_cfg, pack_fraction=frac, pack_bank=n))
        keys = jax.random.split(jax.random.PRNGKey(seed + (0 if frac else 1)), n)
        # Through the settle decisions too (2 with 80-step decisions), as evaluation does.
        st, need = evaluate.settled_worlds(env, keys, [None] * n)
        step = evaluate._step_fn(env)
        pos = np.asarray(
            jax.vmap(lambda d, lay=env.layout: block_positions(d, lay))(st.pipeline_state)
        )
        active = np.asarray(st.info["active"])
        rows = np.flatnonzero(need)
        for i in rows:
            out.append((np.asarray(st.obs[i]), np.asarray(st.info["h84"][i]),
                        pos[i, active[i], :2], kind))  # fmt: skip
        if len(rows):  # a kind with no scene to push is not stepped again
            batches.append((step, st, rows))
    if not out:
        return None
    obs, h84, blocks, kinds = zip(*out, strict=True)

    def push(actions: np.ndarray) -> np.ndarray:
        rewards, at = [], 0
        for step, st, rows in batches:
            a = np.zeros((n, 4), np.float32)
            a[rows] = actions[at : at + len(rows)]
            nxt = step(st, a)
            if not np.asarray(nxt.info["is_push"])[rows].all():
                raise RuntimeError("policy_probe: a scene that needed a push did not push")
            rewards.append(np.asarray(nxt.reward)[rows])
            at += len(rows)
        return np.concatenate(rewards)

    return np.stack(obs), np.stack(h84), list(blocks), list(kinds), push


def main(argv=None) -> int:
    args = parse(argv)
    if args.scenes < 1:
        return fail("--scenes must be >= 1")
    from mjx_clutter import checkpoint as ckpt

    policies = []
    for c in args.checkpoint:
        try:
            policies.append(ckpt.restore_policy(c))
        except (FileNotFoundError, ValueError) as e:
            return fail(f"--checkpoint {c}: {e}")
    try:
        envs = [ckpt.restore_env_config(c) for c in args.checkpoint]
    except (ValueError, TypeError, KeyError) as e:
        return fail(f"--checkpoint: {e}")
    if len({(e.input, e.render.policy_res) for e in envs}) > 1:
        return fail("--checkpoint: the policies take different observations; probe them apart")
    out = pathlib.Path(args.out)
    if (out / "probe.json").exists():
        return fail(f"{out} already holds a probe: choose another --out")

    import jax
    import jax.numpy as jnp

    from mjx_clutter import primitives as prim
    from mjx_clutter.evaluate import protocol_config

    t0 = time.perf_counter()
    env_cfg = protocol_config(envs[0])
    got = _scenes(env_cfg, args.scenes, args.seed)
    if got is None:
        return fail("no scene needed a push: raise --scenes")
    obs, h84, blocks, kinds, push = got
    kinds = np.asarray(kinds)
    print(f"[{time.perf_counter() - t0:6.1f} s] {len(kinds)} scenes need a push "
          f"({np.sum(kinds == 'packs')} packs, {np.sum(kinds == 'drops')} drops)")  # fmt: skip
    rng = np.random.default_rng(args.seed)
    acts = {"uniform random": rng.uniform(-1, 1, (len(kinds), 4)).astype(np.float32)}
    for c, p in zip(args.checkpoint, policies, strict=True):
        acts[c] = np.asarray(p.act(jnp.asarray(obs), jax.random.PRNGKey(0), 0.0))
    on_top = jax.jit(jax.vmap(lambda a, h: prim.push_start_height(a, h, env_cfg)))
    results = {}
    for name, a in acts.items():
        g = push_geometry(a, blocks, env_cfg)
        top = np.asarray(on_top(jnp.asarray(a), jnp.asarray(h84)))
        reward = push(a) if args.outcomes else None
        row = {}
        for kind in ("packs", "drops", "all"):
            m = np.ones(len(kinds), bool) if kind == "all" else kinds == kind
            if not m.any():
                continue
            row[kind] = {
                "scenes": int(m.sum()),
                "start_spread_cm": 100 * _spread(g["start"][m]),
                "nearest_block_cm_median": 100 * float(np.median(g["nearest"][m])),
                "starts_on_a_block": float(np.mean(top[m] > env_cfg.grasp.height_threshold)),
                # tanh saturated: the start sits on the push zone's border whatever the scene.
                "starts_on_the_zone_edge": float(np.mean(np.any(np.abs(a[m, :2]) >= EDGE, axis=1))),
            }
            if reward is not None:
                row[kind].update(outcome_shares(reward[m]))
        row["_geometry"] = g
        if reward is not None:
            row["_reward"] = reward
        results[name] = row
        a_ = row["all"]
        print(f"  {name}: start spread {a_['start_spread_cm']:.1f} cm, nearest block "
              f"{a_['nearest_block_cm_median']:.1f} cm, on a block "
              f"{100 * a_['starts_on_a_block']:.0f}%, on the zone edge "
              f"{100 * a_['starts_on_the_zone_edge']:.0f}%")  # fmt: skip
        if reward is not None:
            for kind in ("packs", "drops"):
                if kind in row:
                    r = row[kind]
                    print(f"    {kind}: frees a grasp {100 * r['frees_a_grasp']:.0f}%, only "
                          f"moves blocks {100 * r['only_moves_blocks']:.0f}%, nothing "
                          f"{100 * r['changes_nothing']:.0f}%")  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    _plot(results, env_cfg, out / "probe.png")
    (out / "probe.json").write_text(
        json.dumps(
            {
                "args": dataclasses.asdict(args),
                "scenes": {k: int(np.sum(kinds == k)) for k in ("packs", "drops")},
                "env": dataclasses.asdict(env_cfg),
                "results": {
                    n: {k: v for k, v in r.items() if not k.startswith("_")}
                    for n, r in results.items()
                },
            },
            indent=2,
            default=float,
        )  # fmt: skip
    )
    print(f"[{time.perf_counter() - t0:6.1f} s] wrote {out / 'probe.json'}, {out / 'probe.png'}")
    return 0


def _plot(results: dict, cfg, path: pathlib.Path) -> None:
    """One panel per policy: the table, the push zone, each scene's start point and a short
    arrow along its direction."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(results)
    fig, axes = plt.subplots(1, n, figsize=(4 * n, 4.3), squeeze=False)
    half = cfg.scene.table_size / 2
    zone = cfg.push_zone_half
    for ax, (name, r) in zip(axes[0], results.items(), strict=True):
        g = r["_geometry"]
        ax.add_patch(plt.Rectangle((-half, -half), 2 * half, 2 * half, fill=False, color="k"))
        ax.add_patch(
            plt.Rectangle((-zone, -zone), 2 * zone, 2 * zone, fill=False, ls="--", color="0.6")
        )
        s, t = g["start"], g["theta"]
        # With --outcomes: green freed a grasp, orange only moved blocks, red changed nothing.
        rew = r.get("_reward")
        colors = (
            ["tab:red"] * len(s)
            if rew is None
            else ["tab:green" if x == 1.0 else "tab:orange" if x == 0.5 else "tab:red" for x in rew]
        )
        ax.quiver(s[:, 0], s[:, 1], np.cos(t), np.sin(t), angles="xy", scale=25, width=0.004,
                  color=colors, alpha=0.6)  # fmt: skip
        ax.scatter(s[:, 0], s[:, 1], s=9, c=colors)
        ax.set_xlim(-half * 1.05, half * 1.05)
        ax.set_ylim(-half * 1.05, half * 1.05)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        label = name if len(name) < 34 else "..." + name[-31:]
        a = r["all"]
        ax.set_title(
            f"{label}\nspread {a['start_spread_cm']:.1f} cm, on a block "
            f"{100 * a['starts_on_a_block']:.0f}%, on the edge "
            f"{100 * a['starts_on_the_zone_edge']:.0f}%"
            + (f"\nfrees a grasp {100 * a['frees_a_grasp']:.0f}%" if "frees_a_grasp" in a else ""),
            fontsize=9,
        )
    title = "push start and direction on scenes that need a push (dashed: push zone)"
    if any("_reward" in r for r in results.values()):
        title += "\ngreen: frees a grasp, orange: only moves blocks, red: nothing"
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
