"""Command-line flag types and the flag groups several commands share.

A bad value is refused while argparse parses (exit 2, the flag named), before anything opens or
moves. Flags that only one command family has live in that family's module.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

from convoy.agents.cli.values import LIMITS, MAX_VALUE, RELATIVE_SENSORS
from convoy.agents.cli.zenoh_flags import add_zenoh_args
from convoy.agents.runtime.command_gate import DEFAULT_MAX_TTL
from convoy.protocol.messages import CONTROLLERS, SHAPES
from convoy.protocol.robot import PROFILES

__all__ = [
    "LOG_LEVELS",
    "add_agent_args",
    "add_command_args",
    "add_path_args",
    "add_run_args",
    "count",
    "positive",
]

#: ``--log-level``'s choices.
LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR")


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


def count(name: str, hi: int, lo: int = 0) -> Any:
    """An argparse ``type`` for a whole number in ``lo..hi``."""

    def conv(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name} must be a whole number, got {text!r}"
            ) from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{name} must be in {lo}..{hi}, got {v}")
        return v

    return conv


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


def add_command_args(p: argparse.ArgumentParser) -> None:
    """A driver's own limits on the commands it obeys."""
    p.add_argument(
        "--max-ttl",
        type=positive("--max-ttl"),
        default=DEFAULT_MAX_TTL,
        help=f"s: obey no command longer than this, whatever its ttl (default {DEFAULT_MAX_TTL})",
    )
    p.add_argument(
        "--clocks-unsynced",
        action="store_true",
        help="skip the commands' age check (ages never need synchronised clocks: docs/clocks.md)",
    )


def add_agent_args(p: argparse.ArgumentParser) -> None:
    """Standard flags of every agent: fleet, zenoh endpoints and config, log level."""
    p.add_argument("--fleet", default="demo", help="fleet name: the key space convoy/v1/<fleet>")
    p.add_argument("--log-level", default="WARNING", choices=list(LOG_LEVELS))
    add_zenoh_args(p)
