"""A corpus of wire payloads: every message type, several values each (bounds, defaults, ints given
for floats, unicode, the largest lists), with the headers fixed.

``tests/unit/data/wire_corpus.json`` holds, for each case, the message's type, its constructor
arguments in JSON form and the hex of the bytes the encoder produced when the corpus was recorded.
test_wire_corpus.py asserts that today's encoder still produces exactly those bytes and that two
decoders (convoy's and msgpack-python's) read them back to the same values. A case flagged
``ints_for_floats`` gives ints for float fields: the encoder that recorded the corpus placed such
fields by value type (and sent int waypoints as ints), so for those the values must match, and
the bytes must be those of the same message given floats.

Record new cases (entries already in the corpus keep the bytes they were recorded with):
``.venv/bin/python tests/unit/wire_corpus.py``
"""

from __future__ import annotations

import json
import math
import pathlib
from typing import Any

from convoy.protocol.codec import encode
from convoy.protocol.messages import MESSAGE_TYPES, Header, Message
from convoy.protocol.robot import RobotSpec

CORPUS = pathlib.Path(__file__).parent / "data" / "wire_corpus.json"
MAX = 2**63 - 1
TAU = 4 * math.pi

H0: dict[str, Any] = {"source": "", "epoch": 0, "seq": 0, "stamp_ns": 0}
H1: dict[str, Any] = {"source": "r1", "epoch": 2**62 + 5, "seq": 42, "stamp_ns": 1_700_000_000_123}
HMAX: dict[str, Any] = {"source": "L" * 64, "epoch": MAX, "seq": MAX, "stamp_ns": MAX}
HMID: dict[str, Any] = {"source": "ground-7_x", "epoch": 1, "seq": 1, "stamp_ns": 2**32}

#: (schema, constructor arguments, whether ints are given for float fields): lists stand for tuples,
#: ``rejected``'s pairs for a dict, a dict ``spec`` for a RobotSpec and ``header`` for a Header.
CASES: list[tuple[str, dict[str, Any], bool]] = [
    ("convoy/path", {"path_id": 7, "shape": "circle", "size": 0.5, "speed": 0.2,
                     "header": H1}, False),
    ("convoy/path", {"path_id": 0, "shape": "line", "size": 1000.0, "speed": 100.0,
                     "start_x": -1e6, "start_y": 1e6, "start_theta": -TAU, "repetitions": 1000,
                     "controller": "goto", "header": HMAX}, False),
    ("convoy/path", {"path_id": MAX, "shape": "waypoints", "size": 0.0, "speed": 0.15,
                     "points": [[0.0, 0.0], [1.0, -2.5], [3.25, 1e6], [-1e6, 5e-324]],
                     "start_theta": TAU, "controller": "smc", "header": HMID}, False),
    ("convoy/path", {"path_id": 3, "shape": "waypoints", "size": 0, "speed": 1,
                     "points": [[0, 1], [2, 3]], "start_x": 2, "start_y": -0.0,
                     "start_theta": 0, "header": H0}, True),
    ("convoy/path", {"path_id": 9, "shape": "waypoints", "size": 2.5, "speed": 0.3,
                     "points": [[0.001 * i, math.sin(0.01 * i)] for i in range(300)],
                     "controller": "pursuit", "header": H1}, False),
    ("convoy/path", {"path_id": 4, "shape": "figure8", "size": 1.5, "speed": 0.25,
                     "controller": "kanayama", "header": H0}, False),
    ("convoy/path", {"path_id": 5, "shape": "sine", "size": 0.1, "speed": 0.05,
                     "start_x": 0.1 + 0.2, "header": H1}, False),
    ("convoy/path", {"path_id": 6, "shape": "square", "size": 2.0, "speed": 0.4,
                     "header": H1}, False),
    ("convoy/encoder", {"left_ticks": -(2**63), "right_ticks": MAX, "ticks_per_rev": 1,
                        "robot_time": 0.0, "step": 0, "heading": None, "header": H0}, False),
    ("convoy/encoder", {"left_ticks": 2**31 + 7, "right_ticks": -5, "ticks_per_rev": 1_000_000,
                        "robot_time": 1e9, "step": MAX, "heading": -TAU, "left_speed": -1e4,
                        "right_speed": 1e4, "header": HMAX}, False),
    ("convoy/encoder", {"left_ticks": 1, "right_ticks": 2, "ticks_per_rev": 360, "robot_time": 12,
                        "step": 99, "heading": 1, "left_speed": 3, "right_speed": -0.0,
                        "header": H1}, True),
    ("convoy/encoder", {"left_ticks": 0, "right_ticks": 0, "ticks_per_rev": 2,
                        "robot_time": 123.456789, "step": 6172, "heading": TAU,
                        "left_speed": 1.0 / 3.0, "right_speed": 2.0 / 3.0, "header": HMID}, False),
    ("convoy/pose", {"x": 1.5, "y": -2.0, "theta": 3.0, "v": 0.2, "w": -0.1, "quality": 0.5,
                     "arc_length": -3.0, "step": 5, "header": H1}, False),
    ("convoy/pose", {"x": 0.0, "y": 0.0, "theta": 0.0, "header": H0}, False),
    ("convoy/pose", {"x": -1e6, "y": 1e6, "theta": -TAU, "v": -1e3, "w": 1e4, "quality": 0.0,
                     "arc_length": 1e9, "robot_time": 1e9, "step": MAX, "header": HMAX}, False),
    ("convoy/pose", {"x": 1e6, "y": -1e6, "theta": TAU, "v": 1e3, "w": -1e4, "quality": 1.0,
                     "arc_length": -1e9, "robot_time": 0.0, "step": 0, "header": HMID}, False),
    ("convoy/pose", {"x": 1, "y": -2, "theta": 0, "v": 0, "w": 1, "quality": 1, "arc_length": 7,
                     "robot_time": 3, "step": 2, "header": H1}, True),
    ("convoy/pose", {"x": -0.0, "y": 5e-324, "theta": math.pi, "v": 1e-300, "w": -1e-300,
                     "quality": 0.1 + 0.2, "arc_length": 2.2250738585072014e-308,
                     "robot_time": 0.02 * 3, "step": 3, "header": H1}, False),
    ("convoy/cmd", {"left": 3.0, "right": -4.5, "ttl": 0.5, "step": 8, "header": H1}, False),
    ("convoy/cmd", {"left": 0.0, "right": 0.0, "header": H0}, False),
    ("convoy/cmd", {"left": -1e4, "right": 1e4, "ttl": 60.0, "step": MAX, "header": HMAX}, False),
    ("convoy/cmd", {"left": 1e4, "right": -1e4, "ttl": 0.0, "step": 0, "header": HMID}, False),
    ("convoy/cmd", {"left": 2, "right": -3, "ttl": 1, "step": 1, "header": H1}, True),
    ("convoy/status", {"role": "leader", "state": "tracking", "follows": None,
                       "tracking_error": 0.01, "header": H1}, False),
    ("convoy/status", {"role": "follower", "state": "fault", "follows": "r1",
                       "rejected": [["msgpack", 3], ["range", 2**40], ["future", 0]],
                       "detail": "lost leader: no pose for 1.0 s ✓", "latches": [1, 2, MAX],
                       "path_id": -1, "path_refused": False, "wheel_envelope": 1e4,
                       "tracking_error": 1e9, "robot_time": 1e9, "header": HMAX}, False),
    ("convoy/status", {"role": "sim", "state": "idle", "follows": None, "header": H0}, False),
    ("convoy/status", {"role": "ground", "state": "stopped", "follows": "F" * 64,
                       "rejected": [[f"reason{i}", i] for i in range(64)], "detail": "é" * 256,
                       "latches": list(range(64)), "path_id": MAX, "path_refused": True,
                       "wheel_envelope": 0.0, "header": HMID}, False),
    ("convoy/status", {"role": "robot", "state": "holding", "follows": "L", "tracking_error": 0,
                       "robot_time": 5, "wheel_envelope": 7, "path_id": 0,
                       "rejected": [["k" * 64, MAX]], "header": H1}, True),
    ("convoy/estop", {"reason": "operator pressed stop", "estop_id": 12345, "header": H1}, False),
    ("convoy/estop", {"header": H0}, False),
    ("convoy/estop", {"reason": "\u2603" * 256, "estop_id": MAX, "header": HMAX}, False),
    ("convoy/resume", {"reason": "", "header": H0}, False),
    ("convoy/resume", {"reason": "all clear", "clears": [0, 1, MAX], "header": H1}, False),
    ("convoy/resume", {"reason": "x" * 256, "clears": list(range(0, 2**40, 2**30)) * 1,
                       "header": HMID}, False),
    ("convoy/resume", {"reason": "many", "clears": [MAX - i for i in range(1024)],
                       "header": HMAX}, False),
    ("convoy/spec", {"spec": {}, "header": H1}, False),
    ("convoy/spec", {"spec": {"wheel_radius": 0.05, "half_track": 0.2, "ticks_per_rev": 2},
                     "header": H0}, False),
    ("convoy/spec", {"spec": {"wheel_radius": 1.0, "half_track": 2.0, "ticks_per_rev": 1_000_000,
                              "max_wheel_speed": 1000.0}, "compass_std": math.pi,
                     "header": HMAX}, False),
    ("convoy/spec", {"spec": {"wheel_radius": 1e-9, "half_track": 1e-9, "ticks_per_rev": 1,
                              "max_wheel_speed": 1e-9}, "compass_std": 0.0, "header": HMID}, False),
    ("convoy/spec", {"spec": {"wheel_radius": 0.033}, "compass_std": 0, "header": H1}, True),
    ("convoy/relative", {"range": 0.3, "bearing": -0.02, "heading": 0.05, "range_std": 0.001,
                         "bearing_std": 0.003, "heading_std": 0.017, "robot_time": 4.5,
                         "step": 225, "sensor": "camera", "header": H1}, False),
    ("convoy/relative", {"range": 0.31, "bearing": 0.1, "range_std": 0.005,
                         "bearing_std": 0.0087, "robot_time": 0.1, "step": 5, "sensor": "lidar",
                         "target": "F1", "header": H0}, False),
    ("convoy/relative", {"range": 1e3, "bearing": -TAU, "heading": TAU, "range_std": 1e3,
                         "bearing_std": math.pi, "heading_std": math.pi, "robot_time": 1e9,
                         "step": MAX, "sensor": "s" * 32, "target": "L" * 64,
                         "header": HMAX}, False),
    ("convoy/relative", {"range": 0, "bearing": 0, "range_std": 1, "bearing_std": 1,
                         "robot_time": 0, "header": HMID}, True),
]  # fmt: skip


def build(schema: str, kwargs: dict[str, Any]) -> Message:
    """The message a corpus entry describes, from its JSON-form constructor arguments."""
    cls = MESSAGE_TYPES[schema]
    args: dict[str, Any] = {}
    for name, value in kwargs.items():
        if name == "header":
            args[name] = Header(**value)
        elif name == "spec":
            args[name] = RobotSpec(**value)
        elif name == "rejected":
            args[name] = dict(value)
        elif name == "points":
            args[name] = tuple((x, y) for x, y in value)
        elif isinstance(value, list):
            args[name] = tuple(value)
        else:
            args[name] = value
    make: Any = cls
    out: Message = make(**args)
    return out


def record() -> list[dict[str, Any]]:
    """Each case with its bytes: as recorded if the corpus has it, as encoded now if new."""
    kept: dict[str, str] = {}
    if CORPUS.exists():
        for e in json.loads(CORPUS.read_text(encoding="utf-8")):
            kept[json.dumps([e["schema"], e["kwargs"]])] = e["hex"]
    out = []
    for schema, kwargs, ints in CASES:
        known = kept.get(json.dumps([schema, kwargs]))
        payload = known if known is not None else encode(build(schema, kwargs)).hex()
        out.append({"schema": schema, "kwargs": kwargs, "ints_for_floats": ints, "hex": payload})
    return out


def main() -> None:
    entries = record()
    assert {e["schema"] for e in entries} == set(MESSAGE_TYPES)
    CORPUS.write_text(json.dumps(entries, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")
    print(f"{len(entries)} payloads -> {CORPUS}")


if __name__ == "__main__":
    main()
