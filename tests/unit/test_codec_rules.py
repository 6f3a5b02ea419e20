"""Codec rules across every field: what decode accepts is exactly what was sent, every bound's ends
are accepted, numpy values encode as plain ones, and a cross-field rule still refuses."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import msgspec
import msgspec.inspect as mi
import numpy as np
import pytest
from convoy.protocol.codec import REASONS, decode, encode
from convoy.protocol.errors import DecodeError
from convoy.protocol.messages import MESSAGE_TYPES, Message, Pose, Status, WheelCommand
from wire_samples import big_path, samples


def _decoded(payload: bytes, expect: Any = None) -> Message | DecodeError:
    try:
        out: Message = decode(payload, expect)
        return out
    except DecodeError as exc:
        return exc


def _body_fields(cls: type[Message]) -> list[Any]:
    info = mi.type_info(cls)
    assert isinstance(info, mi.StructType)
    return [f for f in info.fields if f.name != "header"]


def _mutations(msg: Message) -> list[dict[str, Any]]:
    """Wire maps that differ from ``msg``'s in one place each, valid or not."""
    base = msgpack.unpackb(encode(msg))
    out: list[dict[str, Any]] = []

    def variant(where: str, key: Any, value: Any, *, delete: bool = False) -> None:
        obj = msgpack.unpackb(msgpack.packb(base))
        target = obj if where == "" else obj[where]
        if delete:
            del target[key]
        else:
            target[key] = value
        out.append(obj)

    for key in ("v", "schema", "h", "b", "extra"):
        value: Any
        for value in (None, True, 1, 2, 1.0, "x", [], {}, [0, 1, 2, 3]):
            variant("", key, value)
        if key != "extra":
            variant("", key, None, delete=True)
    for i in range(4):
        for value in (-1, 2**63, 1.0, True, "", "bad id!", "r9", None):
            variant("h", i, value)
    for f in _body_fields(type(msg)):
        for value in (None, True, 0, 1, -1, 2**63, 1.5, -1e7, 1e12, math.nan, math.inf, "", "x",
                      "leader", "waypoints", "goto", [], [[1.0, 2.0]], {}, {"a": 1}):  # fmt: skip
            variant("b", f.name, value)
        variant("b", f.name, None, delete=True)
    variant("b", "surplus", 1.0)
    variant("b", "header", ["", 0, 0, 0])  # the header travels in the envelope only
    return out


def _same_values(a: Any, b: Any) -> bool:
    """Equal as wire values: ints and floats compare by value, arrays and maps item by item."""
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(map(_same_values, a, b))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_same_values(a[k], b[k]) for k in a)
    if type(a) is type(b) or {type(a), type(b)} == {int, float}:
        return bool(a == b)
    return False


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_what_decode_accepts_is_what_was_sent(msg: Message) -> None:
    for obj in _mutations(msg):
        payload = msgpack.packb(obj)
        for expect in (None, type(msg), Pose, (Status, WheelCommand)):
            got = _decoded(payload, expect)
            if isinstance(got, DecodeError):
                assert got.reason in REASONS and got.field, got
                continue
            # Accepted: it re-encodes to the values received, field for field, header included.
            again = msgpack.unpackb(encode(got))
            assert _same_values(again, obj), (obj, again)
            assert expect is None or isinstance(got, expect)


def test_a_header_key_in_the_body_is_refused() -> None:
    obj = msgpack.unpackb(encode(samples()[4]))
    obj["b"]["header"] = ["", 0, 0, 0]
    err = _decoded(msgpack.packb(obj))
    assert isinstance(err, DecodeError) and (err.field, err.reason) == ("header", "extra")


def _extremes(cls: type[Message]) -> list[dict[str, Any]]:
    """Field values at each end of their bounds (a choice field: its first and last choice)."""
    out: list[dict[str, Any]] = []
    fields = _body_fields(cls)
    for end in (0, 1):
        values: dict[str, Any] = {}
        for f in fields:
            t = f.type
            if isinstance(t, mi.UnionType):
                t = next(x for x in t.types if not isinstance(x, mi.NoneType))
            bound: Any = (getattr(t, "ge", None), getattr(t, "le", None))[end]
            if isinstance(t, mi.FloatType):
                values[f.name] = float(bound)
            elif isinstance(t, mi.IntType):
                values[f.name] = int(bound)
            elif isinstance(t, mi.LiteralType):
                values[f.name] = t.values[-end]
            elif isinstance(t, mi.StrType):
                values[f.name] = "x" * (t.max_length or 0) * end
        out.append(values)
    return out


# A Path's lower ends (speed 0) break its cross-field rules: test_codec covers those.
@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES.values() if c.SCHEMA != "convoy/path"])
def test_every_bound_is_inclusive_on_both_sides(cls: type[Message]) -> None:
    base = next(m for m in samples() if type(m) is cls)
    for values in _extremes(cls):
        msg = msgspec.structs.replace(base, **values)
        assert decode(encode(msg), cls) == msg


def test_numpy_values_encode_as_the_plain_ones() -> None:
    pose = Pose(x=1.0, y=2.0, theta=0.5, step=3)
    for name, value in (("x", np.float64(1.0)), ("y", 2), ("step", np.int64(3))):
        odd = msgspec.structs.replace(pose, **{name: value})
        assert encode(odd) == encode(pose)
    with pytest.raises(ValueError, match=r"convoy/pose\.x \(nonfinite\)"):
        encode(msgspec.structs.replace(pose, x=math.nan))


def test_a_message_type_that_needs_its_post_init_keeps_it() -> None:
    # A waypoint path with one point passes every field check; only __post_init__ refuses it.
    obj = msgpack.unpackb(encode(big_path(2)))
    obj["b"]["points"] = [[0.0, 0.0]]
    with pytest.raises(DecodeError) as err:
        decode(msgpack.packb(obj))
    assert err.value.reason == "invalid"
