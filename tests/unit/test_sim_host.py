"""agents/nodes/sim_host.py's per-step message builders build what the constructors build."""

from __future__ import annotations

import math

import pytest
from convoy.agents.nodes.sim_host import _encoder, _truth
from convoy.protocol.codec import decode, encode
from convoy.protocol.messages import EncoderFeedback, Pose


def test_encoder_is_the_constructors() -> None:
    for heading in (0.25, None):
        fast = _encoder(-3, 7, 360, 1.5, 75, heading, 2.5, -1.0)
        slow = EncoderFeedback(
            left_ticks=-3,
            right_ticks=7,
            ticks_per_rev=360,
            robot_time=1.5,
            step=75,
            heading=heading,
            left_speed=2.5,
            right_speed=-1.0,
        )
        assert type(fast) is EncoderFeedback
        assert fast.__dict__ == slow.__dict__
        assert encode(fast) == encode(slow)
        assert decode(encode(fast), EncoderFeedback) == slow


def test_truth_is_the_constructors() -> None:
    fast = _truth(1.0, -2.0, math.pi, 0.2, -0.1, 3.5, 1.5, 75)
    slow = Pose(
        x=1.0, y=-2.0, theta=math.pi, v=0.2, w=-0.1, arc_length=3.5, robot_time=1.5, step=75
    )
    assert type(fast) is Pose
    assert fast.__dict__ == slow.__dict__
    assert encode(fast) == encode(slow)


def test_a_non_finite_value_still_never_goes_out() -> None:
    with pytest.raises(ValueError):
        encode(_truth(math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0))
