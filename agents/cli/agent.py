"""``convoy leader``, ``convoy follower`` and ``convoy agents``: their flags (one shared group of
robot options) and the translation to :class:`~convoy.agents.nodes.robot_agent.AgentOptions` and
:class:`~convoy.agents.nodes.multi_agent.HostOptions`."""

from __future__ import annotations

import argparse
from typing import Any

from convoy.agents.cli import logs
from convoy.agents.cli.common import bus_options, options
from convoy.agents.cli.flags import add_agent_args, positive
from convoy.agents.cli.robots import GRAMMAR, parse_robots
from convoy.agents.cli.values import parse_pose
from convoy.agents.nodes.leader_agent import DEFAULT_MAX_START_DISTANCE, DEFAULT_PATH_BUILD_TIMEOUT
from convoy.agents.nodes.multi_agent import HostOptions, run_agents
from convoy.agents.nodes.robot_agent import AgentOptions, RobotOptions, run_robot_agent
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS
from convoy.protocol.robot import PROFILES

__all__ = ["add_robot_options", "add_supervision_args", "register", "robot_options"]


def add_supervision_args(p: argparse.ArgumentParser | Any) -> None:
    p.add_argument(
        "--deadline",
        type=positive("--deadline"),
        default=0.5,
        help="s without fresh feedback (or predecessor data) before holding (default 0.5)",
    )
    p.add_argument(
        "--rearm-after",
        type=positive("--rearm-after"),
        default=2.0,
        help="an outage longer than this (s) holds until `convoy ground resume` (default 2)",
    )


def add_robot_options(
    p: argparse.ArgumentParser, *, followers: bool, controller_help: str, gap_help: str
) -> None:
    """The options every agent drives its robot with (:class:`RobotOptions`); ``followers``: also
    a follower's (gap, mode, trail window)."""
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    p.add_argument(
        "--ttl", type=positive("--ttl"), default=0.3, help="command time-to-live, s (default 0.3)"
    )
    add_supervision_args(p)
    p.add_argument("--lockstep", action="store_true", help="answer every feedback in step order")
    p.add_argument(
        "--lockstep-timeout",
        type=positive("--lockstep-timeout"),
        default=5.0,
        help="s to wait for a step",
    )
    p.add_argument(
        "--max-start-distance",
        type=positive("--max-start-distance"),
        default=DEFAULT_MAX_START_DISTANCE,
        help="m: refuse a path that starts farther than this from the robot (default 1)",
    )
    p.add_argument(
        "--path-build-timeout",
        type=positive("--path-build-timeout"),
        default=DEFAULT_PATH_BUILD_TIMEOUT,
        help="s: refuse a path whose reference takes longer to build (default 3)",
    )
    p.add_argument("--controller", choices=CONTROLLERS, default=None, help=controller_help)
    if followers:
        p.add_argument("--gap", type=positive("--gap"), default=0.30, help=gap_help)
        p.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
        p.add_argument(
            "--window",
            type=positive("--window"),
            default=None,
            help="m of predecessor trail to keep",
        )
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="exit after this many s"
    )


def robot_options(ns: argparse.Namespace) -> RobotOptions:
    """The :class:`RobotOptions` of the flags :func:`add_robot_options` added (a leader's lack
    the follower's, which keep their defaults)."""
    given = {k: getattr(ns, k) for k in ("gap", "follower_mode", "window") if hasattr(ns, k)}
    return RobotOptions(
        robot_profile=ns.robot_profile,
        controller=ns.controller,
        ttl=ns.ttl,
        deadline=ns.deadline,
        rearm_after=ns.rearm_after,
        lockstep=ns.lockstep,
        lockstep_timeout=ns.lockstep_timeout,
        max_start_distance=ns.max_start_distance,
        path_build_timeout=ns.path_build_timeout,
        duration=ns.duration,
        **given,
    )


_CONTROLLER_HELP = (
    "a leader's law (default smc) or a follower's inner law (default kanayama; not goto)"
)


def cmd_agent(ns: argparse.Namespace) -> int:
    rid = keys.validate_id(ns.id, "--id")
    logs.set_source(rid)
    start = parse_pose(ns.start) if ns.start else None
    follows = None
    if ns.command == "follower":
        if ns.follow == rid:
            raise ConfigError(f"--follow {ns.follow}: a robot cannot follow itself (--id {rid})")
        follows = keys.validate_id(ns.follow, "--follow")
    opts = AgentOptions(
        bus=bus_options(ns),
        robot_id=rid,
        follows=follows,
        start=start,
        bootstrap=not ns.no_bootstrap,
        robot=robot_options(ns),
    )
    return run_robot_agent(opts)


def cmd_agents(ns: argparse.Namespace) -> int:
    host_id = keys.validate_id(ns.id, "--id")
    logs.set_source(host_id)
    robot = robot_options(ns)
    return run_agents(
        options(
            HostOptions,
            ns,
            bus=bus_options(ns),
            host_id=host_id,
            robots=parse_robots(ns.robot, robot.gap),
            robot=robot,
        )
    )


def register(sub: Any) -> None:
    p = sub.add_parser("leader", help="run a leader robot's agent")
    add_agent_args(p)
    p.add_argument("--id", required=True, help="this robot's id")
    p.add_argument("--start", default=None, help="initial pose x,y,heading_deg")
    add_robot_options(p, followers=False, controller_help=_CONTROLLER_HELP, gap_help="")
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose/path")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("follower", help="run a follower robot's agent")
    add_agent_args(p)
    p.add_argument("--id", required=True, help="this robot's id")
    p.add_argument("--start", default=None, help="initial pose x,y,heading_deg")
    p.add_argument("--follow", required=True, help="id of the robot to follow")
    add_robot_options(
        p,
        followers=True,
        controller_help=_CONTROLLER_HELP,
        gap_help="m of arc behind it (default 0.30)",
    )
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose")
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("agents", help="many robots' agents in one process (large simulations)")
    add_agent_args(p)
    p.add_argument("--id", default="agents", help="this host's id (its session source)")
    p.add_argument("--robot", action="append", default=[], metavar=GRAMMAR)
    add_robot_options(
        p,
        followers=True,
        controller_help="the leaders' law",
        gap_help="default gap, m of arc (a --robot entry without GAP)",
    )
    p.set_defaults(func=cmd_agents)
