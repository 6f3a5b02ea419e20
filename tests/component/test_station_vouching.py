"""The station serves only what it can vouch for and stays bounded (issue 15, item 3)."""

from __future__ import annotations

import resource

import pytest
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.codec import encode
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Path, Pose, Status

FLEET = "vouch"


def _served_pose(net: MemoryNetwork, rid: str) -> Pose | None:
    got = net.bus(f"ask-{rid}").get(keys.pose_key(FLEET, rid), Pose)
    return got[0].message if got else None


def _served_path(net: MemoryNetwork, rid: str) -> Path | None:
    got = net.bus(f"askp-{rid}").get(keys.path_key(FLEET, rid), Path)
    return got[0].message if got else None


def test_a_pose_and_path_forged_while_the_leader_is_down_are_not_served() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    forger = net.bus("X")
    forger.publish(keys.pose_key(FLEET, "L"), Pose(x=4.0, y=0.0, theta=0.0))
    forger.publish(keys.path_key(FLEET, "L"), Path(path_id=9, shape="line", size=3.0, speed=0.5))
    station.poll()
    assert _served_pose(net, "L") is None
    assert _served_path(net, "L") is None
    assert station.rejected["pose_unvouched"] == 1


def test_the_leaders_own_pose_and_accepted_path_are_served() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET)
    leader = net.bus("L")
    token = leader.declare_token(keys.alive_key(FLEET, "leader", "L"))
    leader.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    station.poll()
    path = Path(path_id=5, shape="line", size=1.0, speed=0.2)
    net.bus("ground-cli").publish(keys.path_key(FLEET, "L"), path)
    station.poll()
    assert _served_path(net, "L") is None  # not yet accepted
    leader.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="tracking", path_id=5))
    leader.publish(keys.pose_key(FLEET, "L"), Pose(x=0.5, y=0.0, theta=0.0))
    net.bus("X").publish(keys.pose_key(FLEET, "L"), Pose(x=4.0, y=0.0, theta=0.0))  # forger
    station.poll()
    served = _served_pose(net, "L")
    assert served is not None and served.x == 0.5
    p = _served_path(net, "L")
    assert p is not None and p.path_id == 5
    token.close()


@pytest.mark.slow
def test_statuses_from_fifty_thousand_made_up_ids_keep_the_table_bounded() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, max_robots=256)
    st = encode(Status(role="follower", state="tracking", detail="x" * 200))
    pose = encode(Pose(x=0.0, y=0.0, theta=0.0))
    rss = []
    for batch in range(5):
        for i in range(10_000):
            rid = f"R{batch * 10_000 + i}"
            net.inject(keys.status_key(FLEET, rid), st)
            net.inject(keys.pose_key(FLEET, rid), pose)
            if i % 500 == 0:
                station.poll()
        station.poll()
        rss.append(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
    # None of them holds a token: they share the small table of the unvouched.
    assert len(station.robots) == 0
    assert len(station.robots.unvouched) == station.robots.max_unvouched
    assert len(station._served) == 0
    assert station.robots.unvouched_dropped >= 50_000 - station.robots.max_unvouched
    # flat: the peak after 50,000 ids is the peak after 20,000 (KiB)
    assert rss[-1] - rss[1] < 8 * 1024, rss
