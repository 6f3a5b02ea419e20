"""A robot of your own on the convoy's keys: obey wheel commands, publish encoder feedback.

This is all a robot driver does (the simulator, the serial and ROS 2 drivers do more of it): it
takes ``cmd`` (wheel speeds with a time-to-live), moves, and publishes ``encoder`` (cumulative
ticks, the robot's own time, a compass heading). Here the "hardware" is a unicycle integrated in
plain Python, so the example runs anywhere; put your motor and encoder I/O in its place. Run it
beside ``convoy leader --id L --start 0,0,90`` and send a path (``convoy ground path``).

    python examples/custom_robot.py --connect tcp/127.0.0.1:7447 --duration 30
"""

from __future__ import annotations

import argparse
import math
import time

from convoy.protocol import keys
from convoy.protocol.config import ZenohConfig
from convoy.protocol.messages import EncoderFeedback, WheelCommand
from convoy.protocol.robot import RobotSpec, saturate_wheels, wheels_to_unicycle
from convoy.protocol.zenoh_bus import open_bus

PERIOD = 0.02  # s: the feedback rate the agent's controller runs at


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", required=True, help="a Zenoh endpoint of the convoy")
    parser.add_argument("--fleet", default="default")
    parser.add_argument("--robot", default="L")
    parser.add_argument("--duration", type=float, default=30.0, help="run this long, s")
    args = parser.parse_args()

    spec = RobotSpec()
    x, y, theta = 0.0, 0.0, math.pi / 2
    phi_l = phi_r = 0.0  # wheel angles, rad
    left = right = 0.0  # commanded wheel speeds, rad/s
    expires = 0.0  # when the last command's time-to-live runs out (monotonic s)
    config = ZenohConfig(mode="peer", connect=(args.connect,), listen=("tcp/127.0.0.1:0",))
    with open_bus(config, source=f"robot-{args.robot}") as bus:
        cmds = bus.subscribe(keys.cmd_key(args.fleet, args.robot), WheelCommand)
        encoder = bus.publisher(keys.encoder_key(args.fleet, args.robot))
        start = time.monotonic()
        step = 0
        while (now := time.monotonic()) - start < args.duration:
            rec = cmds.take()
            if rec is not None:
                left, right = saturate_wheels(spec, rec.message.left, rec.message.right)
                expires = now + rec.message.ttl
            if now > expires:  # no fresh command: stop, whatever was asked before
                left = right = 0.0
            v, w = wheels_to_unicycle(spec, left, right)
            x += v * math.cos(theta) * PERIOD
            y += v * math.sin(theta) * PERIOD
            theta += w * PERIOD
            phi_l += left * PERIOD
            phi_r += right * PERIOD
            ticks = spec.ticks_per_rev / (2 * math.pi)
            encoder.put(
                EncoderFeedback(
                    left_ticks=math.floor(phi_l * ticks),
                    right_ticks=math.floor(phi_r * ticks),
                    ticks_per_rev=spec.ticks_per_rev,
                    robot_time=step * PERIOD,
                    step=step,
                    heading=math.atan2(math.sin(theta), math.cos(theta)),
                )
            )
            step += 1
            time.sleep(max(0.0, start + step * PERIOD - time.monotonic()))  # pacing the plant
        print(f"robot {args.robot} at x {x:+.3f} y {y:+.3f} after {step} steps")


if __name__ == "__main__":
    main()
