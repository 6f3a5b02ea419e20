"""What every tier of the suite shares: a fake clock, condition waits with deadlines, and the
child processes of a test, each in a process group of its own that is always killed.

A module of its own rather than conftest, so that ``import helpers`` names one file from
tests/unit, tests/component, tests/integration and the benchmarks alike; tests/conftest.py
registers the fixtures defined here for the whole suite.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import pytest
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail
from convoy.protocol.bus import Bus

__all__ = [
    "REPO",
    "FakeClock",
    "Processes",
    "fake_clock",
    "processes",
    "run_grouped",
    "wait_for",
    "wait_until",
]

REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
# The real clock, kept before any test installs a FakeClock over it: deadlines stay real.
_monotonic = time.monotonic


class FakeClock:
    """Wall time (``time.time_ns``: header stamps, receipts, commands' TTL) and monotonic time
    (the status heartbeat) that move only when the test moves them, so staleness is exact and a
    run repeats to the nanosecond."""

    def __init__(self, ns: int = 1_700_000_000 * NS) -> None:
        self.ns = ns

    def time_ns(self) -> int:
        return self.ns

    __call__ = time_ns

    def monotonic(self) -> float:
        return self.ns / NS

    def advance(self, ns: int) -> None:
        self.ns += ns

    def install(self, monkeypatch: pytest.MonkeyPatch) -> FakeClock:
        """Put this clock under ``time.time_ns`` and ``time.monotonic`` until ``monkeypatch``
        undoes it."""
        monkeypatch.setattr(time, "time_ns", self.time_ns)
        monkeypatch.setattr(time, "monotonic", self.monotonic)
        return self

    @contextlib.contextmanager
    def installed(self) -> Iterator[FakeClock]:
        """:meth:`install` for the span of a ``with`` block, outside a test (the benchmarks)."""
        with pytest.MonkeyPatch.context() as mp:
            yield self.install(mp)


def wait_until(pred: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> float:
    """Poll ``pred`` until it holds; return the time waited. Fails the test on timeout (on the
    real clock, also under a :class:`FakeClock`)."""
    start = _monotonic()
    while not pred():
        if _monotonic() - start > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(poll)  # polling interval of a condition wait, not synchronisation
    return _monotonic() - start


def wait_for(bus: Bus, cond: Callable[[], bool], timeout: float = 5.0, what: str = "") -> float:
    """:func:`wait_until`, but woken by ``bus.wakeup`` as soon as a message arrives (re-checking
    at least every 50 ms) rather than polling: the waits on message delivery stay as short as the
    delivery."""
    start = _monotonic()
    while not cond():
        if _monotonic() - start > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what or 'cond'}")
        bus.wakeup.wait(0.05)
        bus.wakeup.clear()
    return _monotonic() - start


def run_grouped(
    argv: Sequence[str], timeout: float, grace: float = 0.0
) -> subprocess.CompletedProcess[str]:
    """Run ``argv`` to completion in its own process group, its output captured. Past ``timeout``
    the group is stopped (SIGTERM and ``grace`` s to clean up, when given, then SIGKILL) and the
    timeout raised."""
    proc = subprocess.Popen(
        list(argv),
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            if grace > 0:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.communicate(timeout=grace)
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)


@dataclass
class Processes:
    """The child processes of one test (or one module's fixture): each started in a session of
    its own with its output in ``log_dir/NAME.log``, found again by name. :meth:`close` stops
    every group ever started here, a name's earlier lives included (call it in ``finally``, or
    use the ``processes`` fixture or a ``with`` block)."""

    log_dir: Path
    cwd: Path = REPO
    procs: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    logs: dict[str, Path] = field(default_factory=dict)
    started: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def spawn(self, name: str, *args: str, wrap: Sequence[str] = ()) -> subprocess.Popen[bytes]:
        """Start ``convoy ARGS`` (behind ``wrap``, e.g. ``ip netns exec NS``, which execs it)."""
        return self.spawn_argv(name, [*wrap, *convoy_command(args)])

    def spawn_argv(self, name: str, argv: Sequence[str]) -> subprocess.Popen[bytes]:
        """Start any command line; a name started again appends to the same log."""
        log = self.log_dir / f"{name}.log"
        proc = spawn_logged(argv, log, append=True, cwd=str(self.cwd))
        self.procs[name], self.logs[name] = proc, log
        self.started.append(proc)
        return proc

    def log(self, name: str, n: int = 3000) -> str:
        """The last ``n`` characters of ``name``'s log."""
        return tail(self.logs[name], n)

    def check_running(self, *names: str) -> None:
        for n in names or tuple(self.procs):
            code = self.procs[n].poll()
            assert code is None, f"{n} exited with {code}:\n{self.log(n)}"

    def kill9(self, name: str) -> int:
        """SIGKILL one child's process group; return the kill time (time.time_ns() just before the
        signal, so nothing stamped after the kill counts as before it)."""
        proc = self.procs[name]
        t = time.time_ns()
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        return t

    def signal(self, name: str, sig: int) -> None:
        os.killpg(self.procs[name].pid, sig)

    def stop(self, name: str, grace: float = 5.0) -> int:
        """Stop one child's group as :meth:`close` does; return its exit status."""
        proc = self.procs[name]
        stop_groups([[proc]], grace)
        return proc.returncode

    def close(self, grace: float = 5.0) -> None:
        # what was put in ``procs`` by hand too: no child outlives its test
        every = self.started + [p for p in self.procs.values() if p not in self.started]
        stop_groups([every], grace)

    def __enter__(self) -> Processes:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@pytest.fixture
def fake_clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    """A :class:`FakeClock` installed over ``time.time_ns`` and ``time.monotonic`` for the test."""
    return FakeClock().install(monkeypatch)


@pytest.fixture
def processes(tmp_path: Path) -> Iterator[Processes]:
    """The test's :class:`Processes`, logging under ``tmp_path``; every group is stopped at
    teardown, whatever the test did."""
    procs = Processes(tmp_path)
    try:
        yield procs
    finally:
        procs.close()
