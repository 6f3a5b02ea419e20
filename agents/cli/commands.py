"""Registers every ``convoy`` subcommand except ``track`` (defined beside the parser)."""

from __future__ import annotations

import argparse
import threading
from typing import Any

__all__ = ["register"]


def cmd_router(ns: argparse.Namespace) -> int:
    from convoy.agents.runtime.agent import install_stop_signals
    from convoy.protocol.config import zenoh_config_from_args
    from convoy.protocol.zenoh_bus import run_router

    config = zenoh_config_from_args(ns)
    stop = threading.Event()
    install_stop_signals(stop)
    print(f"convoy router listening on {', '.join(config.listen) or 'defaults'}", flush=True)
    run_router(config, stop)
    return 0


def register(sub: Any) -> None:
    from convoy.agents.nodes import (
        ground,
        mcu_sim,
        multi_agent,
        robot_agent,
        ros2_driver,
        ros2_export,
        serial_driver,
        sim_host,
        ui,
    )
    from convoy.agents.tools import demo, launch, report
    from convoy.protocol.config import add_zenoh_args

    sim_host.register(sub)
    robot_agent.register(sub)
    ground_actions = ground.register(sub)
    ui.register(ground_actions)
    ros2_export.register(ground_actions)
    demo.register(sub)
    launch.register(sub)
    multi_agent.register(sub)
    serial_driver.register(sub)
    ros2_driver.register(sub)
    mcu_sim.register(sub)

    p = sub.add_parser("router", help="a Zenoh router (the Python library; no extra binary)")
    add_zenoh_args(p)
    p.add_argument("--fleet", default=None, help="accepted for uniformity; a router serves all")
    p.set_defaults(func=cmd_router, mode="router")
    report.register(sub)
