"""bench/policy_probe.py: the push geometry it reports, against hand-computed values, and its
bad-input path (one line, exit 2, nothing written)."""

from __future__ import annotations

import math
import pathlib

import numpy as np
import pytest

from mjx_clutter.config import EnvConfig

ROOT = pathlib.Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def probe(bench_script):
    return bench_script("policy_probe")


def test_push_geometry_by_hand(probe):
    cfg = EnvConfig()
    half = cfg.push_zone * cfg.scene.table_size / 2  # a1 = a2 = 1 is the zone's +x, +y corner
    actions = np.array(
        [
            [0.0, 0.0, 0.5, 0.0],  # the table centre, pushing along +x
            [1.0, -0.5, -0.5, 0.5],  # (half, -half / 2), left side: 180 + 45 degrees
        ],
        np.float32,
    )
    blocks = [np.array([[0.03, 0.04], [-0.1, 0.0]]), np.array([[half, 0.0]])]
    g = probe.push_geometry(actions, blocks, cfg)
    np.testing.assert_allclose(g["start"], [[0.0, 0.0], [half, -half / 2]], atol=1e-7)
    np.testing.assert_allclose(g["theta"], [0.0, math.radians(225)], atol=1e-6)
    # Nearest block centre: 5 cm (3-4-5) in scene 0, half / 2 straight below in scene 1.
    np.testing.assert_allclose(g["nearest"], [0.05, half / 2], atol=1e-6)
    # Two starts: per-axis variances (half / 2)^2 and (half / 4)^2.
    assert g["spread"] == pytest.approx(math.hypot(half / 2, half / 4), rel=1e-5)


def test_outcome_shares_by_hand(probe):
    got = probe.outcome_shares(np.array([1.0, 0.5, 0.0, 0.0, 1.0], np.float32))
    assert got == pytest.approx(
        {"frees_a_grasp": 0.4, "only_moves_blocks": 0.2, "changes_nothing": 0.4}
    )


@pytest.mark.parametrize(
    "args,why",
    [
        (["--checkpoint", "no/such/dir"], "--checkpoint no/such/dir"),
        (
            ["--checkpoint", str(ROOT / "mjx_clutter" / "policies" / "depth"), "--scenes", "0"],
            "--scenes",
        ),
    ],
)
def test_bad_input_exits_2_and_writes_nothing(tmp_path, probe, capsys, args, why):
    out = tmp_path / "probe"
    assert probe.main([*args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and why in err[0] and not out.exists()
