"""``convoy leader`` and ``convoy follower``: one robot's agent in an OS process of its own.

The agent is a role's (:class:`~convoy.agents.nodes.leader_agent.LeaderAgent`,
:class:`~convoy.agents.nodes.follower_agent.FollowerAgent`, both on
:class:`~convoy.agents.nodes.agent_base.RobotAgent`), paced in real time or in lockstep
(:mod:`~convoy.agents.runtime.pacing`, ``--lockstep``) and driven by a
:class:`~convoy.agents.nodes.executor.SessionExecutor` on the process's own session.
:func:`make_agent` is the one place a configuration picks its role.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

from convoy.agents.core.build import RobotConfig
from convoy.agents.nodes.agent_base import RobotAgent
from convoy.agents.nodes.executor import SessionExecutor
from convoy.agents.nodes.follower_agent import FollowerAgent
from convoy.agents.nodes.leader_agent import (
    DEFAULT_MAX_START_DISTANCE,
    DEFAULT_PATH_BUILD_TIMEOUT,
    LeaderAgent,
)
from convoy.agents.runtime.agent import AgentContext, add_agent_args, agent_session
from convoy.agents.runtime.flags import parse_pose, positive
from convoy.agents.runtime.pacing import Lockstep, Pacing, RealTime
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS
from convoy.protocol.robot import PROFILES

__all__ = [
    "add_robot_args",
    "add_supervision_args",
    "make_agent",
    "pacing_of",
    "parse_pose",
    "run_robot_agent",
]


def make_agent(
    ctx: AgentContext,
    config: RobotConfig,
    *,
    pacing: Pacing | None = None,
    ttl: float = 0.3,
    deadline: float = 0.5,
    rearm_after: float = 2.0,
    max_start_distance: float = DEFAULT_MAX_START_DISTANCE,
    path_build_timeout: float = DEFAULT_PATH_BUILD_TIMEOUT,
) -> RobotAgent[Any]:
    """The agent of the role ``config`` describes: a leader unless it follows a robot (the
    path options are a leader's only)."""
    if config.follows is None:
        return LeaderAgent(
            ctx,
            config,
            pacing=pacing,
            ttl=ttl,
            deadline=deadline,
            rearm_after=rearm_after,
            max_start_distance=max_start_distance,
            path_build_timeout=path_build_timeout,
        )
    return FollowerAgent(
        ctx, config, pacing=pacing, ttl=ttl, deadline=deadline, rearm_after=rearm_after
    )


def pacing_of(lockstep: bool, lockstep_timeout: float) -> Pacing:
    """The pacing ``--lockstep`` and ``--lockstep-timeout`` choose."""
    return Lockstep(lockstep_timeout) if lockstep else RealTime()


def add_robot_args(p: argparse.ArgumentParser) -> None:
    add_agent_args(p)
    p.add_argument("--id", required=True, help="this robot's id")
    p.add_argument("--start", default=None, help="initial pose x,y,heading_deg")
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
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=None,
        help="a leader's law (default smc) or a follower's inner law (default kanayama; not goto)",
    )


def add_supervision_args(p: argparse.ArgumentParser) -> None:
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


#: s a starting agent listens for another live agent of its id before it says anything itself.
SECOND_AGENT_WAIT = 0.3


def refuse_a_second_agent(ctx: AgentContext, rid: str, wait: float = SECOND_AGENT_WAIT) -> None:
    """ConfigError when a leader or follower agent for ``rid`` is alive in the fleet already: two
    would drive one robot and its followers would hold on their two epochs. Looked for before
    this process declares its token or publishes: tokens of one key cannot be told apart, and a
    second epoch on the pose key is what makes followers hold. A killed agent's token is gone
    within milliseconds, so a restart is not refused; a frozen one's lasts the link lease."""
    watch = ctx.bus.watch_alive(keys.alive_key(ctx.fleet, keys.ANY, rid))
    try:
        give_up = time.monotonic() + wait
        while True:
            held = sorted(
                k for k in watch.alive() if keys.parse_key(k).role in ("leader", "follower")
            )
            if held or time.monotonic() >= give_up or ctx.stop.is_set():
                break
            ctx.bus.wakeup.wait(0.02)
            ctx.bus.wakeup.clear()
    finally:
        watch.close()
    if held:
        raise ConfigError(
            f"--id {rid}: another agent for {rid} is alive in fleet {ctx.fleet!r} ({held[0]}); "
            "stop it first"
        )


def run_robot_agent(ns: argparse.Namespace, role: str) -> int:
    rid = keys.validate_id(ns.id, "--id")
    start = parse_pose(ns.start) if ns.start else None
    if role == "leader":
        config = RobotConfig(
            spec=PROFILES[ns.robot_profile], start=start, controller=ns.controller or "smc"
        )
    else:
        if ns.follow == rid:
            raise ConfigError(f"--follow {ns.follow}: a robot cannot follow itself (--id {rid})")
        config = RobotConfig(
            follows=keys.validate_id(ns.follow, "--follow"),
            spec=PROFILES[ns.robot_profile],
            start=start,
            follower_controller=ns.controller,
            gap=ns.gap,
            mode=ns.follower_mode,
            window=ns.window,
        )
    with agent_session(ns, role, rid) as ctx:
        refuse_a_second_agent(ctx, rid)
        agent = make_agent(
            ctx,
            config,
            pacing=pacing_of(ns.lockstep, ns.lockstep_timeout),
            ttl=ns.ttl,
            deadline=ns.deadline,
            rearm_after=ns.rearm_after,
            max_start_distance=ns.max_start_distance,
            path_build_timeout=ns.path_build_timeout,
        )
        if not ns.no_bootstrap:
            agent.bootstrap()
        executor = SessionExecutor(ctx.bus, ctx.stop)
        executor.add(agent)
        executor.spin(ns.duration)
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("leader", help="run a leader robot's agent")
    add_robot_args(p)
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="exit after this many s"
    )
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose/path")
    p.set_defaults(func=lambda ns: run_robot_agent(ns, "leader"))

    p = sub.add_parser("follower", help="run a follower robot's agent")
    add_robot_args(p)
    p.add_argument("--follow", required=True, help="id of the robot to follow")
    p.add_argument(
        "--gap", type=positive("--gap"), default=0.30, help="m of arc behind it (default 0.30)"
    )
    p.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
    p.add_argument(
        "--window", type=positive("--window"), default=None, help="m of predecessor trail to keep"
    )
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="exit after this many s"
    )
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose")
    p.set_defaults(func=lambda ns: run_robot_agent(ns, "follower"))
