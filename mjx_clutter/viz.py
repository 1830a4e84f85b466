"""Pictures: height maps with push arrows and grasp lines, episode strips, learning curves.

An episode strip shows, for each decision, the height map the decision was taken on, with the
push drawn as an arrow from its start point along its direction for the push distance, or the
grasp drawn as a line through its centre along the closing direction with the two fingertip
landing patches (as in the paper's Figures 1, 4 and 6). Green marks a successful grasp or a
rewarded push, red a failed grasp or a push with reward 0.

    python -m mjx_clutter.evaluate --scenario test1 --out strip.png   # an episode strip
    python -m mjx_clutter.viz --packs 12 --out docs/random_packs.png   # training's random packs
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import cv2
import numpy as np

from mjx_clutter.config import EnvConfig

SCALE = 1  # the 288x288 map is drawn 1:1


def colorize(height: np.ndarray, max_height: float = 0.1) -> np.ndarray:
    """A height map f32[H, W] (m) as a BGR uint8 image: table dark, higher brighter."""
    v = np.clip(np.nan_to_num(height) / max_height, 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[height <= 1e-4] = (40, 30, 30)
    return img


def _pt(xy: np.ndarray) -> tuple[int, int]:
    return int(round(float(xy[0]) * SCALE)), int(round(float(xy[1]) * SCALE))


def draw_decision(height: np.ndarray, step: dict, cfg: EnvConfig) -> np.ndarray:
    """One panel: the map a decision was taken on, with that decision drawn.

    Args:
      height: f32[H, W] height map (m) before the decision.
      step: dict with is_push, is_grasp, grasp_success, reward, push_start (f32[2], m),
        push_theta (rad), push_stroke (m) and grasp fields center
        (px), angle (rad), width (px) of the grasp used.
      cfg: the environment's config (table size, finger sizes).
    Returns:
      BGR uint8 image.
    """
    from mjx_clutter.render import table_to_pixel

    img = colorize(height)
    res = height.shape[0]
    size = cfg.scene.table_size
    if step["is_push"]:
        start = np.asarray(table_to_pixel(np.asarray(step["push_start"]), res, size))
        th = float(step["push_theta"])
        d = float(step["push_stroke"])
        end_xy = np.asarray(step["push_start"]) + d * np.array([np.cos(th), np.sin(th)])
        end = np.asarray(table_to_pixel(end_xy, res, size))
        color = (60, 220, 60) if float(step["reward"]) > 0 else (60, 60, 230)
        cv2.circle(img, _pt(start), 4, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.arrowedLine(img, _pt(start), _pt(end), color, 2, cv2.LINE_AA, tipLength=0.25)
    elif step["is_grasp"]:
        c = np.asarray(step["center"], np.float64)
        a = float(step["angle"])
        u = np.array([np.cos(a), np.sin(a)])
        g = cfg.grasp
        d = float(step["width"]) / 2 + g.finger_clearance_px + g.finger_thickness_px / 2
        color = (60, 220, 60) if step["grasp_success"] else (60, 60, 230)
        cv2.line(img, _pt(c - d * u), _pt(c + d * u), color, 2, cv2.LINE_AA)
        n = np.array([-u[1], u[0]])
        for s in (-1, 1):
            fc = c + s * d * u
            corners = [
                fc + (i * g.finger_thickness_px / 2) * u + (j * g.finger_width_px / 2) * n
                for i, j in ((1, 1), (1, -1), (-1, -1), (-1, 1))
            ]
            pts = np.array([_pt(p) for p in corners], np.int32)
            cv2.polylines(img, [pts], True, color, 1, cv2.LINE_AA)
        cv2.circle(img, _pt(c), 3, (255, 255, 255), -1, cv2.LINE_AA)
    return img


def _caption(img: np.ndarray, text: str) -> np.ndarray:
    bar = np.full((22, img.shape[1], 3), 255, np.uint8)
    cv2.putText(bar, text, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([bar, img], axis=0)


def episode_strip(frames: list[dict], cfg: EnvConfig, columns: int = 6) -> np.ndarray:
    """Panels of successive decisions, `columns` a row, as one BGR uint8 image.

    Each frame is a dict as `draw_decision` takes, plus "height" (the map before it).
    """
    panels = []
    for k, f in enumerate(frames):
        if f["is_push"]:
            label = f"{k + 1}: push r={float(f['reward']):.1f}"
        elif f["is_grasp"]:
            label = f"{k + 1}: grasp {'ok' if f['grasp_success'] else 'failed'}"
        else:
            label = f"{k + 1}: end"
        panels.append(_caption(draw_decision(f["height"], f, cfg), label))
    if not panels:
        raise ValueError("episode_strip: no frames")
    h, w = panels[0].shape[:2]
    rows = []
    for r in range(0, len(panels), columns):
        row = panels[r : r + columns]
        row += [np.full((h, w, 3), 255, np.uint8)] * (columns - len(row))
        rows.append(
            np.concatenate(
                [np.pad(p, ((2, 2), (2, 2), (0, 0)), constant_values=255) for p in row], axis=1
            )
        )
    return np.concatenate(rows, axis=0)


def frames_from_trajectory(traj: dict, world: int) -> list[dict]:
    """Decision frames of one world from a recorded trajectory, up to its first episode end.

    Args:
      traj: dict of arrays with leading axes (steps, worlds): "height" (map before the step),
        "center", "angle", "width" (grasp used by the step), "is_push", "is_grasp",
        "grasp_success", "reward", "push_start", "push_theta", "push_stroke", "episode_end".
      world: which world.
    """
    frames = []
    steps = np.asarray(traj["is_push"]).shape[0]
    for t in range(steps):
        f = {k: np.asarray(v[t, world]) for k, v in traj.items()}
        if not (f["is_push"] or f["is_grasp"]):
            if frames:
                break  # a reset step: the episode is over
            continue
        frames.append(f)
        if f["episode_end"]:
            break
    return frames


def arrangement_picture(objects: list[dict], cfg: EnvConfig, px: int = 200) -> np.ndarray:
    """Top view (BGR uint8 [px, px, 3]) of an arrangement on the table: each block's footprint
    filled, the push zone outlined."""
    from mjx_clutter import scene

    size = cfg.scene.table_size
    to_px = lambda xy: np.stack([(xy[:, 0] / size + 0.5), (0.5 - xy[:, 1] / size)], -1) * px  # noqa: E731
    img = np.full((px, px, 3), (40, 30, 30), np.uint8)
    z = cfg.push_zone_half
    zone = to_px(np.array([[-z, -z], [z, -z], [z, z], [-z, z]]))
    cv2.polylines(img, [np.round(zone).astype(np.int32)], True, (90, 90, 90), 1, cv2.LINE_AA)
    for o in objects:
        colour = (60, 180, 230) if o["size"] == "long" else (90, 200, 120)
        poly = np.round(to_px(scene._corners(o, cfg.scene))).astype(np.int32)
        cv2.fillPoly(img, [poly], colour, cv2.LINE_AA)
        cv2.polylines(img, [poly], True, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def packs_picture(n: int, cfg: EnvConfig, columns: int = 4) -> np.ndarray:
    """The first `n` arrangements of the env's random-pack bank (`scene.random_packs`, seed 0),
    `columns` a row, each captioned with its index (BGR uint8)."""
    from mjx_clutter import scene

    panels = [
        _caption(arrangement_picture(o, cfg), f"pack {i}: {len(o)} blocks")
        for i, o in enumerate(scene.random_packs(n, cfg))
    ]
    blank = np.full_like(panels[0], 255)
    panels += [blank] * (-len(panels) % columns)
    rows = [np.concatenate(panels[r : r + columns], 1) for r in range(0, len(panels), columns)]
    return np.concatenate(rows, 0)


def save_png(img: np.ndarray, path: str | pathlib.Path) -> None:
    """Write a BGR uint8 image as PNG."""
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"could not write {path}")


def main(argv: list[str] | None = None) -> int:
    """Write a picture of training's random packs (`python -m mjx_clutter.evaluate` writes
    episode strips)."""
    p = argparse.ArgumentParser(
        prog="python -m mjx_clutter.viz", description="Draw training's random packs as PNG."
    )
    p.add_argument(
        "--packs",
        type=int,
        required=True,
        help="how many of the random packs that --pack-fraction training mixes into its resets",
    )
    p.add_argument("--out", required=True, help="PNG file to write")
    args = p.parse_args(argv)
    if args.packs < 1:
        print("error: --packs must be >= 1", file=sys.stderr)
        return 2
    save_png(packs_picture(args.packs, EnvConfig()), args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
