"""msgpack codec for every convoy message: the one place bytes become messages and back.

Wire form of one message (a msgpack map with exactly these four keys, in this order when encoded)::

    {"schema": "convoy/pose",                 # Message.SCHEMA, names the body layout
     "v": 1,                                  # Message.VERSION, bumped on any incompatible change
     "h": [source, epoch, seq, stamp_ns],     # Header: str, int, int, int (all ints 0 .. 2**63-1)
     "b": {"x": 1.0, "y": 2.0, ...}}          # body: every field of the FieldSpec table, no more

Field encodings follow ``FieldSpec.kind`` (``protocol.messages``): ``float`` a msgpack float (an int
is accepted on decode), ``int`` an int, ``str``/``bool`` as is, ``opt_*`` the value or nil,
``points`` an array of ``[x, y]`` float pairs, ``counts`` a map str -> int >= 0, ``ids`` an array of
ints, ``spec`` a map of
the four :class:`~protocol.robot.RobotSpec` fields. Every body field must be present (fields with a
default in Python are still required on the wire), so a firmware author has one layout to produce.

:func:`decode` trusts nothing: the payload size is checked before unpacking (msgpack itself lets
NaN, inf, huge ints, duplicate keys and ext types through), then the envelope, the header and every
body field (type, finiteness, bounds, choices, length) against the message's FieldSpec table, then
the dataclass is built with its ``__post_init__`` cross-field checks. The only exception that leaves
:func:`decode` is :class:`~protocol.errors.DecodeError`, whose ``reason`` is one of :data:`REASONS`
(a small fixed set, so receivers can count rejections by reason).

:func:`encode` runs the same field checks on what it is about to send and raises ``ValueError`` when
a message would be refused by every receiver (a sender bug is better found at the sender).
"""

from __future__ import annotations

import math
import numbers
import operator
import threading
from collections.abc import Callable
from typing import Any, Final, TypeVar, overload

import msgpack
from convoy.protocol.errors import DecodeError, EncodeError, InvalidKeyError
from convoy.protocol.keys import validate_id
from convoy.protocol.messages import MESSAGE_TYPES, FieldSpec, Header, Message, wire_fields
from convoy.protocol.robot import RobotSpec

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

_ENVELOPE: Final = ("schema", "v", "h", "b")
_MAX_INT: Final = 2**63 - 1
_SPEC_FIELDS: Final = ("wheel_radius", "half_track", "ticks_per_rev", "max_wheel_speed")
_MAX_COUNT_KEY: Final = 64

M = TypeVar("M", bound=Message)


class _Invalid(Exception):
    """Internal: a field check failed; turned into DecodeError (or ValueError) by the caller."""

    def __init__(self, reason: str, detail: str, sub: str = "") -> None:
        super().__init__(detail)
        self.reason = reason
        self.detail = detail
        self.sub = sub


def _name(extra: list[str], fallback: str) -> str:
    """The field name to report for unknown keys: the first one, shortened; never empty."""
    return extra[0][:64] if extra and extra[0] else fallback


def _tname(value: object) -> str:
    return type(value).__name__


# --- field checkers: wire value -> Python value, raising _Invalid ---------------------------------

_Check = Callable[[Any], Any]


def _float_check(spec: FieldSpec) -> _Check:
    lo, hi = spec.lo, spec.hi

    def check(v: Any) -> float:
        t = type(v)
        if t is not float:
            if t is not int:  # exact types: bool is not an int, nothing else is a float
                raise _Invalid("type", f"expected a float, got {_tname(v)}")
            v = float(v)
        if not lo <= v <= hi:
            if not math.isfinite(v):
                raise _Invalid("nonfinite", f"non-finite value {v!r}")
            raise _Invalid("range", f"{v!r} outside [{lo:g}, {hi:g}]")
        return v  # type: ignore[no-any-return]

    return check


def _int_check(spec: FieldSpec) -> _Check:
    lo, hi = spec.lo, spec.hi

    def check(v: Any) -> int:
        if type(v) is not int:
            raise _Invalid("type", f"expected an int, got {_tname(v)}")
        if not lo <= v <= hi:
            raise _Invalid("range", f"{v!r} outside [{lo:g}, {hi:g}]")
        return v

    return check


def _str_check(spec: FieldSpec) -> _Check:
    max_len, choices = spec.max_len, spec.choices

    def check(v: Any) -> str:
        if type(v) is not str:
            raise _Invalid("type", f"expected a str, got {_tname(v)}")
        if len(v) > max_len:
            raise _Invalid("length", f"{len(v)} characters, at most {max_len}")
        if choices and v not in choices:
            raise _Invalid("choice", f"{v[:40]!r} not one of {', '.join(choices)}")
        return v

    return check


def _bool_check(spec: FieldSpec) -> _Check:
    def check(v: Any) -> bool:
        if type(v) is not bool:
            raise _Invalid("type", f"expected a bool, got {_tname(v)}")
        return v

    return check


def _optional(inner: _Check) -> _Check:
    def check(v: Any) -> Any:
        return None if v is None else inner(v)

    return check


def _points_check(spec: FieldSpec) -> _Check:
    lo, hi, max_len = spec.lo, spec.hi, spec.max_len
    coord = _float_check(spec)

    def slow(i: int, p: Any) -> tuple[float, float]:
        if (type(p) is not list and type(p) is not tuple) or len(p) != 2:
            raise _Invalid("type", f"point {i}: expected an [x, y] pair, got {_tname(p)}")
        try:
            return coord(p[0]), coord(p[1])
        except _Invalid as exc:
            raise _Invalid(exc.reason, f"point {i}: {exc.detail}") from None

    # Tuples are accepted so encode can check (and msgpack pack) a Path's points as they are;
    # decode only ever sees lists.
    def check(v: Any) -> tuple[tuple[float, float], ...]:
        if type(v) is not list and type(v) is not tuple:
            raise _Invalid("type", f"expected an array of [x, y], got {_tname(v)}")
        if len(v) > max_len:
            raise _Invalid("length", f"{len(v)} points, at most {max_len}")
        out: list[tuple[float, float]] = []
        append = out.append
        for i, p in enumerate(v):
            # Fast path for the common case; anything unusual (ints, NaN, bad shape) goes slow.
            if (type(p) is list or type(p) is tuple) and len(p) == 2:
                x, y = p
                if type(x) is float and type(y) is float and lo <= x <= hi and lo <= y <= hi:
                    append((x, y))
                    continue
            append(slow(i, p))
        return tuple(out)

    return check


def _counts_check(spec: FieldSpec) -> _Check:
    max_len = spec.max_len

    def check(v: Any) -> tuple[tuple[str, int], ...]:
        if type(v) is not dict:
            raise _Invalid("type", f"expected a map str -> int, got {_tname(v)}")
        if len(v) > max_len:
            raise _Invalid("length", f"{len(v)} entries, at most {max_len}")
        for k, n in v.items():
            if type(k) is not str:
                raise _Invalid("type", f"key {k!r}: expected a str")
            if len(k) > _MAX_COUNT_KEY:
                raise _Invalid("length", f"key {k[:20]!r}...: at most {_MAX_COUNT_KEY} characters")
            if type(n) is not int:
                raise _Invalid("type", f"[{k!r}]: expected an int, got {_tname(n)}")
            if not 0 <= n <= _MAX_INT:
                raise _Invalid("range", f"[{k!r}]: {n} outside [0, 2**63-1]")
        return tuple(v.items())

    return check


def _ids_check(spec: FieldSpec) -> _Check:
    max_len = spec.max_len
    one = _int_check(spec)

    def check(v: Any) -> tuple[int, ...]:
        if type(v) is not list and type(v) is not tuple:
            raise _Invalid("type", f"expected an array of int, got {_tname(v)}")
        if len(v) > max_len:
            raise _Invalid("length", f"{len(v)} ids, at most {max_len}")
        out: list[int] = []
        for i, n in enumerate(v):
            try:
                out.append(one(n))
            except _Invalid as exc:
                raise _Invalid(exc.reason, f"id {i}: {exc.detail}") from None
        return tuple(out)

    return check


def _spec_check(spec: FieldSpec) -> _Check:
    real = _float_check(FieldSpec("float", lo=0.0, hi=1e9))
    ticks = _int_check(FieldSpec("int", lo=1, hi=1_000_000))

    def check(v: Any) -> RobotSpec:
        if type(v) is not dict:
            raise _Invalid("type", f"expected a map, got {_tname(v)}")
        for name in _SPEC_FIELDS:
            if name not in v:
                raise _Invalid("missing", "field missing", name)
        if len(v) != len(_SPEC_FIELDS):
            extra = sorted(str(k) for k in v if k not in _SPEC_FIELDS)
            raise _Invalid("extra", f"unknown fields {extra}", _name(extra, ""))
        values: dict[str, Any] = {}
        for name in _SPEC_FIELDS:
            try:
                values[name] = (ticks if name == "ticks_per_rev" else real)(v[name])
            except _Invalid as exc:
                raise _Invalid(exc.reason, exc.detail, name) from None
        try:
            return RobotSpec(**values)
        except ValueError as exc:
            raise _Invalid("range", str(exc)) from None

    return check


_CHECKERS: Final[dict[str, Callable[[FieldSpec], _Check]]] = {
    "float": _float_check,
    "int": _int_check,
    "str": _str_check,
    "bool": _bool_check,
    "opt_float": lambda s: _optional(_float_check(s)),
    "opt_str": lambda s: _optional(_str_check(s)),
    "points": _points_check,
    "counts": _counts_check,
    "ids": _ids_check,
    "spec": _spec_check,
}


# --- Python value -> wire value (encode side) -----------------------------------------------------


def _to_float(v: Any) -> Any:
    if type(v) is float or v is None:
        return v
    if isinstance(v, bool) or not isinstance(v, numbers.Real):
        raise _Invalid("type", f"expected a float, got {_tname(v)}")
    return float(v)  # numpy scalars and ints


def _to_int(v: Any) -> Any:
    if type(v) is int or v is None:
        return v
    if isinstance(v, bool):
        raise _Invalid("type", "expected an int, got bool")
    try:
        return operator.index(v)
    except TypeError:
        raise _Invalid("type", f"expected an int, got {_tname(v)}") from None


def _to_points_slow(v: Any) -> Any:
    try:
        return [[_to_float(x), _to_float(y)] for x, y in v]
    except (TypeError, ValueError):
        raise _Invalid("type", "expected a sequence of (x, y) pairs") from None


def _to_counts(v: Any) -> Any:
    try:
        return {k: _to_int(n) for k, n in dict(v).items()}
    except (TypeError, ValueError):
        raise _Invalid("type", "expected (name, count) pairs") from None


def _to_ids(v: Any) -> Any:
    try:
        return [_to_int(n) for n in v]
    except TypeError:
        raise _Invalid("type", "expected a sequence of int") from None


def _to_spec(v: Any) -> Any:
    if not isinstance(v, RobotSpec):
        raise _Invalid("type", f"expected a RobotSpec, got {_tname(v)}")
    return {name: getattr(v, name) for name in _SPEC_FIELDS}


_SLOW_TO_WIRE: Final[dict[str, Callable[[Any], Any]]] = {"points": _to_points_slow}


def _identity(v: Any) -> Any:
    return v


_TO_WIRE: Final[dict[str, Callable[[Any], Any]]] = {
    "float": _to_float,
    "opt_float": _to_float,
    "int": _to_int,
    "counts": _to_counts,
    "ids": _to_ids,
    "spec": _to_spec,
}


# --- per-message plans, built once at import ------------------------------------------------------


class _Plan:
    __slots__ = (
        "cls", "decoders", "fast_float", "fast_int", "fields", "names", "post_init", "schema",
        "size", "slow",
    )  # fmt: skip

    def __init__(self, cls: type[Message]) -> None:
        self.cls = cls
        self.schema = cls.SCHEMA
        self.fields: tuple[tuple[str, _Check, Callable[[Any], Any]], ...] = tuple(
            (name, _CHECKERS[spec.kind](spec), _TO_WIRE.get(spec.kind, _identity))
            for name, spec in wire_fields(cls)
        )
        self.names = frozenset(name for name, _, _ in self.fields)
        self.size = len(self.fields)
        # encode: converters tried only when a value fails its check as is (numpy arrays, lists)
        self.slow: dict[str, Callable[[Any], Any]] = {
            name: _SLOW_TO_WIRE[spec.kind]
            for name, spec in wire_fields(cls)
            if spec.kind in _SLOW_TO_WIRE
        }
        # (name, lo, hi) of float and int fields, for encode's fast path; anything unusual
        # (NaN, numpy scalars, out of bounds) falls through to the checked path.
        fast = [(name, spec.lo, spec.hi, spec.kind) for name, spec in wire_fields(cls)]
        self.fast_float = tuple((n, lo, hi) for n, lo, hi, kind in fast if kind == "float")
        self.fast_int = tuple((n, lo, hi) for n, lo, hi, kind in fast if kind == "int")
        # decode: (name, checker, exact Python type of the fast path or None, lo, hi)
        fast_type = {"float": float, "int": int}
        self.decoders: tuple[tuple[str, _Check, type | None, float, float], ...] = tuple(
            (name, check, fast_type.get(spec.kind), spec.lo, spec.hi)
            for (name, check, _), (_, spec) in zip(self.fields, wire_fields(cls), strict=True)
        )
        self.post_init: Callable[[Message], None] | None = getattr(cls, "__post_init__", None)


_PLANS: Final[dict[type[Message], _Plan]] = {cls: _Plan(cls) for cls in MESSAGE_TYPES.values()}
_BY_SCHEMA: Final[dict[str, _Plan]] = {p.schema: p for p in _PLANS.values()}


#: (message type, what a receiver expects) -> issubclass(...): receivers ask the same few.
_EXPECTED: dict[tuple[type, Any], bool] = {}

#: Header sources already validated (a fleet has few), so the hot path skips validate_id.
_KNOWN_SOURCES: set[str] = {""}


def _header_check(h: Any, schema: str) -> Header:
    if type(h) is not list:
        raise DecodeError(f"expected an array, got {_tname(h)}", "h", "type", schema=schema)
    if len(h) != 4:
        raise DecodeError(f"expected 4 items, got {len(h)}", "h", "length", schema=schema)
    source, epoch, seq, stamp_ns = h
    if (
        type(epoch) is int
        and type(seq) is int
        and type(stamp_ns) is int
        and 0 <= epoch <= _MAX_INT
        and 0 <= seq <= _MAX_INT
        and 0 <= stamp_ns <= _MAX_INT
        and type(source) is str  # before the set lookup: a list is unhashable
        and source in _KNOWN_SOURCES
    ):
        return _make_header(source, epoch, seq, stamp_ns)  # the common case, checked cheaply
    if type(source) is not str:
        raise DecodeError("expected a str", "h.source", "type", schema=schema)
    if source:
        try:
            validate_id(source, "source")
        except InvalidKeyError as exc:
            raise DecodeError(str(exc), "h.source", "invalid", schema=schema) from None
        if len(_KNOWN_SOURCES) < 1024:  # bounded: a flood of distinct ids is not a leak
            _KNOWN_SOURCES.add(source)
    for name, value in (("epoch", epoch), ("seq", seq), ("stamp_ns", stamp_ns)):
        if type(value) is not int:
            raise DecodeError(f"expected an int, got {_tname(value)}", f"h.{name}", "type",
                              schema=schema)  # fmt: skip
        if not 0 <= value <= _MAX_INT:
            raise DecodeError(f"{value} outside [0, 2**63-1]", f"h.{name}", "range", schema=schema)
    return _make_header(source, epoch, seq, stamp_ns)


def _make_header(source: str, epoch: int, seq: int, stamp_ns: int) -> Header:
    # Header has no checks of its own; filling __dict__ skips the frozen-dataclass __init__ (which
    # costs ~1 us of object.__setattr__ calls per message on the hot path).
    h = object.__new__(Header)
    h.__dict__.update(source=source, epoch=epoch, seq=seq, stamp_ns=stamp_ns)
    return h


def _guess_field(cls: type[Message], text: str, names: frozenset[str]) -> str:
    for name in sorted(names, key=len, reverse=True):
        if name in text:
            return name
    return "body"


_local = threading.local()


def _packer() -> msgpack.Packer:
    """This thread's Packer: ``msgpack.packb`` builds (and frees) one per call, which is a good
    part of a small message's encode; a Packer is not thread-safe, so one per thread."""
    try:
        return _local.packer  # type: ignore[no-any-return]
    except AttributeError:
        _local.packer = msgpack.Packer(use_bin_type=True, autoreset=True)
        return _local.packer  # type: ignore[no-any-return]


# --- public API -----------------------------------------------------------------------------------


def with_header(msg: M, header: Header) -> M:
    """A copy of ``msg`` carrying ``header``: how publishers stamp (cheaper than replace)."""
    out = object.__new__(type(msg))
    out.__dict__.update(msg.__dict__)
    out.__dict__["header"] = header
    return out


def encode_stamped(
    msg: Message, source: str, epoch: int, seq: int, clock: Callable[[], int]
) -> tuple[bytes, int]:
    """``encode(msg)`` with the header ``(source, epoch, seq, clock())`` in place of its own, and
    that ``stamp_ns``: the bytes of ``encode(with_header(msg, Header(...)))``. The clock is read
    after the field checks, just before packing, so the stamp is as close to the send as it gets.

    Raises: as :func:`encode`.
    """
    fast = _FAST_STAMPED.get(type(msg))
    if fast is not None:
        try:
            out: tuple[bytes, int] | None = fast(msg, source, epoch, seq, clock)
        except Exception:  # the checked path below names the field and the reason
            out = None
        if out is not None:
            return out
    stamp_ns = clock()
    return encode(with_header(msg, _make_header(source, epoch, seq, stamp_ns))), stamp_ns


def encode(msg: Message) -> bytes:
    """Serialise a message (header included, as stamped) to the wire form above.

    Raises:
        TypeError: ``msg`` is not one of the registered message types.
        ValueError: a field would be refused by receivers (names the field and the reason), or the
            payload would exceed :data:`MAX_PAYLOAD`.
    """
    fast = _FAST_ENCODE.get(type(msg))
    if fast is not None:
        try:
            payload: bytes | None = fast(msg)
        except Exception:  # the checked path below names the field and the reason
            payload = None
        if payload is not None:
            return payload
    return _encode_checked(msg)


def _encode_checked(msg: Message) -> bytes:
    """:func:`encode` field by field: converts what it can (numpy scalars, lists) and otherwise
    names the field that cannot be sent."""
    plan = _PLANS.get(type(msg))
    if plan is None:
        raise TypeError(f"not a convoy message type: {type(msg).__name__}")
    body: dict[str, Any] = {}
    values = msg.__dict__
    # Hot path of every publish: a plain float (int) within bounds needs no function call.
    for name, lo, hi in plan.fast_float:
        value = values[name]
        if type(value) is float and lo <= value <= hi:
            body[name] = value
    for name, lo, hi in plan.fast_int:
        value = values[name]
        if type(value) is int and lo <= value <= hi:
            body[name] = value
    for name, check, to_wire in plan.fields if len(body) < plan.size else ():
        if name in body:
            continue
        try:
            value = to_wire(getattr(msg, name))
            try:
                check(value)
            except _Invalid:
                slow = plan.slow.get(name)
                if slow is None:
                    raise
                value = slow(value)
                check(value)
        except _Invalid as exc:
            sub = f".{exc.sub}" if exc.sub else ""
            raise EncodeError(
                f"cannot encode {plan.schema}.{name}{sub} ({exc.reason}): {exc.detail}"
            ) from None
        body[name] = value
    h = msg.header
    payload: bytes = _packer().pack(
        {
            "schema": plan.schema,
            "v": plan.cls.VERSION,
            "h": (h.source, h.epoch, h.seq, h.stamp_ns),
            "b": body,
        }
    )
    if len(payload) > MAX_PAYLOAD:
        raise EncodeError(f"cannot encode {plan.schema}: {len(payload)} B > {MAX_PAYLOAD} B")
    return payload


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
        raise DecodeError(f"expected bytes, got {_tname(payload)}", "payload", "type")
    if len(payload) > MAX_PAYLOAD:
        raise DecodeError(f"{len(payload)} B > {MAX_PAYLOAD} B", "payload", "size")
    try:
        # raw=False, strict_map_key=True, use_list=True are msgpack 1.x's defaults (pyproject pins
        # >= 1.0); passing them costs a keyword parse per message.
        obj = _unpackb(payload)
    except Exception as exc:  # msgpack raises a zoo of types (ExtraData, ValueError, ...)
        raise DecodeError(f"not msgpack: {type(exc).__name__}", "payload", "msgpack") from None
    # The common case (a well-formed message from a convoy sender) in one straight-line function
    # per schema; it accepts only what the checks below accept and builds the same message, and
    # anything else (or any exception in it) leaves it to the checks, which give the reason.
    try:
        msg = _FAST_DECODE[obj["schema"]](obj, expect)
    except Exception:
        msg = None
    if msg is not None:
        return msg
    return _decode_checked(obj, expect)


def _decode_checked(obj: Any, expect: type[Message] | tuple[type, ...] | None) -> Message:
    """The rest of :func:`decode` after unpacking: every check, each with its own reason."""
    if type(obj) is not dict:
        raise DecodeError(f"envelope must be a map, got {_tname(obj)}", "payload", "type")
    try:  # the common case in one go; anything else is told apart below
        if len(obj) != len(_ENVELOPE):
            raise KeyError
        schema, version, h, body = obj["schema"], obj["v"], obj["h"], obj["b"]
    except KeyError:
        for key in _ENVELOPE:
            if key not in obj:
                raise DecodeError("envelope key missing", key, "missing") from None
        extra = sorted(str(k) for k in obj if k not in _ENVELOPE)
        raise DecodeError(
            f"unknown envelope keys {extra}", _name(extra, "payload"), "extra"
        ) from None

    if type(schema) is not str:
        raise DecodeError(f"expected a str, got {_tname(schema)}", "schema", "type")
    plan = _BY_SCHEMA.get(schema)
    if plan is None:
        raise DecodeError(f"unknown schema {schema[:64]!r}", "schema", "schema")
    if type(version) is not int:
        raise DecodeError(f"expected an int, got {_tname(version)}", "v", "type", schema=schema)
    if version != plan.cls.VERSION:
        raise DecodeError(
            f"version {version}, this build speaks {plan.cls.VERSION}", "v", "version",
            schema=schema,
        )  # fmt: skip
    if expect is not None:
        ok = _EXPECTED.get((plan.cls, expect))
        if ok is None:
            ok = _EXPECTED[(plan.cls, expect)] = issubclass(plan.cls, expect)
        if not ok:
            raise DecodeError(
                "message type not expected here", "schema", "unexpected", schema=schema
            )

    header = _header_check(h, schema)
    if type(body) is not dict:
        raise DecodeError(f"expected a map, got {_tname(body)}", "b", "type", schema=schema)
    values: dict[str, Any] = {}
    for name, check, kind, lo, hi in plan.decoders:
        try:
            raw = body[name]
        except KeyError:
            raise DecodeError("field missing", name, "missing", schema=schema) from None
        # Inline fast path for the common case (a plain in-bounds number); the checker handles
        # everything else and produces the precise error.
        if type(raw) is kind and lo <= raw <= hi:  # type: ignore[operator]
            values[name] = raw
            continue
        try:
            values[name] = check(raw)
        except _Invalid as exc:
            field = f"{name}.{exc.sub}" if exc.sub else name
            raise DecodeError(exc.detail, field, exc.reason, schema=schema) from None
    if len(body) != len(values):
        extra = sorted(str(k) for k in body if k not in plan.names)
        raise DecodeError(f"unknown fields {extra}", _name(extra, "b"), "extra", schema=schema)
    # Same construction as cls(header=..., **values) at half the cost: the values are already
    # checked, so fill the instance and run only __post_init__ (the cross-field rules).
    msg = object.__new__(plan.cls)
    msg.__dict__.update(values)
    msg.__dict__["header"] = header
    try:
        if plan.post_init is not None:
            plan.post_init(msg)
        return msg
    except (ValueError, TypeError) as exc:
        field = _guess_field(plan.cls, str(exc), plan.names)
        raise DecodeError(str(exc), field, "invalid", schema=schema) from None


# --- straight-line fast paths, generated once per message type ------------------------------------
#
# Every publish and every receipt runs these: one function per schema with each field's check
# written out inline (no loop over a table, no call per field), so a message costs a fraction of
# the interpreted table walk. Each accepts only values the table walk accepts and builds the same
# message or bytes; on anything else it returns None (or raises) and the table walk above runs,
# so error reasons, wire bytes and field order stay exactly those of the checked path.

_unpackb = msgpack.unpackb


def _inline_check(kind: str, var: str, i: int, spec: FieldSpec) -> str | None:
    """A Python condition accepting exactly what the field's checker accepts unchanged; None for
    kinds that need their checker (or a conversion)."""
    # Bounds and choices as literals (a constant load is cheaper than a global one), each of
    # its own type so every comparison is the checked path's; repr round-trips ints and floats.
    if not all(type(b) in (int, float) and math.isfinite(b) for b in (spec.lo, spec.hi)):
        return None
    bounds = f"{spec.lo!r} <= {var} <= {spec.hi!r}"
    text = f"type({var}) is str and len({var}) <= {spec.max_len}"
    if spec.choices:
        text += f" and {var} in {spec.choices!r}"
    simple = {
        "float": f"type({var}) is float and {bounds}",
        "int": f"type({var}) is int and {bounds}",
        "bool": f"type({var}) is bool",
        "str": text,
        "opt_float": f"({var} is None or (type({var}) is float and {bounds}))",
        "opt_str": f"({var} is None or ({text}))",
    }
    return simple.get(kind)


def _constants(plan: _Plan) -> dict[str, Any]:
    env: dict[str, Any] = {
        "CLS": plan.cls, "HEADER": Header, "NEW": object.__new__, "EXPECTED": _EXPECTED,
        "KNOWN": _KNOWN_SOURCES, "MAX_INT": _MAX_INT, "MAX_PAYLOAD": MAX_PAYLOAD,
        "PACKER": _packer,
        # a rule __post_init__ checks that the field checks already imply is not run twice
        "POST_INIT": None if plan.cls.POST_INIT_IMPLIED else plan.post_init,
    }  # fmt: skip
    for i in range(len(plan.fields)):
        env[f"CHECK{i}"] = plan.fields[i][1]
        env[f"TO_WIRE{i}"] = plan.fields[i][2]
    return env


def _compile(source: str, name: str, env: dict[str, Any]) -> Callable[..., Any]:
    exec(compile(source, f"<convoy.protocol.codec {name}>", "exec"), env)
    return env[name]  # type: ignore[no-any-return]


def _fast_decoder(plan: _Plan) -> Callable[[dict[str, Any], Any], Message | None]:
    specs = wire_fields(plan.cls)
    lines = [
        "def fast_decode(obj, expect):",
        "    if len(obj) != 4:",
        "        return None",
        "    version = obj['v']",
        f"    if type(version) is not int or version != {plan.cls.VERSION}:",
        "        return None",
        "    if expect is not None and expect is not CLS and not EXPECTED.get((CLS, expect)):",
        "        return None",
        "    h = obj['h']",
        "    if type(h) is not list or len(h) != 4:",
        "        return None",
        "    source, epoch, seq, stamp_ns = h",
        "    if not (type(epoch) is int and type(seq) is int and type(stamp_ns) is int",
        "            and 0 <= epoch <= MAX_INT and 0 <= seq <= MAX_INT",
        "            and 0 <= stamp_ns <= MAX_INT",
        "            and type(source) is str and source in KNOWN):",
        "        return None",
        "    b = obj['b']",
        f"    if type(b) is not dict or len(b) != {len(specs)}:",
        "        return None",
    ]
    conds = []
    for i, (name, spec) in enumerate(specs):
        cond = _inline_check(spec.kind, f"v{i}", i, spec)
        if cond is None:
            lines.append(f"    v{i} = CHECK{i}(b[{name!r}])")
        else:
            lines.append(f"    v{i} = b[{name!r}]")
            conds.append(cond)
    if conds:
        lines.append("    if not (" + "\n            and ".join(conds) + "):")
        lines.append("        return None")
    fields = ", ".join(f"{name}=v{i}" for i, (name, _) in enumerate(specs))
    lines += [
        "    header = NEW(HEADER)",
        "    header.__dict__.update(source=source, epoch=epoch, seq=seq, stamp_ns=stamp_ns)",
        "    msg = NEW(CLS)",
        f"    msg.__dict__.update({fields}, header=header)",
    ]
    if plan.post_init is not None and not plan.cls.POST_INIT_IMPLIED:
        lines.append("    POST_INIT(msg)")
    lines.append("    return msg")
    return _compile("\n".join(lines) + "\n", "fast_decode", _constants(plan))


def _fast_encoder(plan: _Plan, *, stamping: bool = False) -> Callable[..., Any]:
    """``fast_encode(msg) -> bytes | None``; with ``stamping``, ``fast_encode(msg, source, epoch,
    seq, clock) -> (bytes, stamp_ns) | None``, which reads the clock after the checks."""
    specs = wire_fields(plan.cls)
    index = {name: i for i, (name, _) in enumerate(specs)}
    # The checked encode's body order: the float fields, the int fields, then the rest.
    first = [name for name, _, _ in plan.fast_float] + [name for name, _, _ in plan.fast_int]
    order = first + [name for name, _ in specs if name not in first]
    args = "msg, source, epoch, seq, clock" if stamping else "msg"
    lines = [f"def fast_encode({args}):", "    d = msg.__dict__"]
    conds = []
    wire: dict[str, str] = {}
    for name in order:
        i = index[name]
        spec = specs[i][1]
        lines.append(f"    v{i} = d[{name!r}]")
        cond = _inline_check(spec.kind, f"v{i}", i, spec)
        if cond is not None:
            conds.append(cond)
            wire[name] = f"v{i}"
        elif plan.fields[i][2] is _identity:  # checked as is (points): sent as given
            lines.append(f"    CHECK{i}(v{i})")
            wire[name] = f"v{i}"
        else:
            lines.append(f"    w{i} = TO_WIRE{i}(v{i})")
            lines.append(f"    CHECK{i}(w{i})")
            wire[name] = f"w{i}"
    if conds:
        lines.append("    if not (" + "\n            and ".join(conds) + "):")
        lines.append("        return None")
    body = ", ".join(f"{name!r}: {wire[name]}" for name in order)
    if stamping:
        lines += ["    stamp_ns = clock()", "    header = (source, epoch, seq, stamp_ns)"]
    else:
        lines += ["    h = d['header']", "    header = (h.source, h.epoch, h.seq, h.stamp_ns)"]
    lines += [
        "    payload = PACKER().pack({",
        f"        'schema': {plan.schema!r}, 'v': {plan.cls.VERSION},",
        "        'h': header,",
        f"        'b': {{{body}}},",
        "    })",
        "    if len(payload) > MAX_PAYLOAD:",
        "        return None",
        "    return (payload, stamp_ns)" if stamping else "    return payload",
    ]
    return _compile("\n".join(lines) + "\n", "fast_encode", _constants(plan))


_FAST_DECODE: Final = {plan.schema: _fast_decoder(plan) for plan in _PLANS.values()}
_FAST_ENCODE: Final = {cls: _fast_encoder(plan) for cls, plan in _PLANS.items()}
_FAST_STAMPED: Final = {cls: _fast_encoder(plan, stamping=True) for cls, plan in _PLANS.items()}
