"""agents/serial_driver.py: the docs/serial.md line protocol, and the driver against a fake firmware
on a pseudo-terminal pair (no pyserial needed) with the in-memory bus."""

from __future__ import annotations

import math
import os
import queue
import select
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
from convoy.agents.nodes.serial_driver import (
    MAX_LINE,
    EncoderLine,
    FdPort,
    LineError,
    SerialDriver,
    checksum,
    format_command,
    format_stop,
    parse_line,
)
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import (
    EncoderFeedback,
    EStop,
    Resume,
    SpecMessage,
    Status,
    WheelCommand,
)
from convoy.protocol.robot import RobotSpec
from helpers import wait_for

FLEET = "ser"
SPEC = RobotSpec(ticks_per_rev=360, max_wheel_speed=10.0)

# --- the line protocol -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("raw", "expected"),
    [
        (b"E 1 10 -20 1500", EncoderLine(1, 10, -20, 1500, None)),
        (b"E 1 10 -20 1500 90000", EncoderLine(1, 10, -20, 1500, 90000)),
        (b"E 1 10 -20 1500 -45500\r", EncoderLine(1, 10, -20, 1500, -45500)),
        (b"E 4294967295 0 0 4294967295", EncoderLine(2**32 - 1, 0, 0, 2**32 - 1, None)),
        (b"E 7 1 2 3*" + checksum("E 7 1 2 3").encode(), EncoderLine(7, 1, 2, 3, None)),
        (b"", None),
        (b"# firmware v1.2 booted", None),
    ],
)
def test_parse_valid_lines(raw: bytes, expected: EncoderLine | None) -> None:
    assert parse_line(raw) == expected


@pytest.mark.parametrize(
    ("raw", "reason"),
    [
        (b"E 1 2", "malformed"),
        (b"garbage", "malformed"),
        (b"E 1 a b 3", "malformed"),
        (b"E  1 2 3 4", "malformed"),
        (b"E 1 1_000 2 3", "malformed"),
        (b"E -1 2 3 4", "malformed"),
        (b"E 1 2 3 4 5 6", "malformed"),
        (b"e 1 2 3 4", "malformed"),
        (b"E 1 2 3 4\xff", "malformed"),
        (b"E 1 2 3 4*00", "checksum"),
        (b"E 4294967296 0 0 0", "range"),
        (b"E 1 0 0 0 360001", "range"),
        (b"E 1 99999999999999999999 0 0", "malformed"),
        (b"E 1 9999999999999999999 0 0", "range"),
        (b"E " + b"1" * MAX_LINE, "overlong"),
    ],
)
def test_parse_refuses_bad_lines(raw: bytes, reason: str) -> None:
    with pytest.raises(LineError) as info:
        parse_line(raw)
    assert info.value.reason == reason


def test_checksum_required_when_asked() -> None:
    with pytest.raises(LineError, match="checksum"):
        parse_line(b"E 1 2 3 4", require_checksum=True)
    body = "E 1 2 3 4"
    assert parse_line(f"{body}*{checksum(body).lower()}".encode(), require_checksum=True)


def test_host_lines() -> None:
    assert format_command(1.2345, -0.5, 0.5) == b"C 1234 -500 500\n"
    assert format_command(0.0, 0.0, 99.0) == b"C 0 0 60000\n"
    assert format_stop() == b"S\n"
    assert format_stop(with_checksum=True) == b"S*53\n"
    assert format_command(1.0, 1.0, 0.2, with_checksum=True).endswith(
        f"*{checksum('C 1000 1000 200')}\n".encode()
    )


# --- the driver against a fake firmware on a pty -----------------------------------------------


class FakeFirmware:
    """The robot's side of the pty: writes lines, collects every line the host sends."""

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.port = FdPort(fd)
        self.received: queue.Queue[tuple[float, str]] = queue.Queue()
        self.stop = threading.Event()
        #: Cleared: the firmware stops reading (its UART buffer fills, the host's writes stall).
        self.reading = threading.Event()
        self.reading.set()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self) -> None:
        buf = b""
        while not self.stop.is_set():
            if not self.reading.wait(0.05):
                continue
            data = self.port.read(0.05)
            buf += data
            *lines, buf = buf.split(b"\n")
            for line in lines:
                self.received.put((time.monotonic(), line.decode()))

    def send(self, line: str) -> None:
        data = line.encode() + b"\n"
        give_up = time.monotonic() + 5.0
        while data:
            assert time.monotonic() < give_up, "the host stopped reading the firmware's lines"
            data = data[self.port.write(data) :]
            if data:
                select.select([], [self.fd], [], 0.05)

    def next_line(self, want: Callable[[str], bool], timeout: float = 5.0) -> tuple[float, str]:
        """The next host line for which ``want`` holds (others, e.g. repeated S, are skipped)."""
        give_up = time.monotonic() + timeout
        while True:
            left = give_up - time.monotonic()
            if left <= 0:
                raise AssertionError("timed out waiting for a host line")
            try:
                at, line = self.received.get(timeout=left)
            except queue.Empty:
                continue
            if want(line):
                return at, line

    def drain(self) -> list[str]:
        out = []
        while True:
            try:
                out.append(self.received.get_nowait()[1])
            except queue.Empty:
                return out


@dataclass
class Rig:
    net: MemoryNetwork
    agent: MemoryBus  # plays the robot's agent and the ground
    driver: SerialDriver
    fw: FakeFirmware


@pytest.fixture
def rig() -> Iterator[Rig]:
    master, slave = os.openpty()
    net = MemoryNetwork()
    drv_bus = net.bus("driver-R")
    agent = net.bus("R")
    ctx = AgentContext(drv_bus, FLEET, "robot", "driver-R")
    # max_ttl 60: these tests choose long ttls on purpose (the cap has its own test)
    driver = SerialDriver(ctx, "R", FdPort(slave), SPEC, stop_period=0.2, silence=5.0, max_ttl=60.0)
    fw = FakeFirmware(master)
    thread = threading.Thread(target=driver.run, daemon=True)
    thread.start()
    try:
        fw.next_line(lambda s: s == "S")  # the driver's first word is always stop
        yield Rig(net, agent, driver, fw)
    finally:
        ctx.stop.set()
        drv_bus.wakeup.set()
        thread.join(timeout=5)
        fw.stop.set()
        fw.thread.join(timeout=5)
        for fd in (master, slave):
            os.close(fd)
        assert not thread.is_alive()


def command(rig: Rig, left: float, right: float, ttl: float) -> None:
    rig.agent.publish(keys.cmd_key(FLEET, "R"), WheelCommand(left=left, right=right, ttl=ttl))


def test_encoder_lines_become_feedback(rig: Rig) -> None:
    sub = rig.agent.subscribe(keys.encoder_key(FLEET, "R"), EncoderFeedback, mode="queue")
    rig.fw.send("E 1 0 0 1000")
    rig.fw.send("E 2 36 -18 1100 90000")
    got: list[EncoderFeedback] = []

    def two() -> bool:
        got.extend(r.message for r in sub.drain())
        return len(got) >= 2

    wait_for(rig.agent, two)
    a, b = got
    assert (a.left_ticks, a.right_ticks, a.step, a.robot_time, a.heading) == (0, 0, 0, 1.0, None)
    assert (b.left_ticks, b.right_ticks, b.step, b.robot_time) == (36, -18, 1, 1.1)
    assert b.ticks_per_rev == 360
    assert b.heading == pytest.approx(math.pi / 2)
    # 36 ticks of 360 in 0.1 s: a tenth of a turn in 0.1 s = 2 pi rad/s.
    assert b.left_speed == pytest.approx(2 * math.pi) and b.right_speed == pytest.approx(-math.pi)


def test_command_becomes_c_line_then_s_when_ttl_lapses(rig: Rig) -> None:
    command(rig, 1.5, -2.0, 0.3)
    sent, line = rig.fw.next_line(lambda s: s.startswith("C"))
    assert line == "C 1500 -2000 300"
    stopped, _ = rig.fw.next_line(lambda s: s == "S")
    assert stopped - sent >= 0.25  # not before the ttl lapsed (0.3 s, pty latency aside)
    assert stopped - sent < 1.5


def test_command_is_saturated_keeping_the_curvature(rig: Rig) -> None:
    command(rig, 20.0, 10.0, 0.5)  # max_wheel_speed 10 rad/s: both wheels scaled by 1/2
    _, line = rig.fw.next_line(lambda s: s.startswith("C"))
    assert line == "C 10000 5000 500"


def test_estop_sends_stop_and_ignores_commands_until_resume_and_a_new_command(rig: Rig) -> None:
    command(rig, 1.0, 1.0, 30.0)
    rig.fw.next_line(lambda s: s.startswith("C"))
    sent = time.monotonic()
    rig.agent.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=42), QoS.COMMAND)
    at, _ = rig.fw.next_line(lambda s: s == "S", timeout=1.0)
    assert at - sent < 0.5  # at once, not at the 30 s ttl
    status = rig.agent.subscribe(keys.status_key(FLEET, "driver-R"), Status)
    command(rig, 2.0, 2.0, 30.0)  # ignored while latched
    wait_for(rig.agent, lambda: rig.driver.counts["cmd_during_estop"] == 1)
    rig.agent.publish(keys.estop_key(FLEET), Resume(reason="ok", clears=(42,)), QoS.COMMAND)
    wait_for(rig.agent, lambda: not rig.driver.estop.stopped)
    assert not [s for s in rig.fw.drain() if s.startswith("C")]  # no automatic restart
    rec = status.latest()
    assert rec is not None and rec.message.role == "robot"
    command(rig, 3.0, 3.0, 30.0)
    _, line = rig.fw.next_line(lambda s: s.startswith("C"))
    assert line == "C 3000 3000 30000"


def test_malformed_lines_are_counted_and_dropped(rig: Rig) -> None:
    sub = rig.agent.subscribe(keys.encoder_key(FLEET, "R"), EncoderFeedback, mode="queue")
    status = rig.agent.subscribe(keys.status_key(FLEET, "driver-R"), Status)
    for bad in ("E 1 2", "garbage", "E 1 a b 3", "E 1 1 1 1*00", "# a log line", ""):
        rig.fw.send(bad)
    rig.fw.send("E 1 5 5 2000")
    wait_for(rig.agent, lambda: sub.latest() is not None)
    assert [r.message.left_ticks for r in sub.drain()] == [5]
    rejected = rig.driver.ctx.rejected()
    assert rejected == {"serial_malformed": 3, "serial_checksum": 1}
    # The counts reach the status stream (role robot, the driver's own id key).
    wait_for(rig.agent, lambda: _rejected(status) == rejected, timeout=2.0)


def _rejected(sub: object) -> dict[str, int]:
    rec = sub.latest()  # type: ignore[attr-defined]
    return {} if rec is None else dict(rec.message.rejected)


def test_token_spec_and_out_of_order_commands(rig: Rig) -> None:
    watch = rig.agent.watch_alive(keys.alive_key(FLEET, "robot", keys.ANY))
    assert watch.alive() == {keys.alive_key(FLEET, "robot", "driver-R")}
    (spec,) = rig.agent.get(keys.spec_key(FLEET, "R"), SpecMessage)
    assert spec.message.spec == SPEC
    pub = rig.agent.publisher(keys.cmd_key(FLEET, "R"))
    first = pub.put(WheelCommand(left=1.0, right=1.0, ttl=5.0))
    assert isinstance(first, WheelCommand)
    rig.fw.next_line(lambda s: s.startswith("C"))
    # The same (source, epoch, seq) again, as a duplicated or delayed packet would arrive.
    rig.net.inject(keys.cmd_key(FLEET, "R"), _encoded(first))
    wait_for(rig.agent, lambda: rig.driver.ctx.app_rejected["cmd_seq"] == 1)
    assert rig.driver.counts["cmd_sent"] == 1


def _encoded(msg: WheelCommand) -> bytes:
    from convoy.protocol.codec import encode

    return encode(msg)


def test_a_link_that_stops_draining_is_a_fault_and_the_loop_goes_on(rig: Rig) -> None:
    """Firmware that stops reading fills the pty: the driver's writes never block, its status
    says ``fault`` (the link, not the encoders), feedback and the e-stop latch go on, and once
    the firmware reads again the S of the e-stop reaches it whole with no command after it."""
    enc = rig.agent.subscribe(
        keys.encoder_key(FLEET, "R"), EncoderFeedback, mode="queue", maxlen=10_000
    )
    status = rig.agent.subscribe(
        keys.status_key(FLEET, "driver-R"), Status, mode="queue", maxlen=10_000
    )
    rig.fw.reading.clear()
    pub = rig.agent.publisher(keys.cmd_key(FLEET, "R"))
    seq = [0]

    def flood_and_feed() -> bool:
        for _ in range(20):
            pub.put(WheelCommand(left=1.0, right=-1.0, ttl=30.0))
        seq[0] += 1
        rig.fw.send(f"E {seq[0]} {seq[0]} {seq[0]} {seq[0] * 20}")
        return any(
            r.message.state == "fault" and "not draining" in r.message.detail
            for r in status.drain()
        )

    wait_for(rig.agent, flood_and_feed, timeout=20.0)
    assert rig.driver.counts["line_superseded"] > 0  # only the newest line waited
    # The loop goes on: feedback still flows and the status keeps coming.
    n = len(enc.drain())
    rig.fw.send(f"E {seq[0] + 1} 0 0 {seq[0] * 20 + 20}")
    wait_for(rig.agent, lambda: len(enc.drain()) > 0)
    assert n > 0
    rig.agent.publish(keys.estop_key(FLEET), EStop(reason="stall", estop_id=77), QoS.COMMAND)

    def latched() -> bool:
        # Still "fault" while the S waits; "stopped" if the pty had room for those 2 bytes.
        return any(77 in r.message.latches for r in status.drain())

    wait_for(rig.agent, latched, timeout=5.0)
    rig.fw.drain()
    rig.fw.reading.set()
    rig.fw.next_line(lambda s: s == "S", timeout=10.0)
    wait_for(rig.agent, lambda: rig.driver._waiting_since_ns == 0)
    wait_for(
        rig.agent,
        lambda: any(r.message.state == "stopped" for r in status.drain()),
        timeout=5.0,
    )
    # Nothing but stops after the e-stop's S (a backlog of old C lines may come before it).
    lines = rig.fw.drain()
    assert not [s for s in lines if s.startswith("C")], lines


def test_the_loop_ends_within_2_s_on_a_link_that_does_not_drain(rig: Rig) -> None:
    rig.fw.reading.clear()
    pub = rig.agent.publisher(keys.cmd_key(FLEET, "R"))

    def stalled() -> bool:
        for _ in range(20):
            pub.put(WheelCommand(left=1.0, right=1.0, ttl=30.0))
        return rig.driver._stalled(time.monotonic_ns())

    wait_for(rig.agent, stalled, timeout=20.0)
    t0 = time.monotonic()
    rig.driver.ctx.stop.set()
    rig.driver.ctx.bus.wakeup.set()
    wait_for(rig.agent, lambda: not rig.driver.reader.is_alive(), timeout=2.0)
    assert time.monotonic() - t0 < 2.0
    rig.fw.reading.set()
