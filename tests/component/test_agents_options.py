"""``convoy agents`` takes every robot option a single agent takes and gives it to each hosted
agent (in-memory bus; the host runs a moment and stops)."""

from __future__ import annotations

from typing import Any

import pytest
from convoy.agents.cli.agent import robot_options
from convoy.agents.cli.main import build_parser
from convoy.agents.cli.robots import parse_robots
from convoy.agents.nodes import multi_agent, robot_agent
from convoy.agents.nodes.leader_agent import LeaderAgent
from convoy.agents.nodes.multi_agent import HostOptions
from convoy.agents.runtime.session import BusOptions
from convoy.protocol.config import ZenohConfig
from convoy.protocol.memory import MemoryNetwork

SHARED = [
    "--ttl", "0.2", "--deadline", "0.4", "--rearm-after", "3", "--lockstep-timeout", "7",
    "--max-start-distance", "2.5", "--path-build-timeout", "9", "--robot-profile", "paper",
    "--gap", "0.4", "--follower-mode", "mimic", "--window", "5", "--duration", "0.05",
]  # fmt: skip


def test_agents_and_a_follower_share_one_group_of_robot_options() -> None:
    parser = build_parser()
    host = robot_options(parser.parse_args(["agents", "--robot", "L", *SHARED]))
    single = robot_options(parser.parse_args(["follower", "--id", "F", "--follow", "L", *SHARED]))
    assert host == single
    assert (host.max_start_distance, host.path_build_timeout) == (2.5, 9.0)


def test_every_hosted_agent_gets_the_options(monkeypatch: pytest.MonkeyPatch) -> None:
    net = MemoryNetwork()
    built: list[Any] = []
    real_make = robot_agent.make_agent

    def make(*args: Any, **kw: Any) -> Any:
        agent = real_make(*args, **kw)
        built.append(agent)
        return agent

    monkeypatch.setattr(multi_agent, "open_bus", lambda opts, source: net.bus(source))
    monkeypatch.setattr(multi_agent, "install_stop_signals", lambda stop, bus=None: None)
    monkeypatch.setattr(multi_agent, "make_agent", make)
    ns = build_parser().parse_args(["agents", "--robot", "L", "--robot", "M", *SHARED])
    opts = HostOptions(
        bus=BusOptions(zenoh=ZenohConfig(), fleet="opts"),
        robots=parse_robots(["L", "M", "F1:L"], 0.4),
        robot=robot_options(ns),
    )
    assert multi_agent.run_agents(opts) == 0
    leaders = [a for a in built if isinstance(a, LeaderAgent)]
    assert len(built) == 3 and len(leaders) == 2
    for leader in leaders:
        assert (leader.max_start_distance, leader.path_build_timeout) == (2.5, 9.0)
