"""``convoy sim`` as a real process over real zenoh: commands in, encoder and truth out, silence
stops the wheels, an e-stop brakes them. How long anything took is read on the simulator's own
clock (the robot time of its truth, from the step under way when the test acted), and a command
stream runs until the truth shows its effect, never for a fixed wall time."""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterator

import pytest
from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import EncoderFeedback, EStop, Pose, Resume, Status, WheelCommand
from convoy.protocol.zenoh_bus import open_bus
from helpers import Processes, wait_until

pytestmark = pytest.mark.integration

FLEET = "simtest"


class Truth:
    """Every true pose of R1 the simulator sent, in step order (a queue: none missed)."""

    def __init__(self, bus: Bus) -> None:
        self.sub = bus.subscribe(keys.truth_key(FLEET, "R1"), Pose, mode="queue", maxlen=100_000)
        self.poses: list[Pose] = []

    def poll(self) -> list[Pose]:
        self.poses += [r.message for r in self.sub.drain()]
        return self.poses

    def last(self) -> Pose | None:
        return self.poll()[-1] if self.poll() else None

    def at(self, wall_ns: int) -> float | None:
        """Robot time when the test acted at ``wall_ns``: the last truth stamped at or before it
        (None until one stamped after it has arrived)."""
        before = [p for p in self.poll() if p.header.stamp_ns <= wall_ns]
        if not before or len(before) == len(self.poses):
            return None
        return before[-1].robot_time

    def since(self, t0: float) -> list[Pose]:
        return [p for p in self.poll() if p.robot_time > t0]

    def ran(self, t0: float | None, seconds: float) -> bool:
        """Whether the world has run ``seconds`` of robot time past ``t0``."""
        last = self.last()
        return t0 is not None and last is not None and last.robot_time >= t0 + seconds - 1e-9


@pytest.fixture
def sim_and_bus(processes: Processes) -> Iterator[tuple[subprocess.Popen[bytes], Bus]]:
    port = free_port()
    with open_bus(loopback_peer(listen_port=port), source="tester") as bus:
        proc = processes.spawn(
            "sim", "sim", "--fleet", FLEET,
            "--connect", f"tcp/127.0.0.1:{port}", "--listen", "tcp/127.0.0.1:0",
            "--robot", "R1@0,0,90", "--noise", "ideal", "--duration", "60",
        )  # fmt: skip
        try:
            yield proc, bus
        finally:
            processes.close(grace=10)  # before the session it talks to closes


def test_commands_in_encoder_and_truth_out_silence_stops(
    sim_and_bus: tuple[subprocess.Popen[bytes], Bus],
) -> None:
    proc, bus = sim_and_bus
    enc = bus.subscribe(keys.encoder_key(FLEET, "R1"), EncoderFeedback)
    truth = Truth(bus)
    status = bus.subscribe(keys.status_key(FLEET, "sim"), Status)
    # The two streams are subscribed apart: the first truth may arrive before the first encoder.
    wait_until(lambda: truth.last() is not None, 20, "truth from the sim process")
    wait_until(lambda: enc.latest() is not None, 5, "encoder feedback from the sim process")
    first = enc.latest()
    assert first is not None and first.message.ticks_per_rev > 0

    cmd_pub = bus.publisher(keys.cmd_key(FLEET, "R1"), QoS.STATE)

    def moving() -> bool:
        last = truth.last()
        return last is not None and last.v > 0.1

    # Keep commanding 5 rad/s on both wheels (0.15 m/s straight ahead, +y at heading 90 deg).
    deadline = time.monotonic() + 10
    while not moving():
        assert time.monotonic() < deadline, "robot never moved"
        cmd_pub.put(WheelCommand(left=5.0, right=5.0, ttl=0.3))
        time.sleep(0.02)  # a 50 Hz command stream
    # ... for one more second of the robot's time, as an agent's stream would go on
    going = truth.last()
    assert going is not None
    while not truth.ran(going.robot_time, 1.0):
        assert time.monotonic() < deadline + 20, "the world stopped advancing"
        cmd_pub.put(WheelCommand(left=5.0, right=5.0, ttl=0.3))
        time.sleep(0.02)  # a 50 Hz command stream, as an agent sends it
    t = truth.last()
    e = enc.latest()
    assert t is not None and e is not None
    assert t.y > 0.05 and abs(t.x) < 0.01
    assert e.message.left_ticks > first.message.left_ticks + 50

    # Silence: the command's 0.3 s time-to-live lapses and the wheels ramp to zero.
    silent_ns = time.time_ns()
    wait_until(lambda: (r := truth.last()) is not None and abs(r.v) < 1e-3, 5.0, "stop")
    t_silent = truth.at(silent_ns)
    stop = next(p for p in truth.poses if p.header.stamp_ns > silent_ns and abs(p.v) < 1e-3)
    assert t_silent is not None and stop.robot_time - t_silent < 1.0, (t_silent, stop.robot_time)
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
    truth = Truth(bus)
    wait_until(lambda: truth.last() is not None, 20, "truth")
    cmd_pub = bus.publisher(keys.cmd_key(FLEET, "R1"), QoS.STATE)

    def drive(until: Callable[[], bool], timeout: float, what: str) -> None:
        """Command 6 rad/s at the stream's own 50 Hz until ``until()`` holds."""
        give_up = time.monotonic() + timeout
        while not until():
            assert time.monotonic() < give_up, f"timed out after {timeout} s driving: {what}"
            cmd_pub.put(WheelCommand(left=6.0, right=6.0, ttl=0.3))
            time.sleep(0.02)  # the command stream's own period

    drive(lambda: (r := truth.last()) is not None and r.v > 0.1, 10.0, "the robot moving")
    sent_ns = time.time_ns()
    bus.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=5), QoS.COMMAND)
    # commands keep coming
    drive(lambda: (r := truth.last()) is not None and abs(r.v) < 1e-6, 5.0, "e-stop brake")
    t_sent = truth.at(sent_ns)
    braked = next(p for p in truth.poses if p.header.stamp_ns > sent_ns and abs(p.v) < 1e-6)
    assert t_sent is not None and braked.robot_time - t_sent < 0.1, (t_sent, braked.robot_time)
    # Commands are ignored while stopped: half a second of the robot's time of them.
    drive(lambda: truth.ran(braked.robot_time, 0.5), 10.0, "0.5 s of robot time stopped")
    held = truth.since(braked.robot_time)
    assert held and all(abs(p.v) < 1e-6 for p in held), [p.v for p in held][:5]
    bus.publish(keys.estop_key(FLEET), Resume(reason="test", clears=(5,)), QoS.COMMAND)
    drive(lambda: (r := truth.last()) is not None and r.v > 0.1, 10.0, "moving after the resume")
