"""convoy's messages as ROS 2 messages on ROS 2 topics: the one mapping.

The MCAP recorder (``convoy ground record run.mcap``) and the live ROS 2 export of the station both
go through :class:`Ros2View`, so a recorded run and a live one carry the same topics, types,
definitions and CDR. Types, definitions, hashes and CDR come from
:mod:`convoy.protocol.ros2_types` (rosbags' bundled Jazzy store), never from a second copy.

Topics (``<id>`` is :func:`ros_token` of the robot id; every pose is in frame ``map``):

* ``/convoy/path``: ``nav_msgs/msg/Path``, a leader's Path (its reference, sampled along it);
* ``/convoy/<id>/pose``: ``geometry_msgs/msg/PoseStamped``, the robot's estimate;
* ``/convoy/<id>/truth``: ``geometry_msgs/msg/PoseStamped``, the simulator's truth;
* ``/convoy/<id>/truth_time``: ``sensor_msgs/msg/TimeReference``, the truth's robot clock and step;
* ``/convoy/<id>/ref``: ``geometry_msgs/msg/PoseStamped``, the robot's reference point;
* ``/convoy/<id>/cmd_vel``: ``geometry_msgs/msg/Twist``, its wheel command as (v, w);
* ``/tf``: ``tf2_msgs/msg/TFMessage``, the estimate as map -> ``<id>/base_link``;
* ``/diagnostics``: ``diagnostic_msgs/msg/DiagnosticArray``, every status;
* ``/convoy/estop``: ``std_msgs/msg/String``, e-stops and resumes (JSON text).

Every header stamp is the convoy sender's own stamp (``Header.stamp_ns``, its wall clock). The
robot's own clock (sim time in a simulation) has no field in PoseStamped, so the truth's goes beside
it on ``truth_time``, one TimeReference per truth with the same stamp: ``time_ref`` the robot time
and ``source`` ``"step N"``. A wheel command (wL, wR) becomes v = R (wR + wL) / 2 and
w = R (wR - wL) / (2 L), with R and L from the robot spec. A status's level is OK while idle or
tracking, WARN while holding or stopped, ERROR at a fault.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, Final

from convoy.protocol import ros2_types
from convoy.protocol.messages import EStop, Message, Path, Pose, Resume, Status, WheelCommand
from convoy.protocol.robot import RobotSpec, wheels_to_unicycle

__all__ = [
    "DIAGNOSTICS_TOPIC",
    "ESTOP_TOPIC",
    "FRAME",
    "PATH_POINTS",
    "PATH_TOPIC",
    "STREAM_TYPES",
    "TF_TOPIC",
    "TYPES",
    "Ros2Sample",
    "Ros2View",
    "base_link",
    "robot_topic",
    "ros_token",
    "stamp",
    "stamp_ns_of",
]

FRAME: Final = "map"
PATH_TOPIC: Final = "/convoy/path"
TF_TOPIC: Final = "/tf"
DIAGNOSTICS_TOPIC: Final = "/diagnostics"
ESTOP_TOPIC: Final = "/convoy/estop"
#: Points of a path's reference in its nav_msgs/Path (evenly spaced in arc length, as the
#: dashboard draws it).
PATH_POINTS: Final = 800

PATH_T: Final = "nav_msgs/msg/Path"
POSE_T: Final = "geometry_msgs/msg/PoseStamped"
TWIST_T: Final = "geometry_msgs/msg/Twist"
TF_T: Final = "tf2_msgs/msg/TFMessage"
DIAG_T: Final = "diagnostic_msgs/msg/DiagnosticArray"
STRING_T: Final = "std_msgs/msg/String"
TIMEREF_T: Final = "sensor_msgs/msg/TimeReference"

#: Every ROS 2 type the view produces.
TYPES: Final = (PATH_T, POSE_T, TWIST_T, TF_T, DIAG_T, STRING_T, TIMEREF_T)
#: Per-robot topic suffix -> type (``/convoy/<id>/<suffix>``).
STREAM_TYPES: Final[dict[str, str]] = {
    "pose": POSE_T,
    "truth": POSE_T,
    "truth_time": TIMEREF_T,
    "ref": POSE_T,
    "cmd_vel": TWIST_T,
}

_LEVELS: Final = {"idle": 0, "tracking": 0, "holding": 1, "stopped": 1, "fault": 2}
_NS: Final = 1_000_000_000
_TOKEN: Final = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


def ros_token(robot: str) -> str:
    """``robot`` as one ROS 2 name token: itself when it is one already (a letter first, then
    letters, digits and single underscores, not ending in one), else ``id_`` and the hex of its
    UTF-8 bytes, e.g. ``F-1`` -> ``id_462d31``. convoy ids allow characters ROS names do not."""
    if _TOKEN.fullmatch(robot) and "__" not in robot and not robot.endswith("_"):
        return robot
    return "id_" + robot.encode().hex()


def robot_topic(robot: str, suffix: str) -> str:
    """``/convoy/<token>/<suffix>`` for a suffix of :data:`STREAM_TYPES`."""
    if suffix not in STREAM_TYPES:
        raise ValueError(f"no per-robot topic {suffix!r} (expected one of {sorted(STREAM_TYPES)})")
    return f"/convoy/{ros_token(robot)}/{suffix}"


def base_link(robot: str) -> str:
    """The robot's body frame in /tf, child of :data:`FRAME`."""
    return f"{ros_token(robot)}/base_link"


def stamp(ns: int) -> Any:
    """builtin_interfaces/msg/Time of a time in ns (negative times clamp to 0)."""
    ns = max(0, int(ns))
    return ros2_types.make("builtin_interfaces/msg/Time", sec=ns // _NS, nanosec=ns % _NS)


def stamp_ns_of(t: Any) -> int:
    """A builtin_interfaces/msg/Time back to ns."""
    return int(t.sec) * _NS + int(t.nanosec)


@dataclass(frozen=True, slots=True)
class Ros2Sample:
    """One ROS 2 message to record or publish: its topic, type, message object and the convoy
    sender's stamp (ns), which is also its header stamp."""

    topic: str
    type: str
    message: Any
    stamp_ns: int

    def cdr(self) -> bytes:
        """The message as a CDR payload (little-endian, with its encapsulation header)."""
        return ros2_types.cdr_encode(self.message, self.type)


def _header(ns: int, frame: str = FRAME) -> Any:
    return ros2_types.make("std_msgs/msg/Header", stamp=stamp(ns), frame_id=frame)


def _quat(theta: float) -> Any:
    return ros2_types.make(
        "geometry_msgs/msg/Quaternion",
        x=0.0,
        y=0.0,
        z=math.sin(theta / 2.0),
        w=math.cos(theta / 2.0),
    )


def _pose(x: float, y: float, theta: float) -> Any:
    point = ros2_types.make("geometry_msgs/msg/Point", x=float(x), y=float(y), z=0.0)
    return ros2_types.make("geometry_msgs/msg/Pose", position=point, orientation=_quat(theta))


def _pose_stamped(ns: int, x: float, y: float, theta: float) -> Any:
    return ros2_types.make(POSE_T, header=_header(ns), pose=_pose(x, y, theta))


def _vector(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return ros2_types.make("geometry_msgs/msg/Vector3", x=float(x), y=float(y), z=float(z))


def _kv(key: str, value: Any) -> Any:
    return ros2_types.make("diagnostic_msgs/msg/KeyValue", key=key, value=str(value))


class Ros2View:
    """Maps what a station receives to :class:`Ros2Sample` s (see the module doc for the table).

    ``spec`` gives the wheel radius and half track for cmd_vel and the limits a Path's reference
    is built under. Pure: no I/O, no clock; the caller records or publishes the samples.
    """

    def __init__(self, spec: RobotSpec, *, path_points: int = PATH_POINTS) -> None:
        self.spec = spec
        self.path_points = path_points

    def samples(self, stream: str, robot: str, msg: Message) -> list[Ros2Sample]:
        """The ROS 2 samples of ``msg`` received on the station's ``stream`` (``pose``,
        ``truth``, ``ref``, ``cmd``, ``status``, ``path`` or ``estop``) for ``robot``; none for a
        stream or message type the view does not map."""
        ns = msg.header.stamp_ns
        if isinstance(msg, Pose) and stream in ("pose", "truth", "ref"):
            out = [
                Ros2Sample(
                    robot_topic(robot, stream),
                    POSE_T,
                    _pose_stamped(ns, msg.x, msg.y, msg.theta),
                    ns,
                )
            ]
            if stream == "pose":
                out.append(self._tf(robot, msg))
            elif stream == "truth":
                out.append(self._truth_time(robot, msg))
            return out
        if isinstance(msg, WheelCommand) and stream == "cmd":
            return [self.cmd_vel(robot, msg)]
        if isinstance(msg, Status) and stream == "status":
            return [self.diagnostics(robot, msg)]
        if isinstance(msg, Path) and stream == "path":
            return [self.path(msg)]
        if isinstance(msg, (EStop, Resume)):
            return [self.estop(msg)]
        return []

    def _tf(self, robot: str, msg: Pose) -> Ros2Sample:
        ns = msg.header.stamp_ns
        transform = ros2_types.make(
            "geometry_msgs/msg/Transform",
            translation=_vector(msg.x, msg.y),
            rotation=_quat(msg.theta),
        )
        ts = ros2_types.make(
            "geometry_msgs/msg/TransformStamped",
            header=_header(ns),
            child_frame_id=base_link(robot),
            transform=transform,
        )
        return Ros2Sample(TF_TOPIC, TF_T, ros2_types.make(TF_T, transforms=[ts]), ns)

    def _truth_time(self, robot: str, msg: Pose) -> Ros2Sample:
        ns = msg.header.stamp_ns
        ref = ros2_types.make(
            TIMEREF_T,
            header=_header(ns),
            time_ref=stamp(round(msg.robot_time * _NS)),
            source=f"step {msg.step}",
        )
        return Ros2Sample(robot_topic(robot, "truth_time"), TIMEREF_T, ref, ns)

    def cmd_vel(self, robot: str, msg: WheelCommand) -> Ros2Sample:
        v, w = wheels_to_unicycle(self.spec, msg.left, msg.right)
        twist = ros2_types.make(TWIST_T, linear=_vector(v), angular=_vector(z=w))
        return Ros2Sample(robot_topic(robot, "cmd_vel"), TWIST_T, twist, msg.header.stamp_ns)

    def diagnostics(self, robot: str, msg: Status) -> Ros2Sample:
        ns = msg.header.stamp_ns
        values = [
            _kv("role", msg.role),
            _kv("state", msg.state),
            _kv("follows", msg.follows or ""),
            _kv("tracking_error_m", repr(msg.tracking_error)),
            _kv("robot_time_s", repr(msg.robot_time)),
            _kv("path_id", msg.path_id),
            _kv("path_refused", str(msg.path_refused).lower()),
            _kv("wheel_envelope_rad_s", repr(msg.wheel_envelope)),
            _kv("latches", " ".join(map(str, msg.latches))),
            *(_kv(f"rejected.{k}", n) for k, n in msg.rejected.items()),
        ]
        # make()'s own first parameter is called name, as is a field of DiagnosticStatus
        status = ros2_types.typestore().types["diagnostic_msgs/msg/DiagnosticStatus"](
            level=_LEVELS.get(msg.state, 2),
            name=f"convoy/{ros_token(robot)}",
            message=f"{msg.state}: {msg.detail}" if msg.detail else msg.state,
            hardware_id=robot,
            values=values,
        )
        array = ros2_types.make(DIAG_T, header=_header(ns, ""), status=[status])
        return Ros2Sample(DIAGNOSTICS_TOPIC, DIAG_T, array, ns)

    def path(self, msg: Path) -> Ros2Sample:
        """The leader's reference along ``msg``, sampled at :attr:`path_points` points; an empty
        Path when it cannot be built (an infeasible request: the leader refuses it too)."""
        from convoy.agents.core.trajectories import trajectory_from_path

        ns = msg.header.stamp_ns
        poses: list[Any] = []
        try:
            pts = trajectory_from_path(msg, self.spec).points(self.path_points)
        except ValueError:  # ConfigError and InfeasibleError are ValueErrors
            pts = None
        if pts is not None:
            n = len(pts)
            for i in range(n):
                a, b = (i, i + 1) if i + 1 < n else (i - 1, i)
                th = math.atan2(pts[b, 1] - pts[a, 1], pts[b, 0] - pts[a, 0])
                poses.append(_pose_stamped(ns, float(pts[i, 0]), float(pts[i, 1]), th))
        return Ros2Sample(
            PATH_TOPIC, PATH_T, ros2_types.make(PATH_T, header=_header(ns), poses=poses), ns
        )

    def estop(self, msg: EStop | Resume) -> Ros2Sample:
        """An e-stop or resume as JSON text: ``{"kind", "source", "reason", "estop_id" |
        "clears"}``."""
        body: dict[str, Any] = {"source": msg.header.source, "reason": msg.reason}
        if isinstance(msg, EStop):
            body = {"kind": "estop", **body, "estop_id": msg.estop_id}
        else:
            body = {"kind": "resume", **body, "clears": list(msg.clears)}
        text = ros2_types.make(STRING_T, data=json.dumps(body))
        return Ros2Sample(ESTOP_TOPIC, STRING_T, text, msg.header.stamp_ns)
