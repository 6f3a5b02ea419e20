"""agents/runtime/ratelog.py: a flood of log records becomes about ``rate`` bytes a second, the
first record after a drop says how many were dropped, and a traceback counts at its size."""

from __future__ import annotations

import io
import logging
from collections.abc import Iterator

import pytest
from convoy.agents.runtime.ratelog import OneLineFilter, RateLimitFilter, limit_handlers


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


@pytest.fixture
def logged() -> Iterator[tuple[logging.Logger, io.StringIO, RateLimitFilter, Clock]]:
    clock = Clock()
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    flt = RateLimitFilter(rate=1000.0, burst=4000.0, clock=clock)
    handler.addFilter(flt)
    log = logging.getLogger("convoy.test.ratelog")
    log.propagate = False
    log.addHandler(handler)
    try:
        yield log, out, flt, clock
    finally:
        log.removeHandler(handler)


def test_a_flood_is_held_to_the_rate(
    logged: tuple[logging.Logger, io.StringIO, RateLimitFilter, Clock],
) -> None:
    log, out, flt, clock = logged
    for second in range(10):
        clock.t = float(second)
        for i in range(3000):
            log.warning("refused POST /api/resume from 127.0.0.1: wrong token %d", i)
    written = len(out.getvalue())
    # The burst, then 1 kB a second for the 9 seconds after it.
    assert 4000 <= written <= 4000 + 9 * 1000 + 500, written
    assert flt.dropped > 29_000
    assert "earlier log line(s) dropped: rate limit" in out.getvalue()


def test_the_first_line_after_a_drop_counts_the_dropped(
    logged: tuple[logging.Logger, io.StringIO, RateLimitFilter, Clock],
) -> None:
    log, out, _flt, clock = logged
    for _ in range(200):
        log.warning("x" * 100)
    clock.t = 100.0
    log.warning("quiet again")
    last = out.getvalue().splitlines()[-1]
    assert last.startswith("WARNING quiet again [") and "dropped" in last
    n = int(last.split("[")[1].split()[0])
    assert n == 200 - len(out.getvalue().splitlines()) + 1


def test_a_traceback_costs_its_size(
    logged: tuple[logging.Logger, io.StringIO, RateLimitFilter, Clock],
) -> None:
    log, out, flt, _clock = logged
    for _ in range(100):
        try:
            raise OSError(24, "Too many open files")
        except OSError:
            log.exception("socket.accept() out of system resource")
    assert out.getvalue().count("Traceback") < 20
    assert len(out.getvalue()) <= 4000 + 1000
    assert flt.dropped > 80


def test_limit_handlers_shares_one_filter_and_is_idempotent() -> None:
    log = logging.getLogger("convoy.test.ratelog.shared")
    a, b = logging.StreamHandler(io.StringIO()), logging.StreamHandler(io.StringIO())
    log.addHandler(a)
    log.addHandler(b)
    try:
        first = limit_handlers(log)
        assert limit_handlers(log) is first
        assert a.filters == [first] and b.filters == [first]
    finally:
        log.removeHandler(a)
        log.removeHandler(b)
    with pytest.raises(ValueError):
        RateLimitFilter(rate=0)


def test_one_line_filter_turns_a_traceback_into_a_warning_line() -> None:
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
    log = logging.getLogger("convoy.test.ratelog.oneline")
    log.propagate = False
    log.addHandler(handler)
    log.addFilter(OneLineFilter(width=80))
    try:
        try:
            raise ValueError("400, message:\n  Invalid character in chunk size:\n  b'zz'")
        except ValueError:
            log.exception("Error handling request from %s", "127.0.0.1")
    finally:
        log.removeHandler(handler)
    text = out.getvalue()
    assert "Traceback" not in text and len(text.splitlines()) == 1
    assert text.startswith(
        "WARNING Error handling request from 127.0.0.1: ValueError: 400, message:"
    )
    assert len(text.strip()) <= len("WARNING ") + 80
