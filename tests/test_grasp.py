"""The JAX grasp detector against OpenCV (connectedComponents, convexHull, minAreaRect) and a
plain NumPy re-implementation of the validity rule.

One batched detect is compiled per config (module-scoped) and reused for every image: all calls go
through `_run`, which pads a list of maps to a fixed batch.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mjx_clutter.config import GraspConfig
from mjx_clutter.grasp import (
    choose,
    detect,
    finger_corners,
    finger_heights,
    finger_points,
    grasp_to_table,
    label_components,
)

RES = 288
BATCH = 40
CUBE = (28.8, 28.8)  # 4 cm at 720 px/m
LONG = (57.6, 28.8)  # 8 x 4 cm
TOP = 0.04
N_PARITY = 200

# --------------------------------------------------------------------------------------------
# Synthetic height maps.


def draw_block(h, cx, cy, size, yaw, top):
    """Raise pixels whose centre lies inside a rotated rectangle (analytic test) to `top` (m)."""
    yy, xx = np.mgrid[0 : h.shape[0], 0 : h.shape[1]].astype(np.float64)
    c, s = math.cos(yaw), math.sin(yaw)
    u = (xx - cx) * c + (yy - cy) * s
    v = -(xx - cx) * s + (yy - cy) * c
    inside = (np.abs(u) <= size[0] / 2) & (np.abs(v) <= size[1] / 2)
    np.maximum(h, np.where(inside, top, 0.0), out=h)


def random_scene(rng, mode):
    """1-8 blocks, cubes and long ones: isolated, in blobs, touching side by side, stacked, some
    cut by the border."""
    h = np.zeros((RES, RES))
    blocks = []
    for _ in range(int(rng.integers(1, 9))):
        size = LONG if rng.random() < 0.5 else CUBE
        yaw = rng.uniform(0, math.pi)
        if mode == "blob" and blocks:
            px, py, _, _ = blocks[rng.integers(len(blocks))]
            a, d = rng.uniform(0, 2 * math.pi), rng.uniform(20, 45)
            cx, cy = px + d * math.cos(a), py + d * math.sin(a)
        elif mode == "touch" and blocks:
            px, py, psize, pyaw = blocks[-1]
            d = (psize[1] + size[1]) / 2 + rng.uniform(-0.5, 0.5)
            cx, cy, yaw = px - d * math.sin(pyaw), py + d * math.cos(pyaw), pyaw
        else:
            cx, cy = rng.uniform(-10, RES + 10, 2)
        top = TOP
        if blocks and rng.random() < 0.15:  # stacked on an earlier block
            px, py, _, _ = blocks[rng.integers(len(blocks))]
            cx, cy, top = px + rng.uniform(-8, 8), py + rng.uniform(-8, 8), 2 * TOP
        draw_block(h, cx, cy, size, yaw, top)
        blocks.append((cx, cy, size, yaw))
    return h.astype(np.float32)


def maze(rng, cells=143):
    """A 1-px-corridor perfect maze (depth-first), one region with a path of ~20k pixels."""
    img = np.zeros((RES, RES), bool)
    seen = np.zeros((cells, cells), bool)
    stack = [(0, 0)]
    seen[0, 0] = img[1, 1] = True
    while stack:
        y, x = stack[-1]
        nb = [
            (y + dy, x + dx)
            for dy, dx in ((0, 1), (1, 0), (0, -1), (-1, 0))
            if 0 <= y + dy < cells and 0 <= x + dx < cells and not seen[y + dy, x + dx]
        ]
        if not nb:
            stack.pop()
            continue
        ny, nx = nb[rng.integers(len(nb))]
        seen[ny, nx] = True
        img[1 + 2 * ny, 1 + 2 * nx] = img[1 + y + ny, 1 + x + nx] = True
        stack.append((ny, nx))
    return img


def spiral(gap=1):
    """A square spiral of 1-px wall from the border inwards."""
    img = np.zeros((RES, RES), bool)
    t, b, lft, r = 1, RES - 2, 1, RES - 2
    while t < b and lft < r:
        img[t, lft : r + 1] = True
        img[t : b + 1, r] = True
        img[b, lft : r + 1] = True
        img[t + gap + 1 : b + 1, lft] = True
        t, lft, b, r = t + gap + 1, lft + gap + 1, b - gap - 1, r - gap - 1
    return img


def serpentine():
    img = np.zeros((RES, RES), bool)
    img[::2] = True
    for k, r in enumerate(range(0, RES - 2, 2)):
        img[r : r + 3, -1 if k % 2 == 0 else 0] = True
    return img


# --------------------------------------------------------------------------------------------
# The compiled detector (one per config) and OpenCV references.

TRACES = {"n": 0}


def _batched(cfg):
    def one(h):
        TRACES["n"] += 1  # Python side effect: runs once per trace
        g = detect(h, cfg)
        lab, rounds, _ = label_components(h > cfg.height_threshold, cfg.connectivity, 32)
        extra = {
            "fingers": finger_points(g, cfg),
            "finger_h": finger_heights(h, g, cfg),
            "corners": finger_corners(g, cfg),
            "table": grasp_to_table(g, RES, 0.4),
        }
        return g, lab, rounds, extra

    return jax.jit(jax.vmap(one))


@pytest.fixture(scope="module")
def cfg():
    return GraspConfig()


@pytest.fixture(scope="module")
def run(cfg):
    fn = _batched(cfg)

    def _run(maps):
        maps = [np.asarray(m, np.float32) for m in maps]
        outs = []
        for i in range(0, len(maps), BATCH):
            chunk = maps[i : i + BATCH]
            pad = chunk + [np.zeros((RES, RES), np.float32)] * (BATCH - len(chunk))
            out = jax.tree.map(np.asarray, fn(jnp.asarray(np.stack(pad))))
            n = len(chunk)
            outs.append(jax.tree.map(lambda a, n=n: a[:n], out))
        return jax.tree.map(lambda *a: np.concatenate(a), *outs)

    return _run


def at(tree, i):
    return jax.tree.map(lambda a: a[i], tree)


def cv_rect(mask):
    """cv2.minAreaRect(cv2.convexHull(points)) as (centre xy, short, long, short-side angle)."""
    ys, xs = np.nonzero(mask)
    pts = np.stack([xs, ys], 1).astype(np.int32)
    rect = cv2.minAreaRect(cv2.convexHull(pts))
    bp = cv2.boxPoints(rect)
    e0, e1 = bp[1] - bp[0], bp[2] - bp[1]
    l0, l1 = float(np.linalg.norm(e0)), float(np.linalg.norm(e1))
    short, long_, e = (l0, l1, e0) if l0 <= l1 else (l1, l0, e1)
    return np.array(rect[0], np.float64), short, long_, math.atan2(float(e[1]), float(e[0]))


def angle_err_deg(a, b, period_deg):
    d = math.degrees(a - b)
    return abs((d + period_deg / 2) % period_deg - period_deg / 2)


@pytest.fixture(scope="module")
def parity_set(run):
    rng = np.random.default_rng(12345)
    modes = ("iso", "blob", "touch")
    maps = [random_scene(rng, modes[i % 3]) for i in range(N_PARITY)]
    return maps, run(maps)


# --------------------------------------------------------------------------------------------
# Parity with OpenCV.


def test_parity_with_opencv(parity_set, cfg):
    maps, out = parity_set
    g, lab = out[0], out[1]
    worst = {"centre": 0.0, "width": 0.0, "angle": 0.0}
    n_regions = 0
    for i, h in enumerate(maps):
        binary = (h > cfg.height_threshold).astype(np.uint8)
        n, cvlab = cv2.connectedComponents(binary, connectivity=8)
        assert g.n_regions[i] == n - 1
        # Same partition: the (cv label, our label) pairs are a bijection.
        fg = binary.astype(bool)
        pairs = set(zip(cvlab[fg].tolist(), lab[i][fg].tolist(), strict=True))
        assert len(pairs) == n - 1 and len({p[1] for p in pairs}) == n - 1
        assert np.all(lab[i][~fg] == RES * RES)
        for c in range(1, n):
            mask = cvlab == c
            root = int(np.argmax(mask.ravel()))
            (slot,) = np.nonzero(g.regions.root[i] == root)[0]
            assert g.regions.size[i, slot] == mask.sum()
            cen, short, long_, ang = cv_rect(mask)
            ours = g.regions
            dc = float(np.linalg.norm(cen - ours.center[i, slot]))
            dw = abs(short - (ours.width[i, slot] - 1.0))
            dl = abs(long_ - (ours.length[i, slot] - 1.0))
            if short < 2.0:
                da = 0.0  # a line: no closing direction to compare
            elif long_ - short < 1.5:
                da = angle_err_deg(ang, ours.angle[i, slot], 90.0)
            else:
                da = angle_err_deg(ang, ours.angle[i, slot], 180.0)
            assert dc <= 1.0 and dw <= 1.0 and dl <= 1.0 and da <= 2.0, (i, c, dc, dw, dl, da)
            worst["centre"] = max(worst["centre"], dc)
            worst["width"] = max(worst["width"], dw)
            worst["angle"] = max(worst["angle"], da)
            n_regions += 1
    print(
        f"\nparity over {len(maps)} maps, {n_regions} regions:"
        f" worst centre {worst['centre']:.2e} px, width {worst['width']:.2e} px,"
        f" angle {worst['angle']:.2e} deg;"
        f" labelling rounds max {int(out[2].max())}"
    )
    assert n_regions > 1.5 * len(maps)


# --------------------------------------------------------------------------------------------
# The validity rule and the choice, against NumPy.


def np_patch_offsets(cfg):
    na = max(2, math.ceil(cfg.finger_thickness_px) + 1)
    nc = max(2, math.ceil(cfg.finger_width_px) + 1)
    a = np.linspace(-cfg.finger_thickness_px / 2, cfg.finger_thickness_px / 2, na)
    c = np.linspace(-cfg.finger_width_px / 2, cfg.finger_width_px / 2, nc)
    aa, cc = np.meshgrid(a, c, indexing="ij")
    return aa.ravel(), cc.ravel()


def np_valid(h, centre, angle, width, cfg):
    """The rule in NumPy: max over the 3x3 pixels at the centre - max over each finger patch >
    tau, nearest pixel, 0 off the image."""

    def sample(x, y):
        ix, iy = np.floor(x + 0.5).astype(int), np.floor(y + 0.5).astype(int)
        inside = (ix >= 0) & (ix < RES) & (iy >= 0) & (iy < RES)
        return np.where(inside, h[np.clip(iy, 0, RES - 1), np.clip(ix, 0, RES - 1)], 0.0)

    u = np.array([math.cos(angle), math.sin(angle)])
    nrm = np.array([-u[1], u[0]])
    dist = width / 2 + cfg.finger_clearance_px + cfg.finger_thickness_px / 2
    a, c = np_patch_offsets(cfg)
    d = np.arange(-1.0, 2.0)
    hc = sample(centre[0] + d[:, None], centre[1] + d[None, :]).max()  # 3x3 around the centre
    ok = True
    for k in (1.0, -1.0):
        p = centre + k * dist * u
        xs = p[0] + a * u[0] + c * nrm[0]
        ys = p[1] + a * u[1] + c * nrm[1]
        ok &= bool(hc - sample(xs, ys).max() > cfg.tau)
    return ok


def np_grasps(h, rects, cfg):
    """Per-region (valid, valid turned) and the choice; rects: (centre, angle, width, length)."""
    valid, turned_ok = [], []
    for cen, ang, wid, length in rects:
        valid.append(np_valid(h, cen, ang, wid, cfg))
        near_square = length - wid <= cfg.square_tol_px
        turned_ok.append(near_square and np_valid(h, cen, ang + math.pi / 2, length, cfg))
    best, best_w = -1, math.inf
    for k, (_, _, wid, length) in enumerate(rects):
        if not valid[k] and turned_ok[k]:
            wid = length  # the grasp across the other side of a near square
        elif not valid[k]:
            continue
        if wid < cfg.delta_px and wid < best_w:
            best, best_w = k, wid
    return valid, turned_ok, best


def test_validity_and_choice_match_numpy(parity_set, cfg):
    maps, out = parity_set
    g = out[0]
    agree_cv = n_found = n_turned = 0
    for i, h in enumerate(maps):
        r = at(g.regions, i)
        slots = np.nonzero(r.present)[0]
        # 1. The rule on our own rectangles: exact agreement.
        ours = [(r.center[s], r.angle[s], r.width[s], r.length[s]) for s in slots]
        v_np, t_np, best = np_grasps(h, ours, cfg)
        assert v_np == r.valid[slots].tolist(), i
        assert t_np == r.valid_turned[slots].tolist(), i
        assert g.found[i] == (best >= 0)
        if best >= 0:
            assert g.index[i] == slots[best]
            np.testing.assert_allclose(g.center[i], r.center[slots[best]])
            n_found += 1
            n_turned += bool(r.turned[slots[best]])
        # 2. The rule on OpenCV's rectangles: the same decision.
        n, cvlab = cv2.connectedComponents((h > cfg.height_threshold).astype(np.uint8))
        rects = []
        for c in range(1, n):
            cen, short, long_, ang = cv_rect(cvlab == c)
            rects.append((cen, ang, short + 1, long_ + 1))
        _, _, b_cv = np_grasps(h, rects, cfg)
        same = (b_cv >= 0) == bool(g.found[i])
        if same and b_cv >= 0:
            same = np.linalg.norm(rects[b_cv][0] - g.center[i]) <= 1.0
        agree_cv += same
        if not same:
            print(f"\nmap {i}: ours found={g.found[i]} at {g.center[i]}, OpenCV rects: {b_cv}")
    print(
        f"\nchoice: {n_found}/{len(maps)} maps with a grasp ({n_turned} turned squares);"
        f" same decision on OpenCV rects {agree_cv}/{len(maps)}"
    )
    assert n_found > len(maps) // 4
    assert agree_cv >= 0.97 * len(maps)


# --------------------------------------------------------------------------------------------
# Hand-made cases, all in one batch.


def one_block(size, yaw, cx=143.5, cy=143.5, top=TOP):
    h = np.zeros((RES, RES))
    draw_block(h, cx, cy, size, yaw, top)
    return h


def side_by_side(yaw):
    """Two long blocks touching along their long sides: one 57.6 x 57.6 px region."""
    n = np.array([-math.sin(yaw), math.cos(yaw)]) * 14.4  # half a short side, across the blocks
    h = one_block(LONG, yaw, 143.5 + n[0], 143.5 + n[1])
    draw_block(h, 143.5 - n[0], 143.5 - n[1], LONG, yaw, TOP)
    return h


def hemmed(neighbour_size, neighbour_top):
    """A long block (rows 105.6-134.4) with a neighbour 5 px beyond its +y side."""
    h = one_block(LONG, 0.0, 143.5, 120.0)
    draw_block(h, 143.5, 134.4 + 5.0 + neighbour_size[1] / 2, neighbour_size, 0.0, neighbour_top)
    return h


def cube_hemmed():
    """A cube (rows 105.6-134.4) with a wide (45 px) taller stack 5 px beyond its +y side."""
    h = one_block(CUBE, 0.0, 143.5, 120.0)
    draw_block(h, 143.5, 134.4 + 5.0 + 22.5, (50.0, 45.0), 0.0, 2 * TOP)
    return h


def overflow_squares():
    """20 separated squares, some of equal size, for 16 slots."""
    sides = [3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 4, 6, 8, 10, 12, 14, 16, 18, 20, 9]
    spots = [(30 + 55 * (k % 5), 30 + 60 * (k // 5)) for k in range(20)]
    h = np.zeros((RES, RES))
    for s, (x, y) in zip(sides, spots, strict=True):
        h[y : y + s, x : x + s] = TOP
    return h, [(s * s, y * RES + x) for s, (x, y) in zip(sides, spots, strict=True)]


def disc(radius):
    yy, xx = np.mgrid[0:RES, 0:RES]
    return np.where((xx - 143.5) ** 2 + (yy - 143.5) ** 2 <= radius**2, TOP, 0.0)


def scalloped():
    """One region 288 rows tall whose left edge is a parabola in every 16-row block: each row is
    a vertex of its block's chain (288 block vertices), the hull itself has 10."""
    r = np.arange(RES)
    left = np.rint(10 + ((r % 16) - 7.5) ** 2 / 4).astype(int)
    cols = np.arange(RES)[None, :]
    return np.where((cols >= left[:, None]) & (cols <= 150), TOP, 0.0)


def hard_shapes():
    """Worst cases for label propagation: long 1-px paths, spirals, percolation noise."""
    rng = np.random.default_rng(7)
    return {
        "maze0": maze(rng),
        "maze1": maze(rng),
        "maze_rot": np.ascontiguousarray(np.rot90(maze(rng))),
        "spiral": spiral(1),
        "spiral2": spiral(2),
        "serpentine": serpentine(),
        "serpentine_T": np.ascontiguousarray(serpentine().T[:, ::-1]),
        "noise41": rng.random((RES, RES)) < 0.41,
        "noise60": rng.random((RES, RES)) < 0.6,
        "full": np.ones((RES, RES), bool),
        "antidiag": np.eye(RES, dtype=bool)[::-1].copy(),
    }


@pytest.fixture(scope="module")
def small_set(run):
    cases = {
        "empty": np.zeros((RES, RES)),
        "cube0": one_block(CUBE, 0.0),
        "cube30": one_block(CUBE, math.radians(30.0)),
        "cube45": one_block(CUBE, math.radians(45.0)),
        "long17": one_block(LONG, math.radians(17.0)),
        "long_0.5": one_block(LONG, 0.5),
        "side_by_side0": side_by_side(0.0),
        "side_by_side30": side_by_side(math.radians(30.0)),
        "hemmed_taller": hemmed(LONG, 2 * TOP),
        "hemmed_equal": hemmed(LONG, TOP),
        "overflow": overflow_squares()[0],
        "disc": disc(140.0),
        "scalloped": scalloped(),
        "small_cube_corner": one_block(CUBE, 0.2, 30.0, 30.0),
        "hemmed_wide": hemmed((50.0, 45.0), 2 * TOP),  # a 45 px-wide stack beside the low block
        "cube_hemmed": cube_hemmed(),
    }
    for name, m in hard_shapes().items():
        cases[name] = m * TOP
    out = run(list(cases.values()))
    return {name: jax.tree.map(lambda a, i=i: a[i], out) for i, name in enumerate(cases)}


def test_empty_table(small_set):
    g = small_set["empty"][0]
    assert not g.found and g.n_regions == 0 and not g.regions.present.any() and g.index == -1


@pytest.mark.parametrize("name,deg", [("cube0", 0.0), ("cube30", 30.0), ("cube45", 45.0)])
def test_isolated_cube(small_set, name, deg):
    g = small_set[name][0]
    assert g.found and g.n_regions == 1
    assert abs(g.width - 28.8) <= 1.0, g.width
    assert angle_err_deg(g.angle, math.radians(deg), 90.0) <= 2.0
    np.testing.assert_allclose(g.center, [143.5, 143.5], atol=1.0)


def test_isolated_long_block(small_set):
    g = small_set["long17"][0]
    assert g.found and abs(g.width - 28.8) <= 1.0
    # The fingers close across the block: 90 degrees from its long axis.
    assert angle_err_deg(g.angle, math.radians(17.0 + 90.0), 180.0) <= 2.0
    assert abs(g.regions.length[0] - 57.6) <= 1.0


@pytest.mark.parametrize("name", ["side_by_side0", "side_by_side30"])
def test_two_long_blocks_side_by_side_too_wide(small_set, cfg, name):
    g = small_set[name][0]
    assert g.n_regions == 1 and g.regions.width[0] > cfg.delta_px and not g.found


def test_hemmed_by_taller_block_is_invalid(small_set):
    g = small_set["hemmed_taller"][0]
    r = g.regions
    assert g.n_regions == 2
    low = int(np.argmin(np.abs(r.center[:2, 1] - 120.0)))
    # The low block's +y finger lands on the taller one; the taller one's -y finger lands on the
    # low block, 4 cm lower, which is allowed: it is the grasp.
    assert not r.valid[low] and r.valid[1 - low]
    assert g.found and g.index == 1 - low and abs(g.center[1] - 153.8) <= 1.0
    # A neighbour of equal height blocks both.
    g = small_set["hemmed_equal"][0]
    assert g.n_regions == 2 and not g.regions.valid.any() and not g.found


def test_hemmed_cube_is_grasped_across_its_free_sides(small_set, cfg):
    g = small_set["cube_hemmed"][0]
    assert g.n_regions == 2 and g.found
    # Closing along x (the free direction), whichever side the rectangle called short.
    assert angle_err_deg(g.angle, 0.0, 180.0) <= 2.0 and abs(g.width - 28.8) <= 1.0
    np.testing.assert_allclose(g.center, [143.5, 120.0], atol=1.0)


def test_finger_points_and_heights(small_set, cfg):
    g, _, _, extra = small_set["cube0"]
    d = np.linalg.norm(extra["fingers"] - g.center, axis=-1)
    np.testing.assert_allclose(d, g.width / 2 + cfg.finger_clearance_px + 3.6, atol=1e-4)
    np.testing.assert_allclose(extra["finger_h"], 0.0)
    fh = small_set["hemmed_taller"][3]["finger_h"]
    assert sorted(fh.tolist()) == pytest.approx([0.0, TOP])


def test_overflow_keeps_largest(small_set, cfg):
    """20 regions, 16 slots: the 16 largest are kept, ties to the earlier raster index."""
    g = small_set["overflow"][0]
    r = g.regions
    assert g.n_regions == 20 and r.present.all()
    expect = sorted(overflow_squares()[1], key=lambda t: (-t[0], t[1]))[: cfg.max_regions]
    assert [(int(a), int(b)) for a, b in zip(r.size, r.root, strict=True)] == expect


def test_hull_overflow_is_not_a_candidate(small_set, cfg):
    """A disc of radius 140 px has about 80 hull vertices, more than max_hull_vertices (64)."""
    g = small_set["disc"][0]
    assert g.regions.n_hull[0] > cfg.max_hull_vertices and not g.regions.hull_ok[0]
    assert not g.regions.candidate[0] and not g.found
    g = small_set["small_cube_corner"][0]
    assert g.regions.hull_ok[0] and g.found


def test_hull_candidate_overflow(small_set, cfg):
    """A chain with more block vertices than max_hull_candidates is not trusted; with room for
    them all the same region's rectangle is OpenCV's."""
    g = small_set["scalloped"][0]
    assert not g.regions.hull_ok[0] and g.regions.n_hull[0] > cfg.max_hull_vertices
    assert not g.found
    wide = dataclasses.replace(cfg, max_hull_candidates=RES)
    h = scalloped().astype(np.float32)
    g = jax.tree.map(np.asarray, jax.jit(lambda m: detect(m, wide))(jnp.asarray(h)))
    mask = h > cfg.height_threshold
    ys, xs = np.nonzero(mask)
    n_cv = len(cv2.convexHull(np.stack([xs, ys], 1).astype(np.int32)))
    assert g.regions.hull_ok[0] and g.regions.n_hull[0] == n_cv
    cen, short, long_, _ = cv_rect(mask)
    assert np.linalg.norm(cen - g.regions.center[0]) <= 1.0
    assert abs(short - (g.regions.width[0] - 1.0)) <= 1.0
    assert abs(long_ - (g.regions.length[0] - 1.0)) <= 1.0


# --------------------------------------------------------------------------------------------
# Labelling: exact on hard shapes, rounds, behaviour at the cap, 4-connectivity.


def _same_partition(binary, lab, connectivity):
    n, cvlab = cv2.connectedComponents(binary.astype(np.uint8), connectivity=connectivity)
    pairs = set(zip(cvlab[binary].tolist(), lab[binary].tolist(), strict=True))
    return len(pairs) == n - 1 and len({p[1] for p in pairs}) == n - 1


def test_labelling_hard_shapes(small_set):
    rounds = {}
    for name, m in hard_shapes().items():
        g, lab, n_rounds, _ = small_set[name]
        assert _same_partition(m, lab, 8) and g.converged, name
        rounds[name] = int(n_rounds)
    print("\nlabelling rounds (8-conn):", rounds)
    assert max(rounds.values()) <= 12


def test_labelling_4_connectivity_and_cap():
    shapes = hard_shapes()
    ms = jnp.asarray(np.stack(list(shapes.values())))
    f4 = jax.jit(jax.vmap(lambda b: label_components(b, 4, 32)))
    lab, rounds, conv = jax.tree.map(np.asarray, f4(ms))
    for i, (name, m) in enumerate(shapes.items()):
        assert conv[i] and _same_partition(m, lab[i], 4), name
    print("\nlabelling rounds (4-conn):", dict(zip(shapes, rounds.tolist(), strict=True)))
    # At a cap of 2 rounds the mazes are unfinished: flagged, and labels only split regions.
    f2 = jax.jit(jax.vmap(lambda b: label_components(b, 8, 2)))
    lab, rounds, conv = jax.tree.map(np.asarray, f2(ms))
    assert not conv[0] and rounds[0] == 2
    for i, m in enumerate(shapes.values()):
        _, cvlab = cv2.connectedComponents(m.astype(np.uint8), connectivity=8)
        pairs = set(zip(cvlab[m].tolist(), lab[i][m].tolist(), strict=True))
        assert len({p[1] for p in pairs}) == len(pairs)  # each of our labels in one region


def test_unconverged_image_gives_no_grasp(small_set, cfg):
    g = small_set["cube0"][0]
    again = jax.jit(lambda g: choose(g.regions, g.n_regions, g.converged, cfg))(g)
    assert bool(again.found) and int(again.index) == int(g.index)
    g = jax.jit(lambda g: choose(g.regions, g.n_regions, jnp.asarray(False), cfg))(g)
    assert not bool(g.found) and int(g.index) == -1


def test_original_mode(small_set, cfg):
    orig = dataclasses.replace(cfg, mode="original")
    pick = jax.jit(lambda g: choose(g.regions, g.n_regions, g.converged, orig))
    # No delta: the 57.6 px-wide pair is a grasp.
    g = pick(small_set["side_by_side0"][0])
    assert bool(g.found) and float(g.width) > cfg.delta_px
    # No validity: the hemmed low block (invalid) is chosen, being narrower than its neighbour;
    # the optimized mode finds nothing there (the neighbour is wider than delta).
    g0 = small_set["hemmed_wide"][0]
    assert not g0.found and g0.n_regions == 2
    g = pick(g0)
    assert bool(g.found) and abs(float(g.center[1]) - 120.0) <= 1.0
    assert not g0.regions.valid[int(g.index)]


def test_grasp_to_table_and_corners(small_set, cfg):
    g, _, _, extra = small_set["long_0.5"]
    xy, yaw, wm = extra["table"]
    np.testing.assert_allclose(xy, [0.0, 0.0], atol=0.4 / RES)
    # Closing across the block; pixel y points along table -y, so the yaw flips sign.
    assert angle_err_deg(float(yaw), -(0.5 + math.pi / 2), 180.0) <= 2.0
    assert abs(float(wm) - 0.04) <= 0.4 / RES
    np.testing.assert_allclose(extra["corners"].mean(axis=1), extra["fingers"], atol=1e-4)
    side = np.linalg.norm(extra["corners"][:, 1] - extra["corners"][:, 0], axis=-1)
    np.testing.assert_allclose(side, cfg.finger_width_px, atol=1e-4)


def test_pairwise_hull_finds_the_same_grasps(parity_set, cfg):
    """GraspConfig.hull: "auto" is "blocks" on the CPU, and "pairwise" (the GPU's; every row
    against every other) finds the same regions, rectangles and grasps on the 200 random
    scenes. Its hull may keep an extra collinear vertex, so vertex counts are not compared."""
    from mjx_clutter.grasp import hull_method

    assert hull_method(cfg) == "blocks" and cfg.hull == "auto"
    assert hull_method(dataclasses.replace(cfg, hull="pairwise")) == "pairwise"
    with pytest.raises(ValueError, match="hull"):
        GraspConfig(hull="convex")
    pw = jax.jit(jax.vmap(lambda h: detect(h, dataclasses.replace(cfg, hull="pairwise"))))
    maps, (want, *_) = parity_set
    stack = np.stack(maps, 0).astype(np.float32)
    got = [jax.tree.map(np.asarray, pw(jnp.asarray(stack[i : i + BATCH])))
           for i in range(0, len(maps), BATCH)]  # fmt: skip
    got = jax.tree.map(lambda *a: np.concatenate(a), *got)
    np.testing.assert_array_equal(got.found, want.found)
    for name in ("hull_ok", "valid", "candidate"):
        np.testing.assert_array_equal(getattr(got.regions, name), getattr(want.regions, name))
    for name in ("center", "width", "length"):
        np.testing.assert_allclose(
            getattr(got.regions, name), getattr(want.regions, name), atol=1e-3
        )
    f = want.found
    for name in ("center", "angle", "width"):
        np.testing.assert_allclose(getattr(got, name)[f], getattr(want, name)[f], atol=1e-3)


def test_one_trace_for_any_content(parity_set, small_set):
    """Every batch above (random scenes, empty, mazes, ...) went through one trace."""
    assert TRACES["n"] == 1
