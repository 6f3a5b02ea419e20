"""Codec: round trip of every message type, and each refusal rule with its field and reason."""

from __future__ import annotations

import math
from typing import Any

import msgpack
import msgspec
import pytest
from convoy.protocol.codec import MAX_PAYLOAD, REASONS, decode, encode
from convoy.protocol.errors import DecodeError
from convoy.protocol.messages import (
    MESSAGE_TYPES,
    EStop,
    Message,
    Path,
    Pose,
    Resume,
    RobotSpec,
    SpecMessage,
    Status,
    WheelCommand,
)
from wire_samples import HEADER, big_path, samples


def wire(msg: Message) -> dict[str, Any]:
    obj: dict[str, Any] = msgpack.unpackb(encode(msg))
    return obj


def pack(obj: Any) -> bytes:
    data: bytes = msgpack.packb(obj)
    return data


def refused(obj: Any, expect: Any = None) -> DecodeError:
    payload = obj if isinstance(obj, bytes) else pack(obj)
    with pytest.raises(DecodeError) as info:
        decode(payload, expect)
    assert info.value.reason in REASONS
    return info.value


POSE = Pose(x=1.0, y=2.0, theta=0.5, header=HEADER)
SPEC_MAP = msgspec.structs.asdict(RobotSpec())


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_round_trip_every_type(msg: Message) -> None:
    back = decode(encode(msg), type(msg))
    assert back == msg
    assert back.header == msg.header
    assert decode(encode(msg)) == msg  # expect=None accepts any registered type


def test_wire_form_is_the_documented_envelope() -> None:
    obj = wire(POSE)
    assert list(obj) == ["schema", "v", "h", "b"]
    assert obj["schema"] == "convoy/pose" and obj["v"] == 1
    assert obj["h"] == [HEADER.source, HEADER.epoch, HEADER.seq, HEADER.stamp_ns]
    assert obj["b"]["x"] == 1.0 and set(obj["b"]) == {
        "x", "y", "theta", "v", "w", "quality", "arc_length", "robot_time", "step",
    }  # fmt: skip


def test_points_and_counts_wire_forms() -> None:
    path = Path(path_id=1, shape="waypoints", size=0.0, speed=1.0, points=((0.0, 1.0), (2, 3)))
    assert wire(path)["b"]["points"] == [[0.0, 1.0], [2.0, 3.0]]
    back = decode(encode(path), Path)
    assert back.points == ((0.0, 1.0), (2.0, 3.0))
    assert all(type(p) is tuple for p in back.points)
    status = Status(role="sim", state="idle", follows=None, rejected={"size": 1, "type": 2})
    assert wire(status)["b"]["rejected"] == {"size": 1, "type": 2}
    assert decode(encode(status), Status).rejected == {"size": 1, "type": 2}
    assert wire(SpecMessage(spec=RobotSpec()))["b"]["spec"]["ticks_per_rev"] == 360


def test_ten_thousand_waypoints_fit() -> None:
    path = big_path()
    payload = encode(path)
    assert len(payload) < MAX_PAYLOAD
    assert decode(payload, Path) == path


def test_expect_single_tuple_and_wrong() -> None:
    payload = encode(EStop(reason="x"))
    assert isinstance(decode(payload, (EStop, Resume)), EStop)
    assert refused(payload, Pose).reason == "unexpected"
    assert refused(payload, (Pose, WheelCommand)).reason == "unexpected"


def body_with(msg: Message, **changes: Any) -> dict[str, Any]:
    obj = wire(msg)
    obj["b"].update(changes)
    return obj


@pytest.mark.parametrize(
    ("change", "field", "reason"),
    [
        ({"x": "1.0"}, "x", "type"),
        ({"x": True}, "x", "type"),  # bool is not a number
        ({"x": None}, "x", "type"),
        ({"x": math.nan}, "x", "nonfinite"),
        ({"y": math.inf}, "y", "nonfinite"),
        ({"theta": -math.inf}, "theta", "nonfinite"),
        ({"x": 1e7}, "x", "range"),
        ({"quality": 1.5}, "quality", "range"),
        ({"step": -1}, "step", "range"),
        ({"step": 1.0}, "step", "type"),
        ({"step": False}, "step", "type"),
        ({"extra": 1}, "extra", "extra"),
    ],
)
def test_pose_field_refusals(change: dict[str, Any], field: str, reason: str) -> None:
    err = refused(body_with(POSE, **change), Pose)
    assert (err.field, err.reason, err.schema) == (field, reason, "convoy/pose")


def test_int_accepted_for_float() -> None:
    assert decode(pack(body_with(POSE, x=3)), Pose).x == 3.0


def test_missing_field_even_if_it_has_a_default() -> None:
    obj = wire(POSE)
    del obj["b"]["quality"]
    err = refused(obj)
    assert (err.field, err.reason) == ("quality", "missing")


@pytest.mark.parametrize(
    ("msg", "change", "field", "reason"),
    [
        (Status(role="leader", state="idle", follows=None), {"role": "pilot"}, "role", "choice"),
        (Status(role="leader", state="idle", follows=None), {"detail": "x" * 257}, "detail",
         "length"),
        (Status(role="leader", state="idle", follows=None), {"follows": 3}, "follows", "type"),
        (Status(role="leader", state="idle", follows=None), {"rejected": {"a": -1}}, "rejected",
         "range"),
        (Status(role="leader", state="idle", follows=None), {"rejected": {"a": True}}, "rejected",
         "type"),
        (Status(role="leader", state="idle", follows=None), {"rejected": [["a", 1]]}, "rejected",
         "type"),
        (Status(role="leader", state="idle", follows=None),
         {"rejected": {str(i): 1 for i in range(65)}}, "rejected", "length"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"shape": "spiral"}, "shape",
         "choice"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"speed": 0.0}, "speed", "invalid"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0),
         {"shape": "waypoints", "points": [[0.0, 0.0]]}, "points", "invalid"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"points": [[0.0, math.nan]]},
         "points", "nonfinite"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"points": [[0.0, 1.0, 2.0]]},
         "points", "type"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"points": [[0.0, 2e6]]},
         "points", "range"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"points": [[0.0, 0.0]] * 10_001},
         "points", "length"),
        (Path(path_id=1, shape="line", size=1.0, speed=1.0), {"points": {"a": 1}}, "points",
         "type"),
        (SpecMessage(spec=RobotSpec()), {"spec": {"wheel_radius": 0.03}}, "spec.half_track",
         "missing"),
        (SpecMessage(spec=RobotSpec()),
         {"spec": {**SPEC_MAP, "ticks_per_rev": 2.0}}, "spec.ticks_per_rev", "type"),
        (SpecMessage(spec=RobotSpec()),
         {"spec": {**SPEC_MAP, "mass": 1.0}}, "spec.mass", "extra"),
        (SpecMessage(spec=RobotSpec()),
         {"spec": {**SPEC_MAP, "wheel_radius": 5.0}}, "spec.wheel_radius",
         "range"),
        (SpecMessage(spec=RobotSpec()), {"spec": [1, 2, 3, 4]}, "spec", "type"),
        (WheelCommand(left=1.0, right=1.0), {"ttl": 61.0}, "ttl", "range"),
        (EStop(), {"reason": b"bytes"}, "reason", "type"),
    ],
)  # fmt: skip
def test_field_refusals(msg: Message, change: dict[str, Any], field: str, reason: str) -> None:
    err = refused(body_with(msg, **change), type(msg))
    assert (err.field, err.reason) == (field, reason)


@pytest.mark.parametrize(
    ("mutate", "field", "reason"),
    [
        (lambda o: o.update(schema="convoy/pose2"), "schema", "schema"),
        (lambda o: o.update(schema=7), "schema", "type"),
        (lambda o: o.update(v=2), "v", "version"),
        (lambda o: o.update(v="1"), "v", "type"),
        (lambda o: o.pop("h"), "h", "missing"),
        (lambda o: o.update(zz=1), "zz", "extra"),
        (lambda o: o.update(h=[]), "h", "length"),
        (lambda o: o.update(h={"source": ""}), "h", "type"),
        (lambda o: o.update(h=["r 1", 0, 0, 0]), "h.source", "invalid"),
        (lambda o: o.update(h=[3, 0, 0, 0]), "h.source", "type"),
        (lambda o: o.update(h=["", -1, 0, 0]), "h.epoch", "range"),
        (lambda o: o.update(h=["", 0, 2**64 - 1, 0]), "h.seq", "range"),
        (lambda o: o.update(h=["", 0, 0, 1.5]), "h.stamp_ns", "type"),
        (lambda o: o.update(b=[]), "b", "type"),
    ],
)
def test_envelope_refusals(mutate: Any, field: str, reason: str) -> None:
    obj = wire(POSE)
    mutate(obj)
    err = refused(obj)
    assert (err.field, err.reason) == (field, reason)


def test_empty_source_accepted() -> None:
    obj = wire(POSE)
    obj["h"][0] = ""
    assert decode(pack(obj)).header.source == ""


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b"", "msgpack"),
        (b"\xc1", "msgpack"),  # never-used byte
        (pack(POSE.x) + b"", "type"),
        (pack([1, 2]), "type"),
        (encode(POSE) + b"\x00", "msgpack"),  # trailing data
        (encode(POSE)[:-3], "msgpack"),  # truncated
        (b"\x80" * (MAX_PAYLOAD + 1), "size"),
        (pack({"schema": msgpack.ExtType(1, b"x"), "v": 1, "h": [], "b": {}}), "type"),
    ],
)
def test_byte_level_refusals(payload: bytes, reason: str) -> None:
    assert refused(payload).reason == reason


def test_not_bytes_refused() -> None:
    with pytest.raises(DecodeError):
        decode("text")  # type: ignore[call-overload]


def test_encode_refuses_what_receivers_would_refuse() -> None:
    with pytest.raises(ValueError, match=r"convoy/pose\.x \(range\)"):
        encode(Pose(x=1e7, y=0.0, theta=0.0))
    with pytest.raises(ValueError, match="detail"):
        encode(Status(role="leader", state="idle", follows=None, detail="x" * 300))
    with pytest.raises(TypeError):
        encode(object())  # type: ignore[arg-type]


def test_encode_accepts_numpy_scalars() -> None:
    np = pytest.importorskip("numpy")
    msg = Pose(x=np.float64(1.5), y=np.float32(2.0), theta=0.0, step=np.int64(3))
    back = decode(encode(msg), Pose)
    assert (back.x, back.y, back.step) == (1.5, 2.0, 3)
    assert type(back.x) is float and type(back.step) is int


def test_every_registered_type_has_a_sample() -> None:
    assert {type(m) for m in samples()} == set(MESSAGE_TYPES.values())


def test_encode_converts_point_sequences() -> None:
    np = pytest.importorskip("numpy")
    candidates: list[Any] = [np.array([[0, 1], [2, 3.5]]), [[0, 1], [2, 3.5]]]
    for points in candidates:
        path = Path(path_id=1, shape="waypoints", size=0.0, speed=1.0, points=points)
        assert decode(encode(path), Path).points == ((0.0, 1.0), (2.0, 3.5))
    bad = Path(path_id=1, shape="waypoints", size=0.0, speed=1.0, points=((0.0, math.nan), (1, 1)))
    with pytest.raises(ValueError, match="nonfinite"):
        encode(bad)
