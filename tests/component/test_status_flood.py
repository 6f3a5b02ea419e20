"""A flood on made-up ids never pushes the real robots' messages out (issue 28, item 2).

Statuses and poses from hundreds of made-up ids arrive far faster than the station polls,
interleaved with the real robots' own; every real row stays fresh and ``tracking`` and its pose
current, and what the station dropped is counted.
"""

from __future__ import annotations

import pytest
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import MIN_UNVOUCHED_KEYS, GroundStation
from convoy.protocol import keys
from convoy.protocol.bus import SubscriptionState
from convoy.protocol.codec import encode
from convoy.protocol.errors import ConfigError
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Pose, Status

FLEET = "flood"
STATUS_PERIOD_NS = 500_000_000
MADE_UP = 300
#: Messages of each made-up id between two polls, per stream: 3,000 statuses and 3,000 poses a
#: poll, beyond the shared queues these used to share with the real robots.
PER_POLL = 10


def test_a_made_up_id_flood_leaves_the_real_robots_rows_fresh_and_tracking() -> None:
    now = [1_000 * STATUS_PERIOD_NS]
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground", clock=lambda: now[0]), FLEET, max_unvouched=16)
    roles = {"L": "leader", "F1": "follower"}
    agents = {rid: net.bus(rid) for rid in roles}
    tokens = [agents[r].declare_token(keys.alive_key(FLEET, roles[r], r)) for r in roles]
    status = encode(Status(role="leader", state="tracking", path_id=9))
    pose = encode(Pose(x=9.0, y=9.0, theta=0.0))
    flood_keys = [
        (keys.status_key(FLEET, f"X{i}"), keys.pose_key(FLEET, f"X{i}")) for i in range(MADE_UP)
    ]
    station.poll()  # the station's first poll sees the tokens
    for round_ in range(6):
        now[0] += STATUS_PERIOD_NS
        for k in range(PER_POLL):
            for n, (skey, pkey) in enumerate(flood_keys):
                net.inject(skey, status)
                net.inject(pkey, pose)
                if k == 1 and n == MADE_UP // 2:  # the real robots speak mid-flood
                    for rid, bus in agents.items():
                        st = Status(role=roles[rid], state="tracking", detail=f"r{round_}")
                        bus.publish(keys.status_key(FLEET, rid), st)
                        bus.publish(keys.pose_key(FLEET, rid), Pose(x=round_, y=0.0, theta=0.0))
        station.poll()
        rows = {r["id"]: r for r in Operator.of(station).status_table(now_ns=now[0])}
        assert {rid: rows[rid]["state"] for rid in roles} == {"L": "tracking", "F1": "tracking"}
        assert {rid: rows[rid]["detail"] for rid in roles} == {r: f"r{round_}" for r in roles}
        for rid in roles:
            # (poses are drained before statuses: the first poll's pose precedes the binding)
            view = station.robots[rid]
            p = view.pose if round_ == 0 else view.vouched_pose
            assert p is not None and p.x == round_
    # Only made-up ids lost messages, and every one lost is counted.
    dropped = sum(sub.dropped for _, sub in station.subs if isinstance(sub, SubscriptionState))
    # The ids cycle, so each is the least recently heard when the next comes: a poll holds one
    # message for each of the last MIN_UNVOUCHED_KEYS ids, per stream.
    assert dropped == 6 * 2 * (MADE_UP * PER_POLL - MIN_UNVOUCHED_KEYS)
    assert station.bus.rejected()["overflow"] == dropped
    assert set(station.robots) == set(roles)
    assert len(station.robots.unvouched) == 16
    del tokens


def test_a_robot_with_a_token_but_no_status_yet_keeps_its_first_status_under_the_flood() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, streams=("status",))
    leader = net.bus("L")
    token = leader.declare_token(keys.alive_key(FLEET, "leader", "L"))
    station.poll()  # sees the token: L's key is kept before L has said anything
    status = encode(Status(role="follower", state="tracking"))
    leader.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    for i in range(20_000):
        net.inject(keys.status_key(FLEET, f"X{i}"), status)
    station.poll()
    assert station.robots["L"].status is not None
    assert station.robots["L"].status.state == "idle"
    token.close()


def test_a_per_key_backlog_needs_queue_mode_and_sane_sizes() -> None:
    bus = MemoryNetwork().bus("t")
    latest = bus.subscribe(keys.status_key(FLEET, keys.ANY), Status)
    assert isinstance(latest, SubscriptionState)
    with pytest.raises(ConfigError, match="'queue' mode"):
        latest.queue_per_key(16, 64)
    queue = bus.subscribe(keys.status_key(FLEET, keys.ANY), Status, mode="queue")
    assert isinstance(queue, SubscriptionState)
    with pytest.raises(ConfigError, match=r"max_keys must be in 1\.\.1000000, got 0"):
        queue.queue_per_key(0, 64)


def test_a_vouched_robot_has_a_status_subscription_of_its_own_until_it_is_dropped() -> None:
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground"), FLEET, max_robots=2)
    wild = {name: sub for name, sub in station.subs if name == "status"}
    leader = net.bus("L")
    token = leader.declare_token(keys.alive_key(FLEET, "leader", "L"))
    station.poll()
    own = {keys.status_key(FLEET, "L")}
    assert {
        k for sub in wild.values() if isinstance(sub, SubscriptionState) for k in sub.ignored
    } == own
    leader.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
    station.poll()
    view = station.robots["L"]
    assert view.status is not None and view.status.state == "idle"
    # Two other robots with tokens push L (its token gone, so no bound agent) out of the table.
    token.close()
    others = [net.bus(r) for r in ("A", "B")]
    tokens = [
        b.declare_token(keys.alive_key(FLEET, "leader", r))
        for b, r in zip(others, "AB", strict=True)
    ]
    for b, r in zip(others, "AB", strict=True):
        b.publish(keys.status_key(FLEET, r), Status(role="leader", state="idle"))
    station.poll()
    station.poll()
    assert set(station.robots) == {"A", "B"}
    ignored = {
        k for sub in wild.values() if isinstance(sub, SubscriptionState) for k in sub.ignored
    }
    assert keys.status_key(FLEET, "L") not in ignored
    assert ignored == {keys.status_key(FLEET, "A"), keys.status_key(FLEET, "B")}
    del tokens


def test_a_per_key_backlog_reads_in_arrival_order_across_keys() -> None:
    # A listener pairs L's pose with F1's of the same step: the order one queue gave must hold.
    net = MemoryNetwork()
    bus = net.bus("t")
    sub = bus.subscribe(keys.pose_key(FLEET, keys.ANY), Pose, mode="queue")
    assert isinstance(sub, SubscriptionState)
    sub.queue_per_key(16, 64)
    sub.keep_keys(frozenset({keys.pose_key(FLEET, "L")}))
    sent = [(rid, k) for k in range(5) for rid in ("L", "F1", "X")]
    for rid, k in sent:
        net.bus(rid).publish(keys.pose_key(FLEET, rid), Pose(x=0.0, y=0.0, theta=0.0, step=k))
    got = [(keys.parse_key(r.key).robot, r.message.step) for r in sub.drain()]
    assert got == sent
