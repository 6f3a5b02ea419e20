"""rmw_zenoh's wire: golden type hashes, exact keys and tokens, the attachment, the CDR bytes.

The hashes are ROS 2's own (REP 2011, as ``ros2 interface`` and rmw_zenoh compute them), written
here as literals; the CDR bytes are built by hand with ``struct`` from the CDR rules (4-byte
encapsulation header, little-endian, primitives aligned to their size from the header's end).
"""

from __future__ import annotations

import math
import struct
import threading
from collections.abc import Callable

import pytest
from convoy.protocol import rmw_zenoh as rz
from convoy.protocol import ros2_types as rt
from convoy.protocol.errors import ConfigError

GOLDEN = {
    "geometry_msgs/msg/Twist": (
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
    ),
    "geometry_msgs/msg/TwistStamped": (
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
    ),
    "nav_msgs/msg/Odometry": (
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
    ),
    "sensor_msgs/msg/Imu": (
        "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b"
    ),
    "sensor_msgs/msg/JointState": (
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e"
    ),
    "nav_msgs/msg/Path": (
        "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b"
    ),
    "geometry_msgs/msg/PoseStamped": (
        "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8"
    ),
    "std_msgs/msg/String": (
        "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"
    ),
}
TWIST_HASH = GOLDEN["geometry_msgs/msg/Twist"]


@pytest.mark.parametrize("type_name", sorted(GOLDEN))
def test_type_hash_is_ros2s_golden_value(type_name: str) -> None:
    assert rt.rihs01(type_name) == GOLDEN[type_name]


def test_the_sdk_trap_hash_is_not_what_we_compute() -> None:
    # zenoh-ros2-sdk 0.1.8 computes Twist as RIHS01_1ff2d4e9... from a definition text
    assert not rt.rihs01("geometry_msgs/msg/Twist").startswith("RIHS01_1ff2d4e9")


@pytest.mark.parametrize(
    ("domain", "ns", "topic", "type_name", "key"),
    [
        (
            0,
            "/tb1",
            "cmd_vel",
            "geometry_msgs/msg/Twist",
            f"0/tb1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}",
        ),
        (
            42,
            "tb1/",
            "joint_states",
            "sensor_msgs/msg/JointState",
            "42/tb1/joint_states/sensor_msgs::msg::dds_::JointState_/"
            + GOLDEN["sensor_msgs/msg/JointState"],
        ),
        (
            0,
            "/",
            "odom",
            "nav_msgs/msg/Odometry",
            "0/odom/nav_msgs::msg::dds_::Odometry_/" + GOLDEN["nav_msgs/msg/Odometry"],
        ),
        (
            7,
            "/robots/a",
            "/convoy/path",
            "nav_msgs/msg/Path",
            "7/convoy/path/nav_msgs::msg::dds_::Path_/" + GOLDEN["nav_msgs/msg/Path"],
        ),
    ],
)
def test_data_keys_are_exactly_rmw_zenohs(
    domain: int, ns: str, topic: str, type_name: str, key: str
) -> None:
    assert rz.topic_key(domain, rz.qualify(ns, topic), type_name) == key


def test_bridge_keys_are_the_topic_without_its_slash_under_an_optional_prefix() -> None:
    assert rz.bridge_key("/tb1/cmd_vel") == "tb1/cmd_vel"
    assert rz.bridge_key("/tb1/cmd_vel", "robot7") == "robot7/tb1/cmd_vel"
    assert rz.bridge_key("/odom", "/a/b/") == "a/b/odom"


@pytest.mark.parametrize(
    ("ns", "topic", "why"),
    [
        ("/tb1", "", "non-empty"),
        ("/tb1", "~/x", "private"),
        ("/tb 1", "cmd_vel", "ROS name token"),
        ("/tb1", "cmd//vel", "ROS name token"),
        ("/tb1", "2cmd", "ROS name token"),
        ("/tb1", "cmd_vel/", "does not end"),
        ("/tb*", "cmd_vel", "ROS name token"),
    ],
)
def test_bad_names_are_refused_naming_the_rule(ns: str, topic: str, why: str) -> None:
    with pytest.raises(ConfigError, match=why):
        rz.qualify(ns, topic)


def test_bad_domain_and_type_are_refused() -> None:
    with pytest.raises(ConfigError, match=r"0\.\.232"):
        rz.topic_key(233, "/x", "std_msgs/msg/String")
    with pytest.raises(ConfigError, match="pkg"):
        rz.dds_type_name("Twist")
    with pytest.raises(ConfigError, match="unknown ROS 2 message type"):
        rz.topic_key(0, "/x", "geometry_msgs/msg/Nope")


ZID = "b9b181951d706e9162ad8c9205879f90"


def test_liveliness_tokens_are_exactly_rmw_zenohs() -> None:
    assert rz.node_token(0, ZID, 0, "/tb1", "convoy_tb1") == (
        f"@ros2_lv/0/{ZID}/0/0/NN/%/%tb1/convoy_tb1"
    )
    assert rz.node_token(3, ZID, 2, "/", "n") == f"@ros2_lv/3/{ZID}/2/2/NN/%/%/n"
    assert rz.endpoint_token(
        "MP", 0, ZID, 0, 1, "/tb1", "convoy_tb1", "/tb1/cmd_vel", "geometry_msgs/msg/Twist"
    ) == (
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%tb1/convoy_tb1/%tb1%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/::,:,:,:,,"
    )
    imu = rz.endpoint_token(
        "MS", 0, ZID, 0, 2, "/tb1", "convoy_tb1", "/tb1/imu", "sensor_msgs/msg/Imu", rz.SENSOR_QOS
    )
    assert imu.split("/")[5] == "MS"
    assert imu.endswith(
        "/%tb1%imu/sensor_msgs::msg::dds_::Imu_/" + GOLDEN["sensor_msgs/msg/Imu"] + "/2::,5:,:,:,,"
    )
    with pytest.raises(ConfigError, match="node name"):
        rz.node_token(0, ZID, 0, "/", "a/b")


def test_attachment_is_33_bytes_seq_stamp_0x10_gid() -> None:
    gid = bytes(range(16))
    data = rz.Attachment(5, 1_700_000_000_123_456_789, gid).encode()
    assert len(data) == 33 == rz.ATTACHMENT_LEN
    assert data[:8] == (5).to_bytes(8, "little", signed=True)
    assert data[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little", signed=True)
    assert data[16] == 0x10
    assert data[17:] == gid
    assert rz.Attachment.decode(data) == rz.Attachment(5, 1_700_000_000_123_456_789, gid)
    with pytest.raises(ValueError, match="33"):
        rz.Attachment.decode(data[:-1])
    with pytest.raises(ValueError, match="GID length"):
        rz.Attachment.decode(data[:16] + b"\x0f" + data[17:])
    with pytest.raises(ValueError, match="16 bytes"):
        rz.Attachment(1, 1, b"short").encode()


def _vec(x: float, y: float, z: float) -> object:
    return rt.make("geometry_msgs/msg/Vector3", x=x, y=y, z=z)


def test_twist_cdr_bytes() -> None:
    msg = rt.make(
        "geometry_msgs/msg/Twist", linear=_vec(0.1, 0.0, 0.0), angular=_vec(0.0, 0.0, -0.5)
    )
    data = rt.cdr_encode(msg, "geometry_msgs/msg/Twist")
    assert data == b"\x00\x01\x00\x00" + struct.pack("<6d", 0.1, 0, 0, 0, 0, -0.5)
    assert len(data) == 52


def test_twist_stamped_cdr_bytes() -> None:
    header = rt.make(
        "std_msgs/msg/Header",
        stamp=rt.make("builtin_interfaces/msg/Time", sec=12, nanosec=345),
        frame_id="base_link",
    )
    twist = rt.make(
        "geometry_msgs/msg/Twist", linear=_vec(0.2, 0.0, 0.0), angular=_vec(0.0, 0.0, 1.0)
    )
    msg = rt.make("geometry_msgs/msg/TwistStamped", header=header, twist=twist)
    data = rt.cdr_encode(msg, "geometry_msgs/msg/TwistStamped")
    # header: sec int32, nanosec uint32, frame_id (uint32 length with NUL, bytes, NUL), then the
    # doubles aligned to 8 from the end of the encapsulation header
    body = struct.pack("<iI", 12, 345) + struct.pack("<I", 10) + b"base_link\x00"
    body += b"\x00" * (-len(body) % 8)
    body += struct.pack("<6d", 0.2, 0, 0, 0, 0, 1.0)
    assert data == b"\x00\x01\x00\x00" + body


def test_joint_state_cdr_round_trip_and_bytes() -> None:
    header = rt.make(
        "std_msgs/msg/Header",
        stamp=rt.make("builtin_interfaces/msg/Time", sec=1, nanosec=2),
        frame_id="",
    )
    import numpy as np

    # ros2_types.make's own first parameter is called name, so JointState's name field goes to
    # the store's class directly
    msg = rt.typestore().types["sensor_msgs/msg/JointState"](
        header=header,
        name=["wheel_left_joint", "wheel_right_joint"],
        position=np.array([1.5, -2.0]),
        velocity=np.array([0.0, 0.0]),
        effort=np.array([], dtype=np.float64),
    )
    data = rt.cdr_encode(msg, "sensor_msgs/msg/JointState")
    body = struct.pack("<iI", 1, 2) + struct.pack("<I", 1) + b"\x00"
    body += b"\x00" * (-len(body) % 4) + struct.pack("<I", 2)
    for n in (b"wheel_left_joint", b"wheel_right_joint"):
        body += b"\x00" * (-len(body) % 4) + struct.pack("<I", len(n) + 1) + n + b"\x00"
    body += b"\x00" * (-len(body) % 4) + struct.pack("<I", 2)
    body += b"\x00" * (-len(body) % 8) + struct.pack("<2d", 1.5, -2.0)
    body += struct.pack("<I", 2) + b"\x00" * (-(len(body) + 4) % 8) + struct.pack("<2d", 0, 0)
    body += struct.pack("<I", 0)
    assert data == b"\x00\x01\x00\x00" + body
    back = rt.cdr_decode(data, "sensor_msgs/msg/JointState")
    assert list(back.name) == ["wheel_left_joint", "wheel_right_joint"]
    assert list(back.position) == [1.5, -2.0]


# --- a node on an in-memory transport ------------------------------------------------------------


class _Handle:
    def __init__(self, close: Callable[[], None]) -> None:
        self._close = close

    def close(self) -> None:
        self._close()


class MemoryRaw:
    """Exact-key delivery in the calling thread; tokens as a set."""

    def __init__(self) -> None:
        self.wakeup = threading.Event()
        self.tokens: set[str] = set()
        self.subs: dict[str, list[Callable[[str, bytes, bytes | None], None]]] = {}
        self.puts: list[tuple[str, bytes, bytes | None]] = []

    def zid(self) -> str:
        return ZID

    def raw_publisher(self, key: str, *, reliable: bool = True) -> rz.RawPublisher:
        raw = self

        class Pub:
            def put(self, payload: bytes, attachment: bytes | None = None) -> None:
                raw.puts.append((key, payload, attachment))
                for cb in raw.subs.get(key, []):
                    cb(key, payload, attachment)

        return Pub()

    def raw_subscribe(
        self, key_expr: str, on_sample: Callable[[str, bytes, bytes | None], None]
    ) -> rz.RawToken:
        self.subs.setdefault(key_expr, []).append(on_sample)
        return _Handle(lambda: self.subs[key_expr].remove(on_sample))

    def declare_token(self, key: str) -> rz.RawToken:
        self.tokens.add(key)
        return _Handle(lambda: self.tokens.discard(key))


def test_node_declares_its_tokens_and_publishes_with_the_attachment() -> None:
    raw = MemoryRaw()
    node = rz.RosNode(raw, "convoy_tb1", "/tb1", domain=0)
    pub = node.publisher("cmd_vel", "geometry_msgs/msg/Twist")
    sub = node.subscribe("joint_states", "sensor_msgs/msg/JointState")
    assert raw.tokens == {
        f"@ros2_lv/0/{ZID}/0/0/NN/%/%tb1/convoy_tb1",
        f"@ros2_lv/0/{ZID}/0/1/MP/%/%tb1/convoy_tb1/%tb1%cmd_vel/"
        f"geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}/::,:,:,:,,",
        f"@ros2_lv/0/{ZID}/0/2/MS/%/%tb1/convoy_tb1/%tb1%joint_states/"
        f"sensor_msgs::msg::dds_::JointState_/{GOLDEN['sensor_msgs/msg/JointState']}/::,:,:,:,,",
    }
    msg = rt.make(
        "geometry_msgs/msg/Twist", linear=_vec(0.1, 0.0, 0.0), angular=_vec(0.0, 0.0, 0.0)
    )
    pub.publish(msg, stamp_ns=99)
    pub.publish(msg, stamp_ns=100)
    (k1, p1, a1), (_, _, a2) = raw.puts
    assert k1 == f"0/tb1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{TWIST_HASH}"
    assert p1[:4] == b"\x00\x01\x00\x00"
    assert a1 is not None and a2 is not None
    assert rz.Attachment.decode(a1) == rz.Attachment(1, 99, rz.gid_of(pub.token or ""))
    assert rz.Attachment.decode(a2).seq == 2
    assert sub.key.startswith("0/tb1/joint_states/")
    node.close()
    assert raw.tokens == set()
    assert raw.subs[sub.key] == []


def test_subscription_counts_and_drops_garbage_and_keeps_good_messages() -> None:
    raw = MemoryRaw()
    node = rz.RosNode(raw, "n", "/tb1")
    sub = node.subscribe("cmd_vel", "geometry_msgs/msg/Twist")
    good = rt.cdr_encode(
        rt.make("geometry_msgs/msg/Twist", linear=_vec(1.0, 0.0, 0.0), angular=_vec(0.0, 0.0, 2.0)),
        "geometry_msgs/msg/Twist",
    )
    sub.on_sample(sub.key, b"\x00\x01\x00\x00\x01", None)
    sub.on_sample(sub.key, good, b"short")
    sub.on_sample(sub.key, good, rz.Attachment(3, 4, bytes(16)).encode())
    got = sub.drain()
    assert [r.message.angular.z for r in got] == [2.0, 2.0]
    assert got[0].attachment is None and got[1].attachment == rz.Attachment(3, 4, bytes(16))
    assert node.rejected() == {"ros_cdr": 1, "ros_attachment": 1}


def test_dds_style_has_bridge_keys_no_tokens_no_attachment() -> None:
    raw = MemoryRaw()
    node = rz.RosNode(raw, "n", "/tb1", style="dds", bridge_prefix="site")
    pub = node.publisher("cmd_vel", "geometry_msgs/msg/Twist")
    sub = node.subscribe("odom", "nav_msgs/msg/Odometry")
    assert raw.tokens == set()
    assert pub.key == "site/tb1/cmd_vel" and sub.key == "site/tb1/odom"
    pub.publish(
        rt.make("geometry_msgs/msg/Twist", linear=_vec(0.0, 0.0, 0.0), angular=_vec(0.0, 0.0, 0.0))
    )
    assert raw.puts[0][2] is None
    assert math.isfinite(len(raw.puts[0][1]))


# --- the driver (convoy ros2) on the in-memory bus and an in-memory ROS transport ---------------

FLEET = "f"


def _time(ns: int) -> object:
    return rt.make(
        "builtin_interfaces/msg/Time", sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
    )


def _joint_state(ns: int, names: list[str], pos: list[float]) -> object:
    import numpy as np

    header = rt.make("std_msgs/msg/Header", stamp=_time(ns), frame_id="")
    return rt.typestore().types["sensor_msgs/msg/JointState"](
        header=header,
        name=names,
        position=np.array(pos, dtype=np.float64),
        velocity=np.array([], dtype=np.float64),
        effort=np.array([], dtype=np.float64),
    )


def _imu(yaw: float) -> object:
    import numpy as np

    q = rt.make(
        "geometry_msgs/msg/Quaternion", x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)
    )
    return rt.make(
        "sensor_msgs/msg/Imu",
        header=rt.make("std_msgs/msg/Header", stamp=_time(1), frame_id="imu_link"),
        orientation=q,
        orientation_covariance=np.zeros(9),
        angular_velocity=_vec(0.0, 0.0, 0.0),
        angular_velocity_covariance=np.zeros(9),
        linear_acceleration=_vec(0.0, 0.0, 0.0),
        linear_acceleration_covariance=np.zeros(9),
    )


class DriverRig:
    def __init__(self, **kw: object) -> None:
        from convoy.agents.nodes.ros2_driver import MODELS, Ros2Driver, model_spec
        from convoy.agents.runtime.session import AgentContext
        from convoy.protocol.memory import MemoryNetwork

        self.net = MemoryNetwork()
        self.agent = self.net.bus("L")
        self.raw = MemoryRaw()
        ctx = AgentContext(self.net.bus("driver-L"), FLEET, "robot", "driver-L")
        self.spec = model_spec(MODELS["burger"], 4096)
        node = rz.RosNode(self.raw, "convoy_L", "/tb1")
        self.driver = Ros2Driver(ctx, "L", node, self.spec, max_turn=2.84, **kw)  # type: ignore[arg-type]
        self.base = rz.RosNode(self.raw, "base", "/tb1")
        self.joints = self.base.publisher("joint_states", "sensor_msgs/msg/JointState")
        self.imu = self.base.publisher("imu", "sensor_msgs/msg/Imu")
        self.cmd_vel = self.base.subscribe("cmd_vel", "geometry_msgs/msg/Twist", maxlen=1000)

    def twists(self) -> list[tuple[float, float]]:
        return [(r.message.linear.x, r.message.angular.z) for r in self.cmd_vel.drain()]


def test_driver_turns_joint_states_into_encoder_counts_with_the_imu_heading() -> None:
    from convoy.protocol import keys
    from convoy.protocol.messages import EncoderFeedback

    rig = DriverRig(imu_yaw_offset=math.pi / 2)
    enc = rig.agent.subscribe(keys.encoder_key(FLEET, "L"), EncoderFeedback, mode="queue")
    rig.imu.publish(_imu(0.25))
    t0 = 1_700_000_000 * 1_000_000_000
    rig.joints.publish(_joint_state(t0, ["wheel_right_joint", "wheel_left_joint"], [-0.5, 1.0]))
    rig.joints.publish(
        _joint_state(t0 + 20_000_000, ["wheel_right_joint", "wheel_left_joint"], [-0.4, 1.1])
    )
    rig.driver.poll()
    got = [r.message for r in enc.drain()]
    assert [(e.left_ticks, e.right_ticks) for e in got] == [
        (math.floor(1.0 * 4096 / (2 * math.pi)), math.floor(-0.5 * 4096 / (2 * math.pi))),
        (math.floor(1.1 * 4096 / (2 * math.pi)), math.floor(-0.4 * 4096 / (2 * math.pi))),
    ]
    assert got[0].left_ticks == 651 and got[0].right_ticks == -326
    assert [e.robot_time for e in got] == [0.0, pytest.approx(0.02)]
    assert got[0].heading == pytest.approx(0.25 + math.pi / 2)
    assert got[0].ticks_per_rev == 4096 and [e.step for e in got] == [0, 1]
    assert got[1].left_speed == pytest.approx(
        (got[1].left_ticks - got[0].left_ticks) * 2 * math.pi / 4096 / 0.02
    )


def test_driver_sends_v_and_w_from_the_wheels_and_zero_when_the_ttl_lapses() -> None:
    import time

    from convoy.protocol import keys
    from convoy.protocol.messages import WheelCommand

    rig = DriverRig(stop_period=0.05)
    rig.driver.poll()
    assert rig.twists() == [(0.0, 0.0)]  # the first pass finds no command: stopped
    rig.agent.publish(keys.cmd_key(FLEET, "L"), WheelCommand(left=2.0, right=4.0, ttl=0.1))
    rig.driver.poll()
    ((v, w),) = rig.twists()
    assert v == pytest.approx(0.033 * (4.0 + 2.0) / 2)
    assert w == pytest.approx(0.033 * (4.0 - 2.0) / (2 * 0.080))
    deadline = time.monotonic() + 2.0
    seen: list[tuple[float, float]] = []
    while len(seen) < 3 and time.monotonic() < deadline:
        rig.driver.poll()
        seen += rig.twists()
        time.sleep(0.005)  # polling the loop, as its own wait would
    assert seen[:3] == [(0.0, 0.0)] * 3  # the lapse, then zero repeated while stopped


def test_driver_caps_the_turn_rate_keeping_the_arc() -> None:
    from convoy.agents.nodes.ros2_driver import MODELS, model_spec, twist_for

    spec = model_spec(MODELS["burger"], 4096)
    v, w = twist_for(spec, 1.0, -5.0, 5.0)  # a spin on the spot beyond 1 rad/s
    assert v == pytest.approx(0.0) and w == pytest.approx(1.0)
    v, w = twist_for(spec, 0.5, 3.0, 6.0)
    v0, w0 = 0.033 * 9 / 2, 0.033 * 3 / 0.16
    assert w0 > 0.5 and w == pytest.approx(0.5) and v / w == pytest.approx(v0 / w0)
    v, w = twist_for(spec, 10.0, 100.0, 100.0)  # beyond the wheel limit: 0.22 m/s
    assert v == pytest.approx(0.22) and w == pytest.approx(0.0)


def test_driver_estop_sends_zero_at_once_and_ignores_commands() -> None:
    from convoy.protocol import keys
    from convoy.protocol.bus import QoS
    from convoy.protocol.messages import EStop, WheelCommand

    rig = DriverRig()
    rig.agent.publish(keys.cmd_key(FLEET, "L"), WheelCommand(left=2.0, right=2.0, ttl=0.3))
    rig.driver.poll()
    rig.twists()
    rig.agent.publish(keys.estop_key(FLEET), EStop(reason="t", estop_id=3), QoS.COMMAND)
    rig.agent.publish(keys.cmd_key(FLEET, "L"), WheelCommand(left=2.0, right=2.0, ttl=0.3))
    rig.driver.poll()
    assert rig.twists() == [(0.0, 0.0)]
    assert rig.driver.counts["cmd_during_estop"] == 1


def test_driver_fault_names_the_joints_that_never_came() -> None:
    import time

    rig = DriverRig(silence=0.01)
    rig.joints.publish(_joint_state(5, ["left", "right"], [0.0, 0.0]))
    time.sleep(0.02)  # past the silence the fault is judged on
    rig.driver.poll()
    detail = rig.driver.fault_detail(time.monotonic_ns())
    assert detail == "joint_states has no wheel_left_joint, wheel_right_joint (names: left, right)"
    assert rig.driver.status.state == "fault"
