"""How a station records a report's steps (issue 12): the same report whichever references it
follows, and in a form the garbage collector does not have to walk."""

from __future__ import annotations

import gc
import math

from convoy.agents.runtime.station import GroundStation, RobotEntry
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


def test_a_long_recording_leaves_the_collector_no_object_per_message() -> None:
    """A dict of messages per step was 13 tracked objects a robot-step: every full collection of
    the station walked the whole recording, longer and longer as the run went on."""
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, record_steps=True, serve=False)
    gc.collect()
    before = len(gc.get_objects())
    _feed(net, 1000)
    station.poll()
    gc.collect()
    assert station.robots["F1"].recorded.count("truth") == 1000
    grown = len(gc.get_objects()) - before
    assert grown < 500, f"{grown} more objects for the collector after 6,000 messages"
    assert station.report(LAYOUT)["steps"] == 1000
