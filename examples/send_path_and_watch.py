"""Send a path to a running convoy's leader and watch every robot's pose, as a library user would.

Start a convoy first, for example ``convoy sim --robot L`` and ``convoy leader --id L`` beside a
router or peer, then:

    python examples/send_path_and_watch.py --connect tcp/127.0.0.1:7447 --duration 10
"""

from __future__ import annotations

import argparse
import time

from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol.config import ZenohConfig
from convoy.protocol.messages import Path
from convoy.protocol.zenoh_bus import open_bus


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="a Zenoh endpoint of the convoy")
    parser.add_argument("--fleet", default="default")
    parser.add_argument("--leader", default="L")
    parser.add_argument("--duration", type=float, default=10.0, help="watch this long, s")
    args = parser.parse_args()

    config = ZenohConfig(mode="peer", connect=(args.connect,), listen=("tcp/127.0.0.1:0",))
    with open_bus(config, source="example") as bus:
        station = GroundStation(bus, args.fleet, serve=False, streams=("status", "pose"))
        operator = Operator.of(station)
        path = Path(path_id=time.time_ns() // 1000, shape="circle", size=0.5, speed=0.2)
        operator.send_path(args.leader, path, wait=15.0)
        print(f"path {path.path_id} accepted by {args.leader}")
        end = time.monotonic() + args.duration
        while time.monotonic() < end:
            operator.wait(lambda: False, 1.0)  # listen for a second
            for rid, view in sorted(station.robots.items()):
                if view.pose is not None:
                    p = view.pose
                    state = view.status.state if view.status else "-"
                    print(f"{rid}: x {p.x:+.3f} y {p.y:+.3f} v {p.v:+.2f} ({state})")


if __name__ == "__main__":
    main()
