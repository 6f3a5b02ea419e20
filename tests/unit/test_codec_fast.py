"""The codec's generated fast paths: the same bytes, messages and errors as the checked path."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import msgpack
import numpy as np
import pytest
from convoy.protocol import codec
from convoy.protocol.codec import _FAST_DECODE, _FAST_ENCODE, decode, encode
from convoy.protocol.errors import DecodeError
from convoy.protocol.messages import (
    MESSAGE_TYPES,
    Header,
    Message,
    Pose,
    Status,
    WheelCommand,
    wire_fields,
)
from wire_samples import big_path, samples


def _checked_decode(payload: bytes, expect: Any = None) -> Message | DecodeError:
    try:
        return codec._decode_checked(msgpack.unpackb(payload), expect)
    except DecodeError as exc:
        return exc


def _decoded(payload: bytes, expect: Any = None) -> Message | DecodeError:
    try:
        out: Message = decode(payload, expect)
        return out
    except DecodeError as exc:
        return exc


def _same(a: Message | DecodeError, b: Message | DecodeError) -> None:
    if isinstance(a, DecodeError) or isinstance(b, DecodeError):
        assert isinstance(a, DecodeError) and isinstance(b, DecodeError), (a, b)
        assert (a.reason, a.field, str(a)) == (b.reason, b.field, str(b))
        return
    assert a == b
    assert type(a) is type(b)
    assert list(vars(a)) == list(vars(b))  # same field order in the instance as the checked path


@pytest.mark.parametrize("msg", [*samples(), big_path(2000)], ids=lambda m: type(m).__name__)
def test_fast_paths_match_the_checked_ones(msg: Message) -> None:
    payload = encode(msg)
    assert payload == codec._encode_checked(msg)
    assert _FAST_ENCODE[type(msg)](msg) == payload  # the fast path is the one taken
    decode(payload)  # registers the header source
    assert _FAST_DECODE[type(msg).SCHEMA](msgpack.unpackb(payload), type(msg)) == msg
    _same(_decoded(payload, type(msg)), _checked_decode(payload, type(msg)))
    _same(_decoded(payload), _checked_decode(payload))


def test_every_message_type_has_fast_paths() -> None:
    assert set(_FAST_DECODE) == set(MESSAGE_TYPES)
    assert set(_FAST_ENCODE) == set(MESSAGE_TYPES.values())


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
    for name, _ in wire_fields(type(msg)):
        for value in (None, True, 0, 1, -1, 2**63, 1.5, -1e7, 1e12, math.nan, math.inf, "", "x",
                      "leader", "waypoints", "goto", [], [[1.0, 2.0]], {}, {"a": 1}):  # fmt: skip
            variant("b", name, value)
        variant("b", name, None, delete=True)
    variant("b", "surplus", 1.0)
    return out


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_fast_decode_accepts_and_refuses_exactly_as_the_checked_path(msg: Message) -> None:
    for obj in _mutations(msg):
        payload = msgpack.packb(obj)
        for expect in (None, type(msg), Pose, (Status, WheelCommand)):
            _same(_decoded(payload, expect), _checked_decode(payload, expect))


def test_fast_encode_falls_back_for_values_it_does_not_take_as_they_are() -> None:
    pose = Pose(x=1.0, y=2.0, theta=0.5, step=3)
    for name, value in (("x", np.float64(1.0)), ("y", 2), ("step", np.int64(3))):
        odd = object.__new__(Pose)
        vars(odd).update(vars(pose))
        vars(odd)[name] = value
        assert _FAST_ENCODE[Pose](odd) is None
        assert encode(odd) == codec._encode_checked(odd)
    bad = object.__new__(Pose)
    vars(bad).update(vars(pose))
    vars(bad)["x"] = math.nan
    with pytest.raises(ValueError, match=r"convoy/pose\.x \(nonfinite\)"):
        encode(bad)


def _extremes(cls: type[Message]) -> list[dict[str, Any]]:
    """Field values at each end of their bounds (and every choice), for the implied-rule check."""
    out: list[dict[str, Any]] = []
    specs = dict(wire_fields(cls))
    for end in (0, 1):
        values: dict[str, Any] = {}
        for f in fields(cls):  # type: ignore[arg-type]
            spec = specs.get(f.name)
            if spec is None:
                continue
            if spec.kind in ("float", "opt_float"):
                values[f.name] = float((spec.lo, spec.hi)[end])
            elif spec.kind == "int":
                values[f.name] = int((spec.lo, spec.hi)[end])
            elif spec.kind in ("str", "opt_str"):
                values[f.name] = spec.choices[-end] if spec.choices else "x" * spec.max_len * end
        out.append(values)
    for name, spec in specs.items():
        for choice in spec.choices:
            out.append({**out[0], name: choice})
    return out


@pytest.mark.parametrize("cls", [c for c in MESSAGE_TYPES.values() if c.POST_INIT_IMPLIED])
def test_skipped_post_init_rules_are_implied_by_the_field_checks(cls: type[Message]) -> None:
    for values in _extremes(cls):
        make: Any = cls
        make(**values, header=Header())  # __post_init__ refuses none of them


def test_a_message_type_that_needs_its_post_init_keeps_it() -> None:
    # A waypoint path with one point passes every field check; only __post_init__ refuses it.
    obj = msgpack.unpackb(encode(big_path(2)))
    obj["b"]["points"] = [[0.0, 0.0]]
    with pytest.raises(DecodeError) as err:
        decode(msgpack.packb(obj))
    assert err.value.reason == "invalid"
