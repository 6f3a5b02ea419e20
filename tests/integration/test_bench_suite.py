"""``./scripts/bench --quick`` runs end to end, prints its table with every row and writes JSON.

Only the shape is checked: timing does not belong in tests (the figures are in docs/performance.md).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from agent_helpers import REPO

pytestmark = [pytest.mark.integration, pytest.mark.slow]

sys.path.insert(0, str(REPO / "benchmarks"))


def test_bench_quick_prints_every_row_and_writes_json(tmp_path: Path) -> None:
    from suite import ROWS

    out_json = tmp_path / "bench.json"
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "benchmarks" / "suite.py"), "--quick", "--json", str(out_json)],
        cwd=REPO,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        out, err = proc.communicate(timeout=240)
    finally:
        if proc.poll() is None:  # SIGTERM first: the benchmark then kills what it started
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.communicate(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
    assert proc.returncode == 0, err[-3000:]
    assert "| figure | convoy | target | raw zenoh | ratio |" in out
    for row in ROWS:
        assert f"| {row}" in out, row
    data = json.loads(out_json.read_text())
    assert {"raw", "lockstep", "chain", "one_process", "latency", "rss_mib", "table"} <= set(data)
    assert data["lockstep"]["steps"] > 0 and data["raw"]["steps_per_s"] > 0
