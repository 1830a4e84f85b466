"""Why episodes fail: each uncleared episode's cause, read from the block poses of every step.

An evaluated episode that does not clear the table ends for one of these reasons (the first that
applies):

  lost            a block left the table top (pushed or knocked off); the episode can no longer
                  be cleared, although it runs on until its push limit or an empty table
  invalid         the world's state became invalid (non-finite, exploding)
  push limit      `max_pushes` pushes and blocks are left
  decision limit  `max_decisions` decisions and blocks are left
  grasp-only      a push was needed and the policy never pushes (the grasp-only baseline)

For a lost block the step that lost it gives its position before that step, the push (start and
direction) and the table side it left by. For the blocks left at a push or decision limit, the
count beyond the push zone (where no push start reaches behind them: the paper's "double objects
stay in a corner") and the count that touch another block (footprints closer than `TOUCH`, with
yaw) are given.

    python eval.py --checkpoint mjx_clutter/policies/recommended --scenario test2 --out DIR
writes DIR/failures.png and a "Failure modes" table in DIR/report.md from these.
"""

from __future__ import annotations

import collections
import math

import numpy as np

from mjx_clutter import scene
from mjx_clutter.config import EnvConfig

TOUCH = 0.005
"""Two blocks touch when their footprints are closer than this (m): the grasp detector sees
them as one region (its height-map pixels are 1.4 mm)."""

OUTCOMES = ("cleared", "lost", "invalid", "push limit", "decision limit", "grasp-only")


def _yaw(quat: np.ndarray) -> float:
    """Yaw (rad) of a MuJoCo quaternion (w, x, y, z)."""
    w, x, y, z = (float(v) for v in quat)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _pose(slot: int, qpos: np.ndarray, kind: str) -> dict:
    """A block slot's footprint as an arrangement object (`scene`): slot, size (its kind), x, y
    (m) and yaw (rad) from its free-joint qpos f32[7]."""
    x, y = float(qpos[0]), float(qpos[1])
    return {"slot": int(slot), "size": kind, "x": x, "y": y, "yaw": _yaw(qpos[3:7])}


def gap(a: np.ndarray, b: np.ndarray) -> float:
    """Distance (m) between two convex quadrilaterals f[4, 2] (0 when they overlap or touch):
    `scene._overlap`'s separating-axis test, else the shortest distance from a vertex of one
    to an edge of the other."""
    if scene._overlap(a, b, tol=0.0):
        return 0.0

    def to_edges(p, poly):
        q, r = poly, np.roll(poly, -1, axis=0)
        d = r - q
        t = np.clip(np.einsum("kj,kj->k", p - q, d) / np.einsum("kj,kj->k", d, d), 0, 1)
        return float(np.min(np.hypot(*(q + t[:, None] * d - p).T)))

    return min(min(to_edges(p, b) for p in a), min(to_edges(p, a) for p in b))


def _side(theta: float) -> str:
    """The table side (+x east, +y north) a push in direction `theta` (rad) heads for."""
    c, s = math.cos(theta), math.sin(theta)
    if abs(c) >= abs(s):
        return "east (+x)" if c > 0 else "west (-x)"
    return "north (+y)" if s > 0 else "south (-y)"


def episode_failures(
    rows: list[dict], tracks: dict, num_envs: int, world_episodes, env_cfg, layout: scene.Layout
) -> list[dict]:
    """Each counted episode's outcome, from `evaluate.run_episodes(track=True)`.

    Args:
      rows: the Result's rows (with "episode" and "world").
      tracks: the Result's tracks (arrays [T, B, ...], see `evaluate.Result`).
      num_envs: the run's world count B (a world's k-th episode is k * B + its first).
      world_episodes: the episode index of each world's first episode (default range(B)).
      env_cfg: the evaluated EnvConfig (max_pushes, max_decisions, push zone, table).
      layout: the env's `scene.Layout` (each block slot's kind).

    Returns:
      One dict per row, in the rows' order: episode, outcome (one of OUTCOMES), start (the
      blocks in play at the first decision: slot and an arrangement object), lost (that pose
      before the step that lost it, by "push" or "grasp", the push's start (m) and theta
      (rad), side), left (the poses of the blocks on the table at the end), left_beyond_zone
      and left_touching (counts), push_sides (pushes per side they head for).
    """
    world_episodes = list(range(num_envs)) if world_episodes is None else list(world_episodes)
    kinds = layout.block_kind
    zone = env_cfg.push_zone_half
    spans: dict[tuple[int, int], tuple[int, int]] = {}
    T = tracks["episode_end"].shape[0]
    for w in range(num_envs):
        begin, k = 0, 0
        for t in range(T):
            if tracks["episode_end"][t, w]:
                spans[(k * num_envs + world_episodes[w], w)] = (begin, t)
                begin, k = t + 1, k + 1
    out = []
    for row in rows:
        t0, t1 = spans[(row["episode"], row["world"])]
        w = row["world"]
        get = lambda k, t, w=w: tracks[k][t, w]  # noqa: E731
        # qpos and active at t: before step t; at t + 1: after it.
        decided = [t for t in range(t0, t1 + 1) if get("is_push", t) or get("is_grasp", t)]
        first = decided[0] if decided else t1
        start = [
            _pose(i, q, kinds[i])
            for i, q in enumerate(get("qpos", first))
            if get("active", first)[i]
        ]
        lost, prev_lost = [], 0
        for t in decided:
            n = int(get("lost_after", t)) - prev_lost
            prev_lost = int(get("lost_after", t))
            if n <= 0:
                continue
            if not get("is_push", t):
                # The lifted blocks leave play in a grasp too: only the count is known.
                lost += [{"slot": -1, "by": "grasp"}] * n
                continue
            # On a push every block that leaves play is lost.
            th = float(get("push_theta", t))
            for i in np.nonzero(get("active", t) & ~get("active", t + 1))[0]:
                lost.append(
                    {
                        **_pose(i, get("qpos", t)[i], kinds[i]),
                        "by": "push",
                        "push_start": [float(v) for v in get("push_start", t)],
                        "push_theta": th,
                        "push_stroke": float(get("push_stroke", t)),
                        "side": _side(th),
                    }
                )
        qa, act = get("qpos", t1 + 1), get("active", t1 + 1)
        left = [_pose(i, qa[i], kinds[i]) for i in np.nonzero(act)[0]]
        feet = {d["slot"]: scene._corners(d, env_cfg.scene) for d in left}
        touching = sum(any(gap(feet[a], feet[b]) < TOUCH for b in feet if b != a) for a in feet)
        beyond = sum(max(abs(d["x"]), abs(d["y"])) > zone for d in left)
        if row["cleared"]:
            outcome = "cleared"
        elif row["lost"] > 0:
            outcome = "lost"
        elif row["invalid_resets"]:
            outcome = "invalid"
        elif row["pushes"] >= env_cfg.max_pushes:
            outcome = "push limit"
        elif row["decisions"] >= env_cfg.max_decisions:
            outcome = "decision limit"
        else:
            outcome = "grasp-only"
        out.append(
            {
                "episode": row["episode"],
                "outcome": outcome,
                "start": start,
                "lost": lost,
                "left": left,
                "left_beyond_zone": int(beyond),
                "left_touching": int(touching),
                "push_sides": dict(
                    collections.Counter(
                        _side(float(get("push_theta", t))) for t in decided if get("is_push", t)
                    )
                ),
            }
        )
    return out


def summary(fails: list[dict]) -> dict:
    """Counts over episodes: outcomes, pushes and lost blocks by the side they head for, and for
    episodes stopped at a limit the ones with a block beyond the push zone and the ones with
    touching blocks left."""
    limit = [f for f in fails if f["outcome"] in ("push limit", "decision limit")]
    lost = [b for f in fails for b in f["lost"]]
    sides = collections.Counter()
    for f in fails:
        sides.update(f["push_sides"])
    return {
        "pushes_by_side": dict(sides),
        "outcomes": dict(collections.Counter(f["outcome"] for f in fails)),
        "lost_blocks": len(lost),
        "lost_by_side": dict(collections.Counter(b.get("side", "by a grasp") for b in lost)),
        "limit_with_block_beyond_zone": sum(f["left_beyond_zone"] > 0 for f in limit),
        "limit_with_touching_blocks": sum(f["left_touching"] > 0 for f in limit),
        "limit_blocks_left": sum(len(f["left"]) for f in limit),
    }


def report(fails: list[dict]) -> str:
    """A markdown section: the outcome counts and the causes they break down into."""
    s = summary(fails)
    n = len(fails)
    L = ["## Failure modes", "", "| outcome | episodes |", "| --- | --- |"]
    L += [f"| {o} | {s['outcomes'][o]} of {n} |" for o in OUTCOMES if o in s["outcomes"]]
    L.append("")
    if s["pushes_by_side"]:
        sides = ", ".join(f"{k} {v}" for k, v in sorted(s["pushes_by_side"].items()))
        L.append(f"Pushes by the side they head for: {sides}.")
    if s["lost_blocks"]:
        sides = ", ".join(f"{k} {v}" for k, v in sorted(s["lost_by_side"].items()))
        L.append(f"Blocks lost: {s['lost_blocks']} (the side each was pushed towards: {sides}).")
    lim = s["outcomes"].get("push limit", 0) + s["outcomes"].get("decision limit", 0)
    if lim:
        L.append(
            f"Episodes stopped at a limit: {lim}, with {s['limit_blocks_left']} blocks left; "
            f"{s['limit_with_block_beyond_zone']} of them with a block beyond the push zone, "
            f"{s['limit_with_touching_blocks']} with blocks that touch (closer than "
            f"{TOUCH * 1000:.0f} mm)."
        )
    return "\n".join(L) + "\n"


START_COLOUR = (200, 200, 200)
"""BGR of the outlines of the first episode's starting blocks in `picture`."""
LOST_COLOUR = (60, 60, 230)
"""BGR of the lost blocks' crosses and the pushes that lost them."""
LEFT_COLOUR = (40, 160, 240)
"""BGR of the dots of the blocks left at a push or decision limit."""


def picture(fails: list[dict], env_cfg: EnvConfig, px: int = 360):
    """failures.png: a top view of the table over all episodes (BGR uint8 [H, px, 3]).

    Under a title, the table with axes in cm, its edge and the push zone labelled: the first
    episode's starting blocks (grey outlines), each lost block's position before the push that
    lost it (red cross) with that push (red arrow, from its start, its stroke long), and the
    blocks left at a push or decision limit (orange dots); below, a legend of these marks and
    the outcome counts.
    """
    import cv2

    from mjx_clutter import viz

    def _arrow(img, p, q, colour):
        cv2.arrowedLine(img, p, q, colour, 1, cv2.LINE_AA, tipLength=0.15)

    view = viz.TableView(env_cfg, px)
    img, to_px = view.img, view.to_px
    if fails:
        for b in fails[0]["start"]:
            poly = np.array([to_px(*c) for c in scene._corners(b, env_cfg.scene)], np.int32)
            cv2.polylines(img, [poly], True, START_COLOUR, 1, cv2.LINE_AA)
    n_left = n_lost = 0
    for f in fails:
        for b in f["left"] if f["outcome"] in ("push limit", "decision limit") else []:
            cv2.circle(img, to_px(b["x"], b["y"]), 4, LEFT_COLOUR, -1, cv2.LINE_AA)
            n_left += 1
        for b in f["lost"]:
            if b["by"] != "push":
                continue
            x0, y0 = b["push_start"]
            th = b["push_theta"]
            d = b["push_stroke"]
            end = to_px(x0 + d * math.cos(th), y0 + d * math.sin(th))
            _arrow(img, to_px(x0, y0), end, LOST_COLOUR)
            c = to_px(b["x"], b["y"])
            cv2.drawMarker(img, c, LOST_COLOUR, cv2.MARKER_TILTED_CROSS, 9, 2, cv2.LINE_AA)
            n_lost += 1
    first = f" of episode {fails[0]['episode']}" if fails else ""
    z = env_cfg.push_zone_half * 100

    def outline(sw):
        cv2.rectangle(sw, (9, 4), (25, 13), START_COLOUR, 1, cv2.LINE_AA)

    def cross(sw):
        cv2.drawMarker(sw, (17, 9), LOST_COLOUR, cv2.MARKER_TILTED_CROSS, 9, 2, cv2.LINE_AA)

    def arrow(sw):
        _arrow(sw, (3, 9), (31, 9), LOST_COLOUR)

    def dot(sw):
        cv2.circle(sw, (17, 9), 4, LEFT_COLOUR, -1, cv2.LINE_AA)

    def zone(sw):
        viz._dashed_rect(sw, (3, 3), (30, 14), (120, 120, 120), dash=4)

    key = viz.legend(
        [
            (outline, f"blocks at the start{first}"),
            (cross, f"lost block, where it was before the push that lost it ({n_lost})"),
            (arrow, "that push: from its start, along its stroke"),
            (dot, f"block left when a push or decision limit ended the episode ({n_left})"),
            (zone, f"push zone: pushes start within {z:.0f} cm of the centre in x and y"),
        ],
        px,
    )
    s = summary(fails)
    counts = ", ".join(f"{k} {v}" for k, v in s["outcomes"].items()) or "none"
    n = len(fails)
    return np.concatenate(
        [
            viz.title_bar(f"Failures over {n} episode{'s' * (n != 1)} (top view)", px),
            img,
            key,
            viz.text_block(f"Outcomes: {counts}.", px),
        ],
        axis=0,
    )
