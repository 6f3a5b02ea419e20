"""The ``convoy`` command: one entry point, one subcommand per role or tool.

Every argument is validated before anything is opened or moves; a bad value exits with status 2
and a message naming the flag. Subcommand modules are imported lazily so ``convoy --help`` and the
robot-side agents do not pay for numpy-heavy or optional imports they do not use.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from typing import Any

from agents.runtime import parse_assignments, positive
from protocol.errors import ConvoyError
from protocol.messages import SHAPES

__all__ = ["Progress", "add_path_args", "add_run_args", "build_parser", "main"]


def _count(name: str, hi: int) -> Any:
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
    g.add_argument("--repetitions", type=_count("--repetitions", 1000), default=1)


def add_run_args(p: argparse.ArgumentParser, *, duration: float) -> None:
    add_path_args(p)
    g = p.add_argument_group("convoy")
    g.add_argument("--controller", choices=["smc", "kanayama", "pursuit"], default="smc")
    g.add_argument("--followers", type=_count("--followers", 200), default=2)
    g.add_argument("--gap", type=positive("--gap"), default=0.30, help="m of arc (default 0.30)")
    g.add_argument("--topology", choices=["predecessor", "leader"], default="predecessor")
    g.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
    g.add_argument("--noise", default="realistic", help="ideal | realistic | paper (default)")
    g.add_argument("--noise-file", metavar="TOML", help="noise profile overrides from a TOML file")
    g.add_argument(
        "--noise-set",
        metavar="FIELD=VALUE",
        action="append",
        default=[],
        help="override one noise profile field (repeatable)",
    )
    g.add_argument("--duration", type=positive("--duration"), default=duration, help="s")
    g.add_argument("--seed", type=_count("--seed", 2**32 - 1), default=0)
    g.add_argument("--json", action="store_true", help="print the JSON report instead of a table")
    g.add_argument("--quiet", action="store_true", help="no progress line")


def run_spec_from_args(ns: argparse.Namespace) -> Any:
    """Build a validated RunSpec from parsed flags (ConfigError names the flag)."""
    from agents.control.trajectories import load_waypoints
    from agents.track import RunSpec
    from sim.noise import load_profile

    overrides = parse_assignments(ns.noise_set, "--noise-set")
    profile = load_profile(ns.noise, toml_path=ns.noise_file, overrides=overrides or None)
    shape: str = ns.shape
    points: tuple[tuple[float, float], ...] = ()
    if ns.waypoints:
        shape, points = "waypoints", tuple(load_waypoints(ns.waypoints))
    return RunSpec(
        shape=shape,
        size=ns.size,
        speed=ns.speed,
        points=points,
        repetitions=max(1, ns.repetitions),
        controller=ns.controller,
        followers=ns.followers,
        gap=ns.gap,
        topology=ns.topology,
        follower_mode=ns.follower_mode,
        noise=ns.noise,
        noise_profile=profile,
        duration=ns.duration,
        seed=ns.seed,
    )


class Progress:
    """A one-line progress display on a terminal; silent when not a TTY or when quiet."""

    def __init__(self, total: float, *, quiet: bool = False, label: str = "sim") -> None:
        self.total = total
        self.enabled = (not quiet) and sys.stderr.isatty()
        self.label = label

    def __call__(self, t: float) -> None:
        if self.enabled:
            frac = min(1.0, t / self.total) if self.total > 0 else 1.0
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r{self.label} {t:7.2f}/{self.total:.2f} s [{bar:<30}]")
            sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def cmd_track(ns: argparse.Namespace) -> int:
    from agents.metrics import format_table
    from agents.track import run_track, write_series

    run = run_spec_from_args(ns)
    progress = Progress(run.duration, quiet=ns.quiet or ns.json)
    result = run_track(run, progress)
    progress.done()
    if ns.series:
        write_series(result, ns.series)
    if ns.report:
        with open(ns.report, "w") as fh:
            json.dump(result.report, fh, indent=2)
    if ns.json:
        print(json.dumps(result.report, indent=2))
    else:
        print(format_table(result.report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convoy",
        description="Leader-follower differential-drive robots over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("track", help="deterministic in-process closed-loop run (no middleware)")
    add_run_args(p, duration=60.0)
    p.add_argument("--series", metavar="CSV", help="write leader-minus-follower x, y, theta")
    p.add_argument("--report", metavar="JSON", help="also write the JSON report to a file")
    p.set_defaults(func=cmd_track)

    from agents import commands

    commands.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    try:
        return int(ns.func(ns))
    except ConvoyError as exc:
        print(f"convoy {ns.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
