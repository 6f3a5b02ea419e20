"""Failsafe rules on their own: stop latches by id (with skewed clocks both ways), the feedback
supervisor's state machine, and robot-restart detection."""

from __future__ import annotations

import time

import pytest
from convoy.agents.core.safety import (
    MAX_LATCHES,
    REPORTED_LATCHES,
    Latches,
    Watchdog,
    restart_reason,
)
from convoy.agents.runtime.session import AgentLatches
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.codec import decode, encode, with_header
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import EncoderFeedback, EStop, Header, Pose, Resume, Status

F = "unit"
HOUR_NS = 3600 * 1_000_000_000


def skewed(offset_ns: int) -> object:
    return lambda: time.time_ns() + offset_ns


def test_latches_by_id_idempotent_and_cleared_only_by_name() -> None:
    lat = Latches()
    assert lat.add(5, "button") and not lat.add(5, "button")  # a retransmission is one latch
    assert lat.add(9, "operator")
    assert lat.active and lat.reason == "operator" and lat.ids() == (5, 9)
    assert lat.clear([1, 2]) == []
    assert lat.clear([9, 9]) == [9] and lat.active and lat.reason == "button"
    assert lat.clear([5]) == [5] and not lat.active and lat.reason == ""


def test_latches_bounded_and_never_released_by_overflow() -> None:
    lat = Latches()
    for i in range(1, MAX_LATCHES + 10):
        lat.add(i, "flood")
    assert len(lat) == MAX_LATCHES and 1 in lat and MAX_LATCHES + 9 in lat
    assert len(lat.ids()) == REPORTED_LATCHES and lat.ids()[0] == 1


def test_ids_field_round_trips_and_is_validated() -> None:
    msg = Resume(reason="go", clears=(1, 2**63 - 1))
    assert decode(encode(msg), Resume).clears == (1, 2**63 - 1)
    st = Status(role="leader", state="stopped", follows=None, latches=(3,))
    assert decode(encode(st), Status).latches == (3,)
    with pytest.raises(ValueError):
        encode(Resume(clears=(-1,)))
    with pytest.raises(ValueError):
        encode(Status(role="leader", state="idle", follows=None, latches=tuple(range(65))))


@pytest.mark.parametrize("resume_skew", [HOUR_NS, -HOUR_NS, 0])
def test_estop_after_a_resume_from_a_skewed_clock_always_stops(resume_skew: int) -> None:
    net = MemoryNetwork()
    agent = net.bus("agent")
    latch = AgentLatches(agent, F)
    ground = net.bus("ground")
    skewed_station = net.bus("station", clock=skewed(resume_skew))  # type: ignore[arg-type]
    skewed_station.publish(keys.estop_key(F), Resume(reason="early", clears=(1,)), QoS.COMMAND)
    assert latch.poll() is None and not latch.stopped
    ground.publish(keys.estop_key(F), EStop(reason="stop", estop_id=11), QoS.COMMAND)
    assert latch.poll() == "estop" and latch.stopped and latch.ids() == (11,)
    # Only a Resume naming it clears it, whatever the clock of its sender (ahead or behind).
    skewed_station.publish(keys.estop_key(F), Resume(clears=(12,)), QoS.COMMAND)
    assert latch.poll() is None and latch.stopped
    skewed_station.publish(keys.estop_key(F), Resume(clears=(11,)), QoS.COMMAND)
    assert latch.poll() == "resume" and not latch.stopped
    assert agent.rejected() == {}


def test_estop_stamped_an_hour_ahead_or_behind_still_stops() -> None:
    net = MemoryNetwork()
    agent = net.bus("agent")
    latch = AgentLatches(agent, F)
    for i, skew in enumerate((HOUR_NS, -HOUR_NS), start=1):
        net.bus(f"b{i}", clock=skewed(skew)).publish(  # type: ignore[arg-type]
            keys.estop_key(F), EStop(reason="x", estop_id=i), QoS.COMMAND
        )
    assert latch.poll() == "estop" and latch.ids() == (1, 2)
    assert "future" not in agent.rejected()


def test_holds_are_cleared_by_the_same_resume_and_reported() -> None:
    net = MemoryNetwork()
    latch = AgentLatches(net.bus("agent"), F)
    hid = latch.hold("outage 5.0 s: waiting for resume")
    assert latch.ids() == (hid,) and not latch.stopped
    net.bus("g").publish(keys.estop_key(F), Resume(clears=(hid,)), QoS.COMMAND)
    assert latch.poll() is None and latch.released == [hid] and latch.ids() == ()


def test_stamps_an_hour_off_are_delivered_on_every_stream() -> None:
    # No receiver compares a sender's stamp with its own clock (docs/clocks.md).
    net = MemoryNetwork()
    rx = net.bus("rx")
    sub = rx.subscribe(keys.pose_key(F, "r"), Pose, mode="queue")
    for skew in (HOUR_NS, -HOUR_NS):
        tx = net.bus(f"tx{skew}", clock=skewed(skew))  # type: ignore[arg-type]
        tx.publish(keys.pose_key(F, "r"), Pose(x=0.0, y=0.0, theta=0.0))
        assert len(sub.drain()) == 1
        # Served replies too.
        tx.serve(keys.pose_key(F, f"s{skew}"), lambda: Pose(x=1.0, y=0.0, theta=0.0))
        assert len(rx.get(keys.pose_key(F, f"s{skew}"), Pose)) == 1
    assert rx.rejected() == {}


def test_supervisor_state_machine() -> None:
    sv = Watchdog(deadline=0.5, rearm_after=2.0)
    assert not sv.check(100.0)  # nothing is lost before the first input
    assert sv.accept(100.0) is None
    assert not sv.check(100.4)
    assert sv.check(100.6) and sv.lost
    assert not sv.check(101.0)  # reported once
    assert sv.age(101.0) == pytest.approx(1.0)
    out = sv.accept(101.2)
    assert out is not None and out.length == pytest.approx(1.2) and not out.long
    assert not sv.lost
    assert sv.check(101.3, reachable=False)  # an unreachable sender is lost at once
    out = sv.accept(106.3)
    assert out is not None and out.length == pytest.approx(5.1) and out.long
    with pytest.raises(ValueError):
        Watchdog(deadline=1.0, rearm_after=0.5)


def test_an_input_older_than_the_deadline_ends_an_outage_no_check_saw() -> None:
    """The timer's check may not run between two inputs (a process stopped and continued): the
    gap is an outage all the same."""
    sv = Watchdog(deadline=0.5, rearm_after=2.0)
    assert sv.accept(100.0) is None
    assert sv.accept(100.4) is None  # within the deadline
    out = sv.accept(103.4)
    assert out is not None and out.length == pytest.approx(3.0) and out.long


def _fb(epoch: int, step: int, t: float) -> EncoderFeedback:
    fb = EncoderFeedback(left_ticks=0, right_ticks=0, ticks_per_rev=360, robot_time=t, step=step)
    return with_header(fb, Header(source="sim", epoch=epoch, seq=step + 1))


def test_restart_reasons() -> None:
    prev = _fb(1, 10, 0.2)
    assert restart_reason(prev, _fb(1, 11, 0.22)) is None
    assert restart_reason(prev, _fb(1, 10, 0.2)) is None  # a duplicate is not a restart
    assert restart_reason(prev, _fb(2, 11, 0.22)) == "new encoder epoch"
    assert "step went backwards" in (restart_reason(prev, _fb(1, 0, 0.22)) or "")
    assert "robot_time went backwards" in (restart_reason(prev, _fb(1, 11, 0.0)) or "")


def test_status_table_ages_stale_and_lost_rows_and_the_stations_own_row() -> None:
    from convoy.agents.runtime.operator import Operator
    from convoy.agents.runtime.station import GroundStation

    net = MemoryNetwork()
    st = GroundStation(net.bus("cli"), F, serve=False, streams=("status",))
    leader, station, forger = net.bus("L"), net.bus("ground"), net.bus("F1")
    tok = leader.declare_token(keys.alive_key(F, "leader", "L"))
    station.declare_token(keys.alive_key(F, "ground", "ground"))
    forger.declare_token(keys.alive_key(F, "follower", "F1"))
    leader.publish(keys.status_key(F, "L"), Status(role="leader", state="tracking", follows=None))
    station.publish(keys.status_key(F, "ground"), Status(role="ground", state="idle", follows=None))
    forger.publish(keys.status_key(F, "F1"), Status(role="ground", state="tracking", follows=None))
    st.poll()
    now = time.time_ns()
    rows = {r["id"]: r for r in Operator.of(st).status_table(now)}
    assert rows["L"]["state"] == "tracking" and rows["L"]["age_s"] < 1.0
    assert rows["ground"]["state"] == "idle"  # the station's own row is real
    assert rows["F1"]["state"] == "-" and st.rejected["status_role"] == 1  # a forged claim
    rows = {r["id"]: r for r in Operator.of(st).status_table(now + 3 * 1_000_000_000)}
    assert rows["L"]["state"] == "stale" and rows["L"]["reported_state"] == "tracking"
    tok.close()
    assert {r["id"]: r for r in Operator.of(st).status_table(now)}["L"]["state"] == "lost"


def test_age_meter_a_fast_sender_clock_cannot_make_delayed_data_fresh() -> None:
    from convoy.agents.core.safety import AgeMeter

    ms = 1_000_000
    meter = AgeMeter()
    ahead = 3000 * ms  # the sender's clock runs 3 s fast

    def h(stamp: int, epoch: int = 1) -> Header:
        return Header(source="sim", epoch=epoch, seq=1, stamp_ns=stamp)

    # The promptest message (1 ms in transit) is the reference: age 0.
    assert meter.age_ns(h(1000 * ms + ahead), 1001 * ms) == 0
    # One delayed 800 ms in transit: raw recv - stamp is -2.2 s ("fresh"); the meter says 800 ms
    # (less the drift allowance for the 1.8 s since the reference).
    assert meter.age_ns(h(2000 * ms + ahead), 2801 * ms) == pytest.approx(800 * ms, abs=2 * ms)
    # A sender behind by 2 s is aged on its own stream's offset too; a new run starts afresh.
    assert meter.age_ns(h(5000 * ms, epoch=2), 7001 * ms) == 0
    assert meter.age_ns(h(6000 * ms, epoch=2), 8501 * ms) == pytest.approx(500 * ms, abs=2 * ms)
