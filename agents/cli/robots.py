"""The one ``--robot`` grammar of every command that takes it (``sim``, ``agents``, ``ground run``,
``mcu``): ``ID[:FOLLOWS[:GAP]][@x,y,heading_deg]``, so one list of ``--robot`` flags describes a
convoy to each of them (docs/robots.md). Each command uses the parts it needs and accepts the rest.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from convoy.agents.cli.values import LIMITS, parse_pose
from convoy.agents.runtime.station import RobotEntry
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError

__all__ = ["DEFAULT_GAP", "GRAMMAR", "parse_robot", "parse_robots"]

GRAMMAR = "ID[:FOLLOWS[:GAP]][@x,y,deg]"
#: m of arc behind the robot followed, when an entry gives no GAP and the command no ``--gap``.
DEFAULT_GAP = 0.30


def parse_robot(text: str, default_gap: float = DEFAULT_GAP) -> RobotEntry:
    """One ``--robot`` value; a ConfigError names the flag and the bad part."""
    body, at, pose = text.partition("@")
    parts = body.split(":")
    if not 1 <= len(parts) <= 3 or (at and not pose):
        raise ConfigError(f"--robot expects {GRAMMAR}, got {text!r}")
    rid = keys.validate_id(parts[0], "--robot id")
    follows = keys.validate_id(parts[1], "--robot FOLLOWS") if len(parts) > 1 else None
    if follows == rid:
        raise ConfigError(f"--robot {text!r}: a robot cannot follow itself")
    gap = default_gap
    if len(parts) > 2:
        try:
            gap = float(parts[2])
        except ValueError:
            raise ConfigError(f"--robot {text!r}: GAP must be a number of metres") from None
        if not (math.isfinite(gap) and gap > 0):
            raise ConfigError(f"--robot {text!r}: GAP must be positive")
        if gap > LIMITS["--gap"][1]:  # the range of every --gap flag
            raise ConfigError(f"--robot {text!r}: GAP must be at most {LIMITS['--gap'][1]:g} m")
    start = parse_pose(pose, f"--robot {rid}@") if pose else None
    return RobotEntry(rid, follows, gap if follows is not None else 0.0, start)


def parse_robots(texts: Sequence[str], default_gap: float = DEFAULT_GAP) -> tuple[RobotEntry, ...]:
    """Every ``--robot`` value, refusing an id given twice."""
    entries = tuple(parse_robot(t, default_gap) for t in texts)
    ids = [e.robot_id for e in entries]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"--robot ids must be unique, got {ids}")
    return entries
