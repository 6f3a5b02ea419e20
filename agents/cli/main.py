"""The ``convoy`` command: one entry point, one subcommand per role or tool.

Every argument is validated before anything is opened or moves; a bad value exits with status 2
and a message naming the flag (tests/integration/test_cli_bad_values.py runs every command so).
Every subcommand's module is imported to build the parser; optional imports (Rerun, pyserial) and
the Zenoh session happen only inside the commands that use them.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from convoy.agents.cli import logs
from convoy.protocol.errors import ConvoyError
from convoy.protocol.text import printable

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="convoy",
        description="Leader-follower differential-drive robots over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from convoy.agents.cli import commands

    commands.register(sub)
    return parser


def _run(ns: argparse.Namespace) -> int:
    """The command; with ``CONVOY_PROFILE_DIR`` set, under cProfile (main thread only), its stats
    written to ``<dir>/<command>-<pid>.prof`` on the way out, also for every child a demo starts
    (they inherit the variable): how docs/performance.md profiles one process of a real run."""
    out = os.environ.get("CONVOY_PROFILE_DIR")
    if not out:
        return int(ns.func(ns))
    import cProfile

    prof = cProfile.Profile()
    try:
        return int(prof.runcall(ns.func, ns))
    finally:
        prof.dump_stats(os.path.join(out, f"{ns.command}-{os.getpid()}.prof"))


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)
    if getattr(ns, "log_level", None) is not None:
        logs.configure(ns.log_level)
    try:
        return _run(ns)
    except ConvoyError as exc:
        # An error may quote what a peer sent (a refusal's detail): escaped, and one line.
        print(f"convoy {ns.command}: error: {printable(exc)}", file=sys.stderr)
        return 2
    except OSError as exc:
        # A file named on the command line that cannot be read or written (a directory, no
        # permission, a full disk): the user's to fix, so one line and exit 2, not a traceback.
        print(f"convoy {ns.command}: error: {printable(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
