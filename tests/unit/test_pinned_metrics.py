"""Performance work must not change results: seeded ``convoy track`` runs give the same metrics as
before any optimisation, to 1e-9 relative (issue 12).

The figures in ``data/pinned_metrics.json`` were captured on the code before the optimisations.
Re-capture only for an intended change of behaviour, and say so in the commit:

    .venv/bin/python tests/unit/test_pinned_metrics.py --write
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
from convoy.agents.tools.track import RunSetup, run_track

DATA = Path(__file__).with_name("data") / "pinned_metrics.json"
REL = 1e-9
# Figures that are exactly zero stay zero; anything below this is float noise around zero.
ABS = 1e-15

#: Cases chosen to run every hot-path branch: each controller, both topologies, both follower
#: modes, each noise profile (fine and 2-pulse encoders, compass or not), a waypoint path.
CASES: dict[str, dict[str, Any]] = {
    "smc_circle_realistic": {"followers": 3, "duration": 12.0, "seed": 0},
    "kanayama_figure8_leader": {
        "controller": "kanayama", "shape": "figure8", "topology": "leader", "followers": 2,
        "duration": 10.0, "seed": 3,
    },
    "pursuit_square_ideal": {
        "controller": "pursuit", "shape": "square", "noise": "ideal", "followers": 2,
        "duration": 10.0, "seed": 1,
    },
    "smc_sine_paper": {"shape": "sine", "noise": "paper", "followers": 2, "duration": 10.0,
                       "seed": 7},
    "mimic_line": {"shape": "line", "follower_mode": "mimic", "followers": 2, "duration": 8.0,
                   "seed": 2},
    "waypoints_offset": {
        "shape": "waypoints", "points": [[0.0, 0.0], [0.0, 1.0], [1.0, 1.5], [2.0, 1.0]],
        "followers": 1, "duration": 10.0, "seed": 5, "robot_offset": [0.05, -0.03, 0.1],
    },
}  # fmt: skip


def _spec(kw: dict[str, Any]) -> RunSetup:
    kw = dict(kw)
    if "points" in kw:
        kw["points"] = tuple(tuple(p) for p in kw["points"])
    if "robot_offset" in kw:
        kw["robot_offset"] = tuple(kw["robot_offset"])
    return RunSetup(**kw)


def pinned_figures(report: dict[str, Any]) -> dict[str, Any]:
    """Every robot's metrics, and a digest of the plotted trails and reference (rounded to 0.01 mm
    in the report, so a digest is exact enough and keeps the file small)."""
    plotted = {k: v for k, v in report.items() if k != "robots"}
    digest = hashlib.sha256(json.dumps(plotted, sort_keys=True).encode()).hexdigest()
    return {"robots": report["robots"], "plotted_sha256": digest}


def run_case(name: str) -> dict[str, Any]:
    return pinned_figures(run_track(_spec(CASES[name])).report)


def assert_close(got: Any, want: Any, where: str = "") -> None:
    """Equal structure; numbers within REL relative (ABS near zero); everything else equal."""
    if isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), f"{where}: keys {got} vs {want}"
        for k in want:
            assert_close(got[k], want[k], f"{where}.{k}")
    elif isinstance(want, list):
        assert isinstance(got, list) and len(got) == len(want), f"{where}: {got} vs {want}"
        for i, (g, w) in enumerate(zip(got, want, strict=True)):
            assert_close(g, w, f"{where}[{i}]")
    elif isinstance(want, float) and not isinstance(want, bool):
        assert isinstance(got, (int, float)), f"{where}: {got!r} is not a number"
        if math.isnan(want):
            assert math.isnan(got), f"{where}: {got} vs nan"
        else:
            assert abs(got - want) <= max(ABS, REL * abs(want)), f"{where}: {got!r} vs {want!r}"
    else:
        assert got == want, f"{where}: {got!r} vs {want!r}"


@pytest.fixture(scope="module")
def pinned() -> dict[str, Any]:
    data: dict[str, Any] = json.loads(DATA.read_text())
    return data


def test_every_case_is_pinned(pinned: dict[str, Any]) -> None:
    assert set(pinned["track"]) == set(CASES)


@pytest.mark.parametrize("name", sorted(CASES))
def test_track_metrics_unchanged(name: str, pinned: dict[str, Any]) -> None:
    assert_close(run_case(name), pinned["track"][name], name)


def test_assert_close_catches_a_change() -> None:
    # The guard itself: a difference of 1e-8 relative in one figure must fail.
    want = {"robots": {"L": {"rms_position_m": 0.0123}}}
    got = {"robots": {"L": {"rms_position_m": 0.0123 * (1 + 1e-8)}}}
    with pytest.raises(AssertionError, match="rms_position_m"):
        assert_close(got, want)
    assert_close({"a": [1.0, 0.0]}, {"a": [1.0 * (1 + 1e-12), 0.0]})


if __name__ == "__main__" and "--write" in sys.argv:
    old: dict[str, Any] = json.loads(DATA.read_text()) if DATA.exists() else {}
    old["track"] = {name: run_case(name) for name in sorted(CASES)}
    DATA.write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    print(f"wrote {DATA}")
