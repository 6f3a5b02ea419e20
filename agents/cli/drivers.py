"""``convoy serial`` and ``convoy ros2``: the real robots' drivers' flags and the translation to
:class:`~convoy.agents.nodes.serial_driver.SerialOptions` and
:class:`~convoy.agents.nodes.ros2_driver.Ros2Options`."""

from __future__ import annotations

import argparse
import math
from typing import Any

from convoy.agents.cli.common import command
from convoy.agents.cli.flags import add_agent_args, add_command_args, count, positive
from convoy.agents.cli.values import ROS_DOMAIN_MAX
from convoy.agents.nodes.ros2_driver import MODELS, Ros2Options, run_ros2
from convoy.agents.nodes.serial_driver import SerialOptions, run_serial
from convoy.protocol.robot import DEFAULT_COMPASS_STD, PROFILES

__all__ = ["register"]


def _driver_id(ns: argparse.Namespace) -> str:
    return str(ns.id or f"driver-{ns.robot}")


def _register_serial(sub: Any) -> None:
    p = sub.add_parser("serial", help="drive a real robot's firmware over a serial line")
    add_agent_args(p)
    p.add_argument("--robot", required=True, metavar="ID", help="the robot id this port drives")
    p.add_argument("--port", required=True, help="serial device, e.g. /dev/ttyUSB0")
    p.add_argument("--baud", type=int, default=115200)
    add_command_args(p)
    p.add_argument("--id", default=None, help="driver id for status/token (default driver-ID)")
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    p.add_argument("--ticks-per-rev", type=int, default=None, help="override the profile's")
    p.add_argument(
        "--compass-accuracy",
        type=positive("--compass-accuracy"),
        default=math.degrees(DEFAULT_COMPASS_STD),
        metavar="DEG",
        help="the compass's heading accuracy, served with the spec (default 2)",
    )
    p.add_argument("--checksum", action="store_true", help="send and require *HH checksums")
    p.add_argument("--tty-raw", action="store_true", help="open a POSIX tty without pyserial")
    p.add_argument(
        "--stop-period",
        type=positive("--stop-period"),
        default=0.5,
        help="repeat S every s when stopped",
    )
    p.add_argument(
        "--silence", type=positive("--silence"), default=1.0, help="fault after s without feedback"
    )
    p.add_argument(
        "--write-stall",
        type=positive("--write-stall"),
        default=0.5,
        help="fault after s of a port that takes no bytes (default 0.5)",
    )
    p.add_argument("--duration", type=positive("--duration"), default=None, help="exit after s")
    p.set_defaults(func=command(run_serial, SerialOptions, _driver_id))


def _angle(flag: str) -> Any:
    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be a number, got {text!r}") from None
        if not math.isfinite(v) or abs(v) > 360.0:
            raise argparse.ArgumentTypeError(f"{flag} must be in [-360, 360] deg, got {text!r}")
        return v

    return conv


def _register_ros2(sub: Any) -> None:
    p = sub.add_parser(
        "ros2", help="drive a ROS 2 base on rmw_zenoh (TurtleBot 3/4, any diff drive)"
    )
    add_agent_args(p)
    p.add_argument("--robot", required=True, metavar="ID", help="the convoy robot id of the base")
    p.add_argument("--namespace", default="/", help="the base's ROS namespace, e.g. /tb1")
    p.add_argument("--model", default="burger", choices=sorted(MODELS), help="base preset")
    p.add_argument("--wheel-radius", type=positive("--wheel-radius"), default=None, metavar="M")
    p.add_argument(
        "--wheel-separation", type=positive("--wheel-separation"), default=None, metavar="M"
    )
    p.add_argument("--max-speed", type=positive("--max-speed"), default=None, metavar="M_S")
    p.add_argument("--max-turn", type=positive("--max-turn"), default=None, metavar="RAD_S")
    p.add_argument(
        "--ticks-per-rev",
        type=count("--ticks-per-rev", 1_000_000, lo=1),
        default=4096,
        help="counts per wheel revolution the joint angles become (default 4096, a Dynamixel's)",
    )
    p.add_argument("--joint-left", default=None, help="left wheel joint (model's default)")
    p.add_argument("--joint-right", default=None, help="right wheel joint (model's default)")
    p.add_argument(
        "--cmd-type",
        default="twist",
        choices=["twist", "twist_stamped"],
        help="cmd_vel's type (TurtleBot3 and Nav2 on Jazzy: twist_stamped)",
    )
    p.add_argument("--cmd-frame", default="base_link", help="frame id of a TwistStamped")
    p.add_argument(
        "--domain",
        type=count("--domain", ROS_DOMAIN_MAX),
        default=0,
        help="ROS_DOMAIN_ID (default 0)",
    )
    p.add_argument(
        "--ros-endpoint",
        default=None,
        metavar="ENDPOINT",
        help="a second Zenoh session to the robot's rmw_zenohd, e.g. tcp/10.0.0.5:7447",
    )
    p.add_argument(
        "--bridge",
        default="rmw",
        choices=["rmw", "dds"],
        help="key style: rmw (rmw_zenoh) or dds (zenoh-bridge-ros2dds)",
    )
    p.add_argument("--bridge-prefix", default="", help="zenoh-bridge-ros2dds namespace prefix")
    p.add_argument("--node-name", default=None, help="ROS node name (default convoy_<robot>)")
    add_command_args(p)
    p.add_argument("--id", default=None, help="driver id for status/token (default driver-ID)")
    p.add_argument(
        "--imu-yaw-offset",
        type=_angle("--imu-yaw-offset"),
        default=0.0,
        metavar="DEG",
        help="the map heading at which the Imu reads yaw 0 (default 0)",
    )
    p.add_argument(
        "--compass-accuracy",
        type=positive("--compass-accuracy"),
        default=math.degrees(DEFAULT_COMPASS_STD),
        metavar="DEG",
        help="the Imu heading's accuracy, served with the spec (default 2)",
    )
    p.add_argument(
        "--truth-topic",
        default=None,
        help="an Odometry topic with the true pose (a simulator's), published as convoy truth",
    )
    p.add_argument("--odom-log", default=None, metavar="CSV", help="odometry beside the estimate")
    p.add_argument(
        "--stop-period",
        type=positive("--stop-period"),
        default=0.5,
        help="repeat the zero Twist every s when stopped",
    )
    p.add_argument(
        "--silence",
        type=positive("--silence"),
        default=1.0,
        help="fault after s without a usable joint state",
    )
    p.add_argument("--duration", type=positive("--duration"), default=None, help="exit after s")
    p.set_defaults(func=command(run_ros2, Ros2Options, _driver_id))


def register(sub: Any) -> None:
    _register_serial(sub)
    _register_ros2(sub)
