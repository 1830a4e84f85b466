"""Pictures: height maps with push arrows and grasp lines, episode strips, learning curves.

An episode strip shows, for each decision, the height map the decision was taken on, with the
push drawn as an arrow from its start point along its direction for the push distance, or the
grasp drawn as a line through its centre along the closing direction with the two fingertip
landing patches (as in the paper's Figures 1, 4 and 6). Green marks a successful grasp or a
rewarded push, red a failed grasp or a push with reward 0. Every picture carries its own key:
panels are captioned with their decision, and a legend under them explains the marks and
colours, with a scale bar; top views of the table (`TableView`, failures.png) have axes in cm
and the table's edge and push zone labelled. Drawn with OpenCV alone.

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
FONT = cv2.FONT_HERSHEY_SIMPLEX
INK = (0, 0, 0)
WHITE = (255, 255, 255)
TABLE_COLOUR = (40, 30, 30)
"""BGR of the bare table in every top view and height map."""
PUSH_OK, PUSH_ZERO = (60, 220, 60), (60, 60, 230)
"""BGR of a push with reward > 0 and of one with reward 0 (the same green and red mark a
grasp that lifted a block and one that failed)."""


def colorize(height: np.ndarray, max_height: float = 0.1) -> np.ndarray:
    """A height map f32[H, W] (m) as a BGR uint8 image: table dark, higher brighter."""
    v = np.clip(np.nan_to_num(height) / max_height, 0, 1)
    img = cv2.applyColorMap((v * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)
    img[height <= 1e-4] = TABLE_COLOUR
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
        color = PUSH_OK if float(step["reward"]) > 0 else PUSH_ZERO
        cv2.circle(img, _pt(start), 4, (255, 255, 255), -1, cv2.LINE_AA)
        cv2.arrowedLine(img, _pt(start), _pt(end), color, 2, cv2.LINE_AA, tipLength=0.25)
    elif step["is_grasp"]:
        c = np.asarray(step["center"], np.float64)
        a = float(step["angle"])
        u = np.array([np.cos(a), np.sin(a)])
        g = cfg.grasp
        d = float(step["width"]) / 2 + g.finger_clearance_px + g.finger_thickness_px / 2
        color = PUSH_OK if step["grasp_success"] else PUSH_ZERO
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


# -- Text, legends and axes (OpenCV only: matplotlib is for bench/) ---------------------------


def text_width(text: str, scale: float = 0.4) -> int:
    """Width (px) of `text` drawn at font `scale`."""
    return cv2.getTextSize(text, FONT, scale, 1)[0][0]


def put_text(img, text, org, scale=0.4, colour=INK) -> None:
    """`text` on `img` (in place) with its baseline's left end at `org` (col, row)."""
    cv2.putText(img, text, (int(org[0]), int(org[1])), FONT, scale, colour, 1, cv2.LINE_AA)


def wrap(text: str, width: int, scale: float = 0.4) -> list[str]:
    """`text` broken at spaces into lines no wider than `width` px (a longer word stands
    alone)."""
    lines: list[str] = []
    for word in text.split():
        if lines and text_width(f"{lines[-1]} {word}", scale) <= width:
            lines[-1] += f" {word}"
        else:
            lines.append(word)
    return lines or [""]


def text_block(text: str, width: int, scale: float = 0.4, line: int = 15) -> np.ndarray:
    """`text` wrapped to `width` px on white, `line` px a line (BGR uint8 [n * line + 6,
    width, 3])."""
    lines = wrap(text, width - 8, scale)
    img = np.full((len(lines) * line + 6, width, 3), 255, np.uint8)
    for k, t in enumerate(lines):
        put_text(img, t, (4, (k + 1) * line - 1), scale)
    return img


def title_bar(text: str, width: int) -> np.ndarray:
    """A white bar (BGR uint8 [24, width, 3]) with `text` in black, a little larger than the
    rest."""
    bar = np.full((24, width, 3), 255, np.uint8)
    cv2.putText(bar, text, (4, 17), FONT, 0.5, INK, 1, cv2.LINE_AA)
    return bar


SWATCH = (34, 18)
"""Size (px, width x height) of a legend entry's mark."""


def legend(entries: list, width: int, scale: float = 0.4, tile=TABLE_COLOUR) -> np.ndarray:
    """Legend entries `(draw, text)` laid out left to right, wrapped to `width` px.

    `draw(swatch)` draws an entry's mark on a BGR uint8 [18, 34, 3] tile of colour `tile` (the
    table's, so that marks look as they do on the picture); `text` follows it. An entry
    `(draw, text, w)` has a tile w px wide. Returns BGR uint8 [h, width, 3] on white.
    """
    _, sh = SWATCH
    row_h = sh + 6
    rows: list[list] = [[]]
    x = 4
    for draw, text, *tile_w in entries:
        sw = tile_w[0] if tile_w else SWATCH[0]
        # An entry wider than the picture wraps its text beside its own mark.
        text_w = min(text_width(text, scale), width - sw - 14)
        entry_w = sw + 6 + text_w + 14
        if rows[-1] and x + entry_w > width:
            rows.append([])
            x = 4
        rows[-1].append((x, sw, draw, text, text_w))
        x += entry_w
    blocks = []
    for row in rows:
        lines = [wrap(text, text_w + 1, scale) for *_, text, text_w in row]
        h = max(row_h, max(len(ln) for ln in lines) * 14 + 8)
        img = np.full((h, width, 3), 255, np.uint8)
        for (x0, sw, draw, _, _), ln in zip(row, lines, strict=True):
            swatch = np.full((sh, sw, 3), tile, np.uint8)
            draw(swatch)
            img[3 : 3 + sh, x0 : x0 + sw] = swatch
            for k, t in enumerate(ln):
                put_text(img, t, (x0 + sw + 6, 3 + 13 + 14 * k), scale)
        blocks.append(img)
    return np.concatenate(blocks, axis=0)


class TableView:
    """A top view of the table, `width` px wide, with axes in cm: the table's square (side =
    width - LEFT - RIGHT px) on white, x to the right, y up, ticks every 5 cm (labelled every
    10), the axes named, the table's edge and the push zone (`zone`) outlined and labelled.

    Attributes:
      img: BGR uint8 [TOP + side + BOTTOM, width, 3], to draw on in place.
      side: the table's side (px).
    """

    LEFT, RIGHT, TOP, BOTTOM = 40, 10, 8, 34

    def __init__(self, cfg: EnvConfig, width: int, zone: bool = True):
        side = width - self.LEFT - self.RIGHT
        self.side = side
        self.size = size = cfg.scene.table_size
        self.img = img = np.full((self.TOP + side + self.BOTTOM, width, 3), 255, np.uint8)
        x0, y0 = self.LEFT, self.TOP
        img[y0 : y0 + side, x0 : x0 + side] = TABLE_COLOUR
        grey = (120, 120, 120)
        cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + side, y0 + side), INK, 1)
        # Ticks and labels in cm: every 5 cm, labelled every 10.
        half_cm = int(round(size * 50))
        for cm in range(-half_cm, half_cm + 1, 5):
            col, row = self.to_px(cm / 100, cm / 100)
            long_tick = cm % 10 == 0
            n = 5 if long_tick else 3
            cv2.line(img, (col, y0 + side), (col, y0 + side + n), INK, 1)
            cv2.line(img, (x0 - 1 - n, row), (x0 - 1, row), INK, 1)
            if long_tick:
                t = f"{cm}"
                put_text(img, t, (col - text_width(t, 0.35) // 2, y0 + side + 17), 0.35)
                put_text(img, t, (x0 - 8 - text_width(t, 0.35), row + 4), 0.35)
        put_text(img, "x (cm)", (x0 + side // 2 - text_width("x (cm)") // 2, y0 + side + 31))
        label = np.full((14, text_width("y (cm)") + 4, 3), 255, np.uint8)
        put_text(label, "y (cm)", (2, 11))
        label = cv2.rotate(label, cv2.ROTATE_90_COUNTERCLOCKWISE)
        r0 = y0 + side // 2 - label.shape[0] // 2
        img[r0 : r0 + label.shape[0], 1 : 1 + label.shape[1]] = label
        light = (170, 170, 170)
        put_text(img, f"table edge ({size * 100:.0f} cm)", (x0 + 4, y0 + 12), 0.35, light)
        if zone:
            z = cfg.push_zone_half
            (c0, r0), (c1, r1) = self.to_px(-z, z), self.to_px(z, -z)
            _dashed_rect(img, (c0, r0), (c1, r1), grey)
            # Above the zone's corner, between it and the table's edge, where blocks seldom lie.
            put_text(img, "push zone", (c0, r0 - 4), 0.35, light)

    def to_px(self, x: float, y: float) -> tuple[int, int]:
        """Pixel (col, row) of `img` of the table point (x, y) (m, table-centred)."""
        col = self.LEFT + (x / self.size + 0.5) * self.side
        row = self.TOP + (0.5 - y / self.size) * self.side
        return int(round(col)), int(round(row))


def _dashed_rect(img, p0, p1, colour, dash: int = 6) -> None:
    """The rectangle with corners p0, p1 (col, row) as a dashed line, in place."""
    (c0, r0), (c1, r1) = p0, p1
    for a, b in (
        ((c0, r0), (c1, r0)),
        ((c1, r0), (c1, r1)),
        ((c1, r1), (c0, r1)),
        ((c0, r1), (c0, r0)),
    ):
        a, b = np.asarray(a, float), np.asarray(b, float)
        n = max(int(np.linalg.norm(b - a) // dash), 1)
        for k in range(0, n, 2):
            p = a + (b - a) * k / n
            q = a + (b - a) * min(k + 1, n) / n
            cv2.line(img, _pt(p), _pt(q), colour, 1, cv2.LINE_AA)


def frame_label(k: int, f: dict) -> str:
    """Caption of decision `k` (from 0) of a strip: what was decided and how it went."""
    if f["is_push"]:
        return f"{k + 1}: push, reward {float(f['reward']):.2f}"
    if f["is_grasp"]:
        return f"{k + 1}: grasp, {'lifted a block' if f['grasp_success'] else 'failed'}"
    return f"{k + 1}: end"


def strip_legend(width: int, res: int, cfg: EnvConfig) -> np.ndarray:
    """The legend under an episode strip of res x res maps (BGR uint8 [h, width, 3]): the push
    arrow, the grasp line, the height colours and a 10 cm scale bar."""

    def push(sw):
        cv2.circle(sw, (5, 9), 3, WHITE, -1, cv2.LINE_AA)
        cv2.arrowedLine(sw, (5, 9), (31, 9), PUSH_OK, 2, cv2.LINE_AA, tipLength=0.3)

    def push_zero(sw):
        cv2.circle(sw, (5, 9), 3, WHITE, -1, cv2.LINE_AA)
        cv2.arrowedLine(sw, (5, 9), (31, 9), PUSH_ZERO, 2, cv2.LINE_AA, tipLength=0.3)

    def grasp(sw, colour=PUSH_OK):
        cv2.line(sw, (6, 9), (28, 9), colour, 2, cv2.LINE_AA)
        for c in (6, 28):
            cv2.rectangle(sw, (c - 2, 3), (c + 2, 15), colour, 1, cv2.LINE_AA)
        cv2.circle(sw, (17, 9), 2, WHITE, -1, cv2.LINE_AA)

    def heights(sw):
        ramp = np.linspace(0, 255, sw.shape[1]).astype(np.uint8)[None, :]
        sw[:] = cv2.applyColorMap(np.repeat(ramp, sw.shape[0], 0), cv2.COLORMAP_VIRIDIS)

    bar = int(round(0.1 * res * SCALE / cfg.scene.table_size))

    def scale_bar(sw):
        sw[:] = WHITE
        cv2.line(sw, (0, 9), (bar - 1, 9), INK, 2)
        for c in (0, bar - 1):
            cv2.line(sw, (c, 4), (c, 14), INK, 1)

    return legend(
        [
            (push, "push, reward > 0: from its start (white dot) along the arrow, its stroke long"),
            (push_zero, "push, reward 0"),
            (grasp, "grasp that lifted a block: closing line, finger patches, centre"),
            (lambda sw: grasp(sw, PUSH_ZERO), "grasp that failed"),
            (heights, "height above the table, 0 to 10 cm (the bare table dark)", 60),
            (scale_bar, f"10 cm (a map is the {cfg.scene.table_size * 100:.0f} cm table)", bar),
        ],
        width,
    )


def episode_strip(frames: list[dict], cfg: EnvConfig, columns: int = 6) -> np.ndarray:
    """Panels of successive decisions, `columns` a row, captioned with each decision, and the
    marks' legend under them, as one BGR uint8 image.

    Each frame is a dict as `draw_decision` takes, plus "height" (the map before it).
    """
    panels = [
        _caption(draw_decision(f["height"], f, cfg), frame_label(k, f))
        for k, f in enumerate(frames)
    ]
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
    grid = np.concatenate(rows, axis=0)
    res = frames[0]["height"].shape[0]
    return np.concatenate([grid, strip_legend(grid.shape[1], res, cfg)], axis=0)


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


CUBE_COLOUR, LONG_COLOUR = (90, 200, 120), (60, 180, 230)
"""BGR fills of cubes and long blocks in `arrangement_picture`."""
ZONE_GREY = (90, 90, 90)


def arrangement_picture(objects: list[dict], cfg: EnvConfig, px: int = 200) -> np.ndarray:
    """Top view (BGR uint8 [px, px, 3]) of an arrangement on the table: each block's footprint
    filled, the push zone outlined."""
    from mjx_clutter import scene

    size = cfg.scene.table_size
    to_px = lambda xy: np.stack([(xy[:, 0] / size + 0.5), (0.5 - xy[:, 1] / size)], -1) * px  # noqa: E731
    img = np.full((px, px, 3), TABLE_COLOUR, np.uint8)
    z = cfg.push_zone_half
    zone = to_px(np.array([[-z, -z], [z, -z], [z, z], [-z, z]]))
    cv2.polylines(img, [np.round(zone).astype(np.int32)], True, ZONE_GREY, 1, cv2.LINE_AA)
    for o in objects:
        colour = LONG_COLOUR if o["size"] == "long" else CUBE_COLOUR
        poly = np.round(to_px(scene._corners(o, cfg.scene))).astype(np.int32)
        cv2.fillPoly(img, [poly], colour, cv2.LINE_AA)
        cv2.polylines(img, [poly], True, (20, 20, 20), 1, cv2.LINE_AA)
    return img


def arrangement_legend(cfg: EnvConfig, width: int) -> np.ndarray:
    """The legend of `arrangement_picture` (BGR uint8 [h, width, 3]): block kinds, push zone,
    and what a panel shows."""
    sc = cfg.scene

    def block(colour, w):
        def draw(sw):
            c0 = 17 - w // 2
            cv2.rectangle(sw, (c0, 4), (c0 + w, 13), colour, -1)
            cv2.rectangle(sw, (c0, 4), (c0 + w, 13), (20, 20, 20), 1)

        return draw

    def zone(sw):
        cv2.rectangle(sw, (3, 3), (30, 14), ZONE_GREY, 1, cv2.LINE_AA)

    cube = "x".join(f"{v * 100:g}" for v in sc.cube_size[:2])
    long = "x".join(f"{v * 100:g}" for v in sc.long_size[:2])
    z = cfg.push_zone_half * 100
    return legend(
        [
            (block(CUBE_COLOUR, 10), f"cube, {cube} cm"),
            (block(LONG_COLOUR, 20), f"long block, {long} cm"),
            (zone, f"push zone: pushes start within {z:.0f} cm of the centre in x and y"),
            (lambda sw: None, f"the table, {sc.table_size * 100:.0f} cm a side, from above"),
        ],
        width,
    )


def packs_picture(n: int, cfg: EnvConfig, columns: int = 4) -> np.ndarray:
    """The first `n` arrangements of the env's random-pack bank (`scene.random_packs`, seed 0),
    `columns` a row, each captioned with its index and blocks, and a legend in the first spare
    panel (or in a row of its own below) (BGR uint8)."""
    from mjx_clutter import scene

    def caption(i, objs):
        n_long = sum(o["size"] == "long" for o in objs)
        n_cube = len(objs) - n_long
        return f"pack {i}: {n_cube} cube{'s' * (n_cube != 1)}, {n_long} long"

    panels = [
        _caption(arrangement_picture(o, cfg), caption(i, o))
        for i, o in enumerate(scene.random_packs(n, cfg))
    ]
    h, w = panels[0].shape[:2]
    spare = -len(panels) % columns
    panels += [np.full_like(panels[0], 255) for _ in range(spare)]
    if spare:
        key = arrangement_legend(cfg, w)[: h - 22]
        panels[n][22 : 22 + key.shape[0]] = key
    rows = [np.concatenate(panels[r : r + columns], 1) for r in range(0, len(panels), columns)]
    if not spare:
        rows.append(arrangement_legend(cfg, w * columns))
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
