"""Hostile input for every decoder: only DecodeError (with a known reason) may escape decode."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import msgspec
import pytest
from convoy.protocol.codec import MAX_PAYLOAD, REASONS, decode, encode
from convoy.protocol.errors import DecodeError
from convoy.protocol.messages import MESSAGE_TYPES, Message
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from wire_samples import samples

FUZZ = settings(
    max_examples=150,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
SAMPLES = samples()
PAYLOADS = [encode(m) for m in SAMPLES]
EXPECTS: list[Any] = [None, *MESSAGE_TYPES.values(), tuple(MESSAGE_TYPES.values())]

scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=80),
    st.binary(max_size=40),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=6), st.dictionaries(st.text(max_size=12), inner, max_size=6)
    ),
    max_leaves=20,
)


def only_decode_error(payload: bytes, expect: Any = None) -> Message | None:
    try:
        msg: Message = decode(payload, expect)
    except DecodeError as exc:
        assert exc.reason in REASONS, exc.reason
        assert isinstance(exc.field, str) and exc.field
        return None
    # Whatever got through is a proper message whose floats are all finite.
    for name, value in msgspec.structs.asdict(msg).items():
        if isinstance(value, float):
            assert math.isfinite(value), name
    return msg


@FUZZ
@given(st.binary(max_size=300), st.sampled_from(EXPECTS))
def test_random_bytes(payload: bytes, expect: Any) -> None:
    only_decode_error(payload, expect)


@FUZZ
@given(st.sampled_from(PAYLOADS), st.data())
def test_truncated_valid_payloads(payload: bytes, data: st.DataObject) -> None:
    cut = data.draw(st.integers(min_value=0, max_value=len(payload) - 1))
    assert only_decode_error(payload[:cut]) is None


@FUZZ
@given(st.sampled_from(PAYLOADS), st.data())
def test_flipped_bytes(payload: bytes, data: st.DataObject) -> None:
    buf = bytearray(payload)
    for _ in range(data.draw(st.integers(min_value=1, max_value=4))):
        i = data.draw(st.integers(min_value=0, max_value=len(buf) - 1))
        buf[i] = data.draw(st.integers(min_value=0, max_value=255))
    only_decode_error(bytes(buf))


@FUZZ
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_mutated_body_fields(index: int, data: st.DataObject) -> None:
    """Replace one body field (or header item, or envelope key) with an arbitrary value."""
    obj: dict[str, Any] = msgpack.unpackb(PAYLOADS[index])
    where = data.draw(st.sampled_from(["b", "h", "env", "add", "drop"]))
    value = data.draw(values)
    if where == "b":
        obj["b"][data.draw(st.sampled_from(sorted(obj["b"])))] = value
    elif where == "h":
        obj["h"][data.draw(st.integers(min_value=0, max_value=3))] = value
    elif where == "env":
        obj[data.draw(st.sampled_from(["schema", "v", "h", "b"]))] = value
    elif where == "add":
        obj["b"][data.draw(st.text(max_size=10))] = value
    else:
        del obj["b"][data.draw(st.sampled_from(sorted(obj["b"])))]
    only_decode_error(msgpack.packb(obj), data.draw(st.sampled_from(EXPECTS)))


@FUZZ
@given(st.sampled_from(range(len(SAMPLES))), st.data())
def test_non_finite_and_huge_numbers(index: int, data: st.DataObject) -> None:
    obj: dict[str, Any] = msgpack.unpackb(PAYLOADS[index])
    name = data.draw(st.sampled_from(sorted(obj["b"])))
    bad = data.draw(
        st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2**64 - 1, -(2**63)])
    )
    obj["b"][name] = bad
    msg = only_decode_error(msgpack.packb(obj))
    if msg is not None:  # only ints may pass, and only into fields whose bounds allow them
        assert not isinstance(bad, float) or math.isfinite(bad)


@FUZZ
@given(values)
def test_arbitrary_msgpack_objects(obj: Any) -> None:
    only_decode_error(msgpack.packb(obj))


@pytest.mark.parametrize("size", [MAX_PAYLOAD + 1, 2 * MAX_PAYLOAD])
def test_oversize_is_refused_before_unpacking(size: int) -> None:
    # A valid msgpack str of that size: refused by size, never unpacked.
    payload = msgpack.packb("x" * size)
    with pytest.raises(DecodeError) as info:
        decode(payload)
    assert info.value.reason == "size"


def test_deep_nesting() -> None:
    payload = b"\x91" * 100_000 + b"\xc0"  # [[[[...nil...]]]]: msgpack's own depth limit
    with pytest.raises(DecodeError):
        decode(payload)
