"""Registers every ``convoy`` subcommand except ``track`` (defined beside the parser)."""

from __future__ import annotations

import argparse
import threading
from typing import Any

__all__ = ["register"]


def cmd_router(ns: argparse.Namespace) -> int:
    from agents.runtime import install_stop_signals
    from protocol.config import zenoh_config_from_args
    from protocol.zenoh_bus import run_router

    config = zenoh_config_from_args(ns)
    stop = threading.Event()
    install_stop_signals(stop)
    print(f"convoy router listening on {', '.join(config.listen) or 'defaults'}", flush=True)
    run_router(config, stop)
    return 0


def register(sub: Any) -> None:
    from agents import demo, ground, launch, multi_agent, robot_agent, serial_driver, sim_host
    from protocol.config import add_zenoh_args

    sim_host.register(sub)
    robot_agent.register(sub)
    ground.register(sub)
    demo.register(sub)
    launch.register(sub)
    multi_agent.register(sub)
    serial_driver.register(sub)

    p = sub.add_parser("router", help="a Zenoh router (the Python library; no extra binary)")
    add_zenoh_args(p)
    p.add_argument("--fleet", default=None, help="accepted for uniformity; a router serves all")
    p.set_defaults(func=cmd_router, mode="router")

    try:
        from agents import report
    except ImportError:  # the report needs only optional extras at run time
        return
    report.register(sub)
