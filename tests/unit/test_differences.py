"""The paper's figures 4-6 have one definition (core.metrics): arrays and a live stream agree."""

from __future__ import annotations

import math

import numpy as np
from convoy.agents.core.metrics import StepDifferences, leader_minus_follower


def test_heading_difference_is_wrapped_and_positions_subtracted() -> None:
    lead = np.array([[1.0, 2.0, math.pi - 0.1]])
    follower = np.array([[0.5, 2.5, -math.pi + 0.1]])
    ((dx, dy, dth),) = leader_minus_follower(lead, follower)
    assert (dx, dy) == (0.5, -0.5)
    assert abs(dth + 0.2) < 1e-12  # 2 pi - 0.2, wrapped


def test_the_live_stream_equals_the_arrays_whatever_the_arrival_order() -> None:
    rng = np.random.default_rng(3)
    n = 50
    poses = {rid: rng.uniform(-4, 4, size=(n, 3)) for rid in ("L", "F1", "F2")}
    want = {f: leader_minus_follower(poses["L"], poses[f]) for f in ("F1", "F2")}
    arrivals = [(rid, k) for rid in poses for k in range(n)]
    rng.shuffle(arrivals)
    live = StepDifferences("L", ("F1", "F2"), window=n)
    got: dict[str, dict[int, tuple[float, float, float]]] = {"F1": {}, "F2": {}}
    for rid, k in arrivals:
        x, y, th = poses[rid][k]
        for fid, t, dx, dy, dth in live.add(rid, k, float(k), x, y, th):
            assert t == float(k)
            assert k not in got[fid], "a step's difference is given once"
            got[fid][k] = (dx, dy, dth)
    for fid in ("F1", "F2"):
        assert sorted(got[fid]) == list(range(n))
        np.testing.assert_allclose([got[fid][k] for k in range(n)], want[fid], atol=1e-12)


def test_the_live_stream_keeps_a_bounded_window_and_ignores_strangers() -> None:
    live = StepDifferences("L", ("F1",), window=8)
    for k in range(1000):
        assert live.add("F1", k, 0.0, 0.0, 0.0, 0.0) == []
        assert live.add("STRANGER", k, 0.0, 0.0, 0.0, 0.0) == []
    assert len(live._steps) <= 8
    # A leader pose of a step long gone completes nothing.
    assert live.add("L", 3, 0.0, 1.0, 1.0, 0.0) == []
    assert live.add("L", 999, 0.0, 1.0, 1.0, 0.0) == [("F1", 0.0, 1.0, 1.0, 0.0)]
