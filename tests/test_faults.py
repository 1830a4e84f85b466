"""Faults of the package's edges: import noise, strict arrangement files, readable pictures,
and what the package's import pulls in."""

import json
import os
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement

import mjx_clutter
from mjx_clutter import scene
from mjx_clutter.config import SceneConfig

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
