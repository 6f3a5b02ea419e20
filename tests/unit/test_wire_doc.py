"""docs/wire.md stays true: its field tables are exactly what messages.py declares.

Regenerate the tables with ``.venv/bin/python tests/unit/test_wire_doc.py`` and paste them in.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from convoy.protocol.messages import MESSAGE_TYPES, FieldSpec, Message, wire_fields

DOC = Path(__file__).resolve().parents[2] / "docs" / "wire.md"

_WIRE_TYPE = {
    "float": "float64",
    "int": "int",
    "str": "str",
    "bool": "bool",
    "opt_float": "float64 or nil",
    "opt_str": "str or nil",
    "points": "array of [float64, float64]",
    "counts": "map str -> int",
    "ids": "array of int",
    "spec": "map (RobotSpec)",
}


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


def _bounds(spec: FieldSpec) -> str:
    if spec.kind in ("float", "int", "opt_float"):
        return f"[{_num(spec.lo)}, {_num(spec.hi)}]"
    if spec.kind == "points":
        return f"<= {spec.max_len} points, coords in [{_num(spec.lo)}, {_num(spec.hi)}]"
    if spec.kind in ("str", "opt_str"):
        if spec.choices:
            return "one of " + ", ".join(f"`{c}`" for c in spec.choices)
        return f"<= {spec.max_len} chars"
    if spec.kind == "ids":
        return f"<= {spec.max_len} ids, each in [{_num(spec.lo)}, {_num(spec.hi)}]"
    if spec.kind == "counts":
        return f"<= {spec.max_len} entries, keys <= 64 chars, counts in [0, 2^63-1]"
    if spec.kind == "spec":
        return "see RobotSpec below"
    return ""


def _default(cls: type[Message], name: str) -> str:
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        if f.name == name:
            if f.default is dataclasses.MISSING:
                return "(required)"
            if isinstance(f.default, float) and math.isclose(f.default, math.pi / 2):
                return "pi/2"
            return repr(f.default)
    return ""


def field_tables() -> str:
    out: list[str] = []
    for schema, cls in MESSAGE_TYPES.items():
        out.append(f"### {cls.__name__}: `{schema}` v{cls.VERSION}\n")
        out.append("| field | wire type | bounds | Python default |")
        out.append("| --- | --- | --- | --- |")
        for name, spec in wire_fields(cls):
            out.append(
                f"| `{name}` | {_WIRE_TYPE[spec.kind]} | {_bounds(spec)} | {_default(cls, name)} |"
            )
        out.append("")
    return "\n".join(out)


def test_doc_tables_match_messages() -> None:
    text = DOC.read_text(encoding="utf-8")
    assert field_tables() in text, "docs/wire.md is stale: regenerate the field tables"


if __name__ == "__main__":
    print(field_tables())
