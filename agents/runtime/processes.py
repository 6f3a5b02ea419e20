"""Child processes of the orchestrators (demo, launch, the test helpers): one way to start and one
way to stop them.

Each child runs in a session of its own, so a signal to its process group also reaches anything it
forked, and a Ctrl-C at the terminal reaches only the parent, which then stops the children in the
order it chooses. Output goes to a log file, never a pipe: a pipe nobody reads blocks the child.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence

__all__ = ["convoy_command", "spawn_logged", "stop_groups", "tail"]


def convoy_command(argv: Sequence[str]) -> list[str]:
    """The command line running ``convoy ARGV`` with this interpreter (no PATH lookup)."""
    return [sys.executable, "-m", "convoy.agents.cli", *argv]


def spawn_logged(
    cmd: Sequence[str], log: str | os.PathLike[str], *, append: bool = False, cwd: str | None = None
) -> subprocess.Popen[bytes]:
    """Start ``cmd`` in a new session with stdout and stderr to ``log`` and no stdin."""
    with open(log, "ab" if append else "wb") as fh:
        # The child holds its own copy of the descriptor; ours closes when the block ends.
        return subprocess.Popen(
            list(cmd),
            cwd=cwd,
            stdout=fh,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )


def stop_groups(groups: Iterable[Sequence[subprocess.Popen[bytes]]], grace: float = 10.0) -> None:
    """Stop the children group after group: SIGTERM to each process group of a group, wait up to
    ``grace`` seconds for that group, then SIGKILL whatever of it is left (a child's own
    children included) before the next group is signalled."""
    for group in groups:
        for proc in group:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
        give_up = time.monotonic() + grace
        for proc in group:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, give_up - time.monotonic()))
            # Also when the leader has exited: its forks may still hold the group.
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def tail(path: str | os.PathLike[str], n: int = 2000) -> str:
    """The last ``n`` characters of a child's log."""
    with open(path, errors="replace") as fh:
        return fh.read()[-n:]
