"""``convoy sim`` as a real process over real zenoh: commands in, encoder and truth out, silence
stops the wheels, an e-stop brakes them."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator

import pytest
from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import EncoderFeedback, EStop, Pose, Resume, Status, WheelCommand
from convoy.protocol.zenoh_bus import open_bus

pytestmark = pytest.mark.integration

FLEET = "simtest"


def wait_until(pred: Callable[[], bool], timeout: float, what: str) -> None:
    give_up = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > give_up:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.005)  # polling interval of the condition, not a synchronisation


@pytest.fixture
def sim_and_bus() -> Iterator[tuple[subprocess.Popen[bytes], Bus]]:
    port = free_port()
    with open_bus(loopback_peer(listen_port=port), source="tester") as bus:
        proc = subprocess.Popen(
            [
                sys.executable, "-m", "convoy.agents.cli", "sim", "--fleet", FLEET,
                "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
                "--robot", "R1@0,0,90", "--noise", "ideal", "--duration", "60",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )  # fmt: skip
        try:
            yield proc, bus
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


def test_commands_in_encoder_and_truth_out_silence_stops(
    sim_and_bus: tuple[subprocess.Popen[bytes], Bus],
) -> None:
    proc, bus = sim_and_bus
    enc = bus.subscribe(keys.encoder_key(FLEET, "R1"), EncoderFeedback)
    truth = bus.subscribe(keys.truth_key(FLEET, "R1"), Pose)
    status = bus.subscribe(keys.status_key(FLEET, "sim"), Status)
    wait_until(lambda: truth.latest() is not None, 20, "truth from the sim process")
    first = enc.latest()
    assert first is not None and first.message.ticks_per_rev > 0

    cmd_pub = bus.publisher(keys.cmd_key(FLEET, "R1"), QoS.STATE)

    def moving() -> bool:
        rec = truth.latest()
        return rec is not None and rec.message.v > 0.1

    # Keep commanding 5 rad/s on both wheels (0.15 m/s straight ahead, +y at heading 90 deg).
    deadline = time.monotonic() + 10
    while not moving():
        assert time.monotonic() < deadline, "robot never moved"
        cmd_pub.put(WheelCommand(left=5.0, right=5.0, ttl=0.3))
        time.sleep(0.02)  # a 50 Hz command stream
    for _ in range(50):
        cmd_pub.put(WheelCommand(left=5.0, right=5.0, ttl=0.3))
        time.sleep(0.02)  # a 50 Hz command stream, as an agent sends it
    t = truth.latest()
    e = enc.latest()
    assert t is not None and e is not None
    assert t.message.y > 0.05 and abs(t.message.x) < 0.01
    assert e.message.left_ticks > first.message.left_ticks + 50

    # Silence: the command's 0.3 s time-to-live lapses and the wheels ramp to zero.
    silent_at = time.monotonic()
    wait_until(lambda: (r := truth.latest()) is not None and abs(r.message.v) < 1e-3, 2.0, "stop")
    assert time.monotonic() - silent_at < 1.0
    # ... and the simulator's status says which robot has no fresh command.
    wait_until(
        lambda: (s := status.latest()) is not None and "no fresh command: R1" in s.message.detail,
        3.0,
        "the lapsed time-to-live in the sim's status",
    )
    assert proc.poll() is None


def test_estop_brakes_and_only_resume_restarts(
    sim_and_bus: tuple[subprocess.Popen[bytes], Bus],
) -> None:
    _, bus = sim_and_bus
    truth = bus.subscribe(keys.truth_key(FLEET, "R1"), Pose)
    wait_until(lambda: truth.latest() is not None, 20, "truth")
    cmd_pub = bus.publisher(keys.cmd_key(FLEET, "R1"), QoS.STATE)

    def drive(seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            cmd_pub.put(WheelCommand(left=6.0, right=6.0, ttl=0.3))
            time.sleep(0.02)  # the command stream's own period

    drive(0.6)
    rec = truth.latest()
    assert rec is not None and rec.message.v > 0.1
    bus.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=5), QoS.COMMAND)
    sent = time.monotonic()
    stopped_at: list[float] = []

    def stopped() -> bool:
        cmd_pub.put(WheelCommand(left=6.0, right=6.0, ttl=0.3))  # commands keep coming
        r = truth.latest()
        if r is not None and abs(r.message.v) < 1e-6:
            stopped_at.append(time.monotonic())
            return True
        return False

    wait_until(stopped, 1.0, "e-stop brake")
    assert stopped_at[0] - sent < 0.1
    drive(0.5)  # commands are ignored while stopped
    r = truth.latest()
    assert r is not None and abs(r.message.v) < 1e-6
    bus.publish(keys.estop_key(FLEET), Resume(reason="test", clears=(5,)), QoS.COMMAND)
    drive(0.5)
    r = truth.latest()
    assert r is not None and r.message.v > 0.1
