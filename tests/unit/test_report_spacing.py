"""The report's spacing: each follower's true spacing from the trails, beside the desired one, in
``spacing`` and in metrics.md's last column; it agrees with the run's own gap error."""

from __future__ import annotations

import numpy as np
import pytest
from convoy.agents.core.metrics import gap_errors
from convoy.agents.tools.report import markdown_table, spacing
from convoy.agents.tools.track import RunSetup, TrackResult, run_track


@pytest.fixture(scope="module")
def run() -> TrackResult:
    return run_track(RunSetup(shape="circle", duration=12.0, seed=2, followers=2, speed=0.2))


def test_the_spacing_is_the_report_gap_plus_the_desired(run: TrackResult) -> None:
    got = spacing(run.report)
    assert set(got) == {"F1", "F2"}
    for rid in ("F1", "F2"):
        e = gap_errors(run.recorder, rid)
        sp = got[rid]
        assert sp["desired_m"] == pytest.approx(0.30, abs=1e-4)
        # The trails are thinned and rounded to 0.01 mm; the arc-length gap is the same one.
        assert sp["final_m"] == pytest.approx(0.30 + float(e[-1]), abs=3e-4)
        assert sp["mean_m"] == pytest.approx(0.30 + float(np.mean(e)), abs=3e-4)
        assert sp["min_m"] <= sp["mean_m"] <= sp["max_m"]


def test_the_table_shows_it_beside_the_desired(run: TrackResult) -> None:
    table = markdown_table(run.report)
    head, _, *rows = table.strip().splitlines()
    assert head.endswith("| spacing end / desired (mm) |")
    cells = {r.split("|")[1].strip(): r.split("|")[-2].strip() for r in rows}
    final = spacing(run.report)["F1"]["final_m"]
    assert cells["F1"] == f"{1000 * final:.1f} / 300"
    assert cells["L"] == "-"


def test_without_trails_there_is_no_spacing(run: TrackResult) -> None:
    bare = {"robots": run.report["robots"]}
    assert spacing(bare) == {}
    assert all(r.endswith("| - |") for r in markdown_table(bare).strip().splitlines()[2:])
