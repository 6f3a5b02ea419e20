"""msgpack codec for every convoy message: the one place bytes become messages and back.

Wire form of one message (a msgpack map with exactly these four keys, in this order when encoded)::

    {"schema": "convoy/pose",                 # Message.SCHEMA, names the body layout
     "v": 1,                                  # Message.VERSION, bumped on any incompatible change
     "h": [source, epoch, seq, stamp_ns],     # Header: str, int, int, int (all ints 0 .. 2**63-1)
     "b": {"x": 1.0, "y": 2.0, ...}}          # body: every field of the message's Struct, no more

The message Structs of :mod:`protocol.messages` are the schema, and msgspec does the work in C on
both sides. :func:`decode` checks the payload's size before anything (msgpack itself would let
NaN, inf, huge ints and ext types through), reads the envelope with the header and the body left
as ``msgspec.Raw``, picks the body's type by schema and version, then decodes the header and the
body with their own typed decoders, which check the type, bounds, length and choice of every
field (every body field must be present: a firmware author has one layout to produce). The only
exception that leaves :func:`decode` is :class:`~protocol.errors.DecodeError`, whose ``reason`` is
one of :data:`REASONS` (a small fixed set, so receivers can count rejections by reason) and whose
``field`` names the envelope key, header item (``h.seq``) or body field (``spec.half_track``).

:func:`encode` checks what it is about to send with the receivers' own rules (its body goes
through the same typed decoder), sends each field in its wire type (an int given for a float goes
as a float; numpy scalars and arrays as plain numbers and lists) and raises ``ValueError`` when a
message would be refused by every receiver (a sender bug is better found at the sender).
"""

from __future__ import annotations

import math
import numbers
import operator
import re
from collections.abc import Callable
from typing import Any, Final, TypeVar, overload

import msgspec
import msgspec.structs
from convoy.protocol.errors import DecodeError, EncodeError, InvalidKeyError
from convoy.protocol.keys import validate_id
from convoy.protocol.messages import EMPTY_HEADER, MESSAGE_TYPES, U63, Header, Message
from msgspec import Raw, Struct

__all__ = ["MAX_PAYLOAD", "REASONS", "decode", "encode", "encode_stamped", "with_header"]

#: Largest payload accepted (and produced): a 10,000-waypoint Path is about 190 KB.
MAX_PAYLOAD: Final = 512 * 1024

#: Every ``DecodeError.reason`` decode can produce.
REASONS: Final = (
    "size",  # payload too large, or not bytes
    "msgpack",  # not one valid msgpack object
    "schema",  # unknown schema name
    "version",  # known schema, other version
    "type",  # a value of the wrong wire type (bool is never an int)
    "missing",  # a required envelope key or body field is absent
    "extra",  # an envelope key or body field not in the schema
    "range",  # a number outside the field's bounds
    "nonfinite",  # NaN or +-inf
    "length",  # a string, point list or counts map too long
    "choice",  # a string not among the field's choices
    "unexpected",  # a valid message of a type the receiver did not ask for
    "invalid",  # a value breaking another rule (bad id in the header, message cross-field check)
)

M = TypeVar("M", bound=Message)


class _Envelope(Struct, frozen=True, forbid_unknown_fields=True):
    """The envelope as received: header and body stay undecoded until the schema is known."""

    schema: str
    v: int
    h: Raw
    b: Raw


class _Outgoing(Struct, frozen=True):
    """The envelope as sent: the same four keys in the same order, the body already encoded."""

    schema: str
    v: int
    h: Header
    b: Raw


def _required(cls: type[Struct], name: str) -> Any:
    """A Struct with ``cls``'s fields and bounds, every one required (nested Structs too), and
    unknown fields skipped: msgspec fills in a missing field's default, and the wire has none."""
    fields = []
    for f in msgspec.structs.fields(cls):
        if f.name != "header":
            kind = f.type
            if isinstance(kind, type) and issubclass(kind, Struct):
                kind = _required(kind, f"{kind.__name__}Body")
            fields.append((f.name, kind))
    return msgspec.defstruct(name, fields, frozen=True)


class _Wire:
    """One message type's decoders: ``message`` reads a received body into the message; ``body``
    reads the same fields with every one required, which checks a message being sent (the header
    skipped) and tells which field a received body lacks."""

    __slots__ = ("body", "cls", "message", "names", "nested", "schema", "version")

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.schema = cls.SCHEMA
        self.version = cls.VERSION
        fields = [f for f in msgspec.structs.fields(cls) if f.name != "header"]
        self.names = tuple(f.name for f in fields)
        #: a nested map (SpecMessage's spec) could lack a field that counting entries misses
        self.nested = any(isinstance(f.type, type) and issubclass(f.type, Struct) for f in fields)
        self.message: msgspec.msgpack.Decoder[Message] = msgspec.msgpack.Decoder(cls)
        self.body: msgspec.msgpack.Decoder[Any] = msgspec.msgpack.Decoder(
            _required(cls, f"{cls.__name__}Body")
        )


def _entries(raw: Raw) -> int:
    """The number of entries of the msgpack map ``raw`` begins with (-1: not a map)."""
    view = memoryview(raw)
    head = view[0]
    if 0x80 <= head <= 0x8F:
        return head & 0x0F
    if head in (0xDE, 0xDF):
        return int.from_bytes(view[1 : 3 if head == 0xDE else 5], "big")
    return -1


_WIRES: Final[dict[type[Message], _Wire]] = {cls: _Wire(cls) for cls in MESSAGE_TYPES.values()}
_BY_SCHEMA: Final[dict[str, _Wire]] = {w.schema: w for w in _WIRES.values()}
_ENVELOPE: Final = msgspec.msgpack.Decoder(_Envelope)
_HEADER: Final = msgspec.msgpack.Decoder(tuple[str, U63, U63, U63])
_HEADER_ITEMS: Final = ("source", "epoch", "seq", "stamp_ns")

#: (message type, what a receiver expects) -> issubclass(...): receivers ask the same few.
_EXPECTED: dict[tuple[type, Any], bool] = {}

#: Header sources already validated (a fleet has few), so the common case skips validate_id.
_KNOWN_SOURCES: set[str] = {""}


# --- msgspec's refusals -> (reason, field, detail) --------------------------------------------

_AT: Final = re.compile(r" - at `(?:key` in `)?(\$[^`]*)`$")
_STEP: Final = re.compile(r"\.([^.\[]+)|\[(\d+)\]")
_FIELD: Final = re.compile(r"^Object (missing required|contains unknown) field `(.*)`$", re.S)


def _explain(
    exc: msgspec.ValidationError, raw: Any, names: tuple[str, ...]
) -> tuple[str, str, str]:
    """The reason, field and detail of one msgspec refusal. ``raw`` is the encoded object the
    refusal is about (to tell a non-finite number from one out of bounds), ``names`` its fields
    (to name the one a ``__post_init__`` rule is about)."""
    text = str(exc)
    m = _AT.search(text)
    path = m.group(1) if m else "$"
    detail = text[: m.start()] if m else text
    field = ".".join(step for step in re.split(r"\[", path[2:])[0].split(".") if step)
    named = _FIELD.match(detail)
    if named:
        sub = named.group(2)[:64] or "?"
        return (
            "missing" if named.group(1) == "missing required" else "extra",
            f"{field}.{sub}" if field else sub,
            detail,
        )
    if isinstance(exc.__cause__, ValueError):  # a __post_init__ rule
        return "invalid", field or _guess_field(detail, names), detail
    if ", got `" in detail or (" of length " in detail and "<=" not in detail):
        reason = "type"  # wrong wire type, or an [x, y] pair that is not a pair
    elif " of length " in detail:
        reason = "length"
    elif detail.startswith("Invalid enum value"):
        reason = "choice"
    elif detail.startswith(("Expected `float`", "Expected `int`")):
        reason = "nonfinite" if _non_finite_at(raw, path) else "range"
    else:
        reason = "invalid"
    return reason, field or "body", detail


def _non_finite_at(raw: Any, path: str) -> bool:
    """True when the value at ``path`` ($.points[3][1]) of the encoded ``raw`` is NaN or inf."""
    try:
        value: Any = msgspec.msgpack.decode(raw)
        for name, index in _STEP.findall(path[1:]):
            value = value[name] if name else value[int(index)]
    except Exception:  # a path into something else: not a number, so not non-finite
        return False
    return type(value) is float and not math.isfinite(value)


def _guess_field(text: str, names: tuple[str, ...]) -> str:
    for name in sorted(names, key=len, reverse=True):
        if name in text:
            return name
    return "body"


def _header(raw: Raw, schema: str) -> Header:
    try:
        source, epoch, seq, stamp_ns = _HEADER.decode(raw)
    except msgspec.ValidationError as exc:
        text = str(exc)
        m = _AT.search(text)
        detail = text[: m.start()] if m else text
        if m is None:
            reason = "length" if " of length " in detail else "type"
            raise DecodeError(detail, "h", reason, schema=schema) from None
        item = _HEADER_ITEMS[int(m.group(1)[2:-1])]
        reason = "type" if ", got `" in detail else "range"
        raise DecodeError(detail, f"h.{item}", reason, schema=schema) from None
    except msgspec.DecodeError as exc:  # the envelope skipped over it: bad UTF-8 in a str
        raise DecodeError(f"not msgpack: {exc}", "h", "msgpack", schema=schema) from None
    if source not in _KNOWN_SOURCES:
        try:
            validate_id(source, "source")
        except InvalidKeyError as exc:
            raise DecodeError(str(exc), "h.source", "invalid", schema=schema) from None
        if len(_KNOWN_SOURCES) < 1024:  # bounded: a flood of distinct ids is not a leak
            _KNOWN_SOURCES.add(source)
    return Header(source=source, epoch=epoch, seq=seq, stamp_ns=stamp_ns)


# --- encode side ----------------------------------------------------------------------------------


def _to_wire(obj: Any) -> Any:
    """msgspec's hook for what it cannot encode itself: numpy scalars and arrays."""
    if isinstance(obj, numbers.Integral) and not isinstance(obj, bool):
        return operator.index(obj)
    if isinstance(obj, numbers.Real):
        return float(obj)
    tolist = getattr(obj, "tolist", None)
    if callable(tolist):
        return tolist()
    raise NotImplementedError(f"cannot encode a {type(obj).__name__}")


_ENCODER: Final = msgspec.msgpack.Encoder(enc_hook=_to_wire)
_pack: Final[Callable[[Any], bytes]] = _ENCODER.encode


def _body(msg: Message) -> tuple[_Wire, Raw]:
    """The checked, wire-typed body of ``msg``, encoded."""
    wire = _WIRES.get(type(msg))
    if wire is None:
        raise TypeError(f"not a convoy message type: {type(msg).__name__}")
    try:
        given = _pack(msg)
    except (TypeError, ValueError, OverflowError) as exc:
        raise EncodeError(f"cannot encode {wire.schema} (type): {exc}") from None
    try:
        checked = wire.body.decode(given)
    except msgspec.ValidationError as exc:
        reason, field, detail = _explain(exc, given, wire.names)
        raise EncodeError(f"cannot encode {wire.schema}.{field} ({reason}): {detail}") from None
    return wire, Raw(_pack(checked))


def _envelope(wire: _Wire, header: Header, body: Raw) -> bytes:
    payload = _pack(_Outgoing(schema=wire.schema, v=wire.version, h=header, b=body))
    if len(payload) > MAX_PAYLOAD:
        raise EncodeError(f"cannot encode {wire.schema}: {len(payload)} B > {MAX_PAYLOAD} B")
    return payload


# --- public API -----------------------------------------------------------------------------------


def with_header(msg: M, header: Header) -> M:
    """A copy of ``msg`` carrying ``header``: how publishers stamp."""
    return msgspec.structs.replace(msg, header=header)


def encode_stamped(
    msg: Message, source: str, epoch: int, seq: int, clock: Callable[[], int]
) -> tuple[bytes, int]:
    """``encode(msg)`` with the header ``(source, epoch, seq, clock())`` in place of its own, and
    that ``stamp_ns``: the bytes of ``encode(with_header(msg, Header(...)))``. The clock is read
    after the field checks, just before packing, so the stamp is as close to the send as it gets.

    Raises: as :func:`encode`.
    """
    wire, body = _body(msg)
    stamp_ns = clock()
    header = Header(source=source, epoch=epoch, seq=seq, stamp_ns=stamp_ns)
    return _envelope(wire, header, body), stamp_ns


def encode(msg: Message) -> bytes:
    """Serialise a message (header included, as stamped) to the wire form above.

    Raises:
        TypeError: ``msg`` is not one of the registered message types.
        ValueError: a field would be refused by receivers (names the field and the reason), or the
            payload would exceed :data:`MAX_PAYLOAD`.
    """
    wire, body = _body(msg)
    return _envelope(wire, msg.header, body)


@overload
def decode(payload: bytes, expect: type[M]) -> M: ...
@overload
def decode(payload: bytes, expect: tuple[type, ...] | None = None) -> Message: ...


def decode(payload: bytes, expect: type[Message] | tuple[type, ...] | None = None) -> Message:
    """Parse and validate one payload.

    Args:
        payload: the received bytes (``bytes``, ``bytearray`` or ``memoryview``).
        expect: the message type(s) the caller accepts; any other valid message raises
            ``DecodeError(reason="unexpected")``. None accepts every registered type.

    Raises:
        DecodeError: and nothing else, with ``field`` naming the offending envelope key, header
            item (``h.seq``) or body field (``spec.half_track``) and ``reason`` one of REASONS.
    """
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(payload).__name__}", "payload", "type")
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(f"{len(payload)} B > {MAX_PAYLOAD} B", "payload", "size")
    try:
        env = _ENVELOPE.decode(payload)
    except msgspec.ValidationError as exc:
        reason, field, detail = _explain(exc, payload, ())
        raise DecodeError(detail, "payload" if field == "body" else field, reason) from None
    except Exception as exc:  # malformed, truncated, trailing bytes, too deep
        raise DecodeError(f"not msgpack: {exc}", "payload", "msgpack") from None
    schema = env.schema
    wire = _BY_SCHEMA.get(schema)
    if wire is None:
        raise DecodeError(f"unknown schema {schema[:64]!r}", "schema", "schema")
    if env.v != wire.version:
        raise DecodeError(
            f"version {env.v}, this build speaks {wire.version}", "v", "version", schema=schema
        )
    if expect is not None and expect is not wire.cls:
        ok = _EXPECTED.get((wire.cls, expect))
        if ok is None:
            ok = _EXPECTED[(wire.cls, expect)] = issubclass(wire.cls, expect)
        if not ok:
            raise DecodeError(
                "message type not expected here", "schema", "unexpected", schema=schema
            )
    header = _header(env.h, schema)
    body = env.b
    try:
        if wire.nested or _entries(body) != len(wire.names):
            wire.body.decode(body)  # names the missing field, if one is
        msg = wire.message.decode(body)
    except msgspec.ValidationError as exc:
        reason, field, detail = _explain(exc, body, wire.names)
        raise DecodeError(
            detail, "b" if field == "body" else field, reason, schema=schema
        ) from None
    except msgspec.DecodeError as exc:  # the envelope skipped over it: bad UTF-8 in a str
        raise DecodeError(f"not msgpack: {exc}", "b", "msgpack", schema=schema) from None
    if msg.header is not EMPTY_HEADER:  # the body named a "header" of its own
        raise DecodeError("unknown fields ['header']", "header", "extra", schema=schema)
    # The header comes from the envelope, after the body's own checks: set on the new instance
    # as msgspec's decode would have set it.
    msgspec.structs.force_setattr(msg, "header", header)
    return msg
