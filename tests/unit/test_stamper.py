"""Stamper.encode: the bytes of encode(stamp(msg)), the clock read once, after the checks."""

from __future__ import annotations

import itertools
import math

import msgspec
import numpy as np
import pytest
from convoy.protocol.bus import Stamper
from convoy.protocol.codec import decode, encode, with_header
from convoy.protocol.messages import Header, Message, Pose, Status
from wire_samples import samples


def _clock() -> itertools.count[int]:
    return itertools.count(1_700_000_000_000_000_000, 1000)


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_encode_is_the_bytes_of_the_stamped_message(msg: Message) -> None:
    ticks = _clock()
    stamper = Stamper("r1", 77, lambda: next(ticks))
    for seq in (1, 2):
        payload, got_seq, stamp_ns = stamper.encode(msg)
        assert got_seq == seq
        assert stamp_ns == 1_700_000_000_000_000_000 + 1000 * (seq - 1)  # one clock read each
        stamped = stamper.stamped(msg, got_seq, stamp_ns)
        assert stamped.header == Header(source="r1", epoch=77, seq=seq, stamp_ns=stamp_ns)
        assert payload == encode(stamped)
        assert decode(payload) == stamped


def test_values_not_of_their_wire_type_are_converted_as_before() -> None:
    pose = Pose(x=1.0, y=2.0, theta=0.5, step=3)
    odd = msgspec.structs.replace(pose, x=np.float64(1.0))
    stamper = Stamper("r1", 5, lambda: 123)
    payload, seq, stamp_ns = stamper.encode(odd)
    assert stamp_ns == 123
    assert payload == encode(with_header(odd, Header(source="r1", epoch=5, seq=seq, stamp_ns=123)))


def test_a_refused_message_raises_and_uses_up_its_seq() -> None:
    stamper = Stamper("r1", 5, lambda: 123)
    bad = Status(role="leader", state="idle", tracking_error=math.inf)
    with pytest.raises(ValueError, match="tracking_error"):
        stamper.encode(bad)
    assert stamper.encode(Pose(x=0.0, y=0.0, theta=0.0))[1] == 2
    assert stamper.stamp(Pose(x=0.0, y=0.0, theta=0.0)).header.seq == 3
