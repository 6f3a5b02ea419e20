"""Issue 26's string-stability finding, pinned: in a 10-chain that sees its predecessors with a
camera (predecessor topology), a leader speed step grows down the chain under constant spacing (a
link's peak spacing-error ratio above 1, as Seiler, Pant & Hedrick 2004 prove it must with
predecessor-only feedback), and does not under a constant time headway of 0.6 s (every link's
ratio at most 1). The spacing error is taken against the policy's own desired spacing."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from convoy.agents.core.logic import FollowerLogic, LeaderLogic
from convoy.agents.core.metrics import MetricsRecorder, gap_errors, string_stability
from convoy.agents.tools.track import RunSetup, TrackResult, run_track

# The disturbance of tests/unit/test_relative_string.py: the leader's reference at half speed
# for 4 s on a straight line, then released.
STEP_AT, STEP_END, DT = 14.0, 18.0, 0.02
CHAIN = 10
HEADWAY = 0.6
GAP = 0.30


def _speed_step(k: int, logics: list[LeaderLogic | FollowerLogic]) -> None:
    leader = logics[0]
    assert isinstance(leader, LeaderLogic)
    if STEP_AT <= k * DT < STEP_END:
        leader.rate = 0.5


def _run(headway: float) -> TrackResult:
    run = RunSetup(
        shape="line", size=10.0, followers=CHAIN, duration=28.0, relative="camera", headway=headway
    )
    return run_track(run, before_step=_speed_step)


@pytest.fixture(scope="module")
def runs() -> dict[float, Any]:
    return {h: _run(h) for h in (0.0, HEADWAY)}


def test_constant_spacing_amplifies_somewhere_down_the_chain(runs: dict[float, Any]) -> None:
    links = string_stability(runs[0.0].recorder)["links"]
    assert max(v["peak_ratio"] for v in links.values()) > 1.2


def test_the_time_headway_attenuates_at_every_link(runs: dict[float, Any]) -> None:
    links = string_stability(runs[HEADWAY].recorder)["links"]
    assert len(links) == CHAIN - 1
    for link, v in links.items():
        assert v["peak_ratio"] <= 1.0, link


def test_the_error_is_taken_against_the_policy_spacing(runs: dict[float, Any]) -> None:
    rec = runs[HEADWAY].recorder
    f1 = rec.series["F1"]
    desired = f1.desired_gap(len(f1.t))
    cruise = slice(round((STEP_AT - 4.0) / DT), round(STEP_AT / DT))
    # Cruising at 0.2 m/s the policy asks for 0.30 + 0.6 * 0.2 m, and the follower keeps it: the
    # error against that is millimetres, where against the standstill 0.30 m it would be 12 cm.
    assert float(np.mean(desired[cruise])) == pytest.approx(GAP + HEADWAY * 0.2, abs=0.005)
    assert abs(float(np.mean(gap_errors(rec, "F1")[cruise]))) < 0.01


def test_without_a_headway_the_desired_spacing_is_the_gap() -> None:
    rec = MetricsRecorder()
    rec.robot("L", "leader", None)
    rec.robot("F1", "follower", "L", gap=GAP, start_gap=GAP)
    for k in range(5):
        pose = (0.0, 0.0, 0.0, 0.01 * k)
        rec.series["L"].add(k * DT, pose, pose)
        rec.series["F1"].add(k * DT, pose, pose)
    assert gap_errors(rec, "F1").tolist() == [0.0] * 5
    rec.series["F1"].desired[:] = [GAP + 0.1] * 5
    assert gap_errors(rec, "F1") == pytest.approx([-0.1] * 5)
