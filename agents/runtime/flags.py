"""Command-line flag types and the flag groups several commands share.

A bad value is refused while argparse parses (exit 2, the flag named), before anything opens or
moves. Flags that only one command has live beside that command.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS, SHAPES
from convoy.protocol.robot import PROFILES

__all__ = [
    "LIMITS",
    "MAX_POSITION",
    "MAX_VALUE",
    "add_path_args",
    "add_run_args",
    "count",
    "parse_assignments",
    "parse_pose",
    "positive",
]


#: The largest value any positive flag takes unless :data:`LIMITS` says otherwise: finite is not
#: enough (1e308 is no setting anyone means, and what is computed from it, a count of steps or
#: a deadline, is no longer a number a loop can reach).
MAX_VALUE = 1e7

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


def positive(flag: str) -> Any:
    """An argparse ``type`` for a flag that must be a positive finite number within its range
    (:data:`LIMITS`, else at most :data:`MAX_VALUE`): a bad value is refused while parsing
    (exit 2, the flag named), before anything opens or moves."""
    lo, hi, unit = LIMITS.get(flag, (0.0, MAX_VALUE, ""))
    why = f" ({unit})" if unit else ""

    def conv(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{flag} must be a number, got {text!r}") from None
        if not math.isfinite(v) or v <= 0:
            raise argparse.ArgumentTypeError(f"{flag} must be a positive number, got {text!r}")
        if v < lo:
            raise argparse.ArgumentTypeError(f"{flag} must be at least {lo:g}{why}, got {text!r}")
        if v > hi:
            raise argparse.ArgumentTypeError(f"{flag} must be at most {hi:g}{why}, got {text!r}")
        return v

    return conv


def parse_assignments(
    items: list[str], flag: str, form: str = "FIELD=VALUE", *, strip: bool = True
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


def count(name: str, hi: int) -> Any:
    """An argparse ``type`` for a whole number in ``0..hi``."""

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be a whole number, got {text!r}"
            ) from None
        if not 0 <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be in 0..{hi}, got {v}")
        return v

    return conv


#: ``--relative``'s choices (the simulator's sensor models, sim.relative.SENSOR_NAMES).
RELATIVE_SENSORS = ("none", "lidar", "uwb", "camera")


def _headway(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--headway must be a number, got {text!r}") from None
    if not (math.isfinite(v) and 0.0 <= v <= 5.0):
        raise argparse.ArgumentTypeError(f"--headway must be in 0..5 s, got {text!r}")
    return v


def add_path_args(p: argparse.ArgumentParser) -> None:
    """The paper's GUI choices: shape, size, speed, or a waypoint file."""
    g = p.add_argument_group("path")
    g.add_argument("--shape", choices=[s for s in SHAPES if s != "waypoints"], default="circle")
    g.add_argument(
        "--size",
        type=positive("--size"),
        default=1.0,
        help="m: line length, circle radius, square side, figure-eight lobe radius, sine amplitude",
    )
    g.add_argument("--speed", type=positive("--speed"), default=0.2, help="m/s (default 0.2)")
    g.add_argument("--waypoints", metavar="FILE", help="CSV 'x,y' per line, or JSON [[x,y],...]")
    g.add_argument("--repetitions", type=count("--repetitions", 1000), default=1)


def add_run_args(p: argparse.ArgumentParser, *, duration: float) -> None:
    add_path_args(p)
    g = p.add_argument_group("convoy")
    g.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="smc",
        help="the leader's law (goto: the paper's point-to-point mode)",
    )
    g.add_argument("--followers", type=count("--followers", 200), default=2)
    g.add_argument("--gap", type=positive("--gap"), default=0.30, help="m of arc (default 0.30)")
    g.add_argument("--topology", choices=["predecessor", "leader"], default="predecessor")
    g.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
    g.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    g.add_argument("--noise", default="realistic", help="ideal | realistic | paper (default)")
    g.add_argument("--noise-file", metavar="TOML", help="noise profile overrides from a TOML file")
    g.add_argument(
        "--noise-set",
        metavar="FIELD=VALUE",
        action="append",
        default=[],
        help="override one noise profile field (repeatable)",
    )
    g.add_argument(
        "--relative",
        choices=RELATIVE_SENSORS,
        default="none",
        help="each follower's sensor on the robot it follows (default none; docs/relative.md)",
    )
    g.add_argument(
        "--headway",
        type=_headway,
        default=0.0,
        metavar="S",
        help="constant time headway, s: spacing gap + S * speed (default 0: constant spacing)",
    )
    g.add_argument("--duration", type=positive("--duration"), default=duration, help="s")
    g.add_argument("--seed", type=count("--seed", 2**32 - 1), default=0)
    g.add_argument("--json", action="store_true", help="print the JSON report instead of a table")
    g.add_argument("--quiet", action="store_true", help="no progress line")
