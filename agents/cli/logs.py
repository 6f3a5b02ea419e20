"""The process's logging, set up once by ``convoy``'s main before a command runs.

Every line names its process (the agent's or tool's id, which the command's translation sets with
:func:`set_source` once it has checked it), is escaped (log lines carry remote text: e-stop
reasons, status details) and is bounded (a flood of hostile messages is counted, not written out).
"""

from __future__ import annotations

import logging

from convoy.agents.runtime.ratelog import limit_handlers
from convoy.protocol.text import SafeFormatter

__all__ = ["configure", "set_source"]


class _SourceFilter(logging.Filter):
    """Gives every record the process's id as ``source``."""

    source = "convoy"

    def filter(self, record: logging.LogRecord) -> bool:
        record.source = self.source
        return True


_SOURCE = _SourceFilter()


def set_source(source: str) -> None:
    """Name the process in every later log line."""
    _SOURCE.source = source


def configure(level: str) -> None:
    """Log at ``level`` (a ``--log-level`` choice) to stderr, one escaped line a record."""
    handler = logging.StreamHandler()
    handler.addFilter(_SOURCE)
    handler.setFormatter(SafeFormatter("%(asctime)s %(name)s %(source)s %(levelname)s %(message)s"))
    logging.basicConfig(level=getattr(logging, level, logging.WARNING), handlers=[handler])
    limit_handlers()
