"""A leader drives its path forwards or not at all: a restarted leader joins its served path where
the robot is (it used to start the reference at the path's start, behind the robot or across the
circle, and track it backwards saying ``tracking``); a live path that would be driven backwards is
refused; a leader running against its reference anyway is held until a resume."""

from __future__ import annotations

import math
from collections.abc import Iterator

import pytest
import test_agent_sim
from convoy.agents.core.build import RobotConfig
from convoy.agents.core.trajectories import trajectory_from_path
from convoy.agents.nodes.leader_agent import LeaderAgent
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.messages import Path, Pose, Resume, Status
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec
from helpers import FakeClock
from test_agent_sim import FLEET, START_L, Rig

#: The chaos soak's path: a 0.4 m circle, every point of it within the start-distance limit.
CIRCLE = Path(path_id=1, shape="circle", size=0.4, speed=0.2, repetitions=5)
HALF_LAP_STEPS = round(math.pi * 0.4 / 0.2 * 50) + 50  # half a lap at 50 Hz, the ramp included


@pytest.fixture
def rig(fake_clock: FakeClock) -> Iterator[Rig]:
    """The component tests' leader, follower and simulator on the in-memory bus."""
    yield from test_agent_sim.rig.__wrapped__(fake_clock)  # type: ignore[attr-defined]


def _statuses(rig: Rig) -> list[Status]:
    key = keys.status_key(FLEET, "L")
    return [r.message for r in rig.status.drain() if r.key == key]


def _restart_leader(
    rig: Rig, path: Path, last: Pose, compass_std: float = DEFAULT_COMPASS_STD
) -> LeaderAgent:
    """L killed part-way along ``path`` and started again: the station serves it its last pose
    and the path in force, as the chaos soak's station did. A ``compass_std`` other than the
    robot's has the agent rebuild its logic on the robot's first feedback."""
    rig.ground.declare_token(keys.alive_key(FLEET, "ground", "ground"))
    rig.ground.serve(keys.path_key(FLEET, "L"), lambda: path)
    rig.ground.serve(keys.pose_key(FLEET, "L"), lambda: last)
    again = LeaderAgent(
        AgentContext(rig.net.bus("L-again"), FLEET, "leader", "L"),
        RobotConfig(spec=RobotSpec(), start=START_L, compass_std=compass_std),
    )
    again.bootstrap(timeout=1.0)
    return again


# The ideal simulated robot states an exact compass: an agent configured otherwise rebuilds its
# logic on the first feedback, after it joined the path, and must join it again.
@pytest.mark.parametrize("compass_std", [0.0, DEFAULT_COMPASS_STD], ids=["kept", "rebuilt"])
def test_a_restarted_leader_joins_its_served_path_where_it_is_and_drives_it_forwards(
    rig: Rig, compass_std: float
) -> None:
    rig.ground.publish(keys.path_key(FLEET, "L"), CIRCLE, QoS.COMMAND)
    rig.step(HALF_LAP_STEPS, agents=(rig.leader,))  # across the circle from its start
    last = rig.leader.last
    assert last is not None
    assert math.hypot(last.pose.x - START_L[0], last.pose.y - START_L[1]) > 0.7
    again = _restart_leader(rig, CIRCLE, last.pose, compass_std)
    rig.status.drain()
    rig.step(500, agents=(again,))  # 10 s
    seen = _statuses(rig)
    assert seen and all(s.state == "tracking" and s.path_id == 1 for s in seen[-50:])
    assert again.last is not None
    # Forwards along the circle: it used to back round it at -0.1 m/s, its arc length falling.
    assert again.last.pose.arc_length > 1.5
    assert rig.truth_of("L").v > 0.15
    assert again.last.tracking_error < 0.05
    assert again.ctx.app_rejected["against_reference"] == 0
    assert again.config.compass_std == 0.0  # the robot's, either way


def test_a_served_path_with_no_point_along_the_robots_heading_is_refused(rig: Rig) -> None:
    line = Path(path_id=2, shape="line", size=0.5, speed=0.2)  # from 0,0 towards +y
    facing_back = Pose(x=0.0, y=0.2, theta=-math.pi / 2)
    again = _restart_leader(rig, line, facing_back)
    rig.step(50, agents=(again,))
    answers = _statuses(rig)
    assert answers[-1].path_id == 2 and answers[-1].path_refused
    assert any("path 2 refused: no point within 1 m" in a.detail for a in answers)
    assert rig.truth_of("L").v == 0.0


def test_a_live_path_starting_behind_or_facing_away_from_the_robot_is_refused(rig: Rig) -> None:
    behind = Path(path_id=3, shape="line", size=0.5, speed=0.2, start_y=-0.5)
    rig.ground.publish(keys.path_key(FLEET, "L"), behind, QoS.COMMAND)
    rig.step(5)
    details = [s.detail for s in _statuses(rig)]
    assert "path 3 refused: starts 0.50 m behind the robot (at most 0.1 m): start it from the " \
        "robot's pose" in details  # fmt: skip
    away = Path(path_id=4, shape="line", size=0.5, speed=0.2, start_theta=-math.pi / 2)
    rig.ground.publish(keys.path_key(FLEET, "L"), away, QoS.COMMAND)
    rig.step(5)
    details = [s.detail for s in _statuses(rig)]
    assert any("path 4 refused: starts facing 180 degrees from the robot's heading" in d
               for d in details)  # fmt: skip
    assert rig.leader.logic.path_id is None
    assert rig.leader.ctx.app_rejected["backwards_start_path"] == 2
    rig.step(50)
    assert rig.truth_of("L").v == 0.0


def test_a_leader_backing_against_its_reference_holds_until_a_resume(rig: Rig) -> None:
    # A reference facing away from the robot, adopted past the agent's checks (as the served
    # path was): the law tracks it backwards.
    away = Path(path_id=5, shape="line", size=3.0, speed=0.2, start_theta=-math.pi / 2)
    rig.step(5, agents=(rig.leader,))  # the robot is learned (its logic rebuilt) first
    rig.leader.logic.adopt(away, trajectory_from_path(away, rig.leader.logic.spec))
    rig.step(250, agents=(rig.leader,))  # 5 s
    st = _statuses(rig)[-1]
    assert st.state == "holding"
    assert st.detail.startswith("driving backwards against its reference")
    assert st.detail.endswith("waiting for resume") and len(st.latches) == 1
    assert rig.leader.ctx.app_rejected["against_reference"] == 1
    truth = rig.truth_of("L")
    assert truth.v == 0.0 and truth.y > -0.3  # stopped soon after it began backing
    rig.step(100, agents=(rig.leader,))  # latched: still held 2 s on
    assert _statuses(rig)[-1].state == "holding" and rig.truth_of("L").v == 0.0
    rig.ground.publish(keys.estop_key(FLEET), Resume(clears=st.latches), QoS.COMMAND)
    rig.step(5, agents=(rig.leader,))
    assert st.latches[0] not in _statuses(rig)[-1].latches


def _run_against(rig: Rig, path: Path) -> Status:
    """``path`` adopted past the agent's checks, facing away from the robot, until the leader
    holds for running against it; the hold's status."""
    rig.step(5, agents=(rig.leader,))  # the robot is learned (its logic rebuilt) first
    rig.leader.path = path
    rig.leader.logic.adopt(path, trajectory_from_path(path, rig.leader.logic.spec))
    rig.step(250, agents=(rig.leader,))
    st = _statuses(rig)[-1]
    assert st.state == "holding" and st.detail.startswith("driving backwards against")
    return st


def test_a_leader_resumed_facing_against_its_path_refuses_it(rig: Rig) -> None:
    # The circle runs away from the robot, which backs along it: a re-time at the resume put the
    # reference beside the robot, still facing away, and it backed and held at every resume.
    away = Path(path_id=6, shape="circle", size=0.4, speed=0.2, start_theta=-math.pi / 2,
                repetitions=5)  # fmt: skip
    st = _run_against(rig, away)
    rig.status.drain()
    rig.ground.publish(keys.estop_key(FLEET), Resume(clears=st.latches), QoS.COMMAND)
    rig.step(100, agents=(rig.leader,))
    seen = _statuses(rig)
    assert any("path 6 refused: no point within 0.1 m of the robot runs along its heading: "
               "send a path from the robot's pose" in s.detail for s in seen)  # fmt: skip
    assert seen[-1].path_refused and rig.leader.logic.path_id is None
    assert rig.leader.ctx.app_rejected["against_reference"] == 1
    assert rig.truth_of("L").v == 0.0
