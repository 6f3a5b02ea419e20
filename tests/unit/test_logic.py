"""agents/logic.py: the follower's hold goes through PathFollower.hold(), and its predecessor
extrapolation depends only on the poses and clocks it is given (so lockstep runs reproduce)."""

from __future__ import annotations

import math

import numpy as np
from convoy.agents.core.follower import FollowerCommand
from convoy.agents.core.logic import MAX_PRED_AGE, PRED_STALE, FollowerLogic, LeaderLogic
from convoy.protocol.messages import EncoderFeedback, Path, Pose
from convoy.protocol.robot import RobotSpec

SPEC = RobotSpec()


def _fb(step: int, ticks: int = 0, t: float | None = None) -> EncoderFeedback:
    return EncoderFeedback(
        left_ticks=ticks,
        right_ticks=ticks,
        ticks_per_rev=SPEC.ticks_per_rev,
        robot_time=0.02 * step if t is None else t,
        step=step,
        heading=math.pi / 2,
    )


def _pred(s: float, t: float, v: float = 0.2) -> Pose:
    return Pose(
        x=0.0, y=s, theta=math.pi / 2, v=v, w=0.0, quality=1.0, arc_length=s, robot_time=t, step=0
    )


def test_stale_predecessor_calls_hold_and_resets_the_inner_law() -> None:
    fl = FollowerLogic(SPEC, gap=0.3, start=(0.0, -0.3, math.pi / 2), controller="smc")
    calls: list[int] = []
    orig = fl.follower.hold

    def spy() -> FollowerCommand:
        calls.append(1)
        return orig()

    fl.follower.hold = spy  # type: ignore[method-assign]
    for k in range(5):
        d = fl.on_feedback(_fb(k), _pred(0.004 * k, 0.02 * k), True)
        assert d.state == "tracking" or k == 0
    d = fl.on_feedback(_fb(5), _pred(0.02, 0.1), False)
    assert calls == [1]
    assert (d.state, d.left, d.right, d.detail) == ("holding", 0.0, 0.0, PRED_STALE)
    assert fl.follower._holding  # the next fresh pose resets the SMC before it integrates
    d = fl.on_feedback(_fb(6), None, True)
    assert d.state == "holding" and calls == [1, 1]


def test_extrapolation_is_a_function_of_the_given_clocks() -> None:
    def run(ages: list[float]) -> list[float]:
        fl = FollowerLogic(SPEC, gap=0.3, start=(0.0, -0.3, math.pi / 2))
        out = []
        for k, age in enumerate(ages):
            t = 0.02 * k
            out.append(fl.on_feedback(_fb(k, t=t), _pred(0.2 * (t - age), t - age), True).left)
        return out

    a = run([0.02] * 20)
    assert a == run([0.02] * 20)  # the same inputs, the same commands, bit for bit
    # An unsynchronised clock (pose 5 s "old") extrapolates no more than MAX_PRED_AGE.
    far = FollowerLogic(SPEC, gap=0.3, start=(0.0, -0.3, math.pi / 2))
    near = FollowerLogic(SPEC, gap=0.3, start=(0.0, -0.3, math.pi / 2))
    for k in range(3):
        t = 0.02 * k
        df = far.on_feedback(_fb(k, t=t + 5.0), _pred(0.0, 0.0), True)
        dn = near.on_feedback(_fb(k, t=t + MAX_PRED_AGE), _pred(0.0, 0.0), True)
    assert df.gap_error == dn.gap_error


def test_a_path_may_ask_for_the_point_to_point_law_and_the_next_one_for_the_default() -> None:
    from convoy.agents.core.controllers import PointToPointController, SlidingModeController
    from convoy.agents.core.logic import LeaderLogic
    from convoy.agents.tools.track import RunSetup, run_track
    from convoy.protocol.messages import Path

    leader = LeaderLogic(SPEC, controller="smc")
    pts = ((0.0, 0.3), (0.3, 0.3))
    leader.set_path(
        Path(path_id=1, shape="waypoints", size=0.0, speed=0.2, points=pts, controller="goto")
    )
    assert isinstance(leader.controller, PointToPointController)
    d = leader.on_feedback(_fb(0))
    assert d.state == "tracking" and d.ref is not None and d.ref[:2] == (0.0, 0.3)
    leader.set_path(Path(path_id=2, shape="circle", size=0.5, speed=0.2))
    assert isinstance(leader.controller, SlidingModeController)

    # On the simulated robot the leader visits the points and ends idle, "path complete".
    res = run_track(
        RunSetup(
            shape="waypoints", points=pts, controller="goto", noise="ideal", followers=0, duration=8
        )
    )
    truth = res.recorder.series["L"].arrays("truth")
    assert math.hypot(truth[-1, 0] - 0.3, truth[-1, 1] - 0.3) < 0.06
    assert np.hypot(truth[:, 0] - 0.0, truth[:, 1] - 0.3).min() < 0.06


def test_leader_reference_starts_at_the_first_feedback_after_the_path() -> None:
    """A path adopted between two feedbacks 0.4 s apart (building a long one takes that long)
    starts its reference at the robot's next feedback, not 0.4 s into it."""
    lead = LeaderLogic(SPEC, start=(0.0, 0.0, math.pi / 2))
    for k in range(5):
        assert lead.on_feedback(_fb(k)).state == "idle"
    lead.set_path(Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=1))
    d = lead.on_feedback(_fb(5, t=0.08 + 0.4))
    assert d.ref is not None and math.hypot(d.ref[0], d.ref[1]) < 1e-9
    assert lead.t_ref == 0.0
    d = lead.on_feedback(_fb(6, t=0.08 + 0.42))
    assert lead.t_ref == 0.02 or math.isclose(lead.t_ref, 0.02)
    assert max(abs(d.left), abs(d.right)) < 0.2 * 7.07  # a gentle start, not a lunge


def test_a_restarted_predecessor_counting_its_arc_from_zero_is_followed_on() -> None:
    """A predecessor agent restarted (a new epoch) resumes from its last pose with its arc length
    at 0 again: the trail continues from where the last run left off, never 'reversing'."""
    from convoy.protocol.messages import Header

    def pose(y: float, s: float, t: float, epoch: int) -> Pose:
        p = _pred(y, t)
        return Pose(
            x=p.x, y=y, theta=p.theta, v=p.v, w=0.0, quality=1.0, arc_length=s, robot_time=t,
            step=0, header=Header(source="L", epoch=epoch, seq=1, stamp_ns=0),
        )  # fmt: skip

    fl = FollowerLogic(SPEC, gap=0.3, start=(0.0, -0.3, math.pi / 2), controller="smc")
    for k in range(50):
        d = fl.on_feedback(_fb(k), pose(0.004 * k, 0.004 * k, 0.02 * k, epoch=1), True)
    assert d.state == "tracking"
    y0 = 0.004 * 49
    for k in range(50, 100):
        moved = 0.004 * (k - 50)
        d = fl.on_feedback(_fb(k), pose(y0 + moved, moved, 0.02 * k, epoch=2), True)
        assert d.state == "tracking", (k, d.detail)
    # The gap is measured across the restart: this follower stood still while its predecessor
    # drove 0.196 m in each run, so its gap error is both runs' travel, not the second's alone.
    assert abs(d.gap_error - 2 * 0.196) < 0.01, d.gap_error
