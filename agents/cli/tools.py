"""``convoy track``, ``convoy demo``, ``convoy launch`` and ``convoy report``: the tools' flags and
the translation to :class:`~convoy.agents.tools.track.TrackOptions` (a ``RunSetup``),
:class:`~convoy.agents.tools.demo.DemoOptions`, :class:`~convoy.agents.tools.launch.LaunchOptions`
and :class:`~convoy.agents.tools.report.ReportOptions`."""

from __future__ import annotations

import argparse
from typing import Any

from convoy.agents.cli.common import command, options
from convoy.agents.cli.flags import add_run_args, count, positive
from convoy.agents.cli.values import parse_assignments
from convoy.agents.tools.demo import DemoOptions, run_demo
from convoy.agents.tools.launch import LaunchOptions, cmd_launch
from convoy.agents.tools.report import ReportOptions, cmd_report
from convoy.agents.tools.track import RunSetup, TrackOptions, cmd_track
from convoy.sim.noise import load_profile

__all__ = ["register", "run_spec_from_args"]


def run_spec_from_args(ns: argparse.Namespace) -> RunSetup:
    """Build a validated RunSetup from parsed flags (ConfigError names the flag)."""
    from convoy.agents.runtime.files import load_waypoints

    overrides = parse_assignments(ns.noise_set, "--noise-set")
    profile = load_profile(ns.noise, toml_path=ns.noise_file, overrides=overrides or None)
    shape: str = ns.shape
    points: tuple[tuple[float, float], ...] = ()
    if ns.waypoints:
        shape, points = "waypoints", tuple(load_waypoints(ns.waypoints))
    return RunSetup(
        shape=shape,
        size=ns.size,
        speed=ns.speed,
        points=points,
        repetitions=max(1, ns.repetitions),
        controller=ns.controller,
        followers=ns.followers,
        robot_profile=ns.robot_profile,
        gap=ns.gap,
        topology=ns.topology,
        follower_mode=ns.follower_mode,
        noise=ns.noise,
        noise_profile=profile,
        duration=ns.duration,
        seed=ns.seed,
        relative=ns.relative,
        headway=ns.headway,
    )


def _launch_vars(ns: argparse.Namespace) -> tuple[tuple[str, str], ...]:
    return tuple(parse_assignments(ns.var, "--var", "NAME=VALUE", strip=False).items())


def cmd_demo(ns: argparse.Namespace) -> int:
    return run_demo(options(DemoOptions, ns, run=run_spec_from_args(ns)))


def _register_track(sub: Any) -> None:
    p = sub.add_parser("track", help="deterministic in-process closed-loop run (no middleware)")
    add_run_args(p, duration=60.0)
    p.add_argument("--series", metavar="CSV", help="write leader-minus-follower x, y, theta")
    p.add_argument("--report", metavar="JSON", help="also write the JSON report to a file")
    p.set_defaults(func=command(cmd_track, TrackOptions, run=run_spec_from_args))


def _register_demo(sub: Any) -> None:
    p = sub.add_parser("demo", help="sim, leader, followers and ground station as processes")
    add_run_args(p, duration=20.0)
    p.add_argument("--lockstep", action="store_true", help="deterministic, as fast as possible")
    p.add_argument("--report", metavar="JSON", help="write the report (with pids) here")
    p.add_argument("--rrd", metavar="FILE", help="record a Rerun file (needs the viz extra)")
    p.add_argument(
        "--mcap", metavar="FILE", help="record an MCAP file with ROS 2 types (the ros2 extra)"
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="IP:PORT",
        help="the station serves a live Foxglove view here (default 127.0.0.1:8765)",
    )
    p.add_argument("--fleet", default="demo")
    p.add_argument(
        "--one-agent-process",
        action="store_true",
        help="run every robot's agent in one process (convoy agents) instead of one each",
    )
    p.add_argument(
        "--agent-processes",
        type=count("--agent-processes", 1000),
        default=0,
        metavar="N",
        help="run the robots' agents in N convoy agents processes, each a run of the chain "
        "(0, the default: one process per robot)",
    )
    p.add_argument("--log-dir", default=None, help="where child logs go (default: a temp dir)")
    p.add_argument(
        "--ui",
        nargs="?",
        const="127.0.0.1:8080",
        default=None,
        metavar="HOST:PORT",
        help="the station serves its web page here (default 127.0.0.1:8080; port 0: a free one) "
        "and the path is sent from it; real time only",
    )
    p.add_argument(
        "--require-token",
        action="store_true",
        help="with --ui: require the page's token even on loopback",
    )
    p.set_defaults(func=cmd_demo)


def _register_launch(sub: Any) -> None:
    p = sub.add_parser("launch", help="start and supervise one host's agents from a fleet file")
    p.add_argument("fleet_file", metavar="FLEET.toml")
    p.add_argument("--host", required=True, help="which host of the fleet file this machine is")
    p.add_argument("--var", action="append", default=[], metavar="NAME=VALUE")
    p.add_argument("--log-dir", default="convoy-logs")
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="stop everything after s"
    )
    p.add_argument("--dry-run", action="store_true", help="print the commands, start nothing")
    p.set_defaults(func=command(cmd_launch, LaunchOptions, var=_launch_vars))


def _register_report(sub: Any) -> None:
    p = sub.add_parser("report", help="PNG figures and a Markdown table from a run")
    p.add_argument("run", metavar="RUN", help="report JSON (track/demo --report), .rrd or .mcap")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.set_defaults(func=command(cmd_report, ReportOptions))


def register(sub: Any) -> None:
    _register_track(sub)
    _register_demo(sub)
    _register_launch(sub)
    _register_report(sub)
