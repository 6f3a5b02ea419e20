"""An emulated TurtleBot 3 on rmw_zenoh, written apart from convoy's ROS 2 code: the peer that
``convoy ros2`` is tested against.

It speaks the rmw_zenoh wire through plain zenoh-python and rosbags (its own key strings, its own
attachment packing, ROS 2's golden type hashes as literals; nothing from convoy.protocol's ROS 2
modules), and is moved by convoy.sim's physics (:class:`convoy.sim.world.World`, one robot).

As the real base does, it subscribes to ``<ns>/cmd_vel`` (Twist, and TwistStamped: it takes
whichever comes) and publishes at ``--rate`` Hz ``<ns>/joint_states`` (wheel angles and speeds),
``<ns>/imu`` (yaw from the plant's compass, counted from the start heading as a gyro-integrated
IMU's is) and ``<ns>/odom`` (its own dead reckoning from the wheels, from (0, 0, 0)); also
``<ns>/ground_truth`` (Odometry, the true pose in the world frame, as a Gazebo plugin would).
Its own cmd_vel timeout (``--timeout``) stops the wheels when commands stop coming.

``--trace FILE`` writes JSON lines: every cmd_vel received (``recv_ns`` wall clock, v, w, the
attachment's seq and source stamp) and every timeout, so a test reads timings from the run's own
stamps. Prints ``turtlebot ready`` once its subscriptions and publishers are declared.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import signal
import struct
import sys
import threading
import time
import uuid
from typing import IO, Any

import numpy as np
import zenoh
from convoy.protocol.robot import RobotSpec
from convoy.sim.noise import load_profile
from convoy.sim.world import World
from rosbags.typesys import Stores, get_typestore

HASH = {
    "geometry_msgs/msg/Twist":
        "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/TwistStamped":
        "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    "nav_msgs/msg/Odometry":
        "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "sensor_msgs/msg/Imu":
        "RIHS01_7d9a00ff131080897a5ec7e26e315954b8eae3353c3f995c55faf71574000b5b",
    "sensor_msgs/msg/JointState":
        "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
}  # fmt: skip
#: TurtleBot 3 models (ROBOTIS): wheel radius, wheel separation, max linear speed.
BASES = {"burger": (0.033, 0.160, 0.22), "waffle": (0.033, 0.287, 0.26)}
NS = 1_000_000_000


def key_of(domain: int, topic: str, ros_type: str) -> str:
    pkg, _, name = ros_type.split("/")
    return f"{domain}/{topic.strip('/')}/{pkg}::msg::dds_::{name}_/{HASH[ros_type]}"


class Base:
    def __init__(self, a: argparse.Namespace) -> None:
        self.a = a
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.T = self.ts.types
        r, sep, vmax = BASES[a.model]
        self.r, self.half = r, sep / 2.0
        x, y, deg = (float(v) for v in a.start.split(","))
        self.theta0 = math.radians(deg)
        spec = RobotSpec(wheel_radius=r, half_track=sep / 2.0, max_wheel_speed=vmax / r)
        noise = load_profile(a.noise)
        self.world = World(spec, 1, noise, dt=0.01, seed=a.seed, poses=[(x, y, self.theta0)])
        self.odom = [0.0, 0.0, 0.0]
        self.last_phi = (0.0, 0.0)
        self.lock = threading.Lock()
        self.cmd = (0.0, 0.0)
        self.cmd_ns = 0
        self.timed_out = True
        self.trace: IO[str] | None = open(a.trace, "a", buffering=1) if a.trace else None  # noqa: SIM115
        self.gid = uuid.uuid4().bytes
        self.seq: dict[str, int] = {}
        self.stop = threading.Event()

    # -- wire ------------------------------------------------------------------------------------
    def attachment(self, topic: str) -> bytes:
        self.seq[topic] = self.seq.get(topic, 0) + 1
        return struct.pack("<qqB", self.seq[topic], time.time_ns(), 16) + self.gid

    def header(self, now: int, frame: str) -> Any:
        stamp = self.T["builtin_interfaces/msg/Time"](sec=now // NS, nanosec=now % NS)
        return self.T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)

    def on_cmd(self, sample: zenoh.Sample) -> None:
        recv = time.time_ns()
        key = str(sample.key_expr)
        stamped = "TwistStamped_" in key
        try:
            name = "geometry_msgs/msg/TwistStamped" if stamped else "geometry_msgs/msg/Twist"
            msg: Any = self.ts.deserialize_cdr(sample.payload.to_bytes(), name)
        except Exception:
            return
        tw = msg.twist if stamped else msg
        att = sample.attachment
        seq = stamp = None
        if att is not None:
            raw = att.to_bytes()
            if len(raw) == 33:
                seq, stamp = struct.unpack_from("<qq", raw)
        self.command(recv, float(tw.linear.x), float(tw.angular.z), seq, stamp, stamped)

    def command(
        self, recv: int, v: float, w: float, seq: int | None, stamp: int | None, stamped: bool
    ) -> None:
        with self.lock:
            self.cmd, self.cmd_ns, self.timed_out = (v, w), time.monotonic_ns(), False
        self.log(kind="cmd", recv_ns=recv, v=v, w=w, seq=seq, stamp=stamp, stamped=stamped)

    def log(self, **fields: Any) -> None:
        if self.trace is not None:
            self.trace.write(json.dumps(fields) + "\n")

    # -- physics ---------------------------------------------------------------------------------
    def tick(self, dt: float) -> None:
        with self.lock:
            if not self.timed_out and time.monotonic_ns() - self.cmd_ns > self.a.timeout * NS:
                self.timed_out = True
                self.cmd = (0.0, 0.0)
                self.log(kind="timeout", recv_ns=time.time_ns())
            v, w = self.cmd
        self.world.set_command(0, (v - self.half * w) / self.r, (v + self.half * w) / self.r)
        self.world.step(max(1, round(dt / self.world.dt)))
        phi = self.world.wheel_angle[0]
        dl, dr = (phi[0] - self.last_phi[0]) * self.r, (phi[1] - self.last_phi[1]) * self.r
        self.last_phi = (float(phi[0]), float(phi[1]))
        ds, dth = (dl + dr) / 2.0, (dr - dl) / (2.0 * self.half)
        mid = self.odom[2] + dth / 2.0
        self.odom[0] += ds * math.cos(mid)
        self.odom[1] += ds * math.sin(mid)
        self.odom[2] = math.atan2(math.sin(self.odom[2] + dth), math.cos(self.odom[2] + dth))

    def quat(self, yaw: float) -> Any:
        return self.T["geometry_msgs/msg/Quaternion"](
            x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0)
        )

    def odometry(
        self, now: int, frame: str, x: float, y: float, yaw: float, v: float, w: float
    ) -> Any:
        T = self.T
        pose = T["geometry_msgs/msg/PoseWithCovariance"](
            pose=T["geometry_msgs/msg/Pose"](
                position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0), orientation=self.quat(yaw)
            ),
            covariance=np.zeros(36),
        )
        vec = T["geometry_msgs/msg/Vector3"]
        twist = T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](
                linear=vec(x=v, y=0.0, z=0.0), angular=vec(x=0.0, y=0.0, z=w)
            ),
            covariance=np.zeros(36),
        )
        return T["nav_msgs/msg/Odometry"](
            header=self.header(now, frame), child_frame_id="base_footprint", pose=pose, twist=twist
        )

    def messages(self) -> dict[str, tuple[str, Any]]:
        T, wd, now = self.T, self.world, time.time_ns()
        phi, speed = wd.wheel_angle[0], wd.wheel_speed[0]
        joints = T["sensor_msgs/msg/JointState"](
            header=self.header(now, ""),
            name=list(self.a.joint_names.split(",")),
            position=np.array([phi[0], phi[1]], dtype=np.float64),
            velocity=np.array([speed[0], speed[1]], dtype=np.float64),
            effort=np.zeros(0),
        )
        compass = float(wd.compass()[0])
        heading = float(wd.theta[0]) if math.isnan(compass) else compass
        imu = T["sensor_msgs/msg/Imu"](
            header=self.header(now, "imu_link"),
            orientation=self.quat(heading - self.theta0),
            orientation_covariance=np.zeros(9),
            angular_velocity=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=float(wd.w[0])),
            angular_velocity_covariance=np.zeros(9),
            linear_acceleration=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=9.81),
            linear_acceleration_covariance=np.zeros(9),
        )
        v, w = float(wd.v[0]), float(wd.w[0])
        ox, oy, oyaw = self.odom
        odom = self.odometry(now, "odom", ox, oy, oyaw, v, w)
        truth = self.odometry(now, "map", float(wd.x[0]), float(wd.y[0]), float(wd.theta[0]), v, w)
        return {
            "joint_states": ("sensor_msgs/msg/JointState", joints),
            "imu": ("sensor_msgs/msg/Imu", imu),
            "odom": ("nav_msgs/msg/Odometry", odom),
            "ground_truth": ("nav_msgs/msg/Odometry", truth),
        }


def tokens(
    zid: str, a: argparse.Namespace, pubs: list[tuple[str, str]], subs: list[tuple[str, str]]
) -> list[str]:
    ns = "/" + a.namespace.strip("/")
    base = f"@ros2_lv/{a.domain}/{zid}/0"
    node = "turtlebot3_node"
    out = [f"{base}/0/NN/%/{ns.replace('/', '%')}/{node}"]
    for i, (kind, (topic, ros_type)) in enumerate(
        [("MP", p) for p in pubs] + [("MS", s) for s in subs], start=1
    ):
        pkg, _, name = ros_type.split("/")
        fq = f"{ns.rstrip('/')}/{topic}"
        out.append(
            f"{base}/{i}/{kind}/%/{ns.replace('/', '%')}/{node}/{fq.replace('/', '%')}/"
            f"{pkg}::msg::dds_::{name}_/{HASH[ros_type]}/::,:,:,:,,"
        )
    return out


#: Definitions the SDK's own (empty) type store is given, dependencies first; it never fetches.
SDK_DEFS = [
    ("builtin_interfaces/msg/Time", "int32 sec\nuint32 nanosec\n"),
    ("std_msgs/msg/Header", "builtin_interfaces/Time stamp\nstring frame_id\n"),
    ("geometry_msgs/msg/Vector3", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/msg/Point", "float64 x\nfloat64 y\nfloat64 z\n"),
    ("geometry_msgs/msg/Quaternion", "float64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"),
    ("geometry_msgs/msg/Pose",
        "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"),
    ("geometry_msgs/msg/PoseWithCovariance",
        "geometry_msgs/Pose pose\nfloat64[36] covariance\n"),
    ("geometry_msgs/msg/TwistWithCovariance",
        "geometry_msgs/Twist twist\nfloat64[36] covariance\n"),
]  # fmt: skip
SDK_TOPICS = {
    "geometry_msgs/msg/Twist": "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
    "sensor_msgs/msg/JointState": (
        "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
        "float64[] effort\n"
    ),
    "sensor_msgs/msg/Imu": (
        "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\n"
        "float64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\n"
        "float64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\n"
        "float64[9] linear_acceleration_covariance\n"
    ),
    "nav_msgs/msg/Odometry": (
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n"
    ),
}


def run_sdk(base: Base, a: argparse.Namespace) -> int:
    """The same base over zenoh-ros2-sdk (a third-party rmw_zenoh layer), given ROS 2's golden
    hashes: it would compute wrong ones itself, or try to fetch definitions."""
    from zenoh_ros2_sdk import ROS2Publisher, ROS2Subscriber  # type: ignore[import-untyped]
    from zenoh_ros2_sdk.session import ZenohSession  # type: ignore[import-untyped]

    host, port = a.connect[0].split("/", 1)[1].rsplit(":", 1)
    sdk = ZenohSession.get_instance(host, int(port))
    for name, text in SDK_DEFS[:5]:
        sdk.register_message_type(text, name)
    sdk.register_message_type(SDK_TOPICS["geometry_msgs/msg/Twist"], "geometry_msgs/msg/Twist")
    for name, text in SDK_DEFS[5:]:
        sdk.register_message_type(text, name)
    ns = "/" + a.namespace.strip("/")
    twist = "geometry_msgs/msg/Twist"

    def on_twist(msg: Any) -> None:
        base.command(time.time_ns(), float(msg.linear.x), float(msg.angular.z), None, None, False)

    common = {"router_ip": host, "router_port": int(port), "domain_id": a.domain}
    sub = ROS2Subscriber(
        f"{ns}/cmd_vel", twist, on_twist, msg_definition=SDK_TOPICS[twist],
        type_hash=HASH[twist], node_name="turtlebot3_node", namespace=ns, **common,
    )  # fmt: skip
    pubs = {
        topic: ROS2Publisher(
            f"{ns}/{topic}",
            ros_type,
            msg_definition=SDK_TOPICS[ros_type],
            type_hash=HASH[ros_type],
            node_name="turtlebot3_node",
            namespace=ns,
            **common,
        )
        for topic, (ros_type, _) in base.messages().items()
    }
    print("turtlebot ready", flush=True)
    period = 1.0 / a.rate
    start = time.monotonic()
    k = 0
    while not base.stop.is_set():
        if a.duration is not None and time.monotonic() - start > a.duration:
            break
        base.tick(period)
        for topic, (_, msg) in base.messages().items():
            pubs[topic].publish(**{f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)})
        k += 1
        base.stop.wait(max(0.0, start + k * period - time.monotonic()))
    sub.close()
    for pub in pubs.values():
        pub.close()
    sys.stdout.flush()
    os._exit(0)  # the SDK's session threads can hold the interpreter's exit


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--namespace", default="/tb1")
    p.add_argument("--domain", type=int, default=0)
    p.add_argument("--model", default="burger", choices=sorted(BASES))
    p.add_argument("--start", default="0,0,90", help="x,y,heading_deg in the world frame")
    p.add_argument("--seed", type=int, default=3)
    p.add_argument("--noise", default="realistic")
    p.add_argument("--rate", type=float, default=50.0)
    p.add_argument("--timeout", type=float, default=0.5, help="the base's own cmd_vel timeout, s")
    p.add_argument("--joint-names", default="wheel_left_joint,wheel_right_joint")
    p.add_argument("--trace", default=None)
    p.add_argument("--duration", type=float, default=None)
    p.add_argument("--sdk", action="store_true", help="speak through zenoh-ros2-sdk (Twist only)")
    p.add_argument("--dds", action="store_true", help="zenoh-bridge-ros2dds keys (Twist only)")
    a = p.parse_args(argv)
    base = Base(a)
    signal.signal(signal.SIGTERM, lambda *_: base.stop.set())
    signal.signal(signal.SIGINT, lambda *_: base.stop.set())
    if a.sdk:
        return run_sdk(base, a)
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(a.connect))
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    ns = a.namespace.strip("/")

    def key(topic: str, ros_type: str) -> str:
        # zenoh-bridge-ros2dds: the topic's name alone, under the bridge's prefix
        return f"{ns}/{topic}" if a.dds else key_of(a.domain, f"{ns}/{topic}", ros_type)

    with zenoh.open(conf) as session:
        cb = zenoh.handlers.Callback(base.on_cmd)
        types = ["geometry_msgs/msg/Twist"] + ([] if a.dds else ["geometry_msgs/msg/TwistStamped"])
        subs = [session.declare_subscriber(key("cmd_vel", t), cb) for t in types]
        topics = base.messages()
        pubs = {
            topic: session.declare_publisher(
                key(topic, ros_type), congestion_control=zenoh.CongestionControl.DROP
            )
            for topic, (ros_type, _) in topics.items()
        }
        zid = str(session.info.zid())
        graph = tokens(
            zid,
            a,
            [(t, rt) for t, (rt, _) in topics.items()],
            [("cmd_vel", "geometry_msgs/msg/Twist")],
        )
        held = [] if a.dds else [session.liveliness().declare_token(k) for k in graph]
        print("turtlebot ready", flush=True)
        period = 1.0 / a.rate
        start = time.monotonic()
        k = 0
        while not base.stop.is_set():
            if a.duration is not None and time.monotonic() - start > a.duration:
                break
            base.tick(period)
            for topic, (ros_type, msg) in base.messages().items():
                payload = base.ts.serialize_cdr(msg, ros_type)
                att = None if a.dds else base.attachment(topic)
                pubs[topic].put(bytes(payload), attachment=att)
            k += 1
            # a fixed-rate loop: wait for the next period's start
            base.stop.wait(max(0.0, start + k * period - time.monotonic()))
        for h in held + subs:
            h.undeclare()  # type: ignore[no-untyped-call]
    return 0


if __name__ == "__main__":
    sys.exit(main())
