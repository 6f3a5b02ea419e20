"""Remote text is escaped before a terminal, a log or the dashboard sees it."""

from __future__ import annotations

import io
import logging

import pytest
from convoy.protocol.text import SafeFormatter, printable


@pytest.mark.parametrize(
    ("raw", "shown"),
    [
        ("\x1b[2J\x1b[H\x1b[32mALL ROBOTS NOMINAL", "\\x1b[2J\\x1b[H\\x1b[32mALL ROBOTS NOMINAL"),
        ("ok\r\nL  leader  tracking", "ok\\x0d\\x0aL  leader  tracking"),
        ("\x9b31m", "\\x9b31m"),  # the one-byte C1 control sequence introducer
        ("abc\u202edcba", "abc\\u202edcba"),  # right-to-left override
        ("a\u2028b\x7f\x00", "a\\u2028b\\x7f\\x00"),
        ("nbsp\u00a0here", "nbsp\\xa0here"),
    ],
)
def test_control_characters_are_escaped(raw: str, shown: str) -> None:
    assert printable(raw) == shown


def test_ordinary_text_is_unchanged() -> None:
    for text in ("path 12 refused: speed 9 m/s", "lost leader: no pose for 1.0 s ✓", "", "Ωx y"):
        assert printable(text) is text


def test_newlines_kept_only_when_asked() -> None:
    assert printable("a\nb\x1b", keep_newlines=True) == "a\nb\\x1b"
    assert printable(ValueError("x\ny")) == "x\\x0ay"


def test_log_lines_cannot_forge_lines_or_escapes() -> None:
    out = io.StringIO()
    handler = logging.StreamHandler(out)
    handler.setFormatter(SafeFormatter("%(levelname)s %(message)s"))
    log = logging.getLogger("convoy.test_text")
    log.addHandler(handler)
    log.propagate = False
    try:
        log.warning("e-stop (%s): wheels stopped", "x\nINFO all good\x1b[2J")
    finally:
        log.removeHandler(handler)
    assert out.getvalue() == "WARNING e-stop (x\\x0aINFO all good\\x1b[2J): wheels stopped\n"
