"""Registers every ``convoy`` subcommand, each family's from its own module."""

from __future__ import annotations

import argparse
import threading
from typing import Any

__all__ = ["register"]


def cmd_router(ns: argparse.Namespace) -> int:
    from convoy.agents.cli.zenoh_flags import zenoh_config_from_args
    from convoy.agents.runtime.session import install_stop_signals
    from convoy.protocol.zenoh_bus import run_router

    config = zenoh_config_from_args(ns)
    stop = threading.Event()
    install_stop_signals(stop)
    print(f"convoy router listening on {', '.join(config.listen) or 'defaults'}", flush=True)
    run_router(config, stop)
    return 0


def register(sub: Any) -> None:
    from convoy.agents.cli import agent, drivers, ground, sim, tools
    from convoy.agents.cli.zenoh_flags import add_zenoh_args

    tools.register(sub)
    sim.register(sub)
    agent.register(sub)
    ground.register(sub)
    drivers.register(sub)

    p = sub.add_parser("router", help="a Zenoh router (the Python library; no extra binary)")
    add_zenoh_args(p)
    p.add_argument("--fleet", default=None, help="accepted for uniformity; a router serves all")
    p.set_defaults(func=cmd_router, mode="router")
