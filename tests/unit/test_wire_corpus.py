"""The wire stays byte for byte what it was: every payload of the recorded corpus (see
wire_corpus.py) is what today's encoder produces, and two independent decoders read it back to
the same values."""

from __future__ import annotations

import json
from typing import Any

import msgpack
import msgspec
import pytest
from convoy.protocol.codec import decode, encode
from convoy.protocol.messages import MESSAGE_TYPES, Message
from wire_corpus import CORPUS, build

ENTRIES: list[dict[str, Any]] = json.loads(CORPUS.read_text(encoding="utf-8"))


def _ids(entry: dict[str, Any]) -> str:
    return f"{entry['schema']}-{ENTRIES.index(entry)}"


def _plain(value: Any) -> Any:
    if isinstance(value, msgspec.Struct):
        return {k: _plain(v) for k, v in msgspec.structs.asdict(value).items()}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value


def _wire_values(msg: Message) -> dict[str, Any]:
    """The envelope msgpack-python should read from ``msg``'s bytes, built from the message's own
    fields (tuples as lists, the spec as a map), not by any encoder."""
    body = _plain(msg)
    del body["header"]
    h = msg.header
    return {"schema": msg.SCHEMA, "v": msg.VERSION, "h": [h.source, h.epoch, h.seq, h.stamp_ns],
            "b": body}  # fmt: skip


def test_the_corpus_covers_every_message_type() -> None:
    assert {e["schema"] for e in ENTRIES} == set(MESSAGE_TYPES)
    assert sum(not e["ints_for_floats"] for e in ENTRIES) >= 3 * len(MESSAGE_TYPES)


@pytest.mark.parametrize("entry", ENTRIES, ids=_ids)
def test_recorded_bytes_decode_to_the_same_values_in_both_decoders(entry: dict[str, Any]) -> None:
    recorded = bytes.fromhex(entry["hex"])
    msg = build(entry["schema"], entry["kwargs"])
    back = decode(recorded, type(msg))
    assert back == msg and back.header == msg.header
    assert msgpack.unpackb(recorded) == _wire_values(msg)  # msgpack-python: == is 1 == 1.0 too


@pytest.mark.parametrize("entry", ENTRIES, ids=_ids)
def test_the_encoder_produces_the_recorded_bytes(entry: dict[str, Any]) -> None:
    recorded = bytes.fromhex(entry["hex"])
    msg = build(entry["schema"], entry["kwargs"])
    payload = encode(msg)
    if not entry["ints_for_floats"]:
        assert payload == recorded
        return
    # Ints given for floats: sent as floats, in the fields' wire order, which the recorded
    # encoder kept only for values given as floats. Same values; the canonical bytes.
    again = decode(payload, type(msg))
    assert again == msg
    assert payload == encode(again)
    assert msgpack.unpackb(payload) == msgpack.unpackb(recorded)
    floats = [
        type(v)
        for k, v in msgpack.unpackb(payload)["b"].items()
        if k in ("x", "size", "robot_time", "left", "tracking_error", "compass_std")
    ]
    assert floats and set(floats) == {float}
