"""The ranges of the command line's numbers and the parsers of its compound values (a pose, a list
of assignments), as data and plain functions: :mod:`convoy.agents.cli.flags` refuses a number
outside its range while argparse parses, and each command's translation parses the compound ones.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from convoy.protocol.errors import ConfigError

__all__ = [
    "LIMITS",
    "MAX_POSITION",
    "MAX_VALUE",
    "RELATIVE_SENSORS",
    "ROS_DOMAIN_MAX",
    "parse_assignments",
    "parse_pose",
]


#: The largest value any positive flag takes unless :data:`LIMITS` says otherwise: finite is not
#: enough (1e308 is no setting anyone means, and what is computed from it, a count of steps or
#: a deadline, is no longer a number a loop can reach).
MAX_VALUE = 1e7

#: The largest ROS_DOMAIN_ID DDS and rmw_zenoh take (``--domain``).
ROS_DOMAIN_MAX = 232

#: (smallest, largest, what bounds it) of the positive flags whose range is narrower, by name:
#: one table, so every command's flag of one name has the same range.
LIMITS: dict[str, tuple[float, float, str]] = {
    "--ttl": (0.0, 60.0, "s; the wire's limit for a command's time-to-live"),
    "--max-ttl": (0.0, 60.0, "s; the wire's limit for a command's time-to-live"),
    "--gap": (0.0, 100.0, "m of arc"),
    "--path-build-timeout": (0.0, 600.0, "s"),
    "--lockstep-timeout": (0.0, 3600.0, "s"),
    "--step-timeout": (0.0, 3600.0, "s"),
    "--start-timeout": (0.0, 3600.0, "s"),
    "--deadline": (0.0, 60.0, "s"),
    "--rearm-after": (0.0, 3600.0, "s"),
    "--dt": (1e-4, 1.0, "s"),
    "--control-dt": (1e-3, 1.0, "s"),
    "--speed": (0.0, 100.0, "m/s; the wire's limit for a path's speed"),
    "--size": (0.0, 1000.0, "m; the wire's limit for a path's size"),
    "--compass-accuracy": (0.0, 180.0, "degrees"),
    "--stop-period": (0.0, 60.0, "s"),
    "--silence": (0.0, 60.0, "s"),
    "--write-stall": (0.0, 60.0, "s"),
    "--wait": (0.0, 3600.0, "s"),
    "--period": (0.0, 3600.0, "s"),
    "--max-start-distance": (0.0, 1e6, "m; the wire's limit for a position"),
}

#: The largest |x| or |y| of a pose on the wire (m).
MAX_POSITION = 1e6


def parse_assignments(
    items: Sequence[str], flag: str, form: str = "FIELD=VALUE", *, strip: bool = True
) -> dict[str, str]:
    """``["FIELD=VALUE", ...]`` -> dict, refusing an item without ``=`` or a name (names the flag).

    ``strip=False`` keeps the text around ``=`` as given: a launch variable is substituted
    verbatim into a command line."""
    out: dict[str, str] = {}
    for item in items:
        k, sep, v = item.partition("=")
        if strip:
            k, v = k.strip(), v.strip()
        if not sep or not k.strip():
            raise ConfigError(f"{flag} expects {form}, got {item!r}")
        out[k] = v
    return out


def parse_pose(text: str, flag: str = "--start") -> tuple[float, float, float]:
    """'x,y,theta_deg' -> (x m, y m, theta rad)."""
    parts = text.split(",")
    try:
        if len(parts) != 3:
            raise ValueError
        x, y, deg = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{flag} expects x,y,heading_deg (m, m, degrees), got {text!r}") from None
    if not all(math.isfinite(v) for v in (x, y, deg)):
        raise ConfigError(f"{flag}: values must be finite, got {text!r}")
    if abs(x) > MAX_POSITION or abs(y) > MAX_POSITION:  # a heading is wrapped, any is one
        raise ConfigError(
            f"{flag}: x and y must be within +-{MAX_POSITION:g} m (the wire's limit), got {text!r}"
        )
    return x, y, math.radians(deg)


#: ``--relative``'s choices (the simulator's sensor models, sim.relative.SENSOR_NAMES).
RELATIVE_SENSORS = ("none", "lidar", "uwb", "camera")
