"""``convoy ground ACTION`` (``path``, ``status``, ``watch``, ``estop``, ``resume``, ``run``,
``record``, ``view``, ``ui``, ``ros2``): the flags and the translation to
:class:`~convoy.agents.nodes.ground.StationOptions`, :class:`~convoy.agents.nodes.ui.UiOptions`
and :class:`~convoy.agents.nodes.ros2_export.ExportOptions`."""

from __future__ import annotations

import argparse
from typing import Any

from convoy.agents.cli import logs
from convoy.agents.cli.common import command, options
from convoy.agents.cli.flags import add_agent_args, add_path_args, count, positive
from convoy.agents.cli.robots import GRAMMAR, parse_robots
from convoy.agents.cli.values import ROS_DOMAIN_MAX, parse_pose
from convoy.agents.nodes.ground import (
    VIEW_SERVE,
    StationOptions,
    cmd_estop,
    cmd_path,
    cmd_resume,
    cmd_run,
    cmd_status,
    cmd_watch,
)
from convoy.agents.nodes.ros2_export import ExportOptions, cmd_ros2
from convoy.agents.nodes.ui import DEFAULT_HTTP, UiOptions, parse_http, start_ui
from convoy.agents.runtime.station import (
    DEFAULT_MAX_ROBOTS,
    DEFAULT_MAX_UNVOUCHED,
    GroundStation,
)
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS
from convoy.protocol.robot import PROFILES

__all__ = ["register"]


def _robots(ns: argparse.Namespace) -> Any:
    return parse_robots(getattr(ns, "robot", []))


def _source(ns: argparse.Namespace) -> str:
    """The id the action's session and log lines carry."""
    if ns.ground_command in ("run", "record", "view", "ui"):
        return "ground"
    return "ground-watch" if ns.ground_command == "watch" else "ground-cli"


def _station(run: Any) -> Any:
    return command(run, StationOptions, _source, robots=_robots)


def cmd_ui(ns: argparse.Namespace) -> int:
    parse_http(ns.http)  # a bad address is refused before anything connects
    logs.set_source(_source(ns))
    page = options(UiOptions, ns)
    station = options(StationOptions, ns, robots=_robots(ns))

    def web_page(st: GroundStation) -> Any:
        return start_ui(st, page)

    return cmd_run(station, web_page=web_page)


def _pose_flag(text: str) -> tuple[float, float, float]:
    try:
        return parse_pose(text, "--start")
    except ConfigError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


#: The most ids ``--max-unvouched`` lets a station keep unvouched: each is a row of its own.
MAX_UNVOUCHED = 10_000


def add_station_args(p: argparse.ArgumentParser, name: str) -> None:
    """The flags of the long-running station (``ground run|record|view|ui``)."""
    add_agent_args(p)
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    if name == "record":
        p.add_argument("rrd", metavar="FILE", help="FILE.rrd (Rerun) or FILE.mcap (ROS 2 MCAP)")
    else:
        p.add_argument("--rrd", metavar="FILE.rrd", default=None)
    p.add_argument(
        "--mcap", metavar="FILE", default=None, help="also record an MCAP file with ROS 2 types"
    )
    p.add_argument(
        "--serve",
        nargs="?",
        const=VIEW_SERVE,
        default=None,
        metavar="ADDR",
        help=f"host a Rerun gRPC server on ADDR (default {VIEW_SERVE}; ground view hosts one "
        "unless --foxglove is given)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="IP:PORT",
        help="serve a live Foxglove view (WebSocket) on IP:PORT (default 127.0.0.1:8765)",
    )
    p.add_argument("--robot", action="append", default=[], metavar=GRAMMAR)
    p.add_argument("--report", metavar="JSON", help="write the run's metrics at exit")
    p.add_argument("--duration", type=positive("--duration"), default=None)
    p.add_argument(
        "--max-robots",
        type=count("--max-robots", 100_000),
        default=DEFAULT_MAX_ROBOTS,
        help=f"robots kept, least recently heard dropped past it (default {DEFAULT_MAX_ROBOTS})",
    )
    p.add_argument(
        "--max-unvouched",
        type=count("--max-unvouched", MAX_UNVOUCHED),
        default=DEFAULT_MAX_UNVOUCHED,
        help="ids kept that hold no token and no agent the station has bound, least recently "
        f"heard dropped past it; they never push out a robot (default {DEFAULT_MAX_UNVOUCHED})",
    )


def _register_ground(sub: Any) -> Any:
    """Add ``convoy ground ACTION``; returns the actions' subparsers (``ground ui`` joins them)."""
    g = sub.add_parser("ground", help="ground station: path, status, watch, estop, resume, run")
    gs = g.add_subparsers(dest="ground_command", required=True, metavar="ACTION")

    def common(p: argparse.ArgumentParser) -> None:
        add_agent_args(p)
        p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))

    p = gs.add_parser("path", help="send a path to a leader (refused if none alive or infeasible)")
    common(p)
    add_path_args(p)
    p.add_argument("--leader", default="L", help="leader id (default L)")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=None,
        help="the law the leader drives this path with (default: its own; goto: point to point)",
    )
    p.add_argument("--wait", type=positive("--wait"), default=5.0, help="s to wait for the leader")
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--start", type=_pose_flag, metavar="X,Y,DEG", help="where the path starts (default 0,0,90)"
    )
    where.add_argument(
        "--from-robot",
        action="store_true",
        help="start the path where the leader is now (its last pose), e.g. after a restart",
    )
    p.set_defaults(func=_station(cmd_path))

    p = gs.add_parser("status", help="live robots, roles, who follows whom, state, error")
    common(p)
    p.add_argument(
        "--wait", type=positive("--wait"), default=1.5, help="s to listen before printing"
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=_station(cmd_status))

    p = gs.add_parser("watch", help="live terminal view of every robot")
    common(p)
    p.add_argument("--period", type=positive("--period"), default=0.5)
    p.add_argument("--json", action="store_true", help="one JSON object per refresh (JSON lines)")
    p.add_argument("--duration", type=positive("--duration"), default=None)
    p.set_defaults(func=_station(cmd_watch))

    p = gs.add_parser("estop", help="stop every robot (latched until a resume names it)")
    common(p)
    p.add_argument("--reason", default="operator")
    p.set_defaults(func=_station(cmd_estop))

    p = gs.add_parser(
        "resume", help="explicit resume: clears every latch the live processes report"
    )
    common(p)
    p.add_argument("--reason", default="operator")
    p.add_argument(
        "--wait", type=positive("--wait"), default=2.0, help="s to listen for statuses (default 2)"
    )
    p.add_argument(
        "--latch",
        type=count("--latch", 2**63 - 1),
        action="append",
        default=[],
        metavar="ID",
        help="clear only this latch id (repeatable)",
    )
    p.set_defaults(func=_station(cmd_resume))

    for name, helptext in (
        ("run", "the station: serve path and last poses, record metrics and dashboard"),
        ("record", "the station, recording a run: convoy ground record FILE.rrd|FILE.mcap"),
        ("view", "the station, hosting a Rerun server (or with --foxglove a Foxglove one)"),
    ):
        p = gs.add_parser(name, help=helptext)
        add_station_args(p, name)
        p.set_defaults(func=_station(cmd_run))
    return gs


def add_ui_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--http",
        default=DEFAULT_HTTP,
        metavar="HOST:PORT",
        help=f"where the web page listens (default {DEFAULT_HTTP}; port 0 picks a free one); "
        "any non-loopback address requires the printed token",
    )
    p.add_argument(
        "--require-token",
        action="store_true",
        help="require the token even on loopback (as any other address does)",
    )
    p.add_argument("--leader", default="L", help="the leader the page sends paths to (default L)")


def _register_ui(ground_actions: Any) -> None:
    """Add ``convoy ground ui``: the flags of ``ground run`` and those of the page."""

    p = ground_actions.add_parser(
        "ui", help="the station with its web page: choose the path, drive the fleet, watch it live"
    )
    add_station_args(p, "ui")
    add_ui_args(p)
    p.set_defaults(func=cmd_ui)


def _register_export(gs: Any) -> None:
    """Add ``convoy ground ros2`` to the ground actions' subparsers."""
    p = gs.add_parser("ros2", help="publish the convoy as ROS 2 topics on rmw_zenoh (RViz2)")
    add_agent_args(p)
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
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
        help="a second Zenoh session to the ROS 2 graph's rmw_zenohd, e.g. tcp/127.0.0.1:7447",
    )
    p.add_argument("--node-name", default="convoy_ground", help="ROS node name")
    p.add_argument(
        "--rate", type=positive("--rate"), default=50.0, help="most state per robot a second"
    )
    p.add_argument("--duration", type=positive("--duration"), default=None, help="exit after s")
    p.set_defaults(func=command(cmd_ros2, ExportOptions, lambda ns: "ground-ros2"))


def register(sub: Any) -> None:
    actions = _register_ground(sub)
    _register_ui(actions)
    _register_export(actions)
