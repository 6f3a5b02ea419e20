"""The agent benchmark runs end to end at tiny sizes and prints every figure it promises."""

from __future__ import annotations

import sys

import pytest
from agent_helpers import REPO, run_grouped

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_bench_agents_tiny_prints_every_section() -> None:
    # SIGTERM first on a timeout: the benchmark then stops what it started
    res = run_grouped(
        [sys.executable, str(REPO / "benchmarks" / "bench_agents.py"), "--tiny"], 150, grace=15
    )
    out, err = res.stdout, res.stderr
    assert res.returncode == 0, err[-3000:]
    for needle in (
        "bus one-way (publish -> receive): p50",
        "raw zenoh ping-pong RTT",
        "sim s per wall s",
        "longest chain holding 50 Hz:",
        "longest chain holding 50 Hz in one agent process:",
        "agent mean",
    ):
        assert needle in out, out
