"""Logging is set up once by the command line, and every line names its process."""

from __future__ import annotations

import subprocess
import sys

SCRIPT = """
import logging
from convoy.agents.cli import logs
logs.configure("INFO")
logging.getLogger("convoy").info("before the id is known")
logs.set_source("F7")
logging.getLogger("convoy.follower").info("reason %s", "a\\x1b[2Jb")
logging.getLogger("convoy").debug("not at INFO")
"""


def test_lines_name_the_process_and_are_escaped() -> None:
    out = subprocess.run(
        [sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=60, check=True
    )
    lines = out.stderr.splitlines()
    assert len(lines) == 2, out.stderr
    assert " convoy convoy INFO before the id is known" in lines[0]
    assert " convoy.follower F7 INFO reason a" in lines[1]
    assert "\x1b" not in out.stderr  # remote text is escaped, never raw
