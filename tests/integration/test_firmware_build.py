"""The firmware builds from a clean tree with Debian's gcc-avr, and fits the ATmega328P."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from mcu_helpers import FIRMWARE, build, require_toolchain, size_report

pytestmark = pytest.mark.integration


@pytest.mark.parametrize("profile", ["default", "paper"])
def test_firmware_builds_clean_and_fits(tmp_path: Path, profile: str) -> None:
    require_toolchain()
    # A copy of the sources only: nothing left over from a developer's build can help.
    tree = tmp_path / "firmware"
    shutil.copytree(FIRMWARE, tree, ignore=shutil.ignore_patterns("build"))
    out = tmp_path / "out"
    result = subprocess.run(
        ["make", "-C", str(tree), f"BUILD={out}", f"PROFILE={profile}"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    flash, flash_max, ram, ram_max = size_report(result.stdout)
    assert flash <= flash_max <= 32 * 1024
    assert ram <= ram_max <= 2048
    assert (out / profile / "convoy-fw.hex").stat().st_size > 0


def test_harness_builds(tmp_path: Path) -> None:
    out = build(tmp_path, "default", "harness")
    assert "flash" in out
    assert (tmp_path / "mcu-harness").exists()


def test_bad_profile_is_refused() -> None:
    require_toolchain()
    result = subprocess.run(
        ["make", "-C", str(FIRMWARE), "-n", "PROFILE=nonsense"], capture_output=True, text=True
    )
    assert result.returncode != 0
    assert "PROFILE must be default or paper" in result.stderr
