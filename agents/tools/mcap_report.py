"""Reads a convoy MCAP recording back for ``convoy report run.mcap``.

What the report needs of a run, from the file alone: the layout and metrics (the ``convoy``
metadata record the station writes at exit), the leader's reference (the last non-empty
``/convoy/path``) and every robot's true trail (``/convoy/<id>/truth`` with its robot clock from
``/convoy/<id>/truth_time``). Messages are decoded with the same ROS 2 types they were written
with (:mod:`convoy.protocol.ros2_types`).

The figures and the table come out as from the ``.rrd`` of the same run: the Rerun recording keeps
positions as 32-bit floats and the sim time in ns, so the points are handed to the report rounded
the same way, and the report builds both trails alike.
"""

from __future__ import annotations

import json
from collections import defaultdict
from typing import Any

import numpy as np
from convoy.agents.runtime.ros2_view import PATH_TOPIC, stamp_ns_of
from convoy.protocol import ros2_types
from convoy.protocol.errors import ConfigError

__all__ = ["METADATA_NAME", "read_mcap"]

METADATA_NAME = "convoy"

Rows = dict[str, list[tuple[float, float, float]]]  # id -> (t, x, y) of its true trail


def _f32(v: float) -> float:
    return float(np.float32(v))


def _robot_of(token: str, tokens: dict[str, str]) -> str:
    if token in tokens:
        return tokens[token]
    if token.startswith("id_"):
        try:
            return bytes.fromhex(token[3:]).decode()
        except ValueError:
            pass
    return token


def read_mcap(path: str) -> tuple[dict[str, Any], Rows]:
    """(report, trail points) of a convoy MCAP recording: the report holds ``robots`` (layout
    and metrics) and ``reference`` (when a path was recorded)."""
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        reader = make_reader(fh)
        header = reader.get_header()
        if header.profile != "ros2":
            raise ConfigError(f"{path}: an MCAP file of profile {header.profile!r}, not ros2")
        meta: dict[str, str] = {}
        for record in reader.iter_metadata():
            if record.name == METADATA_NAME:
                meta = dict(record.metadata)
        report: dict[str, Any] = {"robots": {}}
        layout = json.loads(meta["layout"]) if meta.get("layout") else {"robots": []}
        for r in layout["robots"]:
            role = "follower" if r.get("follows") else "leader"
            report["robots"][r["id"]] = {"role": role, "follows": r.get("follows")}
        if meta.get("report"):
            report["robots"].update(json.loads(meta["report"]).get("robots", {}))
        tokens: dict[str, str] = json.loads(meta["tokens"]) if meta.get("tokens") else {}

        points: dict[str, list[tuple[float, float]]] = defaultdict(list)
        times: dict[str, list[float]] = defaultdict(list)
        # file order is write order: each truth is followed by its truth_time
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            if schema is None:  # a schemaless channel is none of convoy's
                continue
            if topic == PATH_TOPIC:
                msg = ros2_types.cdr_decode(message.data, schema.name)
                if msg.poses:
                    report["reference"] = [
                        [_f32(p.pose.position.x), _f32(p.pose.position.y)] for p in msg.poses
                    ]
                continue
            parts = topic.split("/")
            if len(parts) != 4 or parts[1] != "convoy":
                continue
            if parts[3] == "truth":
                p = ros2_types.cdr_decode(message.data, schema.name).pose.position
                points[parts[2]].append((_f32(p.x), _f32(p.y)))
            elif parts[3] == "truth_time":
                ref = ros2_types.cdr_decode(message.data, schema.name)
                times[parts[2]].append(stamp_ns_of(ref.time_ref) / 1e9)
    rows: Rows = {}
    for token, pts in points.items():
        ts = times.get(token, [])
        if len(ts) != len(pts):
            raise ConfigError(
                f"{path}: /convoy/{token}/truth has {len(pts)} messages but truth_time {len(ts)}"
            )
        rows[_robot_of(token, tokens)] = [(t, x, y) for t, (x, y) in zip(ts, pts, strict=True)]
    return report, rows
