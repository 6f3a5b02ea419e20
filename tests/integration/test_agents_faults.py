"""Faults across real processes: kill -9 the leader, kill and restart a follower, e-stop/resume.

Every timing is measured from the simulator's truth stream (what the wheels really did), received
by a watcher session in the test process, on the robots' own clock: from the step under way when
the test acted (the last truth the simulator stamped before it), and every "nothing moved" is
judged over a stretch of robot time, so a loaded machine and an idle one judge the same motion.
"""

from __future__ import annotations

import math
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from agent_helpers import (
    NS,
    Procs,
    Watcher,
    all_tracking,
    describe,
    latched,
    resume_all,
    start_convoy,
)
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.config import ZenohConfig
from convoy.protocol.messages import EStop, Resume
from convoy.protocol.zenoh_bus import open_bus

pytestmark = pytest.mark.integration


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Procs, Watcher]]:
    fleet = "t" + request.node.name.replace("_", "")[-12:]
    procs = Procs(tmp_path)
    watcher = Watcher(fleet)
    try:
        yield procs, watcher
    finally:
        procs.close()
        watcher.close()


def _running(procs: Procs, watcher: Watcher, ids: list[str], timeout: float = 30.0) -> None:
    def ok() -> bool:
        procs.check_running()
        return all_tracking(watcher, ids) and all(
            watcher.moving(r, time.time_ns() - NS // 2) for r in ids
        )

    try:
        watcher.wait(ok, timeout, f"{ids} tracking and moving")
    except AssertionError as exc:
        raise AssertionError(f"{exc}: {describe(watcher, ids)}") from None


@pytest.mark.slow
def test_kill9_leader_stops_every_follower_within_half_a_second(
    rig: tuple[Procs, Watcher],
) -> None:
    procs, w = rig
    start_convoy(procs, w, 2)
    ids = ["L", "F1", "F2"]
    _running(procs, w, ids)
    kill_ns = procs.kill9("L")
    w.wait(lambda: "L" not in w.alive_ids(), 5.0, "the leader's token to vanish")
    for rid in ("F1", "F2"):
        win = w.robot_window(rid, kill_ns, 1.5, 20.0, f"1.5 s of {rid}'s robot time after the kill")
        stop = win.still_from()
        assert stop is not None, f"{rid} never stopped: {describe(w, ids)}"
        took = stop.robot_time - win.t0
        assert took < 0.5, f"{rid} stopped {took:.3f} s of robot time after"
        # and its position stops changing
        assert win.travel(since=0.5) < 0.002
    # The leader's direct follower holds (token gone); the one behind it stands behind a stopped
    # predecessor.
    assert w.state("F1") == "holding", [(r.message.state, r.message.detail) for r in w.status["F1"]]


@pytest.mark.slow
def test_follower_killed_then_restarted_rejoins_only_on_fresh_data(
    rig: tuple[Procs, Watcher],
) -> None:
    procs, w = rig
    start_convoy(procs, w, 2, ground=True)  # the station serves F1's last pose to its restart
    ids = ["L", "F1", "F2"]
    _running(procs, w, ids)
    f1_args = [str(a) for a in procs.procs["F1"].args][3:]  # type: ignore[union-attr]
    kill_ns = procs.kill9("F1")
    w.wait(lambda: "F1" not in w.alive_ids(), 5.0, "F1's token to vanish")
    w.wait(lambda: w.state("F2") == "holding", 2.0, "F2 to hold")
    win = w.robot_window("F2", kill_ns, 1.0, 20.0, "1 s of F2's robot time after the kill")
    stop = win.still_from()
    assert stop is not None and stop.robot_time - win.t0 < 0.5, describe(w, ids)
    ahead = w.robot_window("L", kill_ns, 1.0, 20.0, "1 s of L's robot time after the kill")
    assert ahead.moved(since=0.5), "the leader ahead of the failure keeps going"

    # Freeze the leader (token stays, no poses), then restart F1: with no fresh predecessor
    # data it must hold; it tracks only once the leader publishes again.
    procs.signal("L", signal.SIGSTOP)
    try:
        freeze_ns = time.time_ns()
        w.wait(lambda: time.time_ns() > freeze_ns + NS // 5, 2.0, "the leader's last pose to age")
        # F2's outage runs from the kill to the restarted F1's first pose: keep F1 down past
        # --rearm-after (2 s) with a margin, or a quick start-up makes it too short to latch.
        respawn_ns = kill_ns + 3 * NS
        w.wait(lambda: time.time_ns() > respawn_ns, 4.0, "F1 down for 3 s")
        n_before = len(w.status["F1"])
        procs.spawn("F1", *f1_args)
        w.wait(lambda: "F1" in w.alive_ids(), 30.0, "F1 restarted")
        w.wait(
            lambda: any(r.message.state == "holding" for r in w.status["F1"][n_before:]),
            10.0,
            "the restarted F1 to hold",
        )
        held_ns = time.time_ns()
        # Frozen past --rearm-after (2 s) on the agents' clock: a quick restart of F1 must not
        # make the outages below too short to latch (1.9 s once F1 started in under a second).
        hold_until = freeze_ns + 3 * NS
        w.wait(lambda: time.time_ns() > hold_until, 4.0, "the leader frozen for 3 s")
        # and at least 1 s of F1's own robot time while it holds
        w.robot_window("F1", held_ns, 1.0, 20.0, "1 s of F1's robot time in its hold")
        after = [r.message.state for r in w.status["F1"][n_before:]]
        assert "tracking" not in after, f"F1 tracked without fresh predecessor data: {after}"
        frozen = w.truth_since("F1", freeze_ns + NS // 2)
        assert frozen and not any(p.v > 0.02 for p in frozen), [p.v for p in frozen][:5]
    finally:
        procs.signal("L", signal.SIGCONT)
    cont_ns = time.time_ns()
    # The leader's loop missed its feedback for seconds and F2 its predecessor: both outages are
    # longer than --rearm-after, so they hold until an operator resumes.
    try:
        w.wait(lambda: bool(latched(w, "L")) and bool(latched(w, "F2")), 10.0, "L and F2 to latch")
    except AssertionError as exc:
        last = {r: (w.status[r][-1].message.detail, latched(w, r)) for r in ids if w.status[r]}
        raise AssertionError(f"{exc}: {last}") from None
    assert w.state("L") == "holding" and "waiting for resume" in w.status["L"][-1].message.detail
    # A command computed before the freeze may still go out as the loop thaws: at most one ttl
    # (0.3 s) of the robot's time after the latch; nothing in the rest of the window.
    quiet = w.robot_window("L", time.time_ns(), 0.5, 20.0, "0.5 s of L's robot time latched")
    assert not quiet.moved(since=0.3), [p.v for p in quiet.after(0.3)][:5]
    assert w.state("L") == "holding"
    resume_all(w, ids)
    _running(procs, w, ids)
    assert all(w.moving(r, cont_ns) for r in ("F1", "F2"))
    states = [r.message.state for r in w.status["F1"][n_before:]]
    assert states.index("holding") < states.index("tracking"), states


def _estop_stops_within_100ms(procs: Procs, w: Watcher, ids: list[str], estop_id: int) -> None:
    stop_ns = time.time_ns()
    w.bus.publish(keys.estop_key(w.fleet), EStop(reason="test", estop_id=estop_id), QoS.COMMAND)
    for rid in ids:
        win = w.robot_window(rid, stop_ns, 1.5, 20.0, f"1.5 s of {rid}'s robot time after it")
        first = win.still_from(eps=1e-6)
        assert first is not None, f"{rid} did not stop: {describe(w, ids)}"
        took = first.robot_time - win.t0
        assert took < 0.1, f"{rid}: {took:.3f} s of robot time"
        print(f"{rid}: wheels at zero {took * 1e3:.0f} ms of robot time after the e-stop")
        still = [p for p in win.poses if p.robot_time >= first.robot_time]
        moved = math.hypot(still[-1].x - still[0].x, still[-1].y - still[0].y)
        assert moved < 1e-4, f"{rid} moved while e-stopped"

    def reported() -> bool:
        last = {r: w.status[r][-1].message for r in ids if w.status[r]}
        return all(r in last and last[r].state == "stopped" for r in ids) and all(
            estop_id in last[r].latches for r in ids
        )

    w.wait(reported, 5.0, f"{ids} to report stopped with latch {estop_id}")


@pytest.mark.slow
def test_estop_stops_every_wheel_within_100ms_until_resume(rig: tuple[Procs, Watcher]) -> None:
    procs, w = rig
    start_convoy(procs, w, 2)
    ids = ["L", "F1", "F2"]
    _running(procs, w, ids)
    _estop_stops_within_100ms(procs, w, ids, estop_id=77)
    # Stays stopped: no automatic restart, even though commands keep being computed.
    resume_ns = time.time_ns()
    w.bus.publish(keys.estop_key(w.fleet), Resume(reason="test", clears=(77,)), QoS.COMMAND)
    _running(procs, w, ids)
    assert all(w.moving(r, resume_ns) for r in ids)


@pytest.mark.slow
def test_resume_from_a_clock_an_hour_ahead_clears_only_what_it_names(
    rig: tuple[Procs, Watcher],
) -> None:
    procs, w = rig
    start_convoy(procs, w, 1)
    ids = ["L", "F1"]
    _running(procs, w, ids)
    # Well-formed Resumes from a station whose clock is an hour fast: delivered (no receiver
    # compares its stamp with its own clock), and they clear exactly the latches they name.
    fast = open_bus(
        ZenohConfig(connect=(w.endpoint,), listen=("tcp/127.0.0.1:0",)),
        source="fastclock",
        clock=lambda: time.time_ns() + 3600 * NS,
    )
    try:
        for _ in range(3):  # one sent before the e-stop names nothing it will latch
            fast.publish(keys.estop_key(w.fleet), Resume(reason="skew", clears=(1,)), QoS.COMMAND)
        _estop_stops_within_100ms(procs, w, ids, estop_id=78)
        resume_ns = time.time_ns()
        fast.publish(keys.estop_key(w.fleet), Resume(reason="skew", clears=(78,)), QoS.COMMAND)
        _running(procs, w, ids)
        assert all(w.moving(r, resume_ns) for r in ids)
        assert all("future" not in dict(w.status[r][-1].message.rejected) for r in ids)
    finally:
        fast.close()
