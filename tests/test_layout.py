"""The package's layers (mjx_clutter/__init__.py): every module's imports, read by `ast`.

Imports inside functions count as much as those at the top: a lazy import is still a
dependency, and a cycle of lazy imports is still a cycle.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "mjx_clutter"

LAYERS = (
    ("simulation", ("scene", "render", "warp_physics", "primitives", "env")),
    ("perception", ("grasp",)),
    (
        "learning",
        (
            "networks",
            "replay",
            "losses",
            "td3",
            "choosers",
            "symmetry",
            "sharding",
            "brax_wrappers",
        ),
    ),
    ("run-time", ("config", "cli", "checkpoint", "metrics")),
    ("analysis", ("evaluate", "failures", "viz")),
)
"""The layers in order: a module imports from its own layer or those before it."""

EVERYWHERE = ("config", "cli", "metrics")
"""Run-time modules that every layer may import; they import only each other."""

CROSSINGS = {("primitives", "grasp"), ("env", "grasp")}
"""The imports allowed against the order: the env detects grasps on the images it renders
(`grasp.detect`), and the push's edge guard labels the map's regions as the detector does
(`grasp.label_components`); the detector in turn reads render's pixel frame, so no order of
the two layers has every import point backwards."""

SCRIPTS = ("train", "eval", "bench")
"""Top-level scripts and the benchmark folder, which no package module imports."""


def _imports(path: pathlib.Path) -> set[str]:
    """Top-level names of everything `path` imports, package modules as "mjx_clutter.<name>"."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: from . import x, from .x import y
                base = "mjx_clutter" + (f".{node.module}" if node.module else "")
            else:
                base = node.module or ""
            if base == "mjx_clutter":
                out.update(f"mjx_clutter.{a.name}" for a in node.names)
            else:
                out.add(base)
    return out


def _graph() -> dict[str, set[str]]:
    """Package module -> the package modules it imports (the package itself left out)."""
    mods = {p.stem: p for p in PACKAGE.glob("*.py") if p.stem != "__init__"}
    graph = {}
    for name, path in mods.items():
        deps = {i.split(".")[1] for i in _imports(path) if i.startswith("mjx_clutter.")}
        graph[name] = deps & set(mods)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle of `graph` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}  # 1: on the path, 2: done
    path: list[str] = []

    def visit(m):
        state[m] = 1
        path.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                return path[path.index(d) :] + [d]
            if d not in state and (c := visit(d)):
                return c
        path.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (c := visit(m)):
            return c
    return None


def test_every_module_has_a_layer():
    placed = [m for _, mods in LAYERS for m in mods]
    assert len(placed) == len(set(placed))
    assert sorted(_graph()) == sorted(placed)


def test_no_import_cycle():
    assert _cycle(_graph()) is None


def test_no_module_imports_a_script_or_bench():
    for path in PACKAGE.glob("*.py"):
        bad = {i for i in _imports(path) if i.split(".")[0] in SCRIPTS}
        assert not bad, (path.name, bad)


def test_imports_follow_the_layers():
    rank = {m: k for k, (_, mods) in enumerate(LAYERS) for m in mods}
    bad = []
    used = set()
    for mod, deps in _graph().items():
        for d in deps:
            if mod in EVERYWHERE:
                ok = d in EVERYWHERE
            else:
                ok = d in EVERYWHERE or rank[d] <= rank[mod]
            if not ok and (mod, d) in CROSSINGS:
                used.add((mod, d))
                ok = True
            if not ok:
                bad.append(f"{mod} ({LAYERS[rank[mod]][0]}) imports {d} ({LAYERS[rank[d]][0]})")
    assert not bad, bad
    assert used == CROSSINGS  # an allowed crossing that is gone is struck off the list


@pytest.mark.parametrize(
    "graph, cycle",
    [
        ({"a": {"b"}, "b": {"c"}, "c": {"a"}}, ["a", "b", "c", "a"]),
        ({"a": {"b"}, "b": set(), "c": {"c"}}, ["c", "c"]),
        ({"a": {"b", "c"}, "b": {"c"}, "c": set()}, None),
    ],
)
def test_cycle_finder(graph, cycle):
    assert _cycle(graph) == cycle
