"""ROS 2 robots in the convoy: ``convoy ros2`` against an emulated TurtleBot on rmw_zenoh.

The base (tests/integration/ros2_turtlebot.py) is written apart from convoy's ROS 2 code: plain
zenoh-python, rosbags, ROS 2's golden hashes, convoy.sim's physics. Every process is real and
talks over Zenoh on 127.0.0.1; every timing is read from stamps the run itself made (the base's
trace of each cmd_vel it received, the e-stop's header), never from a sample of the test loop.
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import NS, Procs, Watcher, pose_arg, run_convoy, wait_until
from convoy.agents.tools.track import start_poses
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.config import free_port
from convoy.protocol.messages import EStop
from convoy.protocol.messages import Path as ConvoyPath

pytestmark = pytest.mark.integration

TURTLEBOT = Path(__file__).with_name("ros2_turtlebot.py")
START = (0.0, 0.0, math.pi / 2)
GAP = 0.30


def circle(speed: float = 0.15) -> ConvoyPath:
    """Radius 1 m, centre (-1, 0): what the leader starting at START turns left around."""
    return ConvoyPath(
        path_id=11, shape="circle", size=1.0, speed=speed, start_x=0.0, start_y=0.0,
        start_theta=math.pi / 2, repetitions=20,
    )  # fmt: skip


def off_circle(x: float, y: float) -> float:
    return abs(math.hypot(x + 1.0, y) - 1.0)


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Procs, Watcher]]:
    fleet = "r" + request.node.name.replace("_", "")[-12:]
    procs = Procs(tmp_path)
    watcher = Watcher(fleet)
    try:
        yield procs, watcher
    finally:
        procs.close(grace=3.0)
        watcher.close()


def turtlebot(
    procs: Procs,
    w: Watcher,
    name: str,
    ns: str,
    pose: tuple[float, float, float],
    *extra: str,
    connect: str | None = None,
) -> Path:
    """Start an emulated base (connected to the watcher, or ``connect``); return its trace."""
    trace = procs.log_dir / f"{name}.trace.jsonl"
    argv = [sys.executable, str(TURTLEBOT), "--connect", connect or w.endpoint, "--namespace", ns]
    argv += [f"--start={pose_arg(pose)}", "--trace", str(trace), *extra]
    procs.spawn_argv(name, argv)

    def ready() -> bool:
        procs.check_running(name)
        return "turtlebot ready" in procs.log(name)

    wait_until(ready, 20.0, f"{name} ready")
    return trace


def driver(procs: Procs, w: Watcher, robot: str, ns: str, *extra: str) -> None:
    procs.spawn(
        f"drv-{robot}", "ros2", "--robot", robot, "--namespace", ns, "--fleet", w.fleet,
        *w.connect_args(), "--imu-yaw-offset", "90", "--truth-topic", "ground_truth", *extra,
    )  # fmt: skip


def agent(
    procs: Procs, w: Watcher, rid: str, pose: tuple[float, float, float], follows: str | None
) -> None:
    common = ["--id", rid, f"--start={pose_arg(pose)}", "--fleet", w.fleet, *w.connect_args()]
    if follows is None:
        procs.spawn(rid, "leader", *common)
    else:
        procs.spawn(rid, "follower", *common, "--follow", follows, "--gap", f"{GAP:g}")


def cmds(trace: Path) -> list[dict[str, float]]:
    if not trace.exists():
        return []
    out = []
    for line in trace.read_text().splitlines():
        rec = json.loads(line)
        if rec["kind"] == "cmd":
            out.append(rec)
    return out


def up(procs: Procs, w: Watcher, want: Sequence[str]) -> None:
    def ok() -> bool:
        procs.check_running()
        return set(want) <= set(w.alive_ids())

    w.wait(ok, 30.0, f"{sorted(want)} alive")


def tracking(procs: Procs, w: Watcher, ids: Sequence[str], timeout: float = 30.0) -> None:
    def ok() -> bool:
        procs.check_running()
        return all(w.state(r) == "tracking" for r in ids) and all(
            w.moving(r, time.time_ns() - NS // 2) for r in ids
        )

    w.wait(ok, timeout, f"{ids} tracking and moving")


def test_ros2_leader_and_follower_track_a_circle_under_the_station(
    rig: tuple[Procs, Watcher],
) -> None:
    procs, w = rig
    poses = start_poses(1, GAP, START)
    turtlebot(procs, w, "tb1", "/tb1", poses[0])
    turtlebot(procs, w, "tb2", "/tb2", poses[1])
    procs.spawn("ground", "ground", "run", "--fleet", w.fleet, *w.connect_args())
    odom_log = procs.log_dir / "odom.csv"
    driver(procs, w, "L", "/tb1", "--odom-log", str(odom_log))
    driver(procs, w, "F1", "/tb2", "--cmd-type", "twist_stamped")
    agent(procs, w, "L", poses[0], None)
    agent(procs, w, "F1", poses[1], "L")
    up(procs, w, ["L", "F1", "driver-L", "driver-F1", "ground"])
    w.send_path("L", circle())
    tracking(procs, w, ["L", "F1"])
    t0 = time.time_ns()
    w.wait(lambda: time.time_ns() > t0 + 6 * NS, 10.0, "6 s of tracking")
    for rid, bound in (("L", 0.05), ("F1", 0.08)):
        late = [r.message for r in w.truth[rid] if r.recv_ns > t0]
        assert len(late) > 200, f"{rid}: {len(late)} truth samples"
        worst = max(off_circle(p.x, p.y) for p in late)
        assert worst < bound, f"{rid} {worst:.3f} m off the circle"
    # the follower keeps its gap behind the leader along the circle
    lead, foll = w.last_truth("L"), w.last_truth("F1")
    assert lead is not None and foll is not None
    chord = math.hypot(lead.x - foll.x, lead.y - foll.y)
    assert 0.2 < chord < 0.4, chord
    # the follower's base got TwistStamped, the leader's Twist
    assert cmds(procs.log_dir / "tb2.trace.jsonl")[-1]["stamped"] is True
    assert cmds(procs.log_dir / "tb1.trace.jsonl")[-1]["stamped"] is False
    drv = [r.message for r in w.status["driver-L"]]
    assert drv[-1].state == "tracking" and "odom-estimate gap" in drv[-1].detail, drv[-1]
    # the base's own odometry, recorded beside convoy's estimate, agrees with it
    rows = odom_log.read_text().splitlines()
    assert rows[0].split(",")[-1] == "gap" and len(rows) > 100
    assert max(float(r.split(",")[-1]) for r in rows[1:]) < 0.05


def test_mixed_fleet_ros2_leader_with_a_simulated_follower(rig: tuple[Procs, Watcher]) -> None:
    procs, w = rig
    poses = start_poses(1, GAP, START)
    turtlebot(procs, w, "tb1", "/tb1", poses[0])
    driver(procs, w, "L", "/tb1")
    agent(procs, w, "L", poses[0], None)
    agent(procs, w, "F1", poses[1], "L")
    up(procs, w, ["L", "F1", "driver-L"])
    w.send_path("L", circle())
    procs.spawn(
        "sim", "sim", "--fleet", w.fleet, *w.connect_args(), "--seed", "3",
        "--robot", f"F1@{pose_arg(poses[1])}",
    )  # fmt: skip
    tracking(procs, w, ["L", "F1"])
    t0 = time.time_ns()
    w.wait(lambda: time.time_ns() > t0 + 6 * NS, 10.0, "6 s of tracking")
    for rid in ("L", "F1"):
        late = [r.message for r in w.truth[rid] if r.recv_ns > t0]
        worst = max(off_circle(p.x, p.y) for p in late)
        assert worst < 0.08, f"{rid} {worst:.3f} m off the circle"


def _leader_rig(procs: Procs, w: Watcher, *extra: str) -> Path:
    trace = turtlebot(procs, w, "tb1", "/tb1", START, *extra)
    driver(procs, w, "L", "/tb1")
    agent(procs, w, "L", START, None)
    up(procs, w, ["L", "driver-L"])
    w.send_path("L", circle())
    tracking(procs, w, ["L"])
    return trace


def test_a_leader_on_a_zenoh_ros2_sdk_base_tracks_the_circle(rig: tuple[Procs, Watcher]) -> None:
    """The same base spoken through zenoh-ros2-sdk, a third-party rmw_zenoh layer: the driver's
    Twist and the SDK's JointState, Imu and Odometry meet on the same keys and decode."""
    procs, w = rig
    # as on a robot: the SDK's session and the driver's second one meet at a router (the SDK's
    # peers gossip only to routers), the convoy keys stay on the driver's first session
    router = f"tcp/127.0.0.1:{free_port()}"
    procs.spawn("rmw_zenohd", "router", "--listen", router)
    wait_until(lambda: "listening" in procs.log("rmw_zenohd"), 20.0, "the router")
    trace = turtlebot(procs, w, "tb1", "/tb1", START, "--sdk", connect=router)
    driver(procs, w, "L", "/tb1", "--ros-endpoint", router)
    agent(procs, w, "L", START, None)
    up(procs, w, ["L", "driver-L"])
    w.send_path("L", circle())
    tracking(procs, w, ["L"])
    t0 = time.time_ns()
    w.wait(lambda: time.time_ns() > t0 + 4 * NS, 8.0, "4 s of tracking")
    late = [r.message for r in w.truth["L"] if r.recv_ns > t0]
    assert len(late) > 100
    worst = max(off_circle(p.x, p.y) for p in late)
    assert worst < 0.05, f"{worst:.3f} m off the circle"
    moving = [c for c in cmds(trace) if c["recv_ns"] > t0]
    assert moving and all(0.0 < c["v"] <= 0.22 + 1e-9 for c in moving[-20:]), moving[-3:]
    assert w.status["driver-L"][-1].message.rejected == {}


def test_a_leader_on_a_base_behind_zenoh_bridge_ros2dds_keys(rig: tuple[Procs, Watcher]) -> None:
    """``--bridge dds``: keys are the topic names alone, no attachment, no graph tokens."""
    procs, w = rig
    trace = turtlebot(procs, w, "tb1", "/tb1", START, "--dds")
    driver(procs, w, "L", "/tb1", "--bridge", "dds")
    agent(procs, w, "L", START, None)
    up(procs, w, ["L", "driver-L"])
    w.send_path("L", circle())
    tracking(procs, w, ["L"])
    got = cmds(trace)
    assert got and all(c["seq"] is None for c in got)  # no attachment
    assert got[-1]["v"] > 0, got[-3:]
    graph = w.bus.watch_alive("@ros2_lv/**")
    assert not any("convoy_L" in t for t in graph.alive())


def test_estop_brings_a_zero_twist_to_the_base_within_100ms(rig: tuple[Procs, Watcher]) -> None:
    procs, w = rig
    trace = _leader_rig(procs, w)
    stamped = w.bus.publish(keys.estop_key(w.fleet), EStop(reason="test", estop_id=5), QoS.COMMAND)
    estop_ns = stamped.header.stamp_ns

    def zero_after() -> dict[str, float] | None:
        return next(
            (
                c
                for c in cmds(trace)
                if c["recv_ns"] >= estop_ns and c["v"] == 0.0 and c["w"] == 0.0
            ),
            None,
        )

    wait_until(lambda: zero_after() is not None, 5.0, "a zero Twist at the base")
    zero = zero_after()
    assert zero is not None
    latency = (zero["recv_ns"] - estop_ns) / NS
    assert latency < 0.100, f"zero Twist {latency * 1000:.1f} ms after the e-stop"
    # nothing but zero reaches the base while stopped, and zero keeps coming
    later = estop_ns + int(1.6 * NS)
    wait_until(lambda: time.time_ns() > later, 5.0, "1.6 s stopped")
    after = [c for c in cmds(trace) if c["recv_ns"] > zero["recv_ns"]]
    assert after and all(c["v"] == 0.0 and c["w"] == 0.0 for c in after), after[:5]
    assert len(after) >= 2, "the zero Twist is repeated while stopped"
    w.wait(lambda: w.state("driver-L") == "stopped", 5.0, "the driver to report stopped")


def test_kill9_of_the_driver_stops_the_base_on_its_own_timeout_and_the_agent_holds(
    rig: tuple[Procs, Watcher],
) -> None:
    procs, w = rig
    trace = _leader_rig(procs, w, "--timeout", "0.5")
    kill_ns = procs.kill9("drv-L")

    def timeout_at() -> int | None:
        for line in trace.read_text().splitlines():
            rec = json.loads(line)
            if rec["kind"] == "timeout" and rec["recv_ns"] >= kill_ns:
                return int(rec["recv_ns"])
        return None

    wait_until(lambda: timeout_at() is not None, 5.0, "the base's own cmd_vel timeout")
    last_cmd = max(c["recv_ns"] for c in cmds(trace))
    assert last_cmd <= kill_ns + NS // 10, "nothing commands the base after the kill"
    stop_ns = timeout_at()
    assert stop_ns is not None and (stop_ns - kill_ns) / NS < 0.8
    # the robot really stops (truth from the base stops with the driver, so read the agent)
    w.wait(lambda: w.state("L") == "holding", 5.0, "the leader to hold without feedback")
    assert "no feedback" in w.status["L"][-1].message.detail


def test_a_stopped_driver_leaves_the_base_told_to_stop(rig: tuple[Procs, Watcher]) -> None:
    procs, w = rig
    trace = _leader_rig(
        procs, w, "--timeout", "5"
    )  # the base's own timeout cannot be what stops it
    term_ns = time.time_ns()
    procs.signal("drv-L", signal.SIGTERM)
    assert procs.procs["drv-L"].wait(timeout=10) == 0
    after = [c for c in cmds(trace) if c["recv_ns"] >= term_ns]
    assert after and after[-1]["v"] == 0.0 and after[-1]["w"] == 0.0, after[-3:]
    assert (after[-1]["recv_ns"] - term_ns) / NS < 2.0


def test_missing_wheel_joints_are_a_fault_naming_them(rig: tuple[Procs, Watcher]) -> None:
    procs, w = rig
    turtlebot(procs, w, "tb1", "/tb1", START, "--joint-names", "left,right")
    driver(procs, w, "L", "/tb1", "--silence", "0.5")
    w.wait(lambda: w.state("driver-L") == "fault", 15.0, "the driver's fault")
    detail = w.status["driver-L"][-1].message.detail
    assert "wheel_left_joint" in detail and "wheel_right_joint" in detail, detail
    assert "left, right" in detail, detail


def test_bad_flags_exit_2_before_anything_opens() -> None:
    for args, flag in (
        (["--namespace", "/t b"], "--namespace"),
        (["--domain", "300"], "--domain"),
        (["--ticks-per-rev", "0"], "--ticks-per-rev"),
        (["--model", "roomba"], "--model"),
        (["--ros-endpoint", "nowhere"], "--ros-endpoint"),
        (["--bridge-prefix", "a b"], "--bridge-prefix"),
    ):
        res = run_convoy("ros2", "--robot", "L", *args, timeout=30.0)
        assert res.returncode == 2, (args, res.stderr)
        assert flag in res.stderr.strip().splitlines()[-1], res.stderr
        assert "Traceback" not in res.stderr


POSE_STAMPED_HASH = "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
PATH_HASH = "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"


def test_ground_ros2_shows_the_convoy_to_a_ros2_subscriber(rig: tuple[Procs, Watcher]) -> None:
    """A plain zenoh + rosbags subscriber (no convoy ROS code) sees the path, poses and truth
    on rmw_zenoh's keys with rmw_zenoh's attachment, and the export's graph tokens."""
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    procs, w = rig
    ts = get_typestore(Stores.ROS2_JAZZY)
    got: dict[str, list[tuple[object, bytes | None]]] = {}
    lock = threading.Lock()

    def on(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        att = sample.attachment
        with lock:
            got.setdefault(key, []).append(
                (sample.payload.to_bytes(), None if att is None else att.to_bytes())
            )

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps([w.endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    path_key = f"0/convoy/path/nav_msgs::msg::dds_::Path_/{PATH_HASH}"
    pose_key = f"0/convoy/L/pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_STAMPED_HASH}"
    truth_key = f"0/convoy/L/truth/geometry_msgs::msg::dds_::PoseStamped_/{POSE_STAMPED_HASH}"
    with zenoh.open(conf) as session:
        subs = [
            session.declare_subscriber(k, zenoh.handlers.Callback(on))
            for k in (path_key, pose_key, truth_key)
        ]
        procs.spawn("export", "ground", "ros2", "--fleet", w.fleet, *w.connect_args())
        agent(procs, w, "L", START, None)
        up(procs, w, ["L"])
        w.send_path("L", circle())
        procs.spawn(
            "sim", "sim", "--fleet", w.fleet, *w.connect_args(), "--robot", f"L@{pose_arg(START)}"
        )

        def seen() -> bool:
            procs.check_running()
            with lock:
                return all(len(got.get(k, [])) >= 3 for k in (path_key, pose_key, truth_key))

        wait_until(seen, 20.0, "path, pose and truth on the ROS 2 keys")
        tokens = [
            str(r.ok.key_expr)
            for r in session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
            if r.ok
        ]
        for s in subs:
            s.undeclare()  # type: ignore[no-untyped-call]
    with lock:
        payload, att = got[pose_key][-1]
        path_payload, _ = got[path_key][-1]
    assert isinstance(payload, bytes) and payload[:4] == b"\x00\x01\x00\x00"
    pose: Any = ts.deserialize_cdr(payload, "geometry_msgs/msg/PoseStamped")
    assert pose.header.frame_id == "map"
    assert att is not None and len(att) == 33 and att[16] == 0x10
    assert int.from_bytes(att[8:16], "little") > 1_700_000_000 * NS  # a wall-clock source stamp
    assert isinstance(path_payload, bytes)
    path: Any = ts.deserialize_cdr(path_payload, "nav_msgs/msg/Path")
    assert len(path.poses) > 100 and path.header.frame_id == "map"
    xs = [p.pose.position.x for p in path.poses]
    assert min(xs) == pytest.approx(-2.0, abs=0.02) and max(xs) == pytest.approx(0.0, abs=0.02)
    node = [t for t in tokens if t.endswith("/NN/%/%/convoy_ground")]
    assert len(node) == 1, tokens
    assert any(
        t.split("/")[5] == "MP"
        and t.endswith(
            f"/%convoy%L%pose/geometry_msgs::msg::dds_::PoseStamped_/{POSE_STAMPED_HASH}/::,:,:,:,,"
        )
        for t in tokens
    ), tokens
