"""agents/nodes/sim_host.py sends the world's readings as they are: a non-finite one never goes
out."""

from __future__ import annotations

import math

import pytest
from convoy.protocol.codec import encode
from convoy.protocol.messages import EncoderFeedback, Pose


def test_a_non_finite_value_still_never_goes_out() -> None:
    with pytest.raises(ValueError, match="nonfinite"):
        encode(Pose(x=math.nan, y=0.0, theta=0.0, v=0.0, w=0.0, arc_length=0.0, step=0))
    with pytest.raises(ValueError, match="nonfinite"):
        encode(
            EncoderFeedback(
                left_ticks=0, right_ticks=0, ticks_per_rev=360, robot_time=0.0, step=0,
                left_speed=math.inf,
            )
        )  # fmt: skip
