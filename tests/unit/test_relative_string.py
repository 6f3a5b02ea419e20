"""String stability, measured: a 10-chain on a straight line, the leader's speed stepped down to
half for 4 s and back, and how the spacing error that makes spreads along the chain, with and
without a relative sensor (agents/core/metrics.string_stability, convoy track's hook)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from convoy.agents.core.logic import FollowerLogic, LeaderLogic
from convoy.agents.core.metrics import gap_errors, string_stability
from convoy.agents.tools.track import RunSetup, TrackResult, run_track

STEP_AT, STEP_END, DT = 14.0, 18.0, 0.02
CHAIN = 10


def _speed_step(k: int, logics: list[LeaderLogic | FollowerLogic]) -> None:
    leader = logics[0]
    assert isinstance(leader, LeaderLogic)
    if STEP_AT <= k * DT < STEP_END:
        leader.rate = 0.5  # the reference runs at half speed; released, it ramps back


def _run(sensor: str) -> TrackResult:
    run = RunSetup(shape="line", size=10.0, followers=CHAIN, duration=28.0, relative=sensor)
    return run_track(run, before_step=_speed_step)


def _responses(result: TrackResult) -> list[float]:
    """Each follower's largest spacing-error excursion after the step, from its level before."""
    out = []
    for i in range(1, CHAIN + 1):
        e = gap_errors(result.recorder, f"F{i}")
        before = e[round((STEP_AT - 1.0) / DT) : round(STEP_AT / DT)].mean()
        out.append(float(np.abs(e[round(STEP_AT / DT) :] - before).max()))
    return out


@pytest.fixture(scope="module")
def runs() -> dict[str, Any]:
    return {s: _run(s) for s in ("none", "camera")}


def test_the_step_slows_the_leader(runs: dict[str, Any]) -> None:
    lead = runs["camera"].recorder.series["L"].arrays("truth")
    v = np.diff(lead[:, 3]) / DT
    during = v[round((STEP_AT + 1.5) / DT) : round(STEP_END / DT)]
    assert 0.09 < during.mean() < 0.13  # the leader's law settles onto the slower reference
    assert v[round((STEP_AT - 2.0) / DT) : round(STEP_AT / DT)].mean() == pytest.approx(
        0.2, abs=0.01
    )


def test_with_a_camera_the_step_does_not_grow_down_the_chain(runs: dict[str, Any]) -> None:
    seen, blind = _responses(runs["camera"]), _responses(runs["none"])
    # Every follower's response stays within a few millimetres, the tail's included; without the
    # sensor the errors of two drifting estimates are ten times that down the chain.
    assert max(seen) < 0.008
    assert seen[-1] < 3.0 * seen[0] + 0.002
    assert max(seen) < 0.5 * max(blind)


def test_every_link_is_measured(runs: dict[str, Any]) -> None:
    s = string_stability(runs["camera"].recorder)
    assert list(s["links"]) == [f"F{i}->F{i + 1}" for i in range(1, CHAIN)]
    for v in s["links"].values():
        assert all(math.isfinite(v[k]) and v[k] > 0 for k in ("peak_ratio", "rms_ratio", "hinf"))
    assert s["worst"]["peak_ratio"] == max(v["peak_ratio"] for v in s["links"].values())


def test_the_gain_estimate_of_a_known_filter() -> None:
    # y = 0.5 u delayed by one sample: ||Gamma||_inf is 0.5 at every frequency.
    from convoy.agents.core.metrics import MetricsRecorder

    rng = np.random.default_rng(0)
    u = rng.standard_normal(3000) * 0.01
    y = 0.5 * np.concatenate([[0.0], u[:-1]])
    rec = MetricsRecorder()
    for rid, follows in (("L", None), ("F1", "L"), ("F2", "F1")):
        rec.robot(rid, "leader" if follows is None else "follower", follows, gap=0.3, start_gap=0.3)
    s_l = np.arange(3000) * 0.004
    s_1 = s_l - u  # F1's gap error is u
    s_2 = s_1 - y  # F2's is y
    for k in range(3000):
        rec.series["L"].add(k * DT, (0.0, 0.0, 0.0, s_l[k]), (0.0, 0.0, 0.0, s_l[k]))
        rec.series["F1"].add(k * DT, (0.0, 0.0, 0.0, s_1[k]), (0.0, 0.0, 0.0, s_1[k]))
        rec.series["F2"].add(k * DT, (0.0, 0.0, 0.0, s_2[k]), (0.0, 0.0, 0.0, s_2[k]))
    link = string_stability(rec)["links"]["F1->F2"]
    assert link["hinf"] == pytest.approx(0.5, rel=0.05)
    assert link["rms_ratio"] == pytest.approx(0.5, rel=0.01)
