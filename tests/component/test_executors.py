"""The executors decide when an agent spins: every agent at each wake-up of its own session, or on
a shared host only the agents something was routed to plus those a sweep is due for."""

from __future__ import annotations

import threading
import time

import pytest
from convoy.agents.nodes.executor import SessionExecutor
from convoy.agents.nodes.multi_agent import SWEEP_S, HostExecutor, SharedBus
from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import EncoderFeedback

FLEET = "exec"


class Probe:
    """A node that logs its calls and how much feedback each pass found."""

    def __init__(self, bus: Bus, rid: str, log: list[tuple[str, str, int]]) -> None:
        self.rid, self.log = rid, log
        self.sub = bus.subscribe(keys.encoder_key(FLEET, rid), EncoderFeedback, mode="queue")
        self.passes = 0
        self.stop_after: tuple[int, threading.Event] | None = None

    def start(self) -> None:
        self.log.append((self.rid, "start", 0))

    def spin_once(self) -> None:
        self.passes += 1
        self.log.append((self.rid, "spin", len(self.sub.drain())))
        if self.stop_after is not None and self.passes >= self.stop_after[0]:
            self.stop_after[1].set()

    def shutdown(self) -> None:
        self.log.append((self.rid, "shutdown", 0))


def _fb(step: int) -> EncoderFeedback:
    return EncoderFeedback(
        left_ticks=0, right_ticks=0, ticks_per_rev=360, robot_time=0.0, step=step
    )


def test_a_session_executor_starts_spins_every_node_each_pass_then_shuts_them_down() -> None:
    net = MemoryNetwork()
    bus, stop = net.bus("agent"), threading.Event()
    log: list[tuple[str, str, int]] = []
    a, b = Probe(bus, "A", log), Probe(bus, "B", log)
    b.stop_after = (3, stop)
    ex = SessionExecutor(bus, stop)
    ex.add(a)
    ex.add(b)
    net.bus("robot").publish(keys.encoder_key(FLEET, "A"), _fb(0), QoS.STATE)
    ex.spin()
    assert log[:2] == [("A", "start", 0), ("B", "start", 0)]
    assert log[2:4] == [("A", "spin", 1), ("B", "spin", 0)]
    assert [e[1] for e in log[2:-2]] == ["spin"] * 6
    assert log[-2:] == [("A", "shutdown", 0), ("B", "shutdown", 0)]


def test_a_session_executor_stops_after_its_duration() -> None:
    net = MemoryNetwork()
    bus = net.bus("agent")
    log: list[tuple[str, str, int]] = []
    ex = SessionExecutor(bus, threading.Event())
    ex.add(Probe(bus, "A", log))
    t0 = time.monotonic()
    ex.spin(0.25)
    assert 0.25 <= time.monotonic() - t0 < 5.0
    assert log[-1] == ("A", "shutdown", 0) and ("A", "spin", 0) in log


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_host_executor_spins_the_agents_data_arrived_for_and_sweeps_the_rest(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    clock = Clock()
    monkeypatch.setattr(time, "monotonic", clock)
    net = MemoryNetwork()
    shared = SharedBus(net.bus("agents"), FLEET, frozenset({"A", "B"}))
    host = HostExecutor(shared, threading.Event())
    log: list[tuple[str, str, int]] = []
    for i, rid in enumerate(("A", "B")):
        shared.owner = i
        host.add(Probe(shared, rid, log))
    robot = net.bus("robot")
    host.spin_once()  # the first pass sweeps everyone
    assert log == [("A", "spin", 0), ("B", "spin", 0)]
    log.clear()
    small, sweep = 1 / 64, 1 / 16  # exact in binary; the sweep is over SWEEP_S
    assert small < SWEEP_S < sweep
    clock.t += small
    robot.publish(keys.encoder_key(FLEET, "B"), _fb(1), QoS.STATE)
    host.spin_once()
    assert log == [("B", "spin", 1)]  # only B had data; A's sweep is not due
    log.clear()
    clock.t += sweep
    robot.publish(keys.encoder_key(FLEET, "A"), _fb(2), QoS.STATE)
    host.spin_once()
    assert log == [("A", "spin", 1), ("B", "spin", 0)]  # A fed, B swept, in the order added


def test_a_host_executor_refuses_a_node_built_for_another_owner() -> None:
    net = MemoryNetwork()
    shared = SharedBus(net.bus("agents"), FLEET, frozenset({"A"}))
    host = HostExecutor(shared, threading.Event())
    shared.owner = 1
    with pytest.raises(ValueError, match="owner 1"):
        host.add(Probe(shared, "A", []))
