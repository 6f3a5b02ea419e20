"""The chaos soak's short version: random kills, freezes and e-stops of a convoy on a router, with
the safety rules checked all the time by an observer that shares no code with convoy
(benchmarks/chaos_soak.py; the full soak is its --duration 1200)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
from agent_helpers import REPO, run_grouped

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_a_short_chaos_soak_breaks_no_rule_and_every_fault_recovers(tmp_path: Path) -> None:
    out = tmp_path / "chaos.json"
    # Short: the agents' RSS is judged only past their warm-up, by the full soak.
    res = run_grouped(
        [sys.executable, str(REPO / "benchmarks" / "chaos_soak.py"), "--duration", "45",
         "--every", "5,8", "--seed", "1", "--json", str(out), "--log-dir", str(tmp_path)],
        timeout=120, grace=15,
    )  # fmt: skip
    assert out.exists(), f"no result:\n{res.stdout}\n{res.stderr}"
    result = json.loads(out.read_text())
    assert result["violations"] == [], json.dumps(result["violations"][:5], indent=1)
    assert res.returncode == 0, res.stderr
    faults = result["faults"]
    assert len(faults) >= 3, faults
    assert {f["kind"] for f in faults} >= {"kill", "freeze"}, faults
    assert all(f["recovered_in"] is not None for f in faults), faults
    # The observer heard the convoy throughout: commands, truth and statuses.
    assert min(result["messages_seen"].get(s, 0) for s in ("cmd", "truth", "status")) > 100
