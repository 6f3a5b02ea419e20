"""``convoy agents``: many robots' agents in one process, on one Zenoh session.

One process per robot is the design card's default and what a real fleet runs (an agent beside each
robot). A large simulated convoy does not need hundreds of Python processes and Zenoh sessions,
though: this host runs any number of :class:`~agents.nodes.robot_agent.RobotAgent` loops in
one loop, each with its own liveliness token, status and subscriptions, so to every other process
they look exactly like separate agents.

Agents are served in chain order (a robot after the one it follows), so in lockstep the pose of
step k-1 a follower needs was published by its predecessor in the previous pass.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from typing import Any

from convoy.agents.core.build import RobotConfig
from convoy.agents.nodes.robot_agent import RobotAgent, add_supervision_args, parse_pose
from convoy.agents.runtime.agent import (
    AgentContext,
    add_agent_args,
    install_stop_signals,
    open_bus_from_args,
)
from convoy.agents.runtime.flags import positive
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS
from convoy.protocol.robot import PROFILES

__all__ = ["AgentEntry", "parse_entry", "run_agents"]


class AgentEntry:
    """``ID`` (a leader) or ``ID:FOLLOWS[:GAP]``, optionally ``@x,y,heading_deg``."""

    def __init__(self, text: str, default_gap: float) -> None:
        body, _, pose = text.partition("@")
        parts = body.split(":")
        if not 1 <= len(parts) <= 3:
            raise ConfigError(f"--robot expects ID[:FOLLOWS[:GAP]][@x,y,deg], got {text!r}")
        self.robot_id = keys.validate_id(parts[0], "--robot id")
        self.follows = keys.validate_id(parts[1], "--robot FOLLOWS") if len(parts) > 1 else None
        try:
            self.gap = float(parts[2]) if len(parts) > 2 else default_gap
        except ValueError:
            raise ConfigError(f"--robot {text!r}: GAP must be a number of metres") from None
        if not (math.isfinite(self.gap) and self.gap > 0):
            raise ConfigError(f"--robot {text!r}: GAP must be positive")
        self.start = parse_pose(pose, "--robot ...@") if pose else None


def parse_entry(text: str, default_gap: float = 0.30) -> AgentEntry:
    return AgentEntry(text, default_gap)


def _chain_order(entries: list[AgentEntry]) -> list[AgentEntry]:
    by_id = {e.robot_id: e for e in entries}
    if len(by_id) != len(entries):
        raise ConfigError("--robot ids must be unique")
    order: list[AgentEntry] = []
    placed: set[str] = set()

    def place(e: AgentEntry, seen: tuple[str, ...]) -> None:
        if e.robot_id in placed:
            return
        if e.robot_id in seen:
            raise ConfigError(f"--robot: following loop through {' -> '.join(seen)}")
        if e.follows in by_id:
            place(by_id[e.follows], (*seen, e.robot_id))
        placed.add(e.robot_id)
        order.append(e)

    for e in entries:
        place(e, ())
    return order


def run_agents(ns: argparse.Namespace) -> int:
    if not ns.robot:
        raise ConfigError("convoy agents needs at least one --robot ID[:FOLLOWS[:GAP]][@x,y,deg]")
    entries = _chain_order([parse_entry(r, ns.gap) for r in ns.robot])
    spec = PROFILES[ns.robot_profile]
    source = keys.validate_id(ns.id, "--id")
    bus = open_bus_from_args(ns, source=source)
    stop = threading.Event()
    with bus:
        install_stop_signals(stop, bus)
        agents: list[RobotAgent] = []
        for e in entries:
            config = RobotConfig(
                follows=e.follows,
                spec=spec,
                start=e.start,
                controller=ns.controller or "smc",
                gap=e.gap,
                mode=ns.follower_mode,
                window=ns.window if e.follows is not None else None,
            )
            role = "leader" if e.follows is None else "follower"
            ctx = AgentContext(bus, ns.fleet, role, e.robot_id, stop=stop)
            agents.append(
                RobotAgent(
                    ctx,
                    config,
                    ttl=ns.ttl,
                    deadline=ns.deadline,
                    rearm_after=ns.rearm_after,
                    lockstep=ns.lockstep,
                    lockstep_timeout=ns.lockstep_timeout,
                )
            )
        for a in agents:
            a.status.update("idle", detail="started")
        end = None if ns.duration is None else time.monotonic() + ns.duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            bus.wakeup.wait(0.1)
            bus.wakeup.clear()
            for a in agents:
                a.spin_once()
        for a in agents:
            a.shutdown()
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("agents", help="many robots' agents in one process (large simulations)")
    add_agent_args(p)
    p.add_argument("--id", default="agents", help="this host's id (its session source)")
    p.add_argument("--robot", action="append", default=[], metavar="ID[:FOLLOWS[:GAP]][@x,y,deg]")
    p.add_argument("--gap", type=positive("--gap"), default=0.30, help="default gap, m of arc")
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    p.add_argument("--controller", choices=CONTROLLERS, default=None, help="the leaders' law")
    p.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
    p.add_argument(
        "--window", type=positive("--window"), default=None, help="m of trail each follower keeps"
    )
    p.add_argument("--ttl", type=positive("--ttl"), default=0.3)
    add_supervision_args(p)
    p.add_argument("--lockstep", action="store_true")
    p.add_argument("--lockstep-timeout", type=positive("--lockstep-timeout"), default=5.0)
    p.add_argument("--duration", type=positive("--duration"), default=None)
    p.set_defaults(func=run_agents)
