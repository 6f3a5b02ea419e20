"""A station that follows only the leaders' references records the same report (issue 12)."""

from __future__ import annotations

import math

from convoy.agents.nodes.ground import GroundStation, RobotEntry
from convoy.protocol import keys
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Path, Pose

FLEET = "rec"
LAYOUT = [RobotEntry("L"), RobotEntry("F1", "L", 0.3)]


def _feed(net: MemoryNetwork, steps: int) -> None:
    for rid, lag in (("L", 0.0), ("F1", 0.3)):
        bus = net.bus(f"feed-{rid}")
        for k in range(steps):
            t = 0.02 * k
            s = max(0.0, 0.2 * t - lag)
            truth = Pose(x=s, y=0.01 * k, theta=0.0, arc_length=s, robot_time=t, step=k)
            est = Pose(x=s + 0.001, y=0.01 * k, theta=0.0, arc_length=s, robot_time=t, step=k)
            ref = Pose(x=s + 0.002, y=0.0, theta=0.0, arc_length=s, robot_time=t, step=k)
            bus.publish(keys.truth_key(FLEET, rid), truth)
            bus.publish(keys.pose_key(FLEET, rid), est)
            bus.publish(keys.ref_key(FLEET, rid), ref)


def test_following_only_the_leaders_references_changes_no_figure_of_the_report() -> None:
    reports = []
    for ref_robots in (None, ("L",)):
        net = MemoryNetwork()
        station = GroundStation(
            net.bus("ground"), FLEET, record_steps=True, serve=False, ref_robots=ref_robots
        )
        station.remember_path("L", Path(path_id=1, shape="line", size=2.0, speed=0.2))
        _feed(net, 50)
        station.poll()
        follower_refs = station.robots["F1"].recorded.count("ref")
        assert follower_refs == (50 if ref_robots is None else 0)
        assert station.robots["L"].recorded.count("ref") == 50
        reports.append(station.report(LAYOUT))
    every, leaders_only = reports
    assert every["steps"] == leaders_only["steps"] == 50
    assert every == leaders_only
    assert math.isfinite(every["robots"]["L"]["rms_position_m"])
