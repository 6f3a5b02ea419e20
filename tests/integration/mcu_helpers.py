"""The AVR toolchain and simavr for the firmware tests: found, or installed through the project's
own ``scripts/system-deps``; a test skips (with the reason) only when neither works."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
FIRMWARE = REPO / "deploy" / "firmware"
SIMAVR_HEADER = Path("/usr/include/simavr/sim_avr.h")
_SIZE = re.compile(r"flash (\d+) of (\d+) bytes, static RAM (\d+) of (\d+) bytes")

_checked: str | None = None


def _missing() -> str:
    gone = [
        tool
        for tool in ("avr-gcc", "avr-size", "avr-objcopy", "make", "gcc")
        if not shutil.which(tool)
    ]
    if not SIMAVR_HEADER.exists():
        gone.append("libsimavr-dev")
    return ", ".join(gone)


def require_toolchain() -> None:
    """Skip the calling test unless gcc-avr, avr-libc and libsimavr-dev are (or can be) there."""
    global _checked
    if _checked is None:
        missing = _missing()
        deps = REPO / "scripts" / "system-deps"
        if missing and deps.exists() and os.access(deps, os.X_OK):
            result = subprocess.run([str(deps)], capture_output=True, text=True, timeout=600)
            missing = _missing()
            if missing and result.returncode != 0:
                missing += f" (scripts/system-deps failed: {result.stderr.strip()[-200:]})"
        _checked = missing
    if _checked:
        pytest.skip(f"AVR toolchain / simavr not installed and not installable here: {_checked}")


def build(out: Path, profile: str = "default", *targets: str) -> str:
    """``make`` the firmware (and ``targets``) into ``out``; returns make's output."""
    require_toolchain()
    result = subprocess.run(
        ["make", "-C", str(FIRMWARE), f"BUILD={out}", f"PROFILE={profile}", "all", *targets],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result.stdout


def size_report(make_output: str) -> tuple[int, int, int, int]:
    """(flash, flash limit, RAM, RAM limit) from ``make size``'s line."""
    m = _SIZE.search(make_output)
    assert m is not None, make_output
    flash, flash_max, ram, ram_max = (int(g) for g in m.groups())
    return flash, flash_max, ram, ram_max
