"""The agent benchmark runs end to end at tiny sizes and prints every figure it promises."""

from __future__ import annotations

import os
import signal
import subprocess
import sys

import pytest
from agent_helpers import REPO

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_bench_agents_tiny_prints_every_section() -> None:
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "benchmarks" / "bench_agents.py"), "--tiny"],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=150)
    finally:
        if proc.poll() is None:  # SIGTERM first: the benchmark then kills what it started
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    for needle in (
        "bus one-way (publish -> receive): p50",
        "raw zenoh ping-pong RTT",
        "sim s per wall s",
        "longest chain holding 50 Hz:",
        "longest chain holding 50 Hz in one agent process:",
        "agent mean",
    ):
        assert needle in out, out
