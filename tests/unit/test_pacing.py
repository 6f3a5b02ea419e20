"""The two pacings of a robot agent, decision by decision: what real time refuses, skips, holds
and re-times, and what lockstep answers in step order instead."""

from __future__ import annotations

import time

import pytest
from convoy.agents.core.trajectories import build_cost
from convoy.agents.runtime.pacing import (
    MAX_CLOCK_RATE,
    SYNC_BUILD_SAMPLES,
    TIME_JUMP_SLACK,
    Lockstep,
    RealTime,
)
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Received
from convoy.protocol.messages import EncoderFeedback, Header, Path, Pose

NS = 1_000_000_000


def _fb(step: int, robot_time: float, recv_ns: int, epoch: int = 1) -> Received[EncoderFeedback]:
    msg = EncoderFeedback(
        left_ticks=0,
        right_ticks=0,
        ticks_per_rev=360,
        robot_time=robot_time,
        step=step,
        header=Header(source="L", epoch=epoch, seq=step + 1, stamp_ns=recv_ns),
    )
    return Received("k", msg, recv_ns)


def _pose(step: int, recv_ns: int) -> Received[Pose]:
    return Received("p", Pose(x=float(step), y=0.0, theta=0.0, robot_time=7.0, step=step), recv_ns)


def test_real_time_refuses_stale_feedback_and_lockstep_never() -> None:
    assert RealTime().too_old(NS // 2 + 1, NS // 2) and not RealTime().too_old(NS // 2, NS // 2)
    assert not Lockstep().too_old(100 * NS, NS // 2)


def test_real_time_refuses_a_robot_clock_running_ahead_of_the_receivers() -> None:
    rt, prev = RealTime(), _fb(1, 10.0, 5 * NS).message
    wall = 0.1
    allowed = MAX_CLOCK_RATE * wall + TIME_JUMP_SLACK
    at = 5 * NS + int(wall * NS)
    assert not rt.time_jumps(prev, 5 * NS, _fb(2, 10.0 + allowed - 1e-6, at))
    assert rt.time_jumps(prev, 5 * NS, _fb(2, 10.0 + allowed + 1e-3, at))
    # A new epoch is a restart, judged elsewhere; the first feedback has nothing to judge by.
    assert not rt.time_jumps(prev, 5 * NS, _fb(2, 1e6, at, epoch=2))
    assert not rt.time_jumps(None, 0, _fb(2, 1e6, at))
    assert not Lockstep().time_jumps(prev, 5 * NS, _fb(2, 1e6, at))


def test_real_time_answers_the_newest_feedback_and_counts_the_superseded() -> None:
    pending = [_fb(i, 0.02 * i, i * NS) for i in range(4)]
    assert RealTime().backlog(pending) == (pending[-1:], 3)
    assert RealTime().backlog(pending[:1]) == (pending[:1], 0)
    assert Lockstep().backlog(pending) == (pending, 0)


def test_silence_holds_in_real_time_only_and_lockstep_streams_are_reliable() -> None:
    assert RealTime().holds_on_silence and not Lockstep().holds_on_silence
    pose = keys.pose_key("f", "L")
    assert Lockstep().qos(pose) is QoS.LOCKSTEP
    assert RealTime().qos(pose) is keys.qos_of(pose)


def test_a_costly_path_is_built_aside_in_real_time_and_in_the_loop_in_lockstep() -> None:
    cheap = Path(path_id=1, shape="line", size=1.0, speed=0.2)
    costly = Path(path_id=2, shape="circle", size=1.0, speed=0.2, repetitions=1000)
    assert build_cost(cheap) <= SYNC_BUILD_SAMPLES < build_cost(costly)
    assert RealTime().builds_inline(cheap) and not RealTime().builds_inline(costly)
    assert Lockstep().builds_inline(costly)


def test_only_lockstep_waits_for_the_step_before() -> None:
    waits: list[tuple[int, float]] = []
    RealTime().await_step(5, lambda step, timeout: waits.append((step, timeout)))
    assert waits == []
    Lockstep(timeout=2.5).await_step(5, lambda step, timeout: waits.append((step, timeout)))
    assert waits == [(5, 2.5)]


def test_lockstep_uses_the_predecessors_pose_of_the_step_before() -> None:
    by_step = {k: _pose(k, k * NS) for k in range(3, 6)}
    latest = by_step[5]
    ls = Lockstep()
    pose, fresh = ls.predecessor(_fb(5, 1.0, 9 * NS), by_step, latest, NS, lambda: True, 9 * NS)
    assert pose is by_step[4].message and fresh
    assert ls.predecessor(_fb(5, 1.0, 0), by_step, latest, NS, lambda: False, 0)[1] is False
    assert ls.predecessor(_fb(3, 1.0, 0), by_step, latest, NS, lambda: True, 0) == (None, False)
    assert ls.predecessor(_fb(0, 1.0, 0), by_step, latest, NS, lambda: True, 0) == (None, False)


def test_real_time_uses_the_newest_pose_re_timed_on_the_followers_clock() -> None:
    latest = _pose(5, 10 * NS)
    rt = RealTime()
    fb = _fb(9, 3.0, 10 * NS + NS // 4)
    pose, fresh = rt.predecessor(fb, {}, latest, NS // 2, lambda: True, 10 * NS + NS // 4)
    assert pose is not None and fresh
    assert pose.robot_time == pytest.approx(2.75)  # our 3.0 s less its 0.25 s age
    assert (pose.x, pose.step) == (latest.message.x, 5)
    # Older than the deadline, or its sender gone: used, but not fresh.
    assert not rt.predecessor(fb, {}, latest, NS // 8, lambda: True, fb.recv_ns)[1]
    assert not rt.predecessor(fb, {}, latest, NS, lambda: False, fb.recv_ns)[1]
    assert rt.predecessor(fb, {}, None, NS, lambda: True, fb.recv_ns) == (None, False)


def test_mimic_replays_up_to_the_step_before_in_lockstep(monkeypatch: pytest.MonkeyPatch) -> None:
    assert Lockstep().leader_feed_limit(7) == 6 and RealTime().leader_feed_limit(7) is None
    assert Lockstep().leader_fresh(7, 6, 0, NS) and not Lockstep().leader_fresh(7, 5, 0, NS)
    assert not Lockstep().leader_fresh(0, 5, 0, NS)
    # In real time the leader's feedback is fresh by its age on the receiver's clock.
    monkeypatch.setattr(time, "time_ns", lambda: 10 * NS)
    assert RealTime().leader_fresh(7, 0, 10 * NS - NS // 2, NS // 2)
    assert not RealTime().leader_fresh(7, 7, 10 * NS - NS // 2 - 1, NS // 2)
