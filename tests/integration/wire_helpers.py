"""Helpers shared by the integration tests (a module of its own, not conftest, so importing it
is unambiguous when other test directories add conftest files)."""

from __future__ import annotations

import time
from collections.abc import Callable

from convoy.protocol.bus import Bus


def wait_for(bus: Bus, cond: Callable[[], bool], timeout: float, what: str) -> float:
    """Wait until ``cond()`` holds, waking on ``bus.wakeup`` (re-checking at least every 50 ms);
    return the time waited. Fails the test with ``what`` on timeout."""
    start = time.monotonic()
    while not cond():
        if time.monotonic() - start > timeout:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        bus.wakeup.wait(0.05)
        bus.wakeup.clear()
    return time.monotonic() - start
