"""One representative instance of every message type (shared by the codec tests)."""

from __future__ import annotations

import math

from convoy.protocol.messages import (
    MESSAGE_TYPES,
    EncoderFeedback,
    EStop,
    Header,
    Message,
    Path,
    Pose,
    RelativeMeasurement,
    Resume,
    RobotSpec,
    SpecMessage,
    Status,
    WheelCommand,
)

HEADER = Header(source="r1", epoch=2**62 + 5, seq=42, stamp_ns=1_700_000_000_123_456_789)


def samples() -> list[Message]:
    out: list[Message] = [
        Path(path_id=7, shape="circle", size=0.5, speed=0.2, repetitions=3, header=HEADER),
        Path(
            path_id=2**63 - 1,
            shape="waypoints",
            size=0.0,
            speed=0.15,
            points=((0.0, 0.0), (1.0, -2.5), (3.25, 1e6)),
            start_theta=-math.pi,
        ),
        EncoderFeedback(
            left_ticks=-(2**63),
            right_ticks=2**31 + 7,
            ticks_per_rev=360,
            robot_time=12.5,
            step=99,
            heading=None,
            header=HEADER,
        ),
        EncoderFeedback(
            left_ticks=1, right_ticks=2, ticks_per_rev=2, robot_time=0.0, step=0, heading=1.25
        ),
        Pose(x=1.5, y=-2.0, theta=3.0, v=0.2, w=-0.1, quality=0.5, arc_length=-3.0, step=5),
        WheelCommand(left=3.0, right=-4.5, ttl=0.5, step=8, header=HEADER),
        Status(role="leader", state="tracking", follows=None, tracking_error=0.01),
        Status(
            role="follower",
            state="fault",
            follows="r1",
            rejected={"msgpack": 3, "range": 2**40},
            detail="lost leader: no pose for 1.0 s ✓",
            header=HEADER,
        ),
        EStop(reason="operator pressed stop", header=HEADER),
        Resume(reason=""),
        SpecMessage(spec=RobotSpec(), header=HEADER),
        SpecMessage(spec=RobotSpec(wheel_radius=0.05, half_track=0.2, ticks_per_rev=2)),
        RelativeMeasurement(
            range=0.3,
            bearing=-0.02,
            heading=0.05,
            range_std=0.001,
            bearing_std=0.003,
            heading_std=0.017,
            robot_time=4.5,
            step=225,
            sensor="camera",
            header=HEADER,
        ),
        RelativeMeasurement(
            range=0.0, bearing=math.pi, range_std=1e3, bearing_std=math.pi, robot_time=0.0
        ),
    ]
    assert {type(m) for m in out} == set(MESSAGE_TYPES.values())
    return out


def big_path(n: int = 10_000) -> Path:
    pts = tuple((0.001 * i, math.sin(0.01 * i)) for i in range(n))
    return Path(path_id=1, shape="waypoints", size=0.0, speed=0.2, points=pts, header=HEADER)
