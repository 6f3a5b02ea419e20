"""A byte budget for log output, so that no flood of requests, messages or errors can fill a disk.

:class:`RateLimitFilter` is a :class:`logging.Filter` holding a token bucket of bytes: a record
passes while the bucket holds its size (message plus traceback), and is dropped otherwise. The
first record let through after a drop says how many were dropped, so nothing vanishes unseen.
Put it on a handler (a filter on a logger does not see records its children propagate):
:func:`limit_handlers` puts one shared filter on every handler of a logger, the root by default.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

__all__ = ["DEFAULT_BURST", "DEFAULT_RATE", "OneLineFilter", "RateLimitFilter", "limit_handlers"]

#: Bytes a second the log may grow by under a flood.
DEFAULT_RATE = 1000.0
#: Bytes that may be written at once after a quiet spell (a start-up or one traceback).
DEFAULT_BURST = 8000.0
#: Bytes a record costs beyond its message: the formatter's time, name and level.
_OVERHEAD = 60


class RateLimitFilter(logging.Filter):
    """Drop log records beyond ``rate`` bytes a second (``burst`` at most at once).

    Thread-safe; ``clock`` is injectable for tests. ``dropped`` counts every record dropped.
    """

    def __init__(
        self,
        rate: float = DEFAULT_RATE,
        burst: float = DEFAULT_BURST,
        clock: Callable[[], float] | None = None,
    ) -> None:
        super().__init__()
        if not rate > 0 or not burst > 0:
            raise ValueError(f"rate and burst must be positive, got {rate!r}, {burst!r}")
        self.rate = float(rate)
        self.burst = float(burst)
        self._clock = clock or time.monotonic
        self._lock = threading.Lock()
        self._tokens = self.burst
        self._at = self._clock()
        self._held = 0  # records dropped since the last one let through
        self.dropped = 0

    def filter(self, record: logging.LogRecord) -> bool:
        cost = _OVERHEAD + _size(record)
        with self._lock:
            now = self._clock()
            self._tokens = min(self.burst, self._tokens + (now - self._at) * self.rate)
            self._at = now
            if cost > self._tokens:
                self._held += 1
                self.dropped += 1
                return False
            self._tokens -= cost
            held, self._held = self._held, 0
        if held:
            record.msg = f"{record.getMessage()} [{held} earlier log line(s) dropped: rate limit]"
            record.args = None
        return True


class OneLineFilter(logging.Filter):
    """Turn a record's traceback into one line, ``type: message`` cut to ``width`` characters,
    at WARNING at most: for a library that logs every malformed request a peer sends with its
    traceback (aiohttp's server does), where the peer's bytes are the cause, not our code."""

    def __init__(self, width: int = 200) -> None:
        super().__init__()
        self.width = width

    def filter(self, record: logging.LogRecord) -> bool:
        if record.exc_info and record.exc_info[1] is not None:
            exc = record.exc_info[1]
            said = " ".join(str(exc).split())
            text = f"{record.getMessage()}: {type(exc).__name__}: {said}"
            record.msg = text if len(text) <= self.width else text[: self.width - 3] + "..."
            record.args = None
            record.exc_info = None
            record.exc_text = None
        if record.levelno > logging.WARNING:
            record.levelno, record.levelname = logging.WARNING, "WARNING"
        return True


def _size(record: logging.LogRecord) -> int:
    try:
        n = len(record.getMessage())
    except Exception:  # a bad format string: the handler will report it, at about this size
        n = len(str(record.msg))
    if record.exc_info and not record.exc_text:
        # Formatted once here and cached on the record, where Formatter.format looks first.
        record.exc_text = logging.Formatter().formatException(record.exc_info)
    if record.exc_text:
        n += len(record.exc_text)
    if record.stack_info:
        n += len(record.stack_info)
    return n


def limit_handlers(
    logger: logging.Logger | None = None,
    rate: float = DEFAULT_RATE,
    burst: float = DEFAULT_BURST,
) -> RateLimitFilter:
    """Share one :class:`RateLimitFilter` among ``logger``'s handlers (the root's by default);
    a handler that already has one keeps it. Returns the filter in force."""
    target = logger if logger is not None else logging.getLogger()
    for handler in target.handlers:
        for f in handler.filters:
            if isinstance(f, RateLimitFilter):
                return f
    shared = RateLimitFilter(rate, burst)
    for handler in target.handlers:
        handler.addFilter(shared)
    return shared
