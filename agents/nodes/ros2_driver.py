"""``convoy ros2``: a ROS 2 differential-drive base on rmw_zenoh as a convoy robot (docs/ros2.md).

It stands where ``convoy sim`` or ``convoy serial`` stands, on the same keys, so the robot's
agent, the station and the page cannot tell it from any other robot. No ROS install: the ROS 2
side is :mod:`convoy.protocol.rmw_zenoh` (the wire) over :mod:`convoy.protocol.ros2_types`
(definitions, hashes and CDR from rosbags' bundled Jazzy store).

What it does for robot ``<id>`` whose base lives in namespace ``<ns>`` (the robot obligations of
docs/wire.md section 6):

* ``sensor_msgs/JointState`` on ``<ns>/joint_states`` becomes :class:`EncoderFeedback` on
  ``robot/<id>/encoder``: each wheel's position (rad) as counts, ``floor(rad * CPR / 2 pi)`` at
  the stated ``--ticks-per-rev``; its velocity (rad/s) as the wheel speed; ``robot_time`` the
  message's stamp counted from the first one (the base's clock);
* the yaw of ``sensor_msgs/Imu``'s orientation on ``<ns>/imu`` (plus ``--imu-yaw-offset``) is the
  compass heading of that feedback, when no older than ``imu_max_age``;
* ``nav_msgs/Odometry`` on ``<ns>/odom`` is recorded beside convoy's own estimate (the agent's
  ``pose``): both are aligned at their first common sample and their distance is carried in the
  status detail, and every pair goes to ``--odom-log`` (CSV) when given;
* each valid :class:`WheelCommand` on ``robot/<id>/cmd`` (:class:`CommandGate`: ttl cap, order,
  freshness, one commander) is saturated to the spec and sent as ``geometry_msgs/Twist`` (or
  ``TwistStamped``) on ``<ns>/cmd_vel``: v = r (wR + wL) / 2, w = r (wR - wL) / (2 L), L the half
  track; |w| above the base's turn limit scales both down (the arc is kept);
* stopping is the driver's own, whatever the base's cmd_vel timeout: when the ttl lapses, at an
  e-stop and on exit it sends a zero Twist, and repeats zero every ``stop_period`` while stopped;
* it serves the spec on ``robot/<id>/spec``, holds ``@alive/robot/<driver id>`` and publishes
  Status (role ``robot``) on ``robot/<driver id>/status`` (driver id ``driver-<id>``);
* in the ROS graph it is node ``convoy_<id>`` in ``<ns>``, with a publisher and three
  subscriptions (rmw_zenoh's liveliness tokens), so ``ros2 node list`` shows it.

States (Status.state): ``idle``, ``tracking`` (a command is live), ``stopped`` (e-stop latched),
``fault`` (no usable joint state for ``silence`` s; the detail names the joints that never came).

Threads: zenoh's callbacks only decode and hand over; the driver's own loop does the rest.
"""

from __future__ import annotations

import contextlib
import csv
import logging
import math
import re
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any, Literal

from convoy.agents.runtime.command_gate import DEFAULT_MAX_TTL, CommandGate
from convoy.agents.runtime.session import (
    AgentContext,
    AgentLatches,
    BusOptions,
    StatusPublisher,
    agent_session,
)
from convoy.protocol import keys, ros2_types
from convoy.protocol.angles import wrap_angle
from convoy.protocol.bus import Subscription
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EncoderFeedback, Pose, SpecMessage, WheelCommand
from convoy.protocol.rmw_zenoh import SENSOR_QOS, RawTransport, RosNode, RosReceived
from convoy.protocol.robot import (
    DEFAULT_COMPASS_STD,
    RobotSpec,
    saturate_wheels,
    wheels_to_unicycle,
)

__all__ = [
    "MODELS",
    "BaseModel",
    "Ros2Driver",
    "Ros2Options",
    "model_spec",
    "quaternion_yaw",
    "run_ros2",
    "twist_for",
]

log = logging.getLogger("convoy.ros2")
NS = 1_000_000_000
TWO_PI = 2.0 * math.pi
TWIST = "geometry_msgs/msg/Twist"
TWIST_STAMPED = "geometry_msgs/msg/TwistStamped"
JOINT_STATE = "sensor_msgs/msg/JointState"
IMU = "sensor_msgs/msg/Imu"
ODOMETRY = "nav_msgs/msg/Odometry"
CmdType = Literal["twist", "twist_stamped"]


@dataclass(frozen=True)
class BaseModel:
    """A ROS 2 base's geometry and limits as its vendor states them (SI units)."""

    wheel_radius: float
    wheel_separation: float
    max_speed: float
    max_turn: float
    joint_left: str = "wheel_left_joint"
    joint_right: str = "wheel_right_joint"


#: TurtleBot 3 burger and waffle (ROBOTIS e-Manual), TurtleBot 4 on its iRobot Create 3 base.
MODELS: dict[str, BaseModel] = {
    "burger": BaseModel(0.033, 0.160, 0.22, 2.84),
    "waffle": BaseModel(0.033, 0.287, 0.26, 1.82),
    "create3": BaseModel(0.036, 0.233, 0.306, 1.9, "left_wheel_joint", "right_wheel_joint"),
}


def model_spec(model: BaseModel, ticks_per_rev: int) -> RobotSpec:
    """The convoy spec of a base: half track L = separation / 2, wheel limit = max speed / r."""
    try:
        return RobotSpec(
            wheel_radius=model.wheel_radius,
            half_track=model.wheel_separation / 2.0,
            ticks_per_rev=ticks_per_rev,
            max_wheel_speed=model.max_speed / model.wheel_radius,
        )
    except ConfigError as exc:
        raise ConfigError(f"base model: {exc}") from exc


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float | None:
    """Yaw (rad, about +z, REP 103) of a quaternion; None for a zero or non-finite one."""
    n = x * x + y * y + z * z + w * w
    if not math.isfinite(n) or n < 1e-12:
        return None
    # the scale-free form: a base that sends an unnormalised quaternion still gives its yaw
    return math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z)


def twist_for(spec: RobotSpec, max_turn: float, left: float, right: float) -> tuple[float, float]:
    """(v m/s, w rad/s) for wheel speeds (rad/s): saturated to the spec, then scaled so |w| is
    within ``max_turn`` (both scaled by one factor, so the curvature is kept)."""
    left, right = saturate_wheels(spec, left, right)
    v, w = wheels_to_unicycle(spec, left, right)
    if abs(w) > max_turn:
        k = max_turn / abs(w)
        v, w = v * k, w * k
    return v, w


def _vec(x: float, y: float, z: float) -> Any:
    return ros2_types.make("geometry_msgs/msg/Vector3", x=x, y=y, z=z)


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * NS + int(header.stamp.nanosec)


class _OdomRecord:
    """Odometry beside convoy's estimate: aligned at the first pair, their distance after."""

    def __init__(self, out: IO[str] | None) -> None:
        self.writer = None if out is None else csv.writer(out)
        if self.writer is not None:
            self.writer.writerow(
                ["wall_ns", "odom_x", "odom_y", "odom_yaw", "est_x", "est_y", "est_theta", "gap"]
            )
        self.out = out
        self.align: tuple[float, float, float] | None = None  # odom -> convoy frame
        self.gap = math.nan
        self.worst = 0.0
        self.pairs = 0

    def add(self, wall_ns: int, odom: tuple[float, float, float], est: Pose) -> None:
        ox, oy, oyaw = odom
        if self.align is None:
            dth = wrap_angle(est.theta - oyaw)
            c, s = math.cos(dth), math.sin(dth)
            self.align = (est.x - (c * ox - s * oy), est.y - (s * ox + c * oy), dth)
        tx, ty, dth = self.align
        c, s = math.cos(dth), math.sin(dth)
        mx, my = tx + c * ox - s * oy, ty + s * ox + c * oy
        self.gap = math.hypot(mx - est.x, my - est.y)
        self.worst = max(self.worst, self.gap)
        self.pairs += 1
        if self.writer is not None:
            row = (ox, oy, oyaw, est.x, est.y, est.theta, self.gap)
            self.writer.writerow([wall_ns, *(f"{v:.6f}" for v in row)])


class Ros2Driver:
    """Bridge one ROS 2 base (through ``node``) to the convoy keys of robot ``robot_id``.

    Args:
        ctx: the process context; ``ctx.robot_id`` is the driver id (status and token key).
        robot_id: the robot whose ``encoder``/``cmd``/``spec`` keys this driver owns.
        node: the ROS 2 node the base's topics are reached through.
        spec: geometry and limits (commands saturated to it; feedback at its ``ticks_per_rev``).
        max_turn: the base's turn-rate limit, rad/s.
        joints: the (left, right) wheel joint names in JointState.
        cmd_type: ``twist`` or ``twist_stamped`` on ``cmd_vel``.
        cmd_frame: the frame id of a TwistStamped.
        imu_yaw_offset: added to the Imu's yaw (rad): the map heading at which the Imu reads 0.
        imu_max_age: an Imu reading older than this (s) gives no heading.
        compass_std: the heading accuracy the robot states (rad), served with the spec.
        stop_period: while stopped, repeat the zero Twist every this many s.
        silence: no usable joint state for this long is a ``fault``.
        truth_topic: an Odometry topic with the true pose (a simulator's ground truth), published
            as convoy ``truth``; None for a real robot.
        odom_log: a text file for the odometry/estimate pairs (CSV), or None.
    """

    def __init__(
        self,
        ctx: AgentContext,
        robot_id: str,
        node: RosNode,
        spec: RobotSpec,
        *,
        max_turn: float,
        joints: tuple[str, str] = ("wheel_left_joint", "wheel_right_joint"),
        cmd_type: CmdType = "twist",
        cmd_frame: str = "base_link",
        imu_yaw_offset: float = 0.0,
        imu_max_age: float = 0.5,
        compass_std: float = DEFAULT_COMPASS_STD,
        stop_period: float = 0.5,
        silence: float = 1.0,
        max_ttl: float = DEFAULT_MAX_TTL,
        check_stamps: bool = True,
        truth_topic: str | None = None,
        odom_log: IO[str] | None = None,
    ) -> None:
        if cmd_type not in ("twist", "twist_stamped"):
            raise ConfigError(f"--cmd-type must be twist or twist_stamped, got {cmd_type!r}")
        self.ctx = ctx
        self.robot_id = keys.validate_id(robot_id)
        self.node = node
        self.spec = spec
        self.max_turn = max_turn
        self.joints = joints
        self.cmd_type = cmd_type
        self.cmd_frame = cmd_frame
        self.imu_yaw_offset = imu_yaw_offset
        self.imu_max_age_ns = int(imu_max_age * NS)
        self.stop_period = stop_period
        self.silence = silence
        self.gate = CommandGate(max_ttl, check_stamps, ctx.app_rejected)
        bus, fleet = ctx.bus, ctx.fleet
        self.cmd_sub: Subscription[WheelCommand] = bus.subscribe(
            keys.cmd_key(fleet, robot_id), WheelCommand, mode="queue", maxlen=64
        )
        self.pose_sub: Subscription[Pose] = bus.subscribe(keys.pose_key(fleet, robot_id), Pose)
        self.enc_pub = bus.publisher(keys.encoder_key(fleet, robot_id))
        self.truth_pub = (
            None if truth_topic is None else bus.publisher(keys.truth_key(fleet, robot_id))
        )
        served = SpecMessage(spec=spec, compass_std=compass_std)
        self.spec_served = bus.serve(keys.spec_key(fleet, robot_id), lambda: served)
        self.token = bus.declare_token(keys.alive_key(fleet, "robot", ctx.robot_id))
        self.estop = AgentLatches(bus, fleet)
        self.status = StatusPublisher(ctx, "robot", None, latches=self.estop)
        cmd_name = TWIST if cmd_type == "twist" else TWIST_STAMPED
        self.cmd_pub = node.publisher("cmd_vel", cmd_name)
        self.joint_sub = node.subscribe("joint_states", JOINT_STATE)
        self.imu_sub = node.subscribe("imu", IMU, qos=SENSOR_QOS)
        self.odom_sub = node.subscribe("odom", ODOMETRY)
        self.truth_sub = None if truth_topic is None else node.subscribe(truth_topic, ODOMETRY)
        self.odom = _OdomRecord(odom_log)
        self.counts: Counter[str] = Counter()  # twists and feedback, for status and tests
        self.step = 0
        self.expires_ns = 0  # the live command's deadline (0: none)
        self.stopped_sent_ns = 0  # when zero was last sent (0: the base may be moving)
        self.t0_ns: int | None = None  # the base clock of the first joint state
        self.last_t_ns = -1
        self.last_ticks: tuple[int, int] | None = None
        self.started_ns = time.monotonic_ns()
        self.last_joint_ns = 0  # monotonic time of the last usable joint state (0: none yet)
        self.missing: tuple[str, ...] = ()  # wheel joints absent from the last joint state
        self.seen_names: tuple[str, ...] = ()
        self.imu_yaw: float | None = None
        self.imu_recv_ns = 0
        self.last_odom: tuple[float, float, float] | None = None

    # -- writes ---------------------------------------------------------------------------------
    def _twist(self, v: float, w: float) -> None:
        twist = ros2_types.make(TWIST, linear=_vec(v, 0.0, 0.0), angular=_vec(0.0, 0.0, w))
        now = time.time_ns()
        if self.cmd_type == "twist":
            msg = twist
        else:
            header = ros2_types.make(
                "std_msgs/msg/Header",
                stamp=ros2_types.make(
                    "builtin_interfaces/msg/Time", sec=now // NS, nanosec=now % NS
                ),
                frame_id=self.cmd_frame,
            )
            msg = ros2_types.make(TWIST_STAMPED, header=header, twist=twist)
        try:
            self.cmd_pub.publish(msg, stamp_ns=now)
        except Exception as exc:  # a transport failure must not stop the loop that stops the base
            self.counts["write_error"] += 1
            log.warning("cmd_vel put failed: %s", exc)

    def _send_stop(self, now_ns: int) -> None:
        self._twist(0.0, 0.0)
        self.counts["stop_sent"] += 1
        self.stopped_sent_ns = now_ns
        self.expires_ns = 0

    # -- inputs ---------------------------------------------------------------------------------
    def _handle_commands(self, now_ns: int) -> None:
        for rec in self.cmd_sub.drain():
            ttl = self.gate.accept(rec, now_ns)
            if ttl is None:
                continue
            if self.estop.stopped:
                self.counts["cmd_during_estop"] += 1
                continue
            v, w = twist_for(self.spec, self.max_turn, rec.message.left, rec.message.right)
            self._twist(v, w)
            self.counts["cmd_sent"] += 1
            self.expires_ns = now_ns + int(ttl * NS)
            self.stopped_sent_ns = 0

    def _reject(self, reason: str) -> None:
        self.ctx.app_rejected[reason] += 1

    def _handle_imu(self) -> None:
        for rec in self.imu_sub.drain():
            imu = rec.message
            q = imu.orientation
            cov = imu.orientation_covariance
            if len(cov) and cov[0] == -1.0:  # REP 145: this Imu gives no orientation
                self._reject("ros_imu_no_orientation")
                continue
            yaw = quaternion_yaw(q.x, q.y, q.z, q.w)
            if yaw is None:
                self._reject("ros_imu_bad")
                continue
            self.imu_yaw = wrap_angle(yaw + self.imu_yaw_offset)
            self.imu_recv_ns = time.monotonic_ns()

    def _heading(self) -> float | None:
        if self.imu_yaw is None or time.monotonic_ns() - self.imu_recv_ns > self.imu_max_age_ns:
            return None
        return self.imu_yaw

    def _handle_joints(self) -> None:
        left_name, right_name = self.joints
        for rec in self.joint_sub.drain():
            js = rec.message
            names = tuple(str(n) for n in js.name)
            self.seen_names = names
            self.missing = tuple(n for n in self.joints if n not in names)
            if self.missing:
                self._reject("ros_joint_missing")
                continue
            li, ri = names.index(left_name), names.index(right_name)
            if len(js.position) != len(names):
                self._reject("ros_joint_malformed")
                continue
            lp, rp = float(js.position[li]), float(js.position[ri])
            if not (math.isfinite(lp) and math.isfinite(rp)) or max(abs(lp), abs(rp)) > 1e12:
                self._reject("ros_joint_malformed")
                continue
            self._publish(rec, js, lp, rp, li, ri)

    def _publish(self, rec: RosReceived, js: Any, lp: float, rp: float, li: int, ri: int) -> None:
        t_ns = _stamp_ns(js.header)
        if t_ns <= 0:  # an unstamped joint state: the receipt clock stands in for the base's
            t_ns = rec.recv_ns
        if self.t0_ns is None:
            self.t0_ns = t_ns
        rel = t_ns - self.t0_ns
        if rel <= self.last_t_ns:
            self._reject("ros_joint_time_order")
            return
        k = self.spec.ticks_per_rev / TWO_PI
        ticks = (math.floor(lp * k), math.floor(rp * k))
        ls = rs = 0.0
        vel = js.velocity
        if len(vel) == len(js.name) and math.isfinite(vel[li]) and math.isfinite(vel[ri]):
            ls, rs = float(vel[li]), float(vel[ri])
        elif self.last_ticks is not None and self.last_t_ns >= 0:
            dt = (rel - self.last_t_ns) / NS
            ls = (ticks[0] - self.last_ticks[0]) / k / dt
            rs = (ticks[1] - self.last_ticks[1]) / k / dt
        self.enc_pub.put(
            EncoderFeedback(
                left_ticks=ticks[0],
                right_ticks=ticks[1],
                ticks_per_rev=self.spec.ticks_per_rev,
                robot_time=min(rel / NS, 1e9),
                step=self.step,
                heading=self._heading(),
                left_speed=max(-1e4, min(1e4, ls)),
                right_speed=max(-1e4, min(1e4, rs)),
            )
        )
        self.step += 1
        self.last_t_ns = rel
        self.last_ticks = ticks
        self.last_joint_ns = time.monotonic_ns()

    @staticmethod
    def _odom_pose(odom: Any) -> tuple[float, float, float] | None:
        p, q = odom.pose.pose.position, odom.pose.pose.orientation
        yaw = quaternion_yaw(q.x, q.y, q.z, q.w)
        if yaw is None or not (math.isfinite(p.x) and math.isfinite(p.y)):
            return None
        if max(abs(p.x), abs(p.y)) > 1e6:
            return None
        return float(p.x), float(p.y), yaw

    def _handle_odom(self) -> None:
        for rec in self.odom_sub.drain():
            pose = self._odom_pose(rec.message)
            if pose is None:
                self._reject("ros_odom_bad")
                continue
            self.last_odom = pose
            est = self.pose_sub.latest()
            if est is not None:
                self.odom.add(rec.recv_ns, pose, est.message)
        if self.truth_sub is None or self.truth_pub is None:
            return
        for rec in self.truth_sub.drain():
            pose = self._odom_pose(rec.message)
            if pose is None:
                self._reject("ros_truth_bad")
                continue
            tw = rec.message.twist.twist
            rel = max(0.0, (_stamp_ns(rec.message.header) - (self.t0_ns or 0)) / NS)
            self.truth_pub.put(
                Pose(
                    x=pose[0],
                    y=pose[1],
                    theta=pose[2],
                    v=max(-1e3, min(1e3, float(tw.linear.x))),
                    w=max(-1e4, min(1e4, float(tw.angular.z))),
                    robot_time=min(rel, 1e9) if self.t0_ns is not None else 0.0,
                    step=max(0, self.step - 1),
                )
            )

    def _merge_ros_rejects(self) -> None:
        for reason, n in self.node.rejected().items():
            seen = self.counts[f"seen_{reason}"]
            if n > seen:
                self.ctx.app_rejected[reason] += n - seen
                self.counts[f"seen_{reason}"] = n

    # -- the loop -------------------------------------------------------------------------------
    def fault_detail(self, now_ns: int) -> str | None:
        """Why the feedback is unusable now (None when it is fine)."""
        since = self.last_joint_ns or self.started_ns
        if now_ns - since <= self.silence * NS:
            return None
        if self.missing:
            have = ", ".join(self.seen_names) or "none"
            return f"joint_states has no {', '.join(self.missing)} (names: {have})"
        topic = self.joint_sub.key if self.node.style == "dds" else "joint_states"
        return f"no joint_states ({self.node.namespace} {topic}) for {self.silence:.1f} s"

    def poll(self) -> None:
        """One pass: e-stop, commands, the base's topics, the ttl, status."""
        now = time.monotonic_ns()
        if self.estop.poll() == "estop":
            log.warning("e-stop (%s): base stopped", self.estop.reason)
            self._send_stop(now)
        self._handle_commands(now)
        self._handle_imu()
        self._handle_joints()
        self._handle_odom()
        self._merge_ros_rejects()
        if self.expires_ns and now >= self.expires_ns:
            self._send_stop(now)  # the command's ttl lapsed with nothing newer
        elif not self.expires_ns and now - self.stopped_sent_ns >= self.stop_period * NS:
            self._send_stop(now)  # keep telling a stopped base to stay stopped
        fault = self.fault_detail(now)
        odom = "" if self.odom.pairs == 0 else f", odom-estimate gap {self.odom.gap:.3f} m"
        if self.estop.stopped:
            state, detail = "stopped", f"e-stop: {self.estop.reason}"
        elif fault is not None:
            state, detail = "fault", fault
        elif self.expires_ns:
            state, detail = "tracking", f"feedback {self.step}{odom}"
        else:
            state, detail = "idle", f"feedback {self.step}{odom}"
        self.status.update(state, detail=detail, robot_time=max(0.0, self.last_t_ns / NS))

    def next_timeout(self) -> float:
        now = time.monotonic_ns()
        due = self.expires_ns or (self.stopped_sent_ns + int(self.stop_period * NS))
        return max(0.0, min(self.status.period, (due - now) / NS))

    def run(self, duration: float | None = None) -> None:
        """Run until ``ctx.stop`` (or ``duration`` s); always leaves the base told to stop."""
        end = None if duration is None else time.monotonic() + duration
        wakeup = self.ctx.bus.wakeup
        try:
            self._send_stop(time.monotonic_ns())
            while not self.ctx.stop.is_set() and (end is None or time.monotonic() < end):
                self.poll()
                wakeup.wait(self.next_timeout())
                wakeup.clear()
        finally:
            self._send_stop(time.monotonic_ns())
            self.ctx.stop.set()
            if self.odom.out is not None:
                self.odom.out.flush()
            log.info(
                "odometry beside the estimate: %d pairs, last gap %.3f m, worst %.3f m",
                self.odom.pairs,
                self.odom.gap,
                self.odom.worst,
            )


# --- the command ---------------------------------------------------------------------------------


def _node_name(robot: str) -> str:
    name = "convoy_" + re.sub(r"[^A-Za-z0-9_]", "_", robot)
    return name[:64]


@dataclass(frozen=True, kw_only=True)
class Ros2Options:
    """``convoy ros2``: a ROS 2 base on rmw_zenoh (or zenoh-bridge-ros2dds) as a convoy robot.

    Attributes:
        bus: the fleet's bus.
        robot: the convoy robot id of the base; namespace: its ROS namespace.
        model: the base preset; wheel_radius, wheel_separation (m), max_speed (m/s), max_turn
            (rad/s), joint_left, joint_right override it (None: the preset's).
        ticks_per_rev: counts per wheel revolution the joint angles become.
        cmd_type, cmd_frame: cmd_vel's type and a TwistStamped's frame id.
        domain: ROS_DOMAIN_ID; ros_endpoint: a second session to the robot's router (None: the
            bus's own); bridge, bridge_prefix: the key style; node_name: the ROS node's name.
        id: the driver's id (None: ``driver-<robot>``).
        imu_yaw_offset: degrees; compass_accuracy: degrees.
        truth_topic: an Odometry topic published as convoy truth; odom_log: a CSV file.
        stop_period, silence: s; max_ttl, clocks_unsynced: the robot's rules for commands.
        duration: exit after this many s (None: until stopped).
    """

    bus: BusOptions
    robot: str
    namespace: str = "/"
    model: str = "burger"
    wheel_radius: float | None = None
    wheel_separation: float | None = None
    max_speed: float | None = None
    max_turn: float | None = None
    ticks_per_rev: int = 4096
    joint_left: str | None = None
    joint_right: str | None = None
    cmd_type: Literal["twist", "twist_stamped"] = "twist"
    cmd_frame: str = "base_link"
    domain: int = 0
    ros_endpoint: str | None = None
    bridge: str = "rmw"
    bridge_prefix: str = ""
    node_name: str | None = None
    max_ttl: float = DEFAULT_MAX_TTL
    clocks_unsynced: bool = False
    id: str | None = None
    imu_yaw_offset: float = 0.0
    compass_accuracy: float = 2.0
    truth_topic: str | None = None
    odom_log: str | None = None
    stop_period: float = 0.5
    silence: float = 1.0
    duration: float | None = None


def _model_of(opts: Ros2Options) -> BaseModel:
    base = MODELS[opts.model]
    return BaseModel(
        wheel_radius=opts.wheel_radius or base.wheel_radius,
        wheel_separation=opts.wheel_separation or base.wheel_separation,
        max_speed=opts.max_speed or base.max_speed,
        max_turn=opts.max_turn or base.max_turn,
        joint_left=opts.joint_left or base.joint_left,
        joint_right=opts.joint_right or base.joint_right,
    )


def _ros_config(endpoint: str) -> Any:
    """A peer session to the robot's router, as rmw_zenoh's own sessions are."""
    from convoy.protocol.config import ZenohConfig

    return ZenohConfig(mode="peer", connect=(endpoint,))


@contextlib.contextmanager
def _ros_transport(ctx: AgentContext, endpoint: str | None, source: str) -> Iterator[RawTransport]:
    """The bus's own session, or a second one to the robot's router (``--ros-endpoint``)."""
    from convoy.protocol.zenoh_bus import ZenohBus, open_bus

    if endpoint is None:
        if not isinstance(ctx.bus, ZenohBus):
            raise ConfigError("convoy ros2 needs a Zenoh session")
        yield ctx.bus
        return
    with open_bus(_ros_config(endpoint), source=source) as ros:
        ros.wakeup = ctx.bus.wakeup  # one loop waits for both sessions
        yield ros


def run_ros2(opts: Ros2Options) -> int:
    robot = keys.validate_id(opts.robot)
    driver_id = keys.validate_id(opts.id or f"driver-{robot}", "--id")
    model = _model_of(opts)
    if opts.ticks_per_rev < 1 or opts.ticks_per_rev > 1_000_000:
        raise ConfigError(f"--ticks-per-rev must be in 1..1000000, got {opts.ticks_per_rev}")
    spec = model_spec(model, opts.ticks_per_rev)
    from convoy.protocol.rmw_zenoh import bridge_key, node_token, qualify, validate_namespace

    def check(flag: str, test: Any) -> Any:
        try:
            return test()
        except ConfigError as exc:
            raise ConfigError(f"{flag}: {exc}") from exc

    namespace = check("--namespace", lambda: validate_namespace(opts.namespace))
    node_name = opts.node_name or _node_name(robot)
    check("--node-name", lambda: node_token(0, "0", 0, "/", node_name))
    if opts.bridge_prefix:
        check("--bridge-prefix", lambda: bridge_key("/x", opts.bridge_prefix))
    if opts.truth_topic is not None:
        check("--truth-topic", lambda: qualify(namespace, opts.truth_topic))
    if opts.ros_endpoint is not None:
        check("--ros-endpoint", lambda: _ros_config(opts.ros_endpoint))
    # line-buffered: the pairs are there to read while the robot runs
    log_file = open(opts.odom_log, "w", newline="", buffering=1) if opts.odom_log else None  # noqa: SIM115
    try:
        with (
            agent_session(opts.bus, "robot", driver_id) as ctx,
            _ros_transport(ctx, opts.ros_endpoint, driver_id) as raw,
        ):
            node = RosNode(
                raw,
                node_name,
                namespace,
                domain=opts.domain,
                style="dds" if opts.bridge == "dds" else "rmw",
                bridge_prefix=opts.bridge_prefix,
            )
            try:
                driver = Ros2Driver(
                    ctx,
                    robot,
                    node,
                    spec,
                    max_turn=model.max_turn,
                    joints=(model.joint_left, model.joint_right),
                    cmd_type=opts.cmd_type,
                    cmd_frame=opts.cmd_frame,
                    imu_yaw_offset=math.radians(opts.imu_yaw_offset),
                    compass_std=math.radians(opts.compass_accuracy),
                    stop_period=opts.stop_period,
                    silence=opts.silence,
                    max_ttl=opts.max_ttl,
                    check_stamps=not opts.clocks_unsynced,
                    truth_topic=opts.truth_topic,
                    odom_log=log_file,
                )
                print(
                    f"convoy ros2: robot {robot} on {namespace} ({opts.model}, "
                    f"domain {opts.domain}, {node.style} keys) as {driver_id}",
                    flush=True,
                )
                driver.run(opts.duration)
            finally:
                node.close()
    finally:
        if log_file is not None:
            log_file.close()
    return 0
