"""Terminal-safe text: every string that came off the wire passes through :func:`printable` before
a CLI prints it, a log line carries it or the dashboard shows it.

A status ``detail``, an e-stop ``reason`` or a counter name is chosen by whoever published it;
raw, an escape sequence in one can clear the operator's screen, recolour it or forge whole lines.
Escaping here (not at each print) keeps the rule in one place.
"""

from __future__ import annotations

import logging

__all__ = ["SafeFormatter", "printable"]


def _escape(ch: str) -> str:
    o = ord(ch)
    if o < 0x100:
        return f"\\x{o:02x}"
    if o < 0x10000:
        return f"\\u{o:04x}"
    return f"\\U{o:08x}"


def printable(text: object, *, keep_newlines: bool = False) -> str:
    """``text`` (or its ``str()``) with every non-printable character written as a Python-style
    escape (``\\x1b``, ``\\u202e``): C0/C1 controls, DEL, line and paragraph separators, bidi and
    other format characters, unassigned code points and non-ASCII spaces. ``keep_newlines`` leaves
    ``\\n`` alone (multi-line text we wrote ourselves, such as a traceback)."""
    s = text if isinstance(text, str) else str(text)
    if s.isprintable():  # the common case, one C-level scan
        return s
    return "".join(
        ch if ch.isprintable() or (keep_newlines and ch == "\n") else _escape(ch) for ch in s
    )


class SafeFormatter(logging.Formatter):
    """A log formatter whose lines cannot carry terminal escapes or forged extra lines: the message
    is escaped whole, a traceback keeps its line breaks only."""

    def formatMessage(self, record: logging.LogRecord) -> str:
        return printable(super().formatMessage(record))

    def formatException(self, ei: object) -> str:
        return printable(super().formatException(ei), keep_newlines=True)  # type: ignore[arg-type]

    def formatStack(self, stack_info: str) -> str:
        return printable(super().formatStack(stack_info), keep_newlines=True)
