"""Key schema: every builder as a table of expected strings, the parser, and the refusals."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path

import pytest
from convoy.protocol import keys
from convoy.protocol.errors import InvalidKeyError
from convoy.protocol.keys import ANY, KeyParts

ROBOT_BUILDERS: list[tuple[Callable[[str, str], str], str]] = [
    (keys.path_key, "path"),
    (keys.encoder_key, "encoder"),
    (keys.pose_key, "pose"),
    (keys.ref_key, "ref"),
    (keys.cmd_key, "cmd"),
    (keys.status_key, "status"),
    (keys.truth_key, "truth"),
    (keys.spec_key, "spec"),
    (keys.relative_key, "relative"),
]


def test_streams_constant_matches_builders() -> None:
    assert tuple(stream for _, stream in ROBOT_BUILDERS) == keys.STREAMS


@pytest.mark.parametrize(("builder", "stream"), ROBOT_BUILDERS)
def test_robot_key_builders(builder: Callable[[str, str], str], stream: str) -> None:
    assert builder("lab", "r1") == f"convoy/v1/lab/robot/r1/{stream}"
    assert builder("lab", ANY) == f"convoy/v1/lab/robot/*/{stream}"
    assert keys.parse_key(builder("lab", "r1")) == KeyParts("lab", "r1", stream)


@pytest.mark.parametrize(
    ("call", "expected"),
    [
        (lambda: keys.estop_key("lab"), "convoy/v1/lab/estop"),
        (lambda: keys.alive_key("lab", "leader", "r1"), "convoy/v1/lab/@alive/leader/r1"),
        (lambda: keys.alive_key("lab", ANY, "r1"), "convoy/v1/lab/@alive/*/r1"),
        (lambda: keys.alive_key("lab", "ground", ANY), "convoy/v1/lab/@alive/ground/*"),
        (lambda: keys.alive_key("lab", ANY, ANY), "convoy/v1/lab/@alive/*/*"),
        (lambda: keys.pose_key("fleet-2_a.b", "R_07"), "convoy/v1/fleet-2_a.b/robot/R_07/pose"),
        (lambda: keys.pose_key("f", "x" * 64), f"convoy/v1/f/robot/{'x' * 64}/pose"),
    ],
)
def test_other_builders(call: Callable[[], str], expected: str) -> None:
    assert call() == expected


@pytest.mark.parametrize(
    ("key", "parts"),
    [
        ("convoy/v1/lab/estop", KeyParts("lab", None, "estop")),
        ("convoy/v1/lab/@alive/leader/r1", KeyParts("lab", "r1", "alive", "leader")),
        ("convoy/v1/lab/robot/r9/cmd", KeyParts("lab", "r9", "cmd")),
    ],
)
def test_parse_key(key: str, parts: KeyParts) -> None:
    assert keys.parse_key(key) == parts


@pytest.mark.parametrize(
    ("value", "rule"),
    [
        ("", "empty"),
        ("a/b", "'/'"),
        ("a*", "'*'"),
        ("$x", "'$'"),
        ("a#b", "'#'"),
        ("a?b", "'?'"),
        ("@a", "'@'"),
        ("a b", "whitespace"),
        ("a\tb", "whitespace"),
        ("a\x00b", "control"),
        ("x" * 65, "longer than 64"),
        (ANY, "'*'"),
    ],
)
def test_validate_id_refusals(value: str, rule: str) -> None:
    with pytest.raises(InvalidKeyError, match="robot id") as info:
        keys.validate_id(value)
    assert rule in str(info.value)


def test_validate_id_names_what_and_returns_value() -> None:
    assert keys.validate_id("r1") == "r1"
    with pytest.raises(InvalidKeyError, match="fleet id"):
        keys.pose_key("bad fleet", "r1")
    with pytest.raises(InvalidKeyError, match="fleet id"):
        keys.pose_key(ANY, "r1")  # the fleet is never a wildcard
    with pytest.raises(InvalidKeyError, match="robot id 'r/1'"):
        keys.cmd_key("lab", "r/1")
    with pytest.raises(InvalidKeyError, match="role"):
        keys.alive_key("lab", "le ader", "r1")
    with pytest.raises(InvalidKeyError, match="must be a string"):
        keys.validate_id(7)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "key",
    [
        "",
        "convoy/v1",
        "convoy/v1/lab",
        "convoy/v2/lab/estop",
        "other/v1/lab/estop",
        "convoy/v1/lab/robot/r1",
        "convoy/v1/lab/robot/r1/speed",  # unknown stream
        "convoy/v1/lab/robot/*/pose",  # wildcards are not concrete keys
        "convoy/v1/lab/robot/r1/pose/extra",
        "convoy/v1/lab/robot//pose",
        "convoy/v1/lab/estop/now",
        "convoy/v1/lab/@alive/leader",
        "convoy/v1/lab/@alive/leader/r1/x",
        "convoy/v1/lab/alive/leader/r1",
        "convoy/v1//estop",
        "convoy/v1/l b/estop",
    ],
)
def test_parse_key_refusals(key: str) -> None:
    with pytest.raises(InvalidKeyError):
        keys.parse_key(key)


def _doc_qos() -> dict[str, str]:
    """stream -> QoS class, from the key table of docs/wire.md."""
    doc = Path(__file__).resolve().parents[2] / "docs" / "wire.md"
    out: dict[str, str] = {}
    for m in re.finditer(r"^\| `convoy/v1/<fleet>/([^`]+)` \|.*\| (\w+|-) \| [^|]+ \|$",
                         doc.read_text(encoding="utf-8"), re.MULTILINE):  # fmt: skip
        out[m.group(1).rsplit("/", 1)[-1]] = m.group(2)
    return out


def test_stream_qos_is_the_wire_docs_table() -> None:
    doc = _doc_qos()
    assert doc.pop("<id>") == "-"  # the liveliness token
    assert {k: v.value.upper() for k, v in keys.STREAM_QOS.items()} == doc
    assert set(keys.STREAM_QOS) == {*keys.STREAMS, "estop"}


def test_qos_of_keys() -> None:
    assert keys.qos_of(keys.estop_key("lab")) is keys.QoS.COMMAND
    assert keys.qos_of(keys.estop_key("lab"), lockstep=True) is keys.QoS.COMMAND
    assert keys.qos_of(keys.path_key("lab", "L")) is keys.QoS.COMMAND
    assert keys.qos_of(keys.pose_key("lab", "L")) is keys.QoS.STATE
    assert keys.qos_of(keys.pose_key("lab", "L"), lockstep=True) is keys.QoS.LOCKSTEP
    # Status stays best-effort in lockstep: nothing waits for it.
    assert keys.qos_of(keys.status_key("lab", "L"), lockstep=True) is keys.QoS.STATE
    with pytest.raises(InvalidKeyError):
        keys.qos_of(keys.alive_key("lab", "leader", "L"))
