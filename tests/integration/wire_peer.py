"""Echo peer for the wire integration tests (run as a separate process).

Subscribes to every stream of robot ``a`` in fleet FLEET and to FLEET's e-stop key, and republishes
each valid message on the same key shape in fleet ``FLEET-echo`` (reliable). Whenever its rejected
counters change it publishes a Status carrying them on ``FLEET-echo``'s ``status`` key of robot
``peer``, so the test can see what this process dropped. It declares its liveliness token
``FLEET/@alive/robot/peer`` only after all subscriptions exist: the token is the readiness signal.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

from convoy.agents.cli.zenoh_flags import add_zenoh_args, zenoh_config_from_args
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.messages import MESSAGE_TYPES, Message, Status
from convoy.protocol.zenoh_bus import open_bus

ALL_TYPES = tuple(MESSAGE_TYPES.values())
ROBOT_KEYS: dict[str, Callable[[str, str], str]] = {
    "path": keys.path_key,
    "encoder": keys.encoder_key,
    "pose": keys.pose_key,
    "ref": keys.ref_key,
    "cmd": keys.cmd_key,
    "status": keys.status_key,
    "truth": keys.truth_key,
    "spec": keys.spec_key,
    "relative": keys.relative_key,
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    add_zenoh_args(parser)
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--duration", type=float, default=120.0, help="exit after this many s")
    args = parser.parse_args()
    fleet, echo = args.fleet, f"{args.fleet}-echo"
    with open_bus(zenoh_config_from_args(args), "peer") as bus:
        routes: list[tuple[Subscription[Message], str]] = []
        for build in ROBOT_KEYS.values():
            sub: Subscription[Message] = bus.subscribe(build(fleet, "a"), ALL_TYPES, mode="queue")
            routes.append((sub, build(echo, "a")))
        estop: Subscription[Message] = bus.subscribe(keys.estop_key(fleet), ALL_TYPES, mode="queue")
        routes.append((estop, keys.estop_key(echo)))
        token = bus.declare_token(keys.alive_key(fleet, "robot", "peer"))
        reported: dict[str, int] = {}
        deadline = time.monotonic() + args.duration
        while time.monotonic() < deadline:
            bus.wakeup.wait(0.5)
            bus.wakeup.clear()
            for sub, out_key in routes:
                for item in sub.drain():
                    bus.publish(out_key, item.message, QoS.COMMAND)
            rejected = bus.rejected()
            if rejected != reported:
                reported = rejected
                status = Status(
                    role="robot",
                    state="idle",
                    follows=None,
                    rejected=dict(sorted(rejected.items())),
                )
                bus.publish(keys.status_key(echo, "peer"), status, QoS.COMMAND)
        token.close()


if __name__ == "__main__":
    main()
