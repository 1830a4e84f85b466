"""Faults of the package's edges: import noise, strict arrangement files, readable pictures,
and what the package's import pulls in."""

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

import mjx_clutter
from mjx_clutter import scene
from mjx_clutter.config import SceneConfig

ROOT = Path(__file__).resolve().parent.parent

# ---------------------------------------------------------------------------------------------
# 1. The "Failed to import warp" lines of mujoco.mjx.

IMPORT_CODE = """
import sys
import mjx_clutter
heavy = sorted({m.split(".")[0] for m in sys.modules} & {"jax", "mujoco", "numpy", "cv2"})
print("HEAVY", heavy, file=sys.stderr)
import mujoco.mjx
print("DONE")
"""


def test_importing_mjx_prints_no_warp_lines():
    """`import mjx_clutter` then `import mujoco.mjx`, warp-lang absent: neither stream holds a
    "Failed to import" line, and the package's import itself imports no jax, mujoco, numpy or
    OpenCV (the filter is pure Python)."""
    env = {k: v for k, v in os.environ.items() if k != "PYTHONWARNINGS"}
    out = subprocess.run(
        [sys.executable, "-c", IMPORT_CODE], capture_output=True, text=True, cwd=ROOT, env=env
    )
    assert out.returncode == 0, out.stderr
    assert "Failed to import" not in out.stdout + out.stderr, out.stdout + out.stderr
    assert out.stdout.splitlines() == ["DONE"]
    assert "HEAVY []" in out.stderr.splitlines()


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
