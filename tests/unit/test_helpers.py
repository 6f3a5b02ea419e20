"""The suite's own helpers: the fake clock is what the code under test reads, a wait still ends on
the real clock under it, and the process manager stops every group it started."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import pytest
from helpers import FakeClock, Processes, wait_until

SLEEPER = [sys.executable, "-c", "print('up', flush=True); import time; time.sleep(60)"]


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_the_fake_clock_is_what_time_reads_and_moves_only_when_told(fake_clock: FakeClock) -> None:
    assert time.time_ns() == fake_clock.ns == fake_clock()
    before = time.monotonic()
    fake_clock.advance(20_000_000)
    assert time.time_ns() == fake_clock.ns
    assert time.monotonic() - before == pytest.approx(0.02)


def test_a_wait_times_out_on_the_real_clock_under_a_fake_one(fake_clock: FakeClock) -> None:
    with pytest.raises(AssertionError, match=r"timed out after 0\.2 s waiting for nothing"):
        wait_until(lambda: False, 0.2, "nothing", poll=0.01)


def test_installed_puts_the_real_clock_back() -> None:
    with FakeClock(5).installed() as clock:
        assert time.time_ns() == clock.ns == 5
    assert time.time_ns() > 5


def test_close_stops_every_group_a_name_ever_had(tmp_path: Path) -> None:
    procs = Processes(tmp_path)
    first = procs.spawn_argv("kid", SLEEPER)
    wait_until(lambda: "up" in procs.log("kid"), 20, "the first life's output in its log")
    second = procs.spawn_argv("kid", SLEEPER)  # a restart under the same name
    assert procs.procs["kid"] is second and first.poll() is None
    assert os.getpgid(second.pid) == second.pid != os.getpgid(0)  # a group of its own
    wait_until(lambda: procs.log("kid").count("up") == 2, 20, "both lives in the one log")
    procs.close(grace=1.0)
    assert first.returncode is not None and second.returncode is not None
    assert _gone(first.pid) and _gone(second.pid)
