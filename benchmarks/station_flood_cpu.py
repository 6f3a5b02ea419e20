"""What a station's CPU costs per status while made-up ids flood its status and pose keys, on the
in-memory bus (every message still encoded and decoded), and whether the real robots' rows held.

    .venv/bin/python benchmarks/station_flood_cpu.py                  # 300 ids, 10 a poll each
    .venv/bin/python benchmarks/station_flood_cpu.py --ids 20000 --per-poll 1 --polls 20

Two costs are timed apart, in CPU seconds of this process: the hand-over (what a transport
thread pays per message: decode and ``SubscriptionState.deliver``) and the station's ``poll``
(drain, vouching, the table). Each poll period, every made-up id sends ``--per-poll`` statuses
and as many poses, with the real L's and F1's status and pose amid them; a row is ``held`` when
the status table shows it ``tracking`` with this period's detail after the poll.
"""

from __future__ import annotations

import argparse
import time

from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.codec import encode
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Pose, Status

FLEET = "floodcpu"
PERIOD_NS = 500_000_000


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--ids", type=int, default=300, help="made-up ids (default 300)")
    p.add_argument("--per-poll", type=int, default=10, help="messages per id a poll, per stream")
    p.add_argument("--polls", type=int, default=20)
    a = p.parse_args()
    now = [10**18]
    net = MemoryNetwork()
    station = GroundStation(net.bus("ground", clock=lambda: now[0]), FLEET)
    roles = {"L": "leader", "F1": "follower"}
    agents = {rid: net.bus(rid) for rid in roles}
    tokens = [agents[r].declare_token(keys.alive_key(FLEET, roles[r], r)) for r in roles]
    status = encode(Status(role="leader", state="tracking", path_id=9))
    pose = encode(Pose(x=9.0, y=9.0, theta=0.0))
    flood = [(keys.status_key(FLEET, f"X{i}"), keys.pose_key(FLEET, f"X{i}")) for i in range(a.ids)]
    station.poll()
    handover = polling = 0.0
    held = messages = 0
    for n in range(a.polls):
        now[0] += PERIOD_NS
        t0 = time.process_time()
        for k in range(a.per_poll):
            for i, (skey, pkey) in enumerate(flood):
                net.inject(skey, status)
                net.inject(pkey, pose)
                if k == a.per_poll // 2 and i == len(flood) // 2:
                    for rid, bus in agents.items():
                        st = Status(role=roles[rid], state="tracking", detail=f"p{n}")
                        bus.publish(keys.status_key(FLEET, rid), st)
                        bus.publish(keys.pose_key(FLEET, rid), Pose(x=n, y=0.0, theta=0.0))
        t1 = time.process_time()
        station.poll()
        t2 = time.process_time()
        handover += t1 - t0
        polling += t2 - t1
        messages += 2 * a.per_poll * a.ids + 2 * len(roles)
        rows = {r["id"]: r for r in Operator.of(station).status_table(now_ns=now[0])}
        held += sum(
            1
            for rid in roles
            if rid in rows and rows[rid]["state"] == "tracking" and rows[rid]["detail"] == f"p{n}"
        )
    dropped = station.bus.rejected().get("overflow", 0)
    print(f"made-up ids: {a.ids}, {a.per_poll} statuses and poses each a poll, {a.polls} polls")
    print(f"messages: {messages}, dropped by the subscriptions: {dropped}")
    print(f"hand-over: {1e6 * handover / messages:.2f} us CPU a message")
    print(f"poll: {1e6 * polling / messages:.2f} us CPU a message received")
    print(f"real rows held (tracking, this period's status): {held} of {a.polls * len(roles)}")
    del tokens


if __name__ == "__main__":
    main()
