"""``./scripts/bench --quick`` runs end to end, prints its table with every row and writes JSON.

Only the shape is checked: timing does not belong in tests (the figures are in docs/performance.md).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from agent_helpers import REPO, run_grouped

pytestmark = [pytest.mark.integration, pytest.mark.slow]

sys.path.insert(0, str(REPO / "benchmarks"))


def test_bench_quick_prints_every_row_and_writes_json(tmp_path: Path) -> None:
    from suite import ROWS

    out_json = tmp_path / "bench.json"
    # SIGTERM first on a timeout: the benchmark then stops what it started
    res = run_grouped(
        [sys.executable, str(REPO / "benchmarks" / "suite.py"), "--quick", "--json", str(out_json)],
        240,
        grace=15,
    )
    out, err = res.stdout, res.stderr
    assert res.returncode == 0, err[-3000:]
    assert "| figure | convoy | target | raw zenoh | ratio |" in out
    for row in ROWS:
        assert f"| {row}" in out, row
    data = json.loads(out_json.read_text())
    assert {"raw", "lockstep", "chain", "one_process", "latency", "host", "rss_mib",
            "table"} <= set(data)  # fmt: skip
    assert "tracking" in data["host"]["states"] and data["host"]["cpu_ms_per_robot_step"] > 0
    assert "robot host's pass without zenoh" in out
    assert "latency floors" in out and data["latency"]["msgpack_median_us"] > 0
    assert "own work in a lockstep 1+3 step" in out and data["own_work"]["cpu_ms_per_step"] > 0
    assert data["lockstep"]["steps"] > 0 and data["raw"]["steps_per_s"] > 0
    for run in ("chain", "one_process"):
        assert {"steps_every_robot", "cmd_age_steps"} <= set(data[run]["observed"])
        assert data[run]["superseded"] >= 0
    assert out.count("feedback superseded before the agents' loops reached it") == 2
