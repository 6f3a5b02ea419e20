"""Strangers never evict or forge (issue 28, items 2 and 3), on the in-memory bus.

The station keeps vouched robots (a live token, or an agent it has bound) apart from made-up ids,
believes a status only from the sender holding the robot's token, and the operator's client takes
an answer only from that sender; an agent takes encoder feedback only from its own driver, in
order. Each test names the rule it checks.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterator
from dataclasses import dataclass

import msgspec
import pytest
from convoy.agents.core.build import RobotConfig
from convoy.agents.nodes.leader_agent import LeaderAgent
from convoy.agents.nodes.sim_host import SimHost
from convoy.agents.runtime.intake import FeedbackIntake
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.session import AgentContext
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.codec import encode, with_header
from convoy.protocol.errors import ConfigError
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import EStop, Header, Path, Pose, Status
from convoy.protocol.messages import WheelCommand as Cmd
from convoy.protocol.robot import RobotSpec
from convoy.sim.noise import load_profile
from helpers import FakeClock

FLEET = "strangers"
NS = 1_000_000_000
PERIOD_NS = 20_000_000


def _served_path(net: MemoryNetwork, rid: str) -> Path | None:
    got = net.bus(f"ask-{rid}").get(keys.path_key(FLEET, rid), Path)
    return got[0].message if got else None


def _state(station: GroundStation, rid: str) -> str:
    rows = {r["id"]: r for r in Operator.of(station).status_table()}
    return str(rows[rid]["state"]) if rid in rows else "(no row)"


# -- the robot table ------------------------------------------------------------------------------
def test_made_up_ids_never_evict_a_robot_with_a_token_nor_its_served_path() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, max_robots=8, max_unvouched=16)
    agents = {rid: net.bus(rid) for rid in ("L", "F1")}
    tokens = [
        agents["L"].declare_token(keys.alive_key(FLEET, "leader", "L")),
        agents["F1"].declare_token(keys.alive_key(FLEET, "follower", "F1")),
    ]

    def heartbeat() -> None:
        for rid, bus in agents.items():
            role = "leader" if rid == "L" else "follower"
            st = Status(role=role, state="tracking", path_id=3)
            bus.publish(keys.status_key(FLEET, rid), st)
        station.poll()

    heartbeat()
    station.remember_path("L", Path(path_id=3, shape="circle", size=0.5, speed=0.2))
    flood = net.bus("flood")
    status = encode(Status(role="leader", state="tracking", path_id=9))
    path = encode(Path(path_id=9, shape="line", size=3.0, speed=0.5))
    for i in range(5_000):
        rid = f"X{i}"
        net.inject(keys.status_key(FLEET, rid), status)
        net.inject(keys.path_key(FLEET, rid), path)
        if i % 32 == 0:  # within the path subscription's queue
            station.poll()
    heartbeat()
    assert set(station.robots) == {"L", "F1"}
    assert len(station.robots.unvouched) == 16
    # (each id is heard twice, its status and then its path, in a poll of 32 ids)
    assert station.rejected["unvouched_table_full"] >= 5_000 - 16
    assert station.robots.evicted == 0 and station.rejected["robot_table_full"] == 0
    assert _state(station, "L") == "tracking" and _state(station, "F1") == "tracking"
    served = _served_path(net, "L")
    assert served is not None and served.path_id == 3
    assert [r["id"] for r in Operator.of(station).status_table()] == ["F1", "L"]
    flood.close()
    del tokens


def test_a_token_promotes_an_unvouched_id_and_a_bound_agent_outlasts_token_floods() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, max_robots=4, max_unvouched=4)
    bus = net.bus("L")
    bus.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    station.poll()
    assert "L" in station.robots.unvouched and "L" not in station.robots
    token = bus.declare_token(keys.alive_key(FLEET, "leader", "L"))
    bus.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking"))
    station.poll()
    assert "L" in station.robots and "L" not in station.robots.unvouched
    # Made-up tokens are vouched ids too; they push each other out, never the bound agent.
    forger = net.bus("forger")
    fakes = [forger.declare_token(keys.alive_key(FLEET, "leader", f"T{i}")) for i in range(50)]
    for i in range(50):
        forger.publish(keys.pose_key(FLEET, f"T{i}"), Pose(x=0.0, y=0.0, theta=0.0))
        station.poll()
    assert "L" in station.robots and len(station.robots) == 4
    assert station.robots.evicted == 47
    assert _state(station, "L") == "tracking"
    del fakes, token


def test_the_pages_listeners_hear_only_vouched_robots() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    heard: list[str] = []

    class Listener:
        def on_message(self, stream: str, rid: str, rec: object) -> None:
            heard.append(rid)

        def on_event(self, kind: str, msg: object) -> None:
            pass

    station.listeners.append(Listener())
    bus = net.bus("L")
    token = bus.declare_token(keys.alive_key(FLEET, "leader", "L"))
    bus.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    for i in range(100):
        net.bus("flood").publish(keys.pose_key(FLEET, f"X{i}"), Pose(x=0.0, y=0.0, theta=0.0))
    station.poll()
    assert heard == ["L"]
    del token


# -- statuses and acks ----------------------------------------------------------------------------
def _bound_leader(net: MemoryNetwork, station: GroundStation) -> tuple[MemoryBus, object]:
    bus = net.bus("L")
    token = bus.declare_token(keys.alive_key(FLEET, "leader", "L"))
    bus.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    station.poll()
    return bus, token


def test_a_forged_status_is_neither_shown_nor_an_ack_and_the_path_is_not_served(
    fake_clock: FakeClock,
) -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    leader, token = _bound_leader(net, station)
    fake_clock.advance(NS)  # the agent known, alone, for longer than SETTLE_AFTER
    net.bus("ops").publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=5))
    leader.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="stopped"))
    path = Path(path_id=4, shape="line", size=3.0, speed=0.5)
    net.bus("ground-cli").publish(keys.path_key(FLEET, "L"), path)
    # Another process on the robot's status key, with its source copied but its own epoch.
    forger = net.bus("L")
    forger.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking", path_id=4))
    leader.publish(
        keys.status_key(FLEET, "L"),
        Status(role="leader", state="fault", path_id=4, path_refused=True, detail="far"),
    )
    station.poll()
    assert _state(station, "L") == "fault"
    view = station.robots["L"]
    assert view.path_acks[4].path_refused
    assert station.rejected["status_unvouched"] == 1
    assert _served_path(net, "L") is None
    # Settled before the forger spoke: the agent's answers are still taken.
    assert station.agent_conflict("L") == ""
    assert station.robots["L"].claimant == ("L", forger.epoch)
    del token


def test_two_senders_heard_before_the_binding_settled_show_a_conflict() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    leader, token = _bound_leader(net, station)
    forger = net.bus("L")
    forger.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking"))
    station.poll()
    row = {r["id"]: r for r in Operator.of(station).status_table()}["L"]
    assert row["state"] == "conflict"
    assert "two senders claim to be L's leader" in row["detail"]
    assert "two senders" in station.agent_conflict("L")
    del token, leader


def test_a_status_without_the_roles_token_is_not_believed() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    net.bus("X").publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking"))
    station.poll()
    assert _state(station, "L") == "(no row)"
    assert station.rejected["status_unvouched"] == 1


def test_a_restarted_agent_is_bound_once_its_old_token_is_gone() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    old, token = _bound_leader(net, station)
    assert station.robots["L"].agent == ("leader", "L", old.epoch)
    old.close()
    station.poll()
    assert station.robots["L"].agent is None
    _, token2 = _bound_leader(net, station)
    new = station.robots["L"].agent
    assert new is not None and new[2] != old.epoch
    assert _state(station, "L") == "idle"
    del token, token2


def test_a_silent_agent_is_replaced_after_rebind_after(fake_clock: FakeClock) -> None:
    """A restart whose token gap the station missed: the old sender silent 2 s, a new one binds."""
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    leader, token = _bound_leader(net, station)
    other = net.bus("L")
    other.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking"))
    station.poll()
    assert station.robots["L"].agent == ("leader", "L", leader.epoch)
    fake_clock.advance(int(2.1 * NS))
    other.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking"))
    station.poll()
    assert station.robots["L"].agent == ("leader", "L", other.epoch)
    del token


def _answering(
    net: MemoryNetwork, bus: MemoryBus, stop: threading.Event, *, refuse: bool, heartbeat: bool
) -> threading.Thread:
    """A leader (or a forger) answering each path it hears: refused or accepted."""
    sub = bus.subscribe(keys.path_key(FLEET, "L"), Path, mode="queue")

    def run() -> None:
        while not stop.is_set():
            for rec in sub.drain():
                bus.publish(
                    keys.status_key(FLEET, "L"),
                    Status(
                        role="leader",
                        state="fault" if refuse else "tracking",
                        path_id=rec.message.path_id,
                        path_refused=refuse,
                        detail="path refused: starts 2 m away" if refuse else "",
                    ),
                )
            if heartbeat:
                bus.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
            bus.wakeup.wait(0.1)
            bus.wakeup.clear()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


@pytest.mark.parametrize("forger_first", [True, False], ids=["forger-first", "agent-first"])
def test_a_forged_accepted_ack_never_makes_send_path_say_accepted(forger_first: bool) -> None:
    net = MemoryNetwork()
    real = net.bus("L")
    forger = net.bus("L")  # the leader's own source, its own epoch
    token = real.declare_token(keys.alive_key(FLEET, "leader", "L"))
    first, second = (forger, real) if forger_first else (real, forger)
    station = GroundStation(net.bus("ground-cli"), FLEET, serve=False, streams=("status",))
    first.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    station.poll()
    stop = threading.Event()
    op = Operator.of(station)
    threads = [_answering(net, real, stop, refuse=True, heartbeat=True)]
    if not forger_first:
        # The agent known first: bound for SETTLE_AFTER with no other sender heard.
        assert op.wait(lambda: station.agent_settled("L"), 5.0)
    threads.append(_answering(net, forger, stop, refuse=False, heartbeat=False))
    try:
        path = Path(path_id=11, shape="line", size=1.0, speed=0.2)
        expected = "cannot be trusted" if forger_first else "refused the path"
        with pytest.raises(ConfigError, match=expected):
            op.send_path("L", path, wait=5.0)
        assert "L" not in station.paths
    finally:
        stop.set()
        for t in threads:
            t.join(5)
    del token, second


# -- encoder feedback -----------------------------------------------------------------------------
@dataclass
class Rig:
    net: MemoryNetwork
    clock: FakeClock
    host: SimHost
    leader: LeaderAgent
    status: Subscription[Status]
    cmds: Subscription[Cmd]

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.host.advance()
            self.leader.spin_once()
            self.clock.ns += PERIOD_NS

    def state(self) -> str:
        return self.status.snapshot()[keys.status_key(FLEET, "L")].message.state

    def cmds_of_l(self) -> list[Cmd]:
        return [r.message for r in self.cmds.drain() if r.key == keys.cmd_key(FLEET, "L")]


@pytest.fixture
def rig(fake_clock: FakeClock) -> Iterator[Rig]:
    net = MemoryNetwork()
    ground = net.bus("ground")
    status: Subscription[Status] = ground.subscribe(
        keys.status_key(FLEET, keys.ANY), Status, mode="queue", maxlen=10_000
    )
    cmds: Subscription[Cmd] = ground.subscribe(
        keys.cmd_key(FLEET, keys.ANY), Cmd, mode="queue", maxlen=100_000
    )
    start = (0.0, 0.0, math.pi / 2)
    host = SimHost(
        AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
        [("L", start)],
        RobotSpec(),
        load_profile("ideal"),
        seed=1,
    )
    leader = LeaderAgent(AgentContext(net.bus("L"), FLEET, "leader", "L"), RobotConfig(start=start))
    r = Rig(net, fake_clock, host, leader, status, cmds)
    ground.publish(
        keys.path_key(FLEET, "L"),
        Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=5),
        QoS.COMMAND,
    )
    r.step(50)
    assert r.state() == "tracking"
    yield r
    for b in (ground, host.ctx.bus, leader.ctx.bus):
        b.close()


def test_a_genuine_feedback_replayed_later_is_dropped_not_a_fault(rig: Rig) -> None:
    genuine = rig.leader.prev_fb
    assert genuine is not None
    rig.step(10)  # 0.2 s later
    rig.net.inject(keys.encoder_key(FLEET, "L"), encode(genuine))
    rig.step(20)
    assert rig.state() == "tracking"
    assert rig.leader.ctx.app_rejected["feedback_replay"] == 1
    assert not rig.leader.estop.holds.active


def test_a_strangers_feedback_flood_latches_nothing_and_adds_no_command(rig: Rig) -> None:
    real = rig.leader.prev_fb
    assert real is not None
    rig.cmds_of_l()
    for k in range(50):
        for j in range(20):  # other epochs of the driver's source, and other sources
            h = Header(
                source="sim" if j % 2 else f"x{j}",
                epoch=1000 + 50 * j + k,
                seq=10**6 + k,
                stamp_ns=rig.clock.ns,
            )
            fb = msgspec.structs.replace(real, step=k, robot_time=0.02 * k, left_ticks=-(10**6))
            rig.net.inject(keys.encoder_key(FLEET, "L"), encode(with_header(fb, h)))
        rig.step(1)
    cmds = rig.cmds_of_l()
    assert len(cmds) == 50  # one command per step of the robot's own driver
    assert rig.state() == "tracking"
    assert not rig.leader.estop.holds.active
    assert rig.leader.ctx.app_rejected["feedback_other_sender"] == 50 * 20
    assert rig.leader.ctx.app_rejected["superseded_feedback"] == 0


def test_a_driver_restarted_after_its_stream_lapsed_is_still_a_restart_fault(rig: Rig) -> None:
    old = rig.host
    old.ctx.bus.close()
    rig.clock.ns += NS  # the process restart takes longer than the deadline
    rig.host = SimHost(
        AgentContext(rig.net.bus("sim"), FLEET, "sim", "sim"),
        [("L", (old.world.x[0], old.world.y[0], old.world.theta[0]))],
        RobotSpec(),
        load_profile("ideal"),
        seed=2,
    )
    rig.step(5)
    assert rig.state() == "fault"
    assert rig.leader.ctx.app_rejected["feedback_other_sender"] == 0


def test_feedback_intake_rules() -> None:
    intake = FeedbackIntake(window_ns=NS // 2)

    def h(source: str, epoch: int, seq: int) -> Header:
        return Header(source=source, epoch=epoch, seq=seq, stamp_ns=0)

    assert intake.refuse(h("sim", 1, 1), 0) is None
    intake.accept(h("sim", 1, 1), 0)
    assert intake.refuse(h("sim", 1, 1), 10) == "feedback_replay"
    assert intake.refuse(h("sim", 2, 1), 10) == "feedback_other_sender"
    assert intake.refuse(h("x", 1, 2), 10) == "feedback_other_sender"
    assert intake.refuse(h("sim", 1, 2), 10) is None
    # Refused later by the agent (stale): not accepted, so it cannot raise the seq.
    assert intake.refuse(h("sim", 1, 10**9), 20) is None
    assert intake.refuse(h("sim", 1, 2), 30) is None
    intake.accept(h("sim", 1, 2), 30)
    # The stream lapsed: a new run takes over, and the old one never returns.
    assert intake.refuse(h("sim", 2, 1), NS) is None
    intake.accept(h("sim", 2, 1), NS)
    assert intake.refuse(h("sim", 1, 99), 3 * NS) == "feedback_other_sender"
    assert intake.refuse(h("sim", 1, 1), 3 * NS) == "feedback_other_sender"
    # A replay of the driver's own epoch, long after, is still a replay.
    assert intake.refuse(h("sim", 2, 1), 9 * NS) == "feedback_replay"
