"""Component tests: a leader and a follower agent wired to a SimHost on the in-memory bus, stepped
by hand. The clocks (``time.time_ns``, which stamps headers and receipts and times commands' TTL,
and ``time.monotonic``, the status heartbeat's) are a fake that advances one control period per
step, so staleness is exact and repeatable."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import msgspec
import pytest
from convoy.agents.core.build import RobotConfig
from convoy.agents.core.safety import MAX_LATCHES
from convoy.agents.nodes.agent_base import RobotAgent
from convoy.agents.nodes.follower_agent import FollowerAgent
from convoy.agents.nodes.leader_agent import LeaderAgent
from convoy.agents.nodes.sim_host import SimHost
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.codec import encode, with_header
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import EncoderFeedback, EStop, Header, Path, Pose, Resume, Status
from convoy.protocol.messages import WheelCommand as Cmd
from convoy.protocol.robot import RobotSpec
from convoy.sim.noise import load_profile
from helpers import FakeClock

FLEET = "comp"
NS = 1_000_000_000
PERIOD_NS = 20_000_000  # the control period, 0.02 s
START_L = (0.0, 0.0, math.pi / 2)
START_F = (0.0, -0.30, math.pi / 2)


@dataclass
class Rig:
    net: MemoryNetwork
    clock: FakeClock
    host: SimHost
    leader: LeaderAgent
    follower: FollowerAgent
    ground: MemoryBus
    status: Subscription[Status]
    cmds: Subscription[Cmd]
    truth: Subscription[Pose]

    def step(self, n: int = 1, agents: tuple[RobotAgent[Any], ...] | None = None) -> None:
        run: tuple[RobotAgent[Any], ...] = (
            (self.leader, self.follower) if agents is None else agents
        )
        for _ in range(n):
            self.host.advance()
            for a in run:
                a.spin_once()
            self.clock.ns += PERIOD_NS

    def state(self, rid: str) -> str:
        rec = self.status.snapshot().get(keys.status_key(FLEET, rid))
        assert rec is not None, f"no status from {rid}"
        return rec.message.state

    def truth_of(self, rid: str) -> Pose:
        rec = self.truth.snapshot()[keys.truth_key(FLEET, rid)]
        return rec.message

    def send_path(self) -> None:
        path = Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=5)
        self.ground.publish(keys.path_key(FLEET, "L"), path, QoS.COMMAND)


@pytest.fixture
def rig(fake_clock: FakeClock) -> Iterator[Rig]:
    clock = fake_clock
    net = MemoryNetwork()
    spec = RobotSpec()
    ground = net.bus("ground")
    any_ = keys.ANY
    status: Subscription[Status] = ground.subscribe(
        keys.status_key(FLEET, any_), Status, mode="queue", maxlen=10_000
    )
    cmds: Subscription[Cmd] = ground.subscribe(
        keys.cmd_key(FLEET, any_), Cmd, mode="queue", maxlen=10_000
    )
    truth: Subscription[Pose] = ground.subscribe(keys.truth_key(FLEET, any_), Pose)
    host = SimHost(
        AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
        [("L", START_L), ("F1", START_F)],
        spec,
        load_profile("ideal"),
        seed=1,
    )
    leader = LeaderAgent(
        AgentContext(net.bus("L"), FLEET, "leader", "L"), RobotConfig(spec=spec, start=START_L)
    )
    follower = FollowerAgent(
        AgentContext(net.bus("F1"), FLEET, "follower", "F1"),
        RobotConfig(follows="L", spec=spec, gap=0.30, start=START_F),
    )
    yield Rig(net, clock, host, leader, follower, ground, status, cmds, truth)
    for b in (ground, host.ctx.bus, leader.ctx.bus, follower.ctx.bus):
        b.close()


def _cmds_of(rig: Rig, rid: str) -> list[Cmd]:
    key = keys.cmd_key(FLEET, rid)
    return [r.message for r in rig.cmds.drain() if r.key == key]


def test_path_then_tracking(rig: Rig) -> None:
    rig.step(5)
    assert rig.state("L") == "idle"
    assert rig.truth_of("L").v == 0.0
    rig.send_path()
    rig.leader.spin_once()
    st = rig.status.snapshot()[keys.status_key(FLEET, "L")].message
    assert (st.state, st.detail, st.path_id, st.path_refused) == ("tracking", "path 1", 1, False)
    rig.step(250)  # 5 s
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    lt, ft = rig.truth_of("L"), rig.truth_of("F1")
    assert lt.v == pytest.approx(0.2, abs=0.03) and ft.v == pytest.approx(0.2, abs=0.05)
    # On the unit circle centred at (-1, 0) (start heading +y, turning left).
    assert math.hypot(lt.x + 1.0, lt.y) == pytest.approx(1.0, abs=0.03)
    assert math.hypot(ft.x + 1.0, ft.y) == pytest.approx(1.0, abs=0.05)
    # 30 cm of arc behind (a 0.2989 m chord on this circle); both drove about as far.
    assert math.hypot(lt.x - ft.x, lt.y - ft.y) == pytest.approx(0.299, abs=0.04)
    assert lt.arc_length == pytest.approx(ft.arc_length, abs=0.05)


def test_estop_zero_command_at_once_and_stays_stopped_until_resume(rig: Rig) -> None:
    rig.send_path()
    rig.step(100)
    assert rig.truth_of("L").v > 0.1
    rig.cmds.drain()
    rig.ground.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=7), QoS.COMMAND)
    # No feedback in between: the e-stop event alone makes the agents command zero.
    rig.leader.spin_once()
    rig.follower.spin_once()
    sent_now = rig.cmds.drain()
    for rid in ("L", "F1"):
        got = [r.message for r in sent_now if r.key == keys.cmd_key(FLEET, rid)]
        assert got and (got[-1].left, got[-1].right) == (0.0, 0.0), rid
        assert rig.state(rid) == "stopped"
    rig.step(1)
    assert rig.truth_of("L").v == 0.0 and rig.truth_of("F1").v == 0.0  # the host braked too
    held = (rig.truth_of("L").x, rig.truth_of("L").y)
    rig.cmds.drain()
    rig.step(100)  # 2 s: no automatic restart
    sent = [r.message for r in rig.cmds.drain()]
    assert len(sent) >= 200 and all(c.left == 0.0 and c.right == 0.0 for c in sent)
    assert (rig.truth_of("L").x, rig.truth_of("L").y) == held
    assert rig.state("L") == "stopped" and rig.state("F1") == "stopped"
    st = rig.status.snapshot()[keys.status_key(FLEET, "L")].message
    assert st.latches == (7,)  # what a resume must name
    # A Resume that names other latches changes nothing.
    rig.ground.publish(keys.estop_key(FLEET), Resume(reason="other", clears=(8,)), QoS.COMMAND)
    rig.step(5)
    assert rig.state("L") == "stopped" and rig.truth_of("L").v == 0.0
    # A retransmission of the e-stop delivered after its resume stops again: an e-stop always
    # stops, and the robots wait for a resume naming it.
    rig.ground.publish(keys.estop_key(FLEET), Resume(reason="go", clears=(7,)), QoS.COMMAND)
    rig.step(5)
    assert rig.state("L") == "tracking"
    old = with_header(
        EStop(reason="late", estop_id=7), Header(source="x", stamp_ns=rig.clock.ns - NS)
    )
    rig.net.inject(keys.estop_key(FLEET), encode(old))
    rig.step(1)
    assert rig.state("L") == "stopped" and rig.state("F1") == "stopped"
    rig.ground.publish(keys.estop_key(FLEET), Resume(reason="go", clears=(7,)), QoS.COMMAND)
    rig.step(50)
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    assert rig.truth_of("L").v > 0.1


def test_an_estop_flood_stops_everyone_keeps_every_loop_answering_and_is_cleared(
    rig: Rig,
) -> None:
    """Issue 11: 5,000 e-stops with distinct ids from one session between two steps. Every robot
    stops at once; each loop still answers every step; the latches kept stay bounded; an operator
    clears what the statuses report, round after round, and the fleet tracks again."""
    rig.send_path()
    rig.step(100)
    flood = rig.net.bus("X")
    for i in range(1, 5001):
        flood.publish(keys.estop_key(FLEET), EStop(reason="flood", estop_id=i), QoS.COMMAND)
    rig.cmds.drain()
    rig.step(1)
    sent = rig.cmds.drain()
    assert {r.key for r in sent} == {keys.cmd_key(FLEET, "L"), keys.cmd_key(FLEET, "F1")}
    assert all(r.message.left == 0.0 == r.message.right for r in sent)
    assert rig.state("L") == "stopped" and rig.state("F1") == "stopped"
    for agent in (rig.leader, rig.follower):
        assert 0 < len(agent.estop.estops) <= MAX_LATCHES
    rounds = 0
    while any(r.message.latches for r in rig.status.snapshot().values()):
        _resume_all(rig)
        rig.step(60)  # a status heartbeat (1 s) carries the next latches
        rounds += 1
        assert rounds < 40, "the flood's latches never cleared"
    rig.step(50)
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    assert rig.truth_of("L").v > 0.1


def test_stale_feedback_counted_and_not_acted_on(rig: Rig) -> None:
    rig.send_path()
    rig.step(20)
    rig.cmds.drain()
    fb = EncoderFeedback(left_ticks=0, right_ticks=0, ticks_per_rev=1000, robot_time=9.0, step=999)
    # From the simulator's own run (an age is measured against its stream's promptest feedback).
    sim = rig.host.ctx.bus
    old = with_header(
        fb, Header(source="sim", epoch=sim.epoch, seq=10**6, stamp_ns=rig.clock.ns - NS)
    )
    rig.net.inject(keys.encoder_key(FLEET, "L"), encode(old))
    rig.leader.spin_once()
    assert rig.leader.ctx.rejected().get("stale_feedback") == 1
    assert _cmds_of(rig, "L") == []  # nothing sent: the robot's TTL is what stops it
    assert rig.leader.last_step != 999
    rig.clock.ns += NS  # the next status carries the count
    rig.step(1)
    st = rig.status.snapshot()[keys.status_key(FLEET, "L")].message
    assert dict(st.rejected).get("stale_feedback") == 1


def test_feedback_superseded_before_the_loop_reached_it_is_counted(rig: Rig) -> None:
    rig.send_path()
    rig.step(20)
    assert "superseded_feedback" not in rig.leader.ctx.rejected()  # a loop that keeps up
    before = rig.leader.last_step
    for _ in range(3):  # three feedbacks before the leader's loop runs again
        rig.host.advance()
        rig.clock.ns += PERIOD_NS
    rig.cmds.drain()
    rig.leader.spin_once()
    assert rig.leader.ctx.rejected().get("superseded_feedback") == 2
    # The newest was answered (its counts include the others' ticks), and only it.
    assert rig.leader.last_step == before + 3
    assert [c.step for c in _cmds_of(rig, "L")] == [before + 3]
    rig.clock.ns += NS  # the next status carries the count
    rig.step(1)
    st = rig.status.snapshot()[keys.status_key(FLEET, "L")].message
    assert dict(st.rejected).get("superseded_feedback") == 2


def test_follower_holds_on_old_predecessor_pose_and_rejoins_on_fresh(rig: Rig) -> None:
    rig.send_path()
    rig.step(50)
    assert rig.state("F1") == "tracking"
    # The leader's loop freezes (token still there): its last pose ages past the 0.5 s deadline.
    rig.step(24, agents=(rig.follower,))
    assert rig.state("F1") == "tracking"  # 0.48 s old: still fresh
    rig.step(3, agents=(rig.follower,))
    assert rig.state("F1") == "holding"
    rig.cmds.drain()
    rig.step(5, agents=(rig.follower,))
    assert all(c.left == 0.0 == c.right for c in _cmds_of(rig, "F1"))
    rig.step(2)  # fresh leader data again
    assert rig.state("F1") == "tracking"
    rig.step(10)
    assert rig.truth_of("F1").v > 0.05


def test_follower_holds_when_predecessor_token_vanishes_and_rejoins(rig: Rig) -> None:
    rig.send_path()
    rig.step(50)
    rig.leader.token.close()  # poses still flow, but the process is not reachable any more
    rig.step(1)
    assert rig.state("F1") == "holding"
    rig.step(10)
    assert rig.state("F1") == "holding"
    assert rig.truth_of("F1").v < 0.05
    bus = rig.leader.ctx.bus
    rig.leader.token = bus.declare_token(keys.alive_key(FLEET, "leader", "L"))
    rig.step(2)
    assert rig.state("F1") == "tracking"
    # A closed bus is what a process exit looks like: the follower holds again.
    bus.close()
    rig.step(1, agents=(rig.follower,))
    assert rig.state("F1") == "holding"


# -- failsafes: outages, re-timing, restarts ---------------------------------------------------
#: The path's own wheel-speed profile on the 1 m circle at 0.2 m/s, rad/s.
PROFILE_MAX = (0.2 + 0.2 * RobotSpec().half_track) / RobotSpec().wheel_radius


def _outage(rig: Rig, steps: int) -> None:
    """The network is down: the world goes on, the agents' loops run, no feedback reaches them."""
    for _ in range(steps):
        rig.host.advance()
        for a in (rig.leader, rig.follower):
            a.enc_sub.drain()
            a.spin_once()
        rig.clock.ns += PERIOD_NS


def _detail(rig: Rig, rid: str) -> str:
    return rig.status.snapshot()[keys.status_key(FLEET, rid)].message.detail


def _resume_all(rig: Rig) -> None:
    ids = {i for r in rig.status.snapshot().values() for i in r.message.latches}
    assert ids, "nothing latched"
    rig.ground.publish(keys.estop_key(FLEET), Resume(clears=tuple(ids)), QoS.COMMAND)


def _max_wheel(cmds: list[Cmd]) -> float:
    return max(max(abs(c.left), abs(c.right)) for c in cmds)


def test_short_outage_holds_then_resumes_by_itself_without_catching_up(rig: Rig) -> None:
    rig.send_path()
    rig.step(150)
    assert rig.state("L") == "tracking"
    assert _max_wheel(_cmds_of(rig, "L")) < PROFILE_MAX * 1.1  # the path's own profile
    _outage(rig, 30)  # 0.6 s
    assert rig.state("L") == "holding" and _detail(rig, "L") == "no feedback for 0.5 s"
    assert rig.state("F1") == "holding"
    _outage(rig, 20)  # 1.0 s in all: short of --rearm-after
    assert _detail(rig, "L") == "no feedback for 1.0 s"
    rig.cmds.drain()
    retimes = rig.leader.logic.retimes
    rig.step(250)
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    assert rig.leader.logic.retimes == retimes + 1
    sent = [r.message for r in rig.cmds.drain()]
    assert sent and _max_wheel(sent) < PROFILE_MAX * 1.1, _max_wheel(sent)


def test_long_outage_holds_until_a_resume_names_it(rig: Rig) -> None:
    rig.send_path()
    rig.step(150)
    _outage(rig, 150)  # 3 s
    rig.cmds.drain()
    rig.step(50)  # feedback is back, but the outage was longer than --rearm-after
    for rid in ("L", "F1"):
        assert rig.state(rid) == "holding", rid
        assert _detail(rig, rid) == "outage 3.0 s: waiting for resume", rid
    sent = [r.message for r in rig.cmds.drain()]
    assert sent and all(c.left == 0.0 == c.right for c in sent)
    assert rig.truth_of("L").v == 0.0
    _resume_all(rig)
    rig.step(250)
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    sent = [r.message for r in rig.cmds.drain()]
    assert _max_wheel(sent) < PROFILE_MAX * 1.1, _max_wheel(sent)
    assert rig.status.snapshot()[keys.status_key(FLEET, "L")].message.latches == ()


def test_an_outage_ending_before_the_loop_supervises_still_latches(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A process stopped for 3 s between its supervision and its intake wakes with a feedback
    already received: the timer never saw the outage, the intake must."""
    rig.send_path()
    rig.step(150)
    assert rig.state("L") == "tracking"
    rig.clock.ns += 3 * NS
    rig.host.advance()
    monkeypatch.setattr(rig.leader, "_supervise", lambda: None)
    rig.leader.spin_once()
    assert rig.state("L") == "holding"
    assert _detail(rig, "L") == "outage 3.0 s: waiting for resume"


def test_a_reference_nobody_takes_is_not_sent_until_someone_subscribes(rig: Rig) -> None:
    """Each robot's references carry its publisher's own count (seq): the first one a late
    subscriber gets is the first ever sent, so none were built for nobody."""
    rig.send_path()
    rig.step(100)
    assert rig.state("L") == "tracking" and rig.state("F1") == "tracking"
    refs: Subscription[Pose] = rig.ground.subscribe(
        keys.ref_key(FLEET, keys.ANY), Pose, mode="queue", maxlen=100
    )
    rig.step(5)
    got: dict[str, list[int]] = {}
    for r in refs.drain():
        got.setdefault(r.key, []).append(r.message.header.seq)
    assert got == {keys.ref_key(FLEET, rid): [1, 2, 3, 4, 5] for rid in ("L", "F1")}


def test_robot_restart_is_a_fault_until_resume(rig: Rig) -> None:
    rig.send_path()
    rig.step(150)
    x_before = rig.leader.last.pose.x if rig.leader.last else 0.0
    # A new simulator process: new epoch, step and robot_time from 0, ticks from 0.
    old = rig.host
    old.ctx.bus.close()
    rig.host = SimHost(
        AgentContext(rig.net.bus("sim"), FLEET, "sim", "sim"),
        [("L", (old.world.x[0], old.world.y[0], old.world.theta[0])), ("F1", START_F)],
        RobotSpec(),
        load_profile("ideal"),
        seed=2,
    )
    rig.cmds.drain()
    # The new epoch is another sender until the old one's stream has lapsed (the deadline).
    rig.step(40)
    assert rig.state("L") == "fault" and _detail(rig, "L").startswith("robot restarted")
    assert all(c.left == 0.0 == c.right for c in _cmds_of(rig, "L"))
    assert rig.leader.last is not None
    assert abs(rig.leader.last.pose.x - x_before) < 0.05  # the tick reset was not a movement
    _resume_all(rig)
    rig.step(100)
    assert rig.state("L") == "tracking"


def _feedback(step: int, ticks_per_rev: int) -> EncoderFeedback:
    return EncoderFeedback(
        left_ticks=0, right_ticks=0, ticks_per_rev=ticks_per_rev, robot_time=step * 0.02, step=step
    )


def test_agents_adopt_the_spec_the_robot_serves() -> None:
    net = MemoryNetwork()
    host = SimHost(
        AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
        [("L", START_L)],
        RobotSpec(),
        load_profile("paper"),
    )
    # Configured for the default 360-count encoder: the simulated robot has the paper's 2.
    leader = LeaderAgent(AgentContext(net.bus("L"), FLEET, "leader", "L"), RobotConfig())
    assert leader.logic.spec.ticks_per_rev == 360
    host.advance()
    leader.spin_once()
    assert leader.logic.spec.ticks_per_rev == 2
    assert leader.config.compass_std == pytest.approx(load_profile("paper").compass_accuracy)
    assert leader.config.compass_std != RobotConfig().compass_std
    assert leader.ctx.app_rejected["spec_mismatch"] == 0


def test_feedback_disagreeing_with_the_spec_is_a_fault_and_a_zero_command(rig: Rig) -> None:
    rig.send_path()
    rig.step(3)
    assert rig.state("L") == "tracking"
    rig.cmds.drain()
    # From the simulator's own stream (another sender's feedback is dropped before this check).
    last = rig.leader.prev_fb
    assert last is not None
    h = msgspec.structs.replace(last.header, seq=last.header.seq + 1, stamp_ns=rig.clock.ns)
    rig.net.inject(keys.encoder_key(FLEET, "L"), encode(with_header(_feedback(3, 2), h)))
    rig.leader.spin_once()
    assert rig.state("L") == "fault"
    rec = rig.status.snapshot()[keys.status_key(FLEET, "L")]
    assert "2 ticks/rev" in rec.message.detail and "360" in rec.message.detail
    assert rig.leader.ctx.app_rejected["spec_mismatch"] == 1
    cmds = _cmds_of(rig, "L")
    assert cmds and cmds[-1].left == 0.0 and cmds[-1].right == 0.0


def test_a_robot_serving_no_spec_has_its_first_feedbacks_resolution_adopted() -> None:
    net = MemoryNetwork()
    robot = net.bus("robot")
    leader = LeaderAgent(AgentContext(net.bus("L"), FLEET, "leader", "L"), RobotConfig())
    robot.publish(keys.encoder_key(FLEET, "L"), _feedback(0, 90))
    leader.spin_once()
    assert leader.logic.spec.ticks_per_rev == 90
    assert leader.ctx.app_rejected["spec_mismatch"] == 0
    robot.publish(keys.encoder_key(FLEET, "L"), _feedback(1, 360))
    leader.spin_once()
    assert leader.ctx.app_rejected["spec_mismatch"] == 1


def test_a_sixty_second_ttl_moves_a_robot_for_the_sims_max_ttl_only(rig: Rig) -> None:
    """Issue 15: no agent, one forged command with ttl 60 s: the sim obeys it 0.3 s (its own
    --max-ttl), then stops, and says so in its status."""
    forger = rig.net.bus("X")
    forger.publish(keys.cmd_key(FLEET, "F1"), Cmd(left=5.0, right=5.0, ttl=60.0), QoS.COMMAND)
    moving = []
    for _ in range(50):  # 1 s
        rig.host.advance()
        rig.clock.ns += PERIOD_NS
        moving.append(rig.truth_of("F1").v > 0.01)
    assert any(moving[:10])
    assert not any(moving[25:])  # 0.3 s of command, then the stop (the motor lag aside)
    assert rig.host.ctx.app_rejected["cmd_ttl_capped"] == 1


def test_an_extreme_in_bounds_wheel_command_is_refused_then_saturated_and_lapses(rig: Rig) -> None:
    """Issue 11: another session sends L the largest command the wire allows (+-1e4 rad/s, ttl
    60 s). While L's agent drives, the sim refuses it (one sender at a time); once the agent is
    gone, the sim obeys it at the robot's wheel limit, for its own 0.3 s only."""
    rig.send_path()
    rig.step(100)
    forger = rig.net.bus("X")
    extreme = Cmd(left=1e4, right=-1e4, ttl=60.0)
    limit = rig.host.spec.max_wheel_speed
    for _ in range(20):
        forger.publish(keys.cmd_key(FLEET, "L"), extreme, QoS.COMMAND)
        rig.step(1)
        assert abs(rig.host.world.wheel_speed).max() <= limit * (1 + 1e-9)
    assert rig.host.ctx.app_rejected["cmd_other_source"] == 20
    assert rig.state("L") == "tracking"
    # The agent stops (killed): once its last command has lapsed, the forger's is obeyed.
    rig.step(20, agents=())
    forger.publish(keys.cmd_key(FLEET, "L"), extreme, QoS.COMMAND)
    speeds = []
    for _ in range(50):
        rig.host.advance()
        rig.clock.ns += PERIOD_NS
        speeds.append(float(abs(rig.host.world.wheel_speed[0]).max()))
    assert max(speeds) > 0.5 * limit  # it did move (a spin in place at the limit)
    assert max(speeds) <= limit * (1 + 1e-9)
    assert max(speeds[25:]) < 0.01  # stopped after the sim's 0.3 s, not the 60 s asked


@pytest.mark.parametrize(
    "bad",
    [
        Path(
            path_id=7,
            shape="waypoints",
            points=((0.0, 0.0), (0.0, 0.0), (0.0, 0.0)),
            size=1.0,
            speed=0.2,
        ),
        Path(path_id=7, shape="waypoints", points=((0.0, 0.0), (0.0, 1e-4)), size=1.0, speed=0.2),
        Path(path_id=7, shape="circle", size=0.01, speed=0.2),
        Path(path_id=7, shape="circle", size=1.0, speed=100.0),
    ],
    ids=["one-point", "0.1-mm", "radius-1-cm", "speed-100"],
)
def test_a_degenerate_path_is_refused_and_the_current_one_kept(rig: Rig, bad: Path) -> None:
    """Issue 11: a degenerate path (no length, or beyond the robot's wheels) is refused with a
    reason; the leader keeps tracking the path it had and answers every step meanwhile. (A size or
    speed of 0 cannot be decoded at all: the codec drops and counts it.)"""
    rig.send_path()
    rig.step(50)
    rig.cmds.drain()
    rig.ground.publish(keys.path_key(FLEET, "L"), bad, QoS.COMMAND)
    rig.step(10)
    assert len(_cmds_of(rig, "L")) == 10
    refusals = [d for st, d in _leader_details(rig) if "path 7 refused" in d]
    assert refusals, "no refusal published"
    assert _leader_path(rig) == 1
    rig.step(10)
    assert rig.state("L") == "tracking"


def test_ten_thousand_waypoints_are_built_aside_and_the_loop_keeps_answering(rig: Rig) -> None:
    """Issue 11: a 10,000-point path (a zigzag 1 cm wide, 100 m long) is the dearest waypoint
    path the wire carries; it is built off the control loop, and every step is answered."""
    rig.send_path()
    rig.step(20)
    pts = tuple((0.01 * (k % 2), 0.01 * k) for k in range(10_000))
    big = Path(path_id=8, shape="waypoints", points=pts, size=1.0, speed=0.2)
    rig.ground.publish(keys.path_key(FLEET, "L"), big, QoS.COMMAND)
    rig.cmds.drain()
    rig.step(5)
    assert len(_cmds_of(rig, "L")) == 5
    if rig.leader._build is not None:  # still building: let it finish, the loop never waited
        rig.leader._build[1].result(timeout=60)
    rig.step(2)
    details = _leader_details(rig)
    assert _leader_path(rig) == 8, details  # feasible: adopted, after the build


def test_copies_of_real_feedback_with_a_forged_robot_time_are_refused(rig: Rig) -> None:
    """Issue 15: five copies of the leader's real feedback with robot_time 1e9 (same header run,
    so no restart) are refused, counted; the reference and the state stay where they were."""
    rig.send_path()
    rig.step(100)  # 2 s
    real = rig.leader.prev_fb
    assert real is not None
    ref_before = rig.leader.last
    for k in range(5):
        forged = msgspec.structs.replace(real, robot_time=1e9)
        h = msgspec.structs.replace(real.header, seq=real.header.seq + 1 + k, stamp_ns=rig.clock.ns)
        rig.net.inject(keys.encoder_key(FLEET, "L"), encode(with_header(forged, h)))
        rig.leader.spin_once()
    assert rig.leader.ctx.rejected().get("feedback_time_jump") == 5
    assert rig.leader.last is ref_before  # no decision taken on a forged clock
    rig.step(50)
    assert rig.state("L") == "tracking"
    err = rig.status.snapshot()[keys.status_key(FLEET, "L")].message.tracking_error
    assert err < 0.05


def _leader_status(rig: Rig) -> Status:
    return rig.status.snapshot()[keys.status_key(FLEET, "L")].message


def _leader_path(rig: Rig) -> int | None:
    return rig.leader.logic.path_id


def _leader_details(rig: Rig) -> list[tuple[str, str]]:
    """Every (state, detail) the leader published since the last call: a refusal is one status
    (the next step's decision follows it; the station keeps it as the path's answer)."""
    key = keys.status_key(FLEET, "L")
    return [(r.message.state, r.message.detail) for r in rig.status.drain() if r.key == key]


def test_a_path_starting_far_from_the_robot_is_refused_with_the_distance(rig: Rig) -> None:
    far = Path(path_id=3, shape="line", size=1.0, speed=0.2, start_x=7.0, start_y=0.0)
    rig.ground.publish(keys.path_key(FLEET, "L"), far, QoS.COMMAND)
    rig.step(5)
    refusal = ("fault", "path 3 refused: starts 7.00 m from the robot (at most 1 m)")
    assert refusal in _leader_details(rig)
    assert _leader_path(rig) is None
    assert rig.truth_of("L").v == 0.0
    assert rig.leader.ctx.app_rejected["far_start_path"] == 1


def test_an_expensive_path_is_built_aside_while_the_loop_runs(rig: Rig) -> None:
    rig.send_path()  # a cheap one first, built in the loop
    rig.step(10)
    big = Path(path_id=4, shape="circle", size=1.0, speed=0.2, repetitions=100)
    rig.ground.publish(keys.path_key(FLEET, "L"), big, QoS.COMMAND)
    rig.cmds.drain()
    rig.step(1)  # the path is picked up; building goes on aside
    assert rig.leader._build is not None
    assert len(_cmds_of(rig, "L")) == 1  # this step answered meanwhile
    assert _leader_path(rig) == 1
    fut = rig.leader._build[1]
    fut.result(timeout=60)
    rig.status.drain()
    rig.step(1)
    assert _leader_path(rig) == 4
    assert ("tracking", "path 4") in _leader_details(rig)


def test_a_path_whose_build_overruns_its_deadline_is_refused(rig: Rig) -> None:
    rig.leader.path_build_timeout = 0.01
    big = Path(path_id=5, shape="circle", size=1.0, speed=0.2, repetitions=100)
    rig.ground.publish(keys.path_key(FLEET, "L"), big, QoS.COMMAND)
    rig.step(2)  # the fake clock moves 40 ms: past the deadline, whatever the thread does
    refusal = ("fault", "path 5 refused: building it took over 0.01 s")
    assert refusal in _leader_details(rig)
    assert _leader_path(rig) is None


def test_an_exception_in_a_step_is_a_fault_with_its_reason(
    rig: Rig, monkeypatch: pytest.MonkeyPatch
) -> None:
    rig.send_path()
    rig.step(20)

    def broken(*args: object) -> None:
        raise ValueError("math domain error")

    monkeypatch.setattr(rig.leader.logic, "on_feedback", broken)
    rig.step(10)
    st = _leader_status(rig)
    assert (st.state, st.detail) == ("fault", "internal error: ValueError: math domain error")
    assert len(st.latches) == 1  # one hold for the run of errors, not one per step
    assert rig.leader.ctx.app_rejected["internal_error"] == 10


def test_a_served_path_far_from_the_robot_is_refused_at_a_restart(rig: Rig) -> None:
    """Whoever serves it, a path that starts far from where the robot is gets the live check."""
    token = rig.ground.declare_token(keys.alive_key(FLEET, "ground", "ground"))
    far = Path(path_id=9, shape="line", size=1.0, speed=0.2, start_x=5.0, start_y=5.0)
    served = rig.ground.serve(keys.path_key(FLEET, "L"), lambda: far)
    again = LeaderAgent(
        AgentContext(rig.net.bus("L-again"), FLEET, "leader", "L"),
        RobotConfig(spec=RobotSpec(), start=START_L),
    )
    again.bootstrap(timeout=1.0)
    rig.step(100, agents=(again,))
    answers = [r.message for r in rig.status.drain() if r.key == keys.status_key(FLEET, "L")]
    assert answers[-1].path_id == 9 and answers[-1].path_refused
    assert any("path 9 refused: starts 7.07 m from the robot" in a.detail for a in answers)
    assert again.ctx.app_rejected["far_start_path"] == 1
    truth = rig.truth_of("L")
    assert math.hypot(truth.x - START_L[0], truth.y - START_L[1]) < 1e-9
    served.close()
    token.close()
