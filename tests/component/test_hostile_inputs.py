"""Well-formed but hostile predecessor poses against a real follower agent on the memory bus.

The rig is the one of test_agent_sim (a SimHost with L and F1, both agents, a fake clock stepped
one control period at a time); an impostor session publishes Poses on ``robot/L/pose``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from convoy.agents.core.build import RobotConfig
from convoy.agents.core.logic import wheel_envelope
from convoy.agents.nodes.follower_agent import FollowerAgent
from convoy.agents.nodes.leader_agent import LeaderAgent
from convoy.agents.nodes.sim_host import SimHost
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.codec import encode, with_header
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import Header, Path, Pose, Status, WheelCommand
from convoy.protocol.robot import RobotSpec
from convoy.sim.noise import load_profile

FLEET = "hostile"
NS = 1_000_000_000
PERIOD_NS = 20_000_000
SPEC = RobotSpec()


class Rig:
    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.ns = 1_700_000_000 * NS
        monkeypatch.setattr(time, "time_ns", lambda: self.ns)
        monkeypatch.setattr(time, "monotonic", lambda: self.ns / NS)
        self.net = MemoryNetwork()
        self.ground: MemoryBus = self.net.bus("ground")
        self.status: Subscription[Status] = self.ground.subscribe(
            keys.status_key(FLEET, "F1"), Status, mode="queue", maxlen=10_000
        )
        self.cmds: Subscription[WheelCommand] = self.ground.subscribe(
            keys.cmd_key(FLEET, "F1"), WheelCommand, mode="queue", maxlen=10_000
        )
        self.host = SimHost(
            AgentContext(self.net.bus("sim"), FLEET, "sim", "sim"),
            [("L", (0.0, 0.0, math.pi / 2)), ("F1", (0.0, -0.3, math.pi / 2))],
            SPEC,
            load_profile("ideal"),
            seed=1,
        )
        self.leader = LeaderAgent(
            AgentContext(self.net.bus("L"), FLEET, "leader", "L"),
            RobotConfig(spec=SPEC, start=(0.0, 0.0, math.pi / 2)),
        )
        self.follower = FollowerAgent(
            AgentContext(self.net.bus("F1"), FLEET, "follower", "F1"),
            RobotConfig(follows="L", spec=SPEC, gap=0.30, start=(0.0, -0.3, math.pi / 2)),
        )
        path = Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=5)
        self.ground.publish(keys.path_key(FLEET, "L"), path, QoS.COMMAND)

    def step(self, n: int = 1, forge: Header | None = None) -> None:
        for k in range(n):
            self.host.advance()
            self.leader.spin_once()
            if forge is not None:
                # 3 m ahead of the real leader, as a hostile session once did.
                real = self.leader.last
                assert real is not None
                p = real.pose
                fake = Pose(x=p.x, y=p.y + 3.0, theta=p.theta, v=0.2, arc_length=p.arc_length + 3)
                hdr = Header(
                    source=forge.source,
                    epoch=forge.epoch,
                    seq=forge.seq + k,
                    stamp_ns=self.ns,
                )
                self.net.inject(keys.pose_key(FLEET, "L"), encode(with_header(fake, hdr)))
            self.follower.spin_once()
            self.ns += PERIOD_NS

    def peak_cmd(self) -> float:
        return max(max(abs(r.message.left), abs(r.message.right)) for r in self.cmds.drain())

    def last_status(self) -> Status:
        return self.status.drain()[-1].message


@pytest.fixture
def rig(monkeypatch: pytest.MonkeyPatch) -> Iterator[Rig]:
    r = Rig(monkeypatch)
    yield r
    for b in (r.ground, r.host.ctx.bus, r.leader.ctx.bus, r.follower.ctx.bus):
        b.close()


def test_pose_from_another_source_is_refused_counted_and_the_real_leader_followed(
    rig: Rig,
) -> None:
    rig.step(150)
    clean_peak = rig.peak_cmd()
    rig.step(100, forge=Header(source="X", epoch=77, seq=1))
    assert rig.peak_cmd() <= clean_peak * 1.05  # no chase of the pose 3 m ahead
    assert rig.follower.ctx.app_rejected["wrong_source"] == 100
    rig.ns += NS  # the next status carries the counts
    rig.step(1)
    st = rig.last_status()
    assert st.state == "tracking" and dict(st.rejected)["wrong_source"] == 100


def test_impostor_using_the_leaders_name_makes_the_follower_hold_and_say_why(rig: Rig) -> None:
    rig.step(150)
    assert rig.peak_cmd() > 5.0  # it was driving
    rig.step(50, forge=Header(source="L", epoch=0xBAD, seq=1))
    st = rig.last_status()
    assert st.state == "holding", st
    assert "two senders on L's pose key" in st.detail
    sent = [r.message for r in rig.cmds.drain()]
    assert all(c.left == 0.0 == c.right for c in sent[-40:])  # neither stream is chased
    assert rig.follower.ctx.app_rejected["epoch_conflict"] >= 50
    # The impostor stops: the real leader is followed again.
    rig.step(100)
    assert rig.last_status().state == "tracking"


def test_replayed_leader_poses_are_refused(rig: Rig) -> None:
    rig.step(100)
    epoch = rig.leader.ctx.bus.epoch  # the leader's own epoch, with old seqs
    rig.step(20, forge=Header(source="L", epoch=epoch, seq=1))
    assert rig.follower.ctx.app_rejected["replay"] == 20
    assert rig.last_status().state == "tracking"


def test_the_leaders_wheel_envelope_passes_down_and_an_impostors_status_is_refused(
    rig: Rig,
) -> None:
    rig.step(60)
    leader_logic = rig.leader.logic
    assert leader_logic.trajectory is not None
    want = wheel_envelope(leader_logic.trajectory, SPEC)
    assert leader_logic.envelope == want
    # 1 m circle at 0.2 m/s: 7.07 rad/s at the wheels, + 8 %.
    assert want == pytest.approx(1.08 * 0.2 * (1 + SPEC.half_track) / SPEC.wheel_radius)
    assert rig.follower.envelope == want
    rig.ns += NS  # the next status repeats it
    rig.step(1)
    assert rig.last_status().wheel_envelope == want  # and F1 passes it on to its successor
    # A status on L's key from another session would choke (or loosen) F1's wheels.
    forged = Status(role="leader", state="tracking", wheel_envelope=0.5)
    hdr = Header(source="X", epoch=5, seq=1, stamp_ns=rig.ns)
    rig.net.inject(keys.status_key(FLEET, "L"), encode(with_header(forged, hdr)))
    rig.step(50)
    assert rig.follower.ctx.app_rejected["wrong_source"] == 1
    assert rig.follower.envelope == want
    assert rig.peak_cmd() > 5.0  # still driving at the path's pace


def test_no_follower_wheel_command_exceeds_the_envelope(rig: Rig) -> None:
    rig.step(400)
    assert rig.follower.envelope is not None
    assert 6.5 < rig.peak_cmd() <= rig.follower.envelope
