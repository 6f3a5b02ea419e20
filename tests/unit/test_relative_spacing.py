"""A follower with a relative sensor keeps the spacing, not only the path: the rebuilt (revision
free) frames, the lateral integral and the braking lead, each shown by what breaks without it."""

from __future__ import annotations

import math

import numpy as np
import pytest
from convoy.agents.core import follower as follower_mod
from convoy.agents.core.follower import PathFollower
from convoy.agents.core.metrics import gap_errors
from convoy.agents.core.relative_fusion import DeadReckoning
from convoy.agents.tools.track import RunSetup, TrackResult, run_track
from convoy.protocol.robot import RobotSpec


def test_a_revised_estimate_does_not_move_the_rebuilt_pose() -> None:
    dr = DeadReckoning()
    assert dr.update(1.0, 2.0, 0.0, 5.0) == (1.0, 2.0, 0.0)  # starts where the estimate is
    x, y, th = dr.update(1.01, 2.0, 0.0, 5.01)  # 1 cm of travel straight ahead
    assert x == pytest.approx(1.01) and y == pytest.approx(2.0) and th == 0.0
    # A compass fix moves the estimate 2 cm sideways and 1 cm back with no travel: nothing moves.
    x2, y2, _ = dr.update(1.0, 2.02, 0.0, 5.01)
    assert x2 == pytest.approx(1.01) and y2 == pytest.approx(2.0)
    # A quarter turn over a quarter circle of 0.1 m radius ends near (r, r) from its start.
    dr = DeadReckoning()
    dr.update(0.0, 0.0, 0.0, 0.0)
    n = 200
    for k in range(1, n + 1):
        pose = dr.update(math.nan, math.nan, 0.5 * math.pi * k / n, 0.05 * math.pi * k / n)
    assert pose[0] == pytest.approx(0.1, abs=1e-5) and pose[1] == pytest.approx(0.1, abs=1e-5)


def test_the_measured_terms_are_off_until_switched_on() -> None:
    f = PathFollower(RobotSpec())
    assert (f.ki_lateral, f.lead_time) == (0.0, 0.0)
    f.measured(True)
    assert f.ki_lateral == follower_mod.MEASURED_KI_LATERAL > 0
    assert f.lead_time == follower_mod.MEASURED_LEAD > 0
    f.measured(False)
    assert (f.ki_lateral, f.lead_time) == (0.0, 0.0)


def test_the_lateral_integral_moves_the_reference_against_the_offset() -> None:
    f = PathFollower(RobotSpec())
    f.measured(True)
    # Heading +x, the follower 3 mm right of the trail (lateral < 0): the reference moves left.
    x, y = 0.0, 0.0
    for _ in range(50):
        x, y = f._shift(0.0, 0.0, 0.0, -0.003, 0.2, 0.02)
    assert x == pytest.approx(0.0) and y == pytest.approx(0.3 * 0.003 * 1.0)
    # Standing, it learns nothing; and it is bounded.
    assert f._shift(0.0, 0.0, 0.0, -0.003, 0.0, 0.02)[1] == pytest.approx(y)
    for _ in range(100_000):
        f._shift(0.0, 0.0, 0.0, -1.0, 0.2, 0.02)
    assert f._lat_i == pytest.approx(0.02)


def _camera() -> TrackResult:
    return run_track(RunSetup(shape="circle", seed=0, relative="camera"))


def _rest(result: TrackResult, rid: str) -> float:
    """The mean true gap error once everyone is at rest (the path ends near 32 s)."""
    t = np.asarray(result.recorder.series["L"].t)
    return float(gap_errors(result.recorder, rid)[t > 40.0].mean())


@pytest.fixture(scope="module")
def camera() -> TrackResult:
    return _camera()


def test_with_a_camera_the_spacing_error_is_millimetres(camera: TrackResult) -> None:
    robots = camera.report["robots"]
    for rid in ("F1", "F2"):
        assert robots[rid]["rms_gap_error_m"] < 0.005, rid
        assert robots[rid]["rms_lateral_m"] < 0.002, rid
        # It stops at the gap when its predecessor stops (it never backs up: a late brake is
        # a too-close follower for the rest of the run).
        assert abs(_rest(camera, rid)) < 0.005, rid


def test_without_the_braking_lead_a_follower_stops_too_close(
    camera: TrackResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(follower_mod, "MEASURED_LEAD", 0.0)
    late = _camera()
    assert _rest(late, "F1") < _rest(camera, "F1") - 0.003


def test_without_the_lateral_integral_the_followers_travel_more(
    camera: TrackResult, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(follower_mod, "MEASURED_KI_LATERAL", 0.0)
    plain = _camera()
    for rid in ("F1", "F2"):
        # Running outside the circle, each travels more than its predecessor: its arc-length
        # gap shrinks, at twice the error or more.
        got, base = plain.report["robots"][rid], camera.report["robots"][rid]
        assert got["rms_gap_error_m"] > 2.0 * base["rms_gap_error_m"], rid
        assert got["rms_lateral_m"] > base["rms_lateral_m"], rid
