"""Ages on the receiver's clock, whatever the sender's says (docs/clocks.md): the AgeMeter's
measured offset (either sign, drift, steps, runs), the robot side's command ages, and the operator
client's answers from senders an hour and ten seconds off."""

from __future__ import annotations

import time

import pytest
from convoy.agents.core.safety import DRIFT_ALLOWANCE, MAX_RUNS, AgeMeter
from convoy.agents.runtime.command_gate import CommandGate
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Received
from convoy.protocol.codec import with_header
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import Header, Resume, Status, WheelCommand

NS = 1_000_000_000
MS = 1_000_000
HOUR = 3600 * NS
T0 = 1_800_000_000 * NS
F = "clk"
OFFSETS = [-HOUR, -10 * NS, 3 * NS, HOUR]


def _h(stamp: int, epoch: int = 1, source: str = "sim") -> Header:
    return Header(source=source, epoch=epoch, seq=1, stamp_ns=stamp)


@pytest.mark.parametrize("sender_ahead", OFFSETS)
def test_a_delay_is_seen_whatever_the_senders_offset(sender_ahead: int) -> None:
    meter = AgeMeter()
    transit = 1 * MS
    assert meter.age_ns(_h(T0 + sender_ahead), T0 + transit) == 0
    for k in range(1, 50):  # a steady 50 Hz stream: fresh
        t = T0 + k * 20 * MS
        assert meter.age_ns(_h(t + sender_ahead), t + transit) < MS
    t = T0 + NS
    # 600 ms late in transit (a reliable link catching up after loss): seen as 600 ms.
    assert meter.age_ns(_h(t + sender_ahead), t + transit + 600 * MS) == pytest.approx(
        600 * MS, abs=2 * MS
    )
    assert meter.offset_ns("sim", 1) == transit - sender_ahead


@pytest.mark.parametrize("ppm", [-200, 200])
def test_200_ppm_of_drift_for_two_hours_never_ages_a_prompt_stream(ppm: int) -> None:
    meter = AgeMeter()
    worst = 0
    for k in range(7200):  # one message a second for two hours of the receiver's clock
        recv = T0 + k * NS
        stamp = T0 + HOUR + k * NS + (k * NS * ppm) // 1_000_000
        worst = max(worst, meter.age_ns(_h(stamp), recv + MS))
    assert worst < MS
    # A real delay at the end of it is still seen.
    recv = T0 + 7200 * NS
    stamp = T0 + HOUR + 7200 * NS + (7200 * NS * ppm) // 1_000_000
    assert meter.age_ns(_h(stamp), recv + 700 * MS) > 650 * MS


def test_without_the_drift_allowance_a_slow_sender_would_look_stale() -> None:
    # Why the allowance exists: 200 ppm slow for an hour is 0.72 s, over a 0.5 s deadline.
    meter = AgeMeter(allowance=0.0)
    age = 0
    for k in range(3601):
        age = meter.age_ns(_h(T0 + k * NS - (k * NS * 200) // 1_000_000), T0 + k * NS)
    assert age > 500 * MS
    assert DRIFT_ALLOWANCE > 200e-6


def test_a_sender_clock_stepped_forward_is_fresh_and_stepped_back_is_stale() -> None:
    meter = AgeMeter()
    assert meter.age_ns(_h(T0), T0) == 0
    # NTP steps a robot that booted without a real-time clock an hour forward: fresh at once.
    assert meter.age_ns(_h(T0 + HOUR + NS), T0 + NS) == 0
    assert meter.age_ns(_h(T0 + HOUR + 2 * NS), T0 + 2 * NS) == 0
    # Stepped back by 2 s while running: its stream reads 2 s old (the safe side) ...
    assert meter.age_ns(_h(T0 + HOUR + NS), T0 + 3 * NS) >= 2 * NS - 10 * MS
    # ... until it restarts: a new run is measured afresh.
    assert meter.age_ns(_h(T0 + 4 * NS, epoch=2), T0 + 4 * NS) == 0


def test_runs_are_bounded() -> None:
    meter = AgeMeter()
    for e in range(3 * MAX_RUNS):
        meter.age_ns(_h(T0 + e, epoch=e), T0)
    assert len(meter._low) <= MAX_RUNS
    with pytest.raises(ValueError):
        AgeMeter(allowance=-1.0)


def _cmd(seq: int, stamp: int, recv: int, source: str = "L") -> Received[WheelCommand]:
    h = Header(source=source, epoch=7, seq=seq, stamp_ns=stamp)
    return Received("k", with_header(WheelCommand(left=0.1, right=0.1, ttl=0.3), h), recv)


@pytest.mark.parametrize("agent_ahead", OFFSETS)
def test_the_robot_obeys_an_agent_hours_off_and_drops_its_late_commands(agent_ahead: int) -> None:
    gate = CommandGate()
    for k in range(1, 20):
        t = T0 + k * 20 * MS
        assert gate.accept(_cmd(k, t + agent_ahead, t + MS), t + MS) is not None
    t = T0 + NS
    assert gate.accept(_cmd(50, t + agent_ahead, t + 400 * MS), t + 400 * MS) is None
    assert gate.counts == {"cmd_stale": 1}


def _fleet(agent_ahead: int) -> tuple[Operator, MemoryBus]:
    """An operator on this machine's clock and a leader ``agent_ahead`` of it (an operator 10 s
    behind its fleet is a fleet 10 s ahead of it)."""
    net = MemoryNetwork()
    cli = net.bus("cli")
    op = Operator.of(GroundStation(cli, F, serve=False, streams=("status",)))
    agent = net.bus("L", clock=lambda: time.time_ns() + agent_ahead)
    agent.declare_token(keys.alive_key(F, "leader", "L"))
    return op, agent


@pytest.mark.parametrize("fleet_ahead", [-10 * NS, 10 * NS, -HOUR, HOUR])
def test_the_operator_hears_and_resumes_a_fleet_whatever_its_clock(fleet_ahead: int) -> None:
    op, agent = _fleet(fleet_ahead)
    stopped = Status(role="leader", state="stopped", follows=None, latches=(41,))
    agent.publish(keys.status_key(F, "L"), stopped)
    op.station.poll()
    rows = {r["id"]: r for r in op.status_table()}
    # Aged on the receiving machine's clock: fresh, not an hour old nor "from the future".
    assert rows["L"]["state"] == "stopped" and rows["L"]["age_s"] < 1.0
    assert op.latches() == {41: ["L"]}
    assert op.bus.rejected() == {}
    # The resume names the latch; the leader's next status without it confirms it.
    got = agent.subscribe(keys.estop_key(F), Resume, mode="queue")
    op.resume((41,))
    assert [r.message.clears for r in got.drain()] == [(41,)] * 3
    agent.publish(keys.status_key(F, "L"), Status(role="leader", state="idle", follows=None))
    assert op.confirm_resumed((41,), 1.0) == {}


def test_a_resume_the_robot_did_not_take_is_reported_with_what_was_heard() -> None:
    op, agent = _fleet(10 * NS)
    agent.publish(
        keys.status_key(F, "L"), Status(role="leader", state="stopped", follows=None, latches=(9,))
    )
    op.station.poll()
    op.bus.publish(keys.estop_key(F), Resume(clears=(9,)), QoS.COMMAND)
    # The leader still says it is latched: the tool must not claim the fleet resumed.
    t0 = time.monotonic()
    assert op.confirm_resumed((9,), 0.3) == {9: ["L"]}
    assert time.monotonic() - t0 < 2.0
    seen = op.seen()
    assert "L stopped" in seen and "s ago" in seen
