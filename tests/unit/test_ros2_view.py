"""The ROS 2 view of convoy's messages: topics, types, fields, stamps, and CDR that a third-party
decoder (mcap_ros2's, built from the definition text alone) reads back."""

from __future__ import annotations

import json
import math
from typing import Any

import pytest
from convoy.agents.runtime import ros2_view as rv
from convoy.protocol import ros2_types
from convoy.protocol.messages import (
    EStop,
    Header,
    Message,
    Path,
    Pose,
    Resume,
    Status,
    WheelCommand,
)
from convoy.protocol.robot import RobotSpec

pytest.importorskip("rosbags")
from mcap_ros2._dynamic import generate_dynamic

SPEC = RobotSpec(wheel_radius=0.033, half_track=0.08)
STAMP = 1_766_000_000_123_456_789
H = Header(source="L", epoch=7, seq=3, stamp_ns=STAMP)


def _decode(sample: rv.Ros2Sample) -> Any:
    """The sample's CDR decoded by mcap_ros2 from the ros2msg definition only."""
    decoders = generate_dynamic(sample.type, ros2_types.msgdef(sample.type))
    return decoders[sample.type](sample.cdr())


def _one(stream: str, msg: Message, robot: str = "L") -> list[rv.Ros2Sample]:
    return rv.Ros2View(SPEC).samples(stream, robot, msg)


def test_topics_and_types_table() -> None:
    assert rv.robot_topic("F1", "pose") == "/convoy/F1/pose"
    assert rv.robot_topic("F1", "truth") == "/convoy/F1/truth"
    assert rv.robot_topic("F1", "cmd_vel") == "/convoy/F1/cmd_vel"
    assert rv.base_link("F1") == "F1/base_link"
    assert rv.PATH_TOPIC == "/convoy/path"
    assert rv.TF_TOPIC == "/tf"
    assert rv.DIAGNOSTICS_TOPIC == "/diagnostics"
    assert rv.ESTOP_TOPIC == "/convoy/estop"
    with pytest.raises(ValueError, match="no per-robot topic 'cmd'"):
        rv.robot_topic("F1", "cmd")
    for t in rv.TYPES:
        assert ros2_types.rihs01(t).startswith("RIHS01_")


@pytest.mark.parametrize(
    ("robot", "token"),
    [("L", "L"), ("F1", "F1"), ("robot_2", "robot_2"), ("F-1", "id_462d31"), ("1a", "id_3161")],
)
def test_robot_ids_become_ros_name_tokens(robot: str, token: str) -> None:
    assert rv.ros_token(robot) == token
    assert rv.robot_topic(robot, "pose") == f"/convoy/{token}/pose"


def test_estimate_is_a_pose_stamped_and_a_transform() -> None:
    pose = Pose(x=1.5, y=-2.25, theta=0.75, step=4, robot_time=0.08, header=H)
    out = _one("pose", pose)
    assert [(s.topic, s.type) for s in out] == [
        ("/convoy/L/pose", "geometry_msgs/msg/PoseStamped"),
        ("/tf", "tf2_msgs/msg/TFMessage"),
    ]
    ps = _decode(out[0])
    assert (ps.header.stamp.sec, ps.header.stamp.nanosec) == (1_766_000_000, 123_456_789)
    assert ps.header.frame_id == "map"
    assert (ps.pose.position.x, ps.pose.position.y, ps.pose.position.z) == (1.5, -2.25, 0.0)
    q = ps.pose.orientation
    assert 2 * math.atan2(q.z, q.w) == pytest.approx(0.75, abs=1e-15)
    tf = _decode(out[1]).transforms
    assert len(tf) == 1
    assert (tf[0].header.frame_id, tf[0].child_frame_id) == ("map", "L/base_link")
    assert (tf[0].transform.translation.x, tf[0].transform.translation.y) == (1.5, -2.25)
    assert all(s.stamp_ns == STAMP for s in out)


def test_truth_carries_its_robot_clock_and_step_beside_it() -> None:
    pose = Pose(x=0.1, y=0.2, theta=-3.0, step=1234, robot_time=24.68, header=H)
    out = _one("truth", pose, "F2")
    assert [s.topic for s in out] == ["/convoy/F2/truth", "/convoy/F2/truth_time"]
    ref = _decode(out[1])
    assert rv.stamp_ns_of(ref.time_ref) == round(24.68 * 1e9)
    assert ref.source == "step 1234"
    assert rv.stamp_ns_of(ref.header.stamp) == STAMP


def test_wheel_command_is_v_and_w_from_the_spec() -> None:
    out = _one("cmd", WheelCommand(left=4.0, right=6.0, header=H))
    assert [(s.topic, s.type) for s in out] == [("/convoy/L/cmd_vel", "geometry_msgs/msg/Twist")]
    tw = _decode(out[0])
    assert tw.linear.x == pytest.approx(0.033 * (6.0 + 4.0) / 2, abs=1e-15)
    assert tw.angular.z == pytest.approx(0.033 * (6.0 - 4.0) / (2 * 0.08), abs=1e-15)
    assert (tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y) == (0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize(("state", "level"), [("tracking", 0), ("holding", 1), ("fault", 2)])
def test_status_is_one_diagnostic_status(state: str, level: int) -> None:
    st = Status(
        role="follower",
        state=state,
        follows="L",
        tracking_error=0.0125,
        rejected={"stale": 3},
        latches=(11, 12),
        detail="why",
        header=H,
    )
    (out,) = _one("status", st, "F1")
    assert (out.topic, out.type) == ("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray")
    (ds,) = _decode(out).status
    assert ds.level == level
    assert (ds.name, ds.hardware_id, ds.message) == ("convoy/F1", "F1", f"{state}: why")
    kv = {v.key: v.value for v in ds.values}
    assert kv["role"] == "follower" and kv["follows"] == "L" and kv["state"] == state
    assert float(kv["tracking_error_m"]) == 0.0125
    assert kv["rejected.stale"] == "3" and kv["latches"] == "11 12"


def test_path_is_its_reference_sampled_along_it() -> None:
    path = Path(path_id=9, shape="line", size=2.0, speed=0.2, start_theta=0.0, header=H)
    (out,) = _one("path", path)
    assert (out.topic, out.type) == ("/convoy/path", "nav_msgs/msg/Path")
    msg = _decode(out)
    assert msg.header.frame_id == "map" and len(msg.poses) == rv.PATH_POINTS
    xs = [p.pose.position.x for p in msg.poses]
    assert xs[0] == pytest.approx(0.0) and xs[-1] == pytest.approx(2.0)
    assert all(p.pose.position.y == pytest.approx(0.0, abs=1e-12) for p in msg.poses)


def test_an_infeasible_path_is_an_empty_one() -> None:
    path = Path(path_id=9, shape="line", size=2.0, speed=50.0, header=H)
    (out,) = _one("path", path)
    assert _decode(out).poses == []


def test_estop_and_resume_are_json_strings() -> None:
    (stop,) = _one("estop", EStop(reason="operator", estop_id=42, header=H))
    (res,) = _one("estop", Resume(reason="ok", clears=(42, 43), header=H))
    assert (stop.topic, stop.type) == ("/convoy/estop", "std_msgs/msg/String")
    assert json.loads(_decode(stop).data) == {
        "kind": "estop",
        "source": "L",
        "reason": "operator",
        "estop_id": 42,
    }
    assert json.loads(_decode(res).data)["clears"] == [42, 43]


def test_unmapped_streams_give_nothing() -> None:
    assert _one("encoder", Pose(x=0, y=0, theta=0, header=H)) == []
    assert _one("pose", WheelCommand(left=0, right=0, header=H)) == []


def test_rosbags_reads_the_same_cdr_back() -> None:
    (out,) = _one("cmd", WheelCommand(left=1.0, right=-1.0, header=H))
    tw = ros2_types.cdr_decode(out.cdr(), out.type)
    assert tw.linear.x == 0.0 and tw.angular.z == pytest.approx(-0.033 / 0.08)
