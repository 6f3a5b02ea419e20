"""Component tests: a chain's agents on one :class:`SharedBus` decide exactly what the same agents
decide on buses of their own (in-memory bus, stepped by hand on a fake clock, paper noise so the
estimator and the follower have work to do)."""

from __future__ import annotations

import math
from typing import Any

import pytest
from convoy.agents.core.build import RobotConfig
from convoy.agents.nodes.multi_agent import SharedBus
from convoy.agents.nodes.robot_agent import make_agent
from convoy.agents.nodes.sim_host import SimHost
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS
from convoy.protocol.errors import ConfigError
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import EncoderFeedback, EStop, Path, Pose, Resume
from convoy.protocol.messages import WheelCommand as Cmd
from convoy.protocol.robot import RobotSpec
from convoy.sim.noise import load_profile
from helpers import FakeClock

FLEET = "shared"
PERIOD_NS = 20_000_000
CHAIN = [("L", None), ("F1", "L"), ("F2", "F1"), ("F3", "F2")]


def _run(
    monkeypatch: pytest.MonkeyPatch, shared: bool, steps: int, corked: bool = False
) -> dict[str, Any]:
    clock = FakeClock().install(monkeypatch)  # a fresh one per run: both runs start alike
    net = MemoryNetwork()
    spec = RobotSpec()
    ground = net.bus("ground")
    cmds = ground.subscribe(keys.cmd_key(FLEET, keys.ANY), Cmd, mode="queue", maxlen=100_000)
    poses = ground.subscribe(keys.pose_key(FLEET, keys.ANY), Pose, mode="queue", maxlen=100_000)
    probe = ground.subscribe(keys.cmd_key(FLEET, keys.ANY), Cmd, mode="queue", maxlen=100_000)
    starts = [(0.0, -0.3 * i, math.pi / 2) for i in range(len(CHAIN))]
    host = SimHost(
        AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
        [(rid, s) for (rid, _), s in zip(CHAIN, starts, strict=True)],
        spec,
        load_profile("paper"),
        seed=3,
    )
    one = SharedBus(net.bus("agents"), FLEET, frozenset(r for r, _ in CHAIN)) if shared else None
    agents = []
    for i, ((rid, follows), start) in enumerate(zip(CHAIN, starts, strict=True)):
        bus: Bus
        if one is not None:
            one.owner = i
            bus = one
        else:
            bus = net.bus(rid)
        role = "leader" if follows is None else "follower"
        config = RobotConfig(follows=follows, spec=spec, gap=0.30, start=start)
        agents.append(make_agent(AgentContext(bus, FLEET, role, rid), config))

    def step(n: int) -> None:
        for _ in range(n):
            host.advance()
            if corked:
                assert one is not None
                one.cork()  # as `convoy agents` does around a pass
            for a in agents:
                a.spin_once()
            if corked:
                assert one is not None
                assert not probe.drain(), "a corked put went out"
                one.uncork()
                assert probe.drain(), "the uncork sent nothing"
            clock.ns += PERIOD_NS

    step(5)
    path = Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=5)
    ground.publish(keys.path_key(FLEET, "L"), path, QoS.COMMAND)
    step(steps)
    # An e-stop reaches every hosted agent at once; a resume naming it releases them.
    stop = ground.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=7), QoS.COMMAND)
    step(3)
    assert isinstance(stop, EStop)
    ground.publish(keys.estop_key(FLEET), Resume(clears=(7,)), QoS.COMMAND)
    step(20)
    return {
        "cmds": [(r.key, r.message.left, r.message.right, r.message.step) for r in cmds.drain()],
        "poses": [
            (r.key, r.message.x, r.message.y, r.message.theta, r.message.step)
            for r in poses.drain()
        ],
        "states": [a.status.state for a in agents],
        "rejected": [dict(a.ctx.app_rejected) for a in agents],
    }


def test_a_chain_on_one_shared_bus_decides_exactly_as_on_buses_of_its_own(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    alone = _run(monkeypatch, shared=False, steps=150)
    together = _run(monkeypatch, shared=True, steps=150)
    assert len(alone["cmds"]) > 4 * 150
    assert together == alone
    assert together["states"] == ["tracking"] * len(CHAIN)


def test_a_corked_pass_decides_the_same_and_sends_it_all_at_the_uncork(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The host corks each pass: a hosted follower still reads its predecessor's pose at once
    (from the publisher, not the bus), and every held pose and command reaches the station."""
    alone = _run(monkeypatch, shared=False, steps=60)
    corked = _run(monkeypatch, shared=True, steps=60, corked=True)
    assert corked == alone


def test_a_view_keeps_the_bus_bounds_and_counts_what_it_drops() -> None:
    net = MemoryNetwork()
    shared = SharedBus(net.bus("agents"), FLEET, frozenset({"L"}))
    sim = net.bus("sim")
    key = keys.encoder_key(FLEET, "L")
    view = shared.subscribe(key, EncoderFeedback, mode="queue", maxlen=2)
    newest = shared.subscribe(key, EncoderFeedback)  # latest mode
    for k in range(5):
        fb = EncoderFeedback(
            left_ticks=k,
            right_ticks=k,
            ticks_per_rev=360,
            robot_time=0.02 * k,
            step=k,
            heading=None,
        )
        sim.publish(key, fb)
    assert [r.message.step for r in view.drain()] == [3, 4]  # the oldest dropped
    assert shared.rejected()["overflow"] == 3
    taken = newest.take()
    assert taken is not None and taken.message.step == 4
    assert newest.take() is None  # nothing new since
    with pytest.raises(ConfigError, match="mode"):
        shared.subscribe(key, EncoderFeedback, mode="lifo")  # type: ignore[arg-type]
