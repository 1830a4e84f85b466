"""Faults of the package's edges: import noise, strict arrangement files, readable pictures,
and what the package's import pulls in."""

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from packaging.requirements import Requirement

import mjx_clutter
from mjx_clutter import failures, scene, viz
from mjx_clutter.config import EnvConfig, SceneConfig

ROOT = Path(__file__).resolve().parent.parent

# ---------------------------------------------------------------------------------------------
# 1. The "Failed to import warp" lines of mujoco.mjx.

IMPORT_CODE = """
import importlib, pkgutil, sys
import mjx_clutter
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"jax", "mujoco", "numpy", "cv2"})
print("HEAVY", heavy, file=sys.stderr)
import mujoco.mjx
for m in pkgutil.walk_packages(mjx_clutter.__path__, "mjx_clutter."):
    importlib.import_module(m.name)
print("MATPLOTLIB", "matplotlib" in sys.modules, file=sys.stderr)
print("DONE")
"""


@pytest.fixture(scope="module")
def imported():
    """stdout and stderr of a child process that imports mjx_clutter, then mujoco.mjx, then
    every module of the package."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    out = subprocess.run(
        [sys.executable, "-c", IMPORT_CODE], capture_output=True, text=True, cwd=ROOT, env=env
    )
    assert out.returncode == 0, out.stderr
    return out


def test_importing_mjx_prints_no_warp_lines(imported):
    """`import mjx_clutter` then `import mujoco.mjx`, warp-lang absent: neither stream holds a
    "Failed to import" line, and the package's import itself imports no jax, mujoco, numpy or
    OpenCV (the filter is pure Python)."""
    both = imported.stdout + imported.stderr
    assert "Failed to import" not in both, both
    assert imported.stdout.splitlines() == ["DONE"]
    assert "HEAVY []" in imported.stderr.splitlines()


def test_warp_filter_drops_only_the_warp_absent_lines(tmp_path, monkeypatch, capsys):
    """The hooked module's other output, and a warp that is there but fails otherwise, still
    print; only the two warp-absent lines are dropped."""
    (tmp_path / "fake_warp_mod.py").write_text(
        "print('before')\n"
        "print('Failed to import warp:', \"No module named 'warp'\")\n"
        "print('Failed to import mujoco_warp:', \"No module named 'warp'\")\n"
        "print('Failed to import warp: CUDA driver too old')\n"
        "print('after', end='')\n"
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setattr(mjx_clutter._QuietWarpFinder, "NAME", "fake_warp_mod")
    monkeypatch.delitem(sys.modules, "fake_warp_mod", raising=False)
    import fake_warp_mod  # noqa: F401

    assert capsys.readouterr().out == ("before\nFailed to import warp: CUDA driver too old\nafter")
    assert isinstance(sys.modules["fake_warp_mod"].__loader__, mjx_clutter._QuietWarpLoader)


# ---------------------------------------------------------------------------------------------
# 2. Strict arrangement files.

CUBE0 = {"size": "cube", "x": 0.0, "y": 0.0}


def _write(tmp_path, text: str) -> Path:
    p = tmp_path / "layout.json"
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    "second, key",
    [
        ('{"size": "cube", "x": true, "y": 0.1}', "x"),
        ('{"size": "cube", "x": false, "y": 0.1}', "x"),
        ('{"size": "cube", "x": 0.1, "y": "0.1"}', "y"),
        ('{"size": "cube", "x": 0.1, "y": 0.1, "yaw": "0.3"}', "yaw"),
        ('{"size": "cube", "x": 0.1, "y": 0.1, "yaw": true}', "yaw"),
        ('{"size": "cube", "x": null, "y": 0.1}', "x"),
        ('{"size": "cube", "x": [0.1], "y": 0.1}', "x"),
        ('{"size": "cube", "x": NaN, "y": 0.1}', "x"),
        ('{"size": "cube", "x": 0.1, "y": -Infinity}', "y"),
        ('{"size": "cube", "x": 0.1, "y": 1e999}', "y"),
        ('{"size": "cube", "x": 1' + "0" * 400 + ', "y": 0.1}', "x"),
        ('{"size": "cube", "x": 0.1}', "y"),
        ('{"size": "Cube", "x": 0.1, "y": 0.1}', "size"),
        ('{"size": ["cube"], "x": 0.1, "y": 0.1}', "size"),
        ('{"x": 0.1, "y": 0.1}', "size"),
    ],
    ids=[
        *("x-true x-false y-string yaw-string yaw-true x-null x-list x-nan y-minus-inf".split()),
        *("y-overflow x-huge-int y-missing size-case size-list size-missing".split()),
    ],
)
def test_arrangement_rejects_non_numbers(tmp_path, second, key):
    """x, y, yaw must be finite JSON numbers (not true/false, not "0.1"), size a kind's name:
    the message names the file, the object's index and the key."""
    p = _write(tmp_path, '{"objects": [' + json.dumps(CUBE0) + ", " + second + "]}")
    with pytest.raises(ValueError) as e:
        scene.load_arrangement(p, SceneConfig())
    msg = str(e.value)
    assert msg.startswith(f"arrangement {p}: objects[1].{key}: "), msg
    assert "\n" not in msg


def test_arrangement_still_takes_what_it_took(tmp_path):
    """Integers, a missing yaw (0) and extra keys are taken as before; numbers come back as
    Python floats."""
    p = _write(
        tmp_path,
        '{"objects": [{"size": "cube", "x": 0, "y": 0, "note": "centre"}, '
        '{"size": "long", "x": 0.1, "y": -0.1, "yaw": 1}], "name": "two"}',
    )
    objs = scene.load_arrangement(p, SceneConfig())
    assert objs == [
        {"size": "cube", "x": 0.0, "y": 0.0, "yaw": 0.0},
        {"size": "long", "x": 0.1, "y": -0.1, "yaw": 1.0},
    ]
    assert all(type(o[k]) is float for o in objs for k in ("x", "y", "yaw"))
    # The checks after the types' name the file too.
    off = _write(tmp_path, '{"objects": [{"size": "cube", "x": 0.5, "y": 0}]}')
    with pytest.raises(ValueError, match=re.escape(f"arrangement {off}: objects[0]: off the")):
        scene.load_arrangement(off, SceneConfig())


# ---------------------------------------------------------------------------------------------
# 3. Pictures readable without the code: titles, axes in cm, legends.

CFG = EnvConfig()
PAIR = [
    {"slot": 0, "size": "long", "x": 0.0, "y": -0.02, "yaw": 0.0},
    {"slot": 1, "size": "long", "x": 0.0, "y": 0.02, "yaw": 0.0},
]
LOST = {
    "episode": 3,
    "outcome": "lost",
    "start": PAIR,
    "lost": [
        {**PAIR[0], "x": 0.14, "by": "push", "push_start": [0.08, 0.0], "push_theta": 0.0}
        | {"push_stroke": 0.1, "side": "east (+x)"},
        {"slot": -1, "by": "grasp"},
    ],
    "left": [PAIR[1]],
    "left_beyond_zone": 0,
    "left_touching": 0,
    "push_sides": {"east (+x)": 1},
}
LIMIT = {**LOST, "episode": 4, "outcome": "push limit", "lost": [], "left": PAIR}
CLEARED = {**LOST, "episode": 5, "outcome": "cleared", "lost": [], "left": []}


def _has(img, colour, tol: int = 0) -> bool:
    """Some pixel of `img` has BGR `colour` (within `tol` a channel: anti-aliased lines)."""
    diff = np.abs(img.astype(int) - np.asarray(colour))
    return bool(np.any(np.all(diff <= tol, axis=-1)))


def _on_tiles(img) -> np.ndarray:
    """`img` with white where no legend tile (the table's colour) lies within 2 px."""
    import cv2

    tile = np.all(img == viz.TABLE_COLOUR, axis=-1).astype(np.uint8)
    near = cv2.dilate(tile, np.ones((5, 5), np.uint8)) > 0
    return np.where(near[..., None], img, 255).astype(np.uint8)


def _ink(img) -> int:
    """Pixels of dark text (or axis lines) on the white parts of a picture."""
    return int(np.sum(np.all(img < 90, axis=-1) & ~np.all(img == viz.TABLE_COLOUR, axis=-1)))


def _json_round_trip(tmp_path, fails):
    # eval.py writes failures.json with json.dumps and draws what it wrote.
    p = tmp_path / "failures.json"
    p.write_text(json.dumps(fails, indent=1))
    return json.loads(p.read_text())


@pytest.mark.parametrize("fails", [[], [CLEARED], [LOST], [LOST, LIMIT]], ids=[0, 1, "lost", 2])
def test_failures_picture_has_title_axes_and_legend(tmp_path, fails):
    """failures.png from a failures.json with no, one or two episodes: 360 px wide, a title,
    the table's square with cm ticks (every 5 cm, 0 at its centre) and axis labels, and under
    it a legend that shows each mark in its colour, with text, whatever was drawn above."""
    img = failures.picture(_json_round_trip(tmp_path, fails), CFG)
    view = viz.TableView(CFG, 360)
    top = 24  # the title bar
    table_end = top + view.img.shape[0]
    assert img.shape[1] == 360 and img.shape[0] > table_end + 5 * viz.SWATCH[1]
    assert _ink(img[:top]) > 100  # the title
    # The table's square, its cm ticks below it and beside it, their labels and axis names.
    left, tp, side = view.LEFT, view.TOP, view.side
    table = img[top + tp : top + tp + side, left : left + side]
    assert np.mean(np.all(table == viz.TABLE_COLOUR, -1)) > 0.8
    for cm in range(-20, 21, 5):
        col, row = view.to_px(cm / 100, cm / 100)
        assert np.all(img[top + tp + side + 2, col] == 0), cm  # x tick
        assert np.all(img[top + row, left - 3] == 0), cm  # y tick
    assert _ink(img[top + tp + side + 6 : table_end]) > 150  # x tick labels, "x (cm)"
    assert _ink(img[top:table_end, : left - 6]) > 150  # y tick labels, "y (cm)"
    # The legend: every mark in its colour, and its words.
    key = img[table_end:]
    on_tiles = _on_tiles(key)  # the marks' tiles: text's grey edges are no outline
    for colour in (failures.START_COLOUR, failures.LOST_COLOUR, failures.LEFT_COLOUR):
        assert _has(on_tiles, colour, tol=16), colour
    assert _ink(key) > 1000
    # The marks on the table only where there is something to mark.
    assert _has(table, failures.LOST_COLOUR) == (LOST in fails)
    assert _has(table, failures.LEFT_COLOUR) == (LIMIT in fails)
    assert _has(table, failures.START_COLOUR, tol=16) == bool(fails)


def _frames():
    h = np.zeros((288, 288), np.float32)
    h[130:160, 100:160] = 0.04
    base = {
        "is_push": False, "is_grasp": False, "grasp_success": False, "reward": 0.0,
        "push_start": np.array([-0.08, 0.0]), "push_theta": 0.0, "push_stroke": 0.1,
        "center": np.array([115.0, 145.0]), "angle": 0.0, "width": 30.0, "height": h,
    }  # fmt: skip
    return [
        {**base, "is_push": True, "reward": 0.5},
        {**base, "is_grasp": True, "grasp_success": True},
        {**base, "is_grasp": True},
    ]


def _viridis_ends():
    """BGR of the lowest and highest heights in `viz.colorize`'s colours."""
    import cv2

    ramp = np.array([[0, 255]], np.uint8)
    return [tuple(int(v) for v in c) for c in cv2.applyColorMap(ramp, cv2.COLORMAP_VIRIDIS)[0]]


def test_episode_strip_captions_decisions_and_has_a_legend():
    """Each panel is captioned with its decision and outcome; under the panels a legend shows
    the push arrow and grasp line in both colours, the height colours and a 10 cm bar."""
    frames = _frames()
    assert [viz.frame_label(k, f) for k, f in enumerate(frames)] == [
        "1: push, reward 0.50",
        "2: grasp, lifted a block",
        "3: grasp, failed",
    ]
    img = viz.episode_strip(frames, CFG, columns=3)
    grid_h = 2 + 22 + 288 + 2
    assert img.shape[1] == 3 * 292 and img.shape[0] > grid_h + viz.SWATCH[1]
    for k in range(3):
        assert _ink(img[2:24, 292 * k : 292 * (k + 1)]) > 100  # the caption
    key = img[grid_h:]
    assert _has(key, viz.PUSH_OK) and _has(key, viz.PUSH_ZERO) and _has(key, viz.WHITE)
    ramp = _viridis_ends()
    assert _has(key, ramp[0]) and _has(key, ramp[-1])  # the height colours, low to high
    assert _ink(key) > 2000
    # The scale bar is 10 cm of the 288 px map of the 40 cm table: 72 px of black.
    rows = [np.sum(np.all(r == 0, -1)) for r in key]
    assert max(rows) >= 72
    one = viz.episode_strip(frames[:1], CFG, columns=1)  # a narrow strip wraps its legend
    assert one.shape[1] == 292 and _has(one[grid_h:], viz.PUSH_ZERO)


def test_packs_picture_names_kinds_and_zone():
    """viz --packs: each panel captioned with its blocks by kind, and a legend of the kinds'
    colours and the push zone, in the spare panel (3 packs: the size stays 222 x 800) or in a
    row of its own (4 packs)."""
    three = viz.packs_picture(3, CFG)
    assert three.shape == (222, 800, 3)
    key = three[22:, 600:]
    assert _has(key, viz.CUBE_COLOUR) and _has(key, viz.LONG_COLOUR) and _ink(key) > 500
    four = viz.packs_picture(4, CFG)
    assert four.shape[1] == 800 and four.shape[0] > 222
    assert _has(four[222:], viz.CUBE_COLOUR) and _ink(four[222:]) > 500


# ---------------------------------------------------------------------------------------------
# 5. Dependencies: matplotlib only for bench/, pinned versions.

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
KEY_PACKAGES = (
    "jax jaxlib mujoco mujoco-mjx brax flax optax orbax-checkpoint numpy "
    "opencv-python-headless tensorboardX tqdm"
).split()


def _norm(name: str) -> str:
    return name.lower().replace("_", "-")


def _constraints() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, sep, version = line.partition("==")
            assert sep and version and " " not in line, f"not an exact pin: {line!r}"
            assert _norm(name) not in pins, f"pinned twice: {name}"
            pins[_norm(name)] = version
    return pins


def test_matplotlib_is_bench_only(imported):
    """matplotlib is no core dependency but the bench extra's (which the test extra takes, as
    the tests draw bench/'s plots), and importing every module of the package leaves it out."""
    core = {_norm(Requirement(r).name) for r in PYPROJECT["dependencies"]}
    assert "matplotlib" not in core
    extras = PYPROJECT["optional-dependencies"]
    assert [Requirement(r).name for r in extras["bench"]] == ["matplotlib"]
    assert "mjx_clutter[bench]" in extras["test"]
    assert {"tensorboardx", "tqdm", "brax", "opencv-python-headless"} <= core  # train.py, eval.py
    assert "MATPLOTLIB False" in imported.stderr.splitlines()


def test_versions_are_pinned():
    """mujoco and mujoco-mjx at 4.2.x, brax 0.14.x with jax 0.10.x; constraints.txt pins every
    key package exactly, at a version inside pyproject's range."""
    reqs = {_norm(Requirement(r).name): Requirement(r) for r in PYPROJECT["dependencies"]}
    for name in ("mujoco", "mujoco-mjx"):
        spec = reqs[name].specifier
        assert "4.2.0" in spec and "4.2.7" in spec and "4.3.0" not in spec and "3.3" not in spec
    assert "0.14.2" in reqs["brax"].specifier and "0.15.0" not in reqs["brax"].specifier
    assert "0.10.2" in reqs["jax"].specifier and "0.9.2" not in reqs["jax"].specifier
    pins = _constraints()
    assert {_norm(k) for k in KEY_PACKAGES} <= set(pins)
    for name, req in reqs.items():
        assert name in pins, f"{name} is not in constraints.txt"
        assert pins[name] in req.specifier, f"{name}=={pins[name]} outside {req.specifier}"
    for extra in PYPROJECT["optional-dependencies"].values():
        for r in map(Requirement, extra):
            if _norm(r.name) in pins:
                assert pins[_norm(r.name)] in r.specifier, r


def test_results_are_strict_json():
    """NaN and infinities are written as null (`allow_nan=False`): strict parsers read them."""
    import json
    import math

    from mjx_clutter import metrics

    text = metrics.dumps({"reward_per_step": math.nan, "rows": [{"x": math.inf}], "n": 1})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"constant {c}")) == {
        "reward_per_step": None,
        "rows": [{"x": None}],
        "n": 1,
    }
