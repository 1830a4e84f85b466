"""How blocks leave the table in evaluation: every decision that loses one, replayed step by step.

Runs eval.py's episodes (same policy, chooser, seed and episode numbering), keeps the state
before each decision that loses a block, and replays that decision one physics step at a time
from that exact state (the replay's end is checked against the evaluation's). For each lost
block it reports the decision (push or grasp), the edge it left by and, for a push, whether that
edge lies ahead of the push or beside it, when in the decision it crossed (fraction of the
decision: a push's finger stops at 0.75), its speed when the finger stopped, and how far the
finger travelled after first touching anything. A picture shows each replayed decision: the
height map before it, every block's centre path (red: the lost one) and the gripper's path.

    python bench/lost_blocks.py --checkpoint mjx_clutter/policies/depth_p40_zone1 \
        --select 64 --symmetries d4 --scenario test2 --seed 3000 --episodes 60 --out DIR

writes DIR/lost.json, DIR/lost.md and DIR/lost.png.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

# Outward normals of the table's four edges.
NORMALS = np.array([(1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0)])


def parse(argv):
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    p.add_argument("--checkpoint", required=True, help="training workdir or shipped policy")
    p.add_argument("--select", type=int, default=64, help="critic-scored candidates (eval.py)")
    p.add_argument("--symmetries", choices=("mirror", "d4"), default=None, help="as eval.py")
    p.add_argument("--scenario", default="test2", help="random | test1 | test2")
    p.add_argument("--seed", type=int, default=3000, help="seed of arrangements and noise")
    p.add_argument("--episodes", type=int, default=60, help="episodes to run")
    p.add_argument(
        "--push-edge-guard",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="cut strokes near the table's edge (eval.py's flag)",
    )
    p.add_argument(
        "--guard-margin",
        type=float,
        default=None,
        help="EnvConfig.push_edge_margin (m) to evaluate with (default: the checkpoint's)",
    )
    p.add_argument(
        "--decision-steps", type=int, default=None, help="as eval.py (default: the checkpoint's)"
    )
    p.add_argument(
        "--settle-decisions", type=int, default=None, help="as eval.py (default: the checkpoint's)"
    )
    p.add_argument("--out", required=True, help="output directory")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    if args.episodes < 1:
        print("lost_blocks: --episodes must be >= 1", file=sys.stderr)
        return 2
    if args.scenario not in ("random", "test1", "test2"):
        print(f"lost_blocks: --scenario must be random, test1 or test2, got {args.scenario!r}",
              file=sys.stderr)  # fmt: skip
        return 2
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    import mjx_clutter
    from mjx_clutter import checkpoint as ckpt
    from mjx_clutter import evaluate, failures, grasp, viz
    from mjx_clutter import primitives as prim
    from mjx_clutter.env import ClutterEnv

    mjx_clutter.use_compile_cache("auto")
    try:
        pol = ckpt.restore_policy(args.checkpoint)
        env_cfg = ckpt.restore_env_config(args.checkpoint)
    except (FileNotFoundError, ValueError, TypeError, KeyError) as e:
        print(f"lost_blocks: checkpoint {args.checkpoint}: {e}", file=sys.stderr)
        return 2
    over = {"push_edge_guard": args.push_edge_guard}
    if args.guard_margin is not None:
        over["push_edge_margin"] = args.guard_margin
    for name in ("decision_steps", "settle_decisions"):
        if getattr(args, name) is not None:
            over[name] = getattr(args, name)
    try:
        env_cfg = evaluate.protocol_config(
            dataclasses.replace(env_cfg, scenario=args.scenario, **over)
        )
        env = ClutterEnv(env_cfg)
    except (ValueError, TypeError) as e:
        print(f"lost_blocks: {e}", file=sys.stderr)
        return 2
    try:
        policy = ckpt.push_policy(pol, args.select, args.symmetries)
    except ValueError as e:
        print(f"lost_blocks: {e} ({args.checkpoint})", file=sys.stderr)
        return 2

    losses = []  # (step, losing worlds, the batch's states before, its actions, states after)
    step_no = [0]

    def observe(prev, action, state):
        step_no[0] += 1
        before, after, reset = jax.device_get(
            (prev.info["lost"], state.info["lost"], prev.info["needs_reset"])
        )
        worlds = np.nonzero((after > before) & ~reset)[0]
        if len(worlds):  # the whole batch: its replay runs the evaluation's batched program
            batch = jax.device_get((prev, action, state))
            losses.append((step_no[0], [int(w) for w in worlds], *batch))

    res = evaluate.run_episodes(
        env,
        policy,
        episodes=args.episodes,
        num_envs=min(args.episodes, 16) if jax.devices()[0].platform == "cpu" else args.episodes,
        seed=args.seed,
        observe=observe,
    )
    print(f"{args.episodes} episodes: completion {res.metrics['completion']:.2f}, "
          f"{len(losses)} decisions lost blocks")  # fmt: skip

    cfg, lay, model = env.cfg, env.layout, env.mjx_model
    n = cfg.decision_steps
    half = cfg.scene.table_size / 2

    @jax.jit
    @jax.vmap
    def replay(st, action):
        info = st.info
        sched, do_push, do_grasp, _, stroke = env.decision_schedule(info, action)
        parked = ~info["active"]
        data = prim.hold_parked(prim.place_gripper(st.pipeline_state, sched.values[0]), parked, lay)

        def body(d, k):
            d = mjx.step(model, d.replace(ctrl=prim.setpoint(sched, (k + 1.0) / n)))
            d = prim.hold_parked(d, parked, lay)
            return d, (prim.block_positions(d, lay), d.qpos[:3])

        _, (pos, grip) = jax.lax.scan(body, data, jnp.arange(n, dtype=jnp.float32))
        start, theta = prim.action_to_push(action, cfg)
        xy, yaw, width = grasp.grasp_to_table(
            info["grasp"], info["height"].shape[0], cfg.scene.table_size
        )
        return pos, grip, do_push, do_grasp, stroke, start, theta, xy, yaw, width

    dt = float(env.mj_model.opt.timestep)
    rows, panels = [], []
    vadr = np.asarray(lay.block_vadr)
    cases = []
    for t, worlds, st_b, action_b, after_b in losses:
        out_b = jax.device_get(replay(st_b, action_b))
        for w in worlds:
            pick = lambda x, w=w: x[w]  # noqa: E731
            cases.append((t, w, *jax.tree.map(pick, (st_b, action_b, after_b, out_b))))
    for t, w, st, _, after, out in cases:
        pos, grip, do_push, do_grasp, stroke, start, theta, gxy, gyaw, gwidth = out
        pos0 = np.asarray(prim.block_positions(st.pipeline_state, lay))
        qvel = np.asarray(st.pipeline_state.qvel)
        active = np.asarray(st.info["active"])
        after_active = np.asarray(after.info["active"])
        end_pos = np.asarray(prim.block_positions(after.pipeline_state, lay))
        off = (np.abs(pos[..., 0]) > half) | (np.abs(pos[..., 1]) > half) | (pos[..., 2] < -0.05)
        lost_slots = [i for i in range(lay.n_blocks) if active[i] and off[-1, i]]
        reproduced = sorted(lost_slots) == sorted(
            i for i in range(lay.n_blocks) if active[i] and not after_active[i]
        ) or bool(do_grasp)
        u = np.array([math.cos(float(theta)), math.sin(float(theta))])
        moved = np.linalg.norm(pos[-1, :, :2] - pos0[:, :2], axis=1) > 0.002
        for i in lost_slots:
            k = int(np.argmax(off[:, i]))
            p = pos[k, i]
            nrm = NORMALS[np.argmax(NORMALS @ p[:2])]  # the edge it crossed
            edge = failures._side(math.atan2(nrm[1], nrm[0]))
            row = {
                "step": t,
                "world": w,
                "slot": i,
                "size": lay.block_kind[i],
                "by": "push" if do_push else "grasp",
                "start_xy": [round(float(v), 4) for v in pos0[i, :2]],
                "edge": edge,
                "edge_gap_start": round(float(half - np.dot(nrm, pos0[i, :2])), 4),
                "crossed_at": round((k + 1) / n, 3),
                "max_z": round(float(pos[:, i, 2].max()), 4),
                "speed_before": round(float(np.linalg.norm(qvel[vadr[i] : vadr[i] + 3])), 3),
                "reproduced": reproduced,
                "moved_blocks": int(np.sum(moved & active)),
            }
            if do_push:
                k75 = int(0.75 * n) - 1
                v = np.linalg.norm(pos[k75, i, :2] - pos[k75 - 1, i, :2]) / dt
                row.update(
                    relation="ahead" if np.dot(nrm, u) > 0.7 else
                    ("beside" if np.dot(nrm, u) > -0.7 else "behind"),
                    push_start=[round(float(v), 4) for v in start],
                    push_theta=round(float(theta), 3),
                    stroke=round(float(stroke), 4),
                    speed_at_stop=round(float(v), 3),
                    at_stop_gap=round(float(half - np.dot(nrm, pos[k75, i, :2])), 4),
                )  # fmt: skip
            else:
                d = np.linalg.norm(pos0[:, :2] - gxy[None], axis=1)
                d = np.where(active, d, np.inf)
                row.update(
                    target=int(np.argmin(d)),
                    grasped_this=int(np.argmin(d)) == i,
                    grasp_xy=[round(float(v), 4) for v in gxy],
                    grasp_yaw=round(float(gyaw), 3),
                    grasp_width=round(float(gwidth), 4),
                )
            rows.append(row)
        # Sanity: the replay ends where the evaluation's step ended, for the blocks in play.
        err = np.max(np.abs(pos[-1] - end_pos)[active & after_active], initial=0.0)
        if err > 1e-3:
            print(f"warning: replay of step {t} world {w} ends {err:.4f} m from the evaluation")
        panels.append(_panel(viz, np.asarray(st.info["height"]), pos, grip, active, lost_slots,
                             cfg, f"{'push' if do_push else 'grasp'} t{t} w{w}"))  # fmt: skip

    outd = pathlib.Path(args.out)
    outd.mkdir(parents=True, exist_ok=True)
    (outd / "lost.json").write_text(
        json.dumps(
            {
                "args": vars(args),
                "env": dataclasses.asdict(env_cfg),
                "metrics": res.metrics,
                "losses": rows,
            },
            indent=1,
            default=str,
        )
    )
    cols = ["by", "block", "edge", "relation", "start gap (m)", "crossed at",
            "speed at stop (m/s)", "gap at stop (m)", "stroke (m)", "max z (m)",
            "speed before (m/s)", "grasped this", "replayed"]  # fmt: skip
    lines = [
        f"# Blocks lost: {args.checkpoint}, {args.scenario}, seed {args.seed}, "
        f"{args.episodes} episodes\n",
        f"completion {res.metrics['completion']:.2f}\n",
        "| " + " | ".join(cols) + " |",
        "|" + " --- |" * len(cols),
    ]
    for r in rows:
        lines.append(
            f"| {r['by']} | {r['slot']} {r['size']} | {r['edge']} | {r.get('relation', '-')} | "
            f"{r['edge_gap_start']} | {r['crossed_at']} | {r.get('speed_at_stop', '-')} | "
            f"{r.get('at_stop_gap', '-')} | {r.get('stroke', '-')} | {r['max_z']} | "
            f"{r['speed_before']} | {r.get('grasped_this', '-')} | {r['reproduced']} |"
        )
    (outd / "lost.md").write_text("\n".join(lines) + "\n")
    if panels:
        cols = min(4, len(panels))
        blank = np.zeros_like(panels[0])
        grid = panels + [blank] * (-len(panels) % cols)
        img = np.vstack([np.hstack(grid[r : r + cols]) for r in range(0, len(grid), cols)])
        viz.save_png(img, outd / "lost.png")
    print("\n".join(lines))
    return 0


def _panel(viz, height, pos, grip, active, lost, cfg, title):
    """The map before a decision with block-centre paths (red: lost) and the gripper's (white)."""
    import cv2

    img = viz.colorize(height)
    res, size = height.shape[0], cfg.scene.table_size

    def px(xy):
        return int(round((xy[0] / size + 0.5) * res)), int(round((0.5 - xy[1] / size) * res))

    pad = 40  # room around the table: lost blocks' paths leave it
    img = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=(15, 15, 15))

    def pts(path):
        return np.array([[px(p)[0] + pad, px(p)[1] + pad] for p in path], np.int32)

    low = grip[:, 2] < 0.1  # the gripper's path while it is down among the blocks
    if low.any():
        cv2.polylines(img, [pts(grip[low, :2])], False, (255, 255, 255), 1)
    for i in np.nonzero(active)[0]:
        colour = (0, 0, 255) if i in lost else (0, 200, 255)
        cv2.polylines(img, [pts(pos[:, i, :2])], False, colour, 2 if i in lost else 1)
    return viz._caption(img, title)


if __name__ == "__main__":
    sys.exit(main())
