"""docs/wire.md stays true: its field tables are exactly what messages.py declares (read from the
message Structs through ``msgspec.inspect``, in wire order).

Regenerate the tables with ``.venv/bin/python tests/unit/test_wire_doc.py`` and paste them in.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, get_args

import msgspec
import msgspec.inspect as mi
from convoy.protocol.messages import MESSAGE_TYPES

DOC = Path(__file__).resolve().parents[2] / "docs" / "wire.md"


def _num(v: float) -> str:
    if isinstance(v, int) or float(v).is_integer():
        iv = int(v)
        for exp in (63, 31):
            if iv == 2**exp - 1:
                return f"2^{exp}-1"
            if iv == -(2**exp):
                return f"-2^{exp}"
        if abs(iv) >= 10**6 and str(abs(iv)).rstrip("0") == "1":
            return f"{'-' if iv < 0 else ''}1e{len(str(abs(iv))) - 1}"
        return str(iv)
    for k in (1, 2, 4):
        if math.isclose(abs(v), k * math.pi):
            return f"{'-' if v < 0 else ''}{k if k > 1 else ''}pi"
    return f"{v:g}"


def _range(t: Any) -> str:
    return f"[{_num(t.ge)}, {_num(t.le)}]"


def _plain(t: Any) -> Any:
    """The type of an optional field without its nil."""
    if isinstance(t, mi.UnionType):
        return next(x for x in t.types if not isinstance(x, mi.NoneType))
    return t


def _wire_type(t: Any) -> str:
    if isinstance(t, mi.UnionType):
        return f"{_wire_type(_plain(t))} or nil"
    if isinstance(t, mi.FloatType):
        return "float64"
    if isinstance(t, mi.IntType):
        return "int"
    if isinstance(t, (mi.StrType, mi.LiteralType)):
        return "str"
    if isinstance(t, mi.BoolType):
        return "bool"
    if isinstance(t, mi.VarTupleType) and isinstance(t.item_type, mi.TupleType):
        return "array of [float64, float64]"
    if isinstance(t, mi.VarTupleType):
        return "array of int"
    if isinstance(t, mi.DictType):
        return "map str -> int"
    if isinstance(t, mi.StructType):
        return f"map ({t.cls.__name__})"
    raise AssertionError(f"no wire type for {t}")


def _choices(declared: Any) -> tuple[str, ...]:
    """A Literal's values (of an optional one too) in the order declared: msgspec sorts them."""
    for t in (declared, *get_args(declared)):
        args = get_args(t)
        if args and all(isinstance(a, str) for a in args):
            return args
    raise AssertionError(f"no choices in {declared}")


def _bounds(t: Any, declared: Any) -> str:
    t = _plain(t)
    if isinstance(t, mi.LiteralType):
        return "one of " + ", ".join(f"`{c}`" for c in _choices(declared))
    if isinstance(t, (mi.FloatType, mi.IntType)):
        return _range(t)
    if isinstance(t, mi.VarTupleType) and isinstance(t.item_type, mi.TupleType):
        return f"<= {t.max_length} points, coords in {_range(t.item_type.item_types[0])}"
    if isinstance(t, mi.StrType):
        return f"<= {t.max_length} chars"
    if isinstance(t, mi.VarTupleType):
        return f"<= {t.max_length} ids, each in {_range(t.item_type)}"
    if isinstance(t, mi.DictType):
        key: Any = t.key_type
        return (
            f"<= {t.max_length} entries, keys <= {key.max_length} chars, "
            f"counts in {_range(t.value_type)}"
        )
    if isinstance(t, mi.StructType):
        return f"see {t.cls.__name__} below"
    return ""


def _default(f: Any) -> str:
    if f.required:
        return "(required)"
    if f.default_factory is not msgspec.NODEFAULT:
        return repr(f.default_factory())
    if isinstance(f.default, float) and math.isclose(f.default, math.pi / 2):
        return "pi/2"
    return repr(f.default)


def field_tables() -> str:
    out: list[str] = []
    for schema, cls in MESSAGE_TYPES.items():
        out.append(f"### {cls.__name__}: `{schema}` v{cls.VERSION}\n")
        out.append("| field | wire type | bounds | Python default |")
        out.append("| --- | --- | --- | --- |")
        info = mi.type_info(cls)
        assert isinstance(info, mi.StructType)
        declared = {f.name: f.type for f in msgspec.structs.fields(cls)}
        for f in info.fields:
            if f.name != "header":
                bounds = _bounds(f.type, declared[f.name])
                out.append(f"| `{f.name}` | {_wire_type(f.type)} | {bounds} | {_default(f)} |")
        out.append("")
    return "\n".join(out)


def test_doc_tables_match_messages() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert field_tables() in text, "docs/wire.md is stale: regenerate the field tables"


if __name__ == "__main__":
    print(field_tables())
