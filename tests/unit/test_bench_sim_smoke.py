"""benchmarks/bench_sim.py runs end to end (``--quick``); its figures are not asserted."""

from __future__ import annotations

import runpy
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "benchmarks" / "bench_sim.py"


def test_bench_sim_quick_runs(capsys: pytest.CaptureFixture[str]) -> None:
    main = runpy.run_path(str(BENCH))["main"]
    assert main(["--quick"]) == 0
    out = capsys.readouterr().out
    assert "N= 10000" in out and "ratio world(N=10000) / plain" in out
