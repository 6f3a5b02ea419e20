"""ROS 2 robots in the convoy, measured (a script that prints numbers, not a test).

1. **Command latency**: a WheelCommand put on ``robot/L/cmd`` (its header's ``stamp_ns``) to the
   Twist's arrival at the emulated TurtleBot (``tests/integration/ros2_turtlebot.py``, its trace's
   ``recv_ns``): through ``convoy ros2``, one machine so one clock. Each command carries its own
   wheel speed, so each Twist is matched to the command it came from. Median, p90, p99, max.
2. **Tracking**: a leader on a ROS 2 base (``convoy ros2`` + the emulated TurtleBot, moved by
   convoy.sim's physics) against the same leader on ``convoy sim``, same seed, same path (a 1 m
   circle at 0.15 m/s), same duration: the true position's distance to the circle (RMS and max
   after the first 2 s) and the estimate's distance to the truth (RMS).
3. **Graph**: the liveliness tokens a ROS 2 graph tool (``ros2 node list``, ``ros2 topic list``)
   would read from ``convoy ros2``.

    .venv/bin/python benchmarks/bench_ros2.py                 # about 1 minute
    .venv/bin/python benchmarks/bench_ros2.py --commands 200 --duration 10
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import Path as ConvoyPath
from convoy.protocol.messages import Pose, Status, WheelCommand
from convoy.protocol.zenoh_bus import ZenohBus, open_bus

ROOT = Path(__file__).resolve().parents[1]
TURTLEBOT = ROOT / "tests" / "integration" / "ros2_turtlebot.py"
NS = 1_000_000_000
START = "0,0,90"
R_BURGER = 0.033


def wait(pred: Callable[[], bool], timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > end:
            raise SystemExit(f"bench_ros2: timed out waiting for {what}")
        time.sleep(0.02)  # polling a condition


class Rig:
    """A hub session in this process and the children it started (killed as groups at close)."""

    def __init__(self, fleet: str, tmp: Path) -> None:
        self.fleet = fleet
        self.tmp = tmp
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.bus: ZenohBus = open_bus(loopback_peer(self.port), source="bench")
        self.alive = self.bus.watch_alive(keys.alive_key(fleet, keys.ANY, keys.ANY))
        self.status: Subscription[Status] = self.bus.subscribe(
            keys.status_key(fleet, keys.ANY), Status
        )
        self.truth: Subscription[Pose] = self.bus.subscribe(
            keys.truth_key(fleet, "L"), Pose, mode="queue", maxlen=100_000
        )
        self.pose: Subscription[Pose] = self.bus.subscribe(
            keys.pose_key(fleet, "L"), Pose, mode="queue", maxlen=100_000
        )
        self.procs: list[Any] = []

    def conn(self) -> list[str]:
        return ["--fleet", self.fleet, "--connect", self.endpoint, "--listen", "tcp/127.0.0.1:0"]

    def convoy(self, name: str, *args: str) -> None:
        self.procs.append(spawn_logged(convoy_command(args), self.tmp / f"{name}.log"))

    def turtlebot(self, trace: Path) -> None:
        argv = [sys.executable, str(TURTLEBOT), "--connect", self.endpoint, f"--start={START}"]
        log = self.tmp / "tb1.log"
        self.procs.append(spawn_logged([*argv, "--trace", str(trace)], log))
        wait(lambda: "turtlebot ready" in log.read_text(), 20.0, "the emulated TurtleBot")

    def ros2_driver(self) -> None:
        self.convoy(
            "driver",
            "ros2",
            "--robot",
            "L",
            "--namespace",
            "/tb1",
            *self.conn(),
            "--imu-yaw-offset",
            "90",
            "--truth-topic",
            "ground_truth",
        )

    def up(self, *ids: str) -> None:
        def ok() -> bool:
            alive = {keys.parse_key(k).robot for k in self.alive.alive()}
            return set(ids) <= alive

        wait(ok, 30.0, f"{ids} alive")

    def close(self) -> None:
        stop_groups([self.procs], 3.0)
        self.bus.close()


def cmd_latency(n: int, tmp: Path) -> dict[str, Any]:
    rig = Rig("benchlat", tmp)
    trace = tmp / "lat.trace.jsonl"
    try:
        rig.turtlebot(trace)
        rig.ros2_driver()
        rig.up("driver-L")
        pub = rig.bus.publisher(keys.cmd_key(rig.fleet, "L"))
        sent: dict[int, int] = {}
        period = 0.02
        t0 = time.monotonic()
        for i in range(n + 25):
            k = i + 1
            # left = right = k mrad/s: v = r * k / 1000, unique per command
            msg = pub.put(WheelCommand(left=k / 1000.0, right=k / 1000.0, ttl=0.3))
            if i >= 25:  # the first half second warms the route up
                sent[k] = msg.header.stamp_ns
            time.sleep(max(0.0, t0 + (i + 1) * period - time.monotonic()))  # 50 Hz pacing
        time.sleep(0.5)  # the last Twists in flight
        got: dict[int, int] = {}
        for line in trace.read_text().splitlines():
            rec = json.loads(line)
            if rec["kind"] == "cmd" and rec["v"] > 0:
                k = round(rec["v"] / R_BURGER * 1000.0)
                got.setdefault(k, rec["recv_ns"])
        lat = sorted((got[k] - s) / 1e6 for k, s in sent.items() if k in got)
        if not lat:
            raise SystemExit("bench_ros2: no Twist reached the base")
        q = statistics.quantiles(lat, n=100)
        return {
            "commands": len(sent),
            "twists_matched": len(lat),
            "median_ms": round(statistics.median(lat), 3),
            "p90_ms": round(q[89], 3),
            "p99_ms": round(q[98], 3),
            "max_ms": round(lat[-1], 3),
        }
    finally:
        rig.close()


def graph_tokens(tmp: Path) -> list[str]:
    rig = Rig("benchgraph", tmp)
    try:
        rig.turtlebot(tmp / "graph.trace.jsonl")
        rig.ros2_driver()
        rig.up("driver-L")

        graph = rig.bus.watch_alive("@ros2_lv/0/**")

        def tokens() -> list[str]:
            return sorted(graph.alive())

        # the node, its cmd_vel publisher and its joint_states, imu and odom subscriptions
        wait(lambda: sum("/convoy_L" in t for t in tokens()) >= 5, 10.0, "the driver's tokens")
        return [t for t in tokens() if "/convoy_L" in t]
    finally:
        rig.close()


def tracking(kind: str, duration: float, tmp: Path) -> dict[str, Any]:
    rig = Rig(f"bench{kind}", tmp)
    try:
        start = f"--start={START}"
        if kind == "ros2":
            rig.turtlebot(tmp / "track.trace.jsonl")
            rig.ros2_driver()
        rig.convoy("leader", "leader", "--id", "L", start, *rig.conn(), "--no-bootstrap")
        rig.up("L")
        path = ConvoyPath(
            path_id=5,
            shape="circle",
            size=1.0,
            speed=0.15,
            start_x=0.0,
            start_y=0.0,
            start_theta=math.pi / 2,
            repetitions=20,
        )

        def acked() -> bool:
            rec = rig.status.snapshot().get(keys.status_key(rig.fleet, "L"))
            if rec is not None and rec.message.path_id == path.path_id:
                return True
            rig.bus.publish(keys.path_key(rig.fleet, "L"), path, QoS.COMMAND)
            time.sleep(0.3)
            return False

        wait(acked, 20.0, "the path acknowledged")
        if kind == "sim":
            rig.convoy("sim", "sim", *rig.conn(), "--seed", "3", "--robot", f"L@{START}")
        wait(lambda: rig.truth.latest() is not None, 20.0, "truth")
        t0 = time.time_ns()
        time.sleep(duration)  # the run itself: record what it does
        truth = [r for r in rig.truth.drain() if r.recv_ns > t0 + 2 * NS]
        poses = {r.message.step: r.message for r in rig.pose.drain() if r.recv_ns > t0 + 2 * NS}
        off = [abs(math.hypot(p.message.x + 1.0, p.message.y) - 1.0) for p in truth]
        est = [
            math.hypot(poses[t.message.step].x - t.message.x, poses[t.message.step].y - t.message.y)
            for t in truth
            if t.message.step in poses
        ]
        return {
            "truth_samples": len(truth),
            "off_circle_rms_mm": round(1000 * math.sqrt(sum(d * d for d in off) / len(off)), 2),
            "off_circle_max_mm": round(1000 * max(off), 2),
            "estimate_vs_truth_rms_mm": (
                round(1000 * math.sqrt(sum(d * d for d in est) / len(est)), 2) if est else None
            ),
        }
    finally:
        rig.close()


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--commands", type=int, default=500, help="commands timed (default 500)")
    p.add_argument("--duration", type=float, default=20.0, help="tracking run, s (default 20)")
    a = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_ros2_") as d:
        tmp = Path(d)
        out: dict[str, Any] = {"cmd_to_twist_at_base": cmd_latency(a.commands, tmp)}
        print(json.dumps(out["cmd_to_twist_at_base"]), flush=True)
        out["graph_tokens"] = graph_tokens(tmp)
        for t in out["graph_tokens"]:
            print(t, flush=True)
        ros2 = tracking("ros2", a.duration, tmp)
        print("ros2 leader", json.dumps(ros2), flush=True)
        sim = tracking("sim", a.duration, tmp)
        print("sim leader ", json.dumps(sim), flush=True)
        ratio = ros2["off_circle_rms_mm"] / max(sim["off_circle_rms_mm"], 1e-9)
        out["tracking"] = {"ros2": ros2, "sim": sim, "rms_ratio_ros2_over_sim": round(ratio, 2)}
        print(f"off-circle RMS, ROS 2 leader / simulated leader: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
