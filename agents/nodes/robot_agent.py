"""``convoy leader`` and ``convoy follower``: one robot's agent in an OS process of its own.

The agent is a role's (:class:`~convoy.agents.nodes.leader_agent.LeaderAgent`,
:class:`~convoy.agents.nodes.follower_agent.FollowerAgent`, both on
:class:`~convoy.agents.nodes.agent_base.RobotAgent`), paced in real time or in lockstep
(:mod:`~convoy.agents.runtime.pacing`, ``--lockstep``) and driven by a
:class:`~convoy.agents.nodes.executor.SessionExecutor` on the process's own session.
:func:`make_agent` is the one place a configuration picks its role.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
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
from convoy.agents.runtime.pacing import Lockstep, Pacing, RealTime
from convoy.agents.runtime.session import AgentContext, BusOptions, agent_session
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS
from convoy.protocol.robot import PROFILES

__all__ = [
    "AgentOptions",
    "RobotOptions",
    "make_agent",
    "pacing_of",
    "robot_config",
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


@dataclass(frozen=True, kw_only=True)
class RobotOptions:
    """How an agent drives its robot: the options ``convoy leader``, ``convoy follower`` and each
    robot ``convoy agents`` hosts share (times in s, distances in m).

    Attributes:
        robot_profile: the robot's geometry and limits (a key of ``protocol.robot.PROFILES``).
        controller: a leader's law (None: smc); a follower's inner law (None: kanayama), except
            in ``convoy agents``, where it is the leaders' law only.
        ttl: the time-to-live of every command sent.
        deadline: time without fresh feedback (or predecessor data) before holding.
        rearm_after: an outage longer than this holds until an operator's resume.
        lockstep: answer every feedback in step order (else real time).
        lockstep_timeout: how long a lockstep agent waits for a step.
        max_start_distance: a leader refuses a path that starts farther than this from it.
        path_build_timeout: a leader refuses a path whose reference takes longer to build.
        gap: a follower's gap, m of arc behind the robot it follows.
        follower_mode: ``track`` or ``mimic``.
        window: m of predecessor trail a follower keeps (None: the default).
        duration: exit after this many s (None: run until stopped).
    """

    robot_profile: str = "default"
    controller: str | None = None
    ttl: float = 0.3
    deadline: float = 0.5
    rearm_after: float = 2.0
    lockstep: bool = False
    lockstep_timeout: float = 5.0
    max_start_distance: float = DEFAULT_MAX_START_DISTANCE
    path_build_timeout: float = DEFAULT_PATH_BUILD_TIMEOUT
    gap: float = 0.30
    follower_mode: str = "track"
    window: float | None = None
    duration: float | None = None

    def __post_init__(self) -> None:
        if self.robot_profile not in PROFILES:
            raise ConfigError(
                f"robot_profile: {self.robot_profile!r} is not one of {sorted(PROFILES)}"
            )
        if self.controller is not None and self.controller not in CONTROLLERS:
            raise ConfigError(f"controller: {self.controller!r} is not one of {CONTROLLERS}")


@dataclass(frozen=True, kw_only=True)
class AgentOptions:
    """One robot's agent in a process of its own (``convoy leader``, ``convoy follower``).

    Attributes:
        bus: the fleet's bus.
        robot_id: this robot's id (a valid key chunk).
        follows: the id of the robot it follows; None for a leader.
        start: the initial pose (x m, y m, theta rad), None to take the robot's.
        bootstrap: query the last pose (and a leader's path) at start.
        robot: how it drives.
    """

    bus: BusOptions
    robot_id: str
    follows: str | None = None
    start: tuple[float, float, float] | None = None
    bootstrap: bool = True
    robot: RobotOptions = field(default_factory=RobotOptions)

    @property
    def role(self) -> str:
        return "leader" if self.follows is None else "follower"


def robot_config(
    robot: RobotOptions,
    follows: str | None,
    start: tuple[float, float, float] | None,
    *,
    gap: float | None = None,
    hosted: bool = False,
) -> RobotConfig:
    """The :class:`RobotConfig` of one robot: a leader unless it ``follows`` one. ``hosted``: as
    ``convoy agents`` runs it (its controller is the leaders' law only)."""
    spec = PROFILES[robot.robot_profile]
    if hosted:
        return RobotConfig(
            follows=follows,
            spec=spec,
            start=start,
            controller=robot.controller or "smc",
            gap=robot.gap if gap is None else gap,
            mode=robot.follower_mode,
            window=robot.window if follows is not None else None,
        )
    if follows is None:
        return RobotConfig(spec=spec, start=start, controller=robot.controller or "smc")
    return RobotConfig(
        follows=follows,
        spec=spec,
        start=start,
        follower_controller=robot.controller,
        gap=robot.gap if gap is None else gap,
        mode=robot.follower_mode,
        window=robot.window,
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


def run_robot_agent(opts: AgentOptions) -> int:
    rid = opts.robot_id
    if opts.follows == rid:
        raise ConfigError(f"--follow {rid}: a robot cannot follow itself (--id {rid})")
    config = robot_config(opts.robot, opts.follows, opts.start)
    robot = opts.robot
    with agent_session(opts.bus, opts.role, rid) as ctx:
        refuse_a_second_agent(ctx, rid)
        agent = make_agent(
            ctx,
            config,
            pacing=pacing_of(robot.lockstep, robot.lockstep_timeout),
            ttl=robot.ttl,
            deadline=robot.deadline,
            rearm_after=robot.rearm_after,
            max_start_distance=robot.max_start_distance,
            path_build_timeout=robot.path_build_timeout,
        )
        if opts.bootstrap:
            agent.bootstrap()
        executor = SessionExecutor(ctx.bus, ctx.stop)
        executor.add(agent)
        executor.spin(robot.duration)
    return 0
