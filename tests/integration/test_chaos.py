"""The chaos soak's short version: random kills, freezes, e-stops and loss bursts on a convoy
spread over network namespaces, with the safety rules checked all the time by an observer that
shares no code with convoy (benchmarks/chaos_soak.py; the full soak is its --duration 1200)."""

from __future__ import annotations

import json
import os
import secrets
import sys
from pathlib import Path

import pytest
from agent_helpers import REPO, run_grouped
from netns import remove_lab, unavailable_reason

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_a_short_chaos_soak_breaks_no_rule_and_every_fault_recovers(tmp_path: Path) -> None:
    why_not = unavailable_reason()
    if why_not is not None:
        pytest.skip(f"the soak's loss bursts need network namespaces: {why_not}")
    out = tmp_path / "chaos.json"
    tag = f"cvs{os.getpid() % 100000}{secrets.token_hex(2)}"
    # Seed 297 in 45 s: a loss burst on the leader's link, a router kill and a station freeze.
    # Short: the agents' RSS is judged only past their warm-up, by the full soak.
    try:
        res = run_grouped(
            [sys.executable, str(REPO / "benchmarks" / "chaos_soak.py"), "--duration", "45",
             "--every", "5,8", "--seed", "297", "--netns", "on", "--lab-tag", tag,
             "--json", str(out), "--log-dir", str(tmp_path)],
            timeout=120, grace=15,
        )  # fmt: skip
    finally:
        # The soak removes its namespaces itself; these are what a killed soak left.
        left = remove_lab(tag)
    assert left == [], f"the soak left namespaces behind: {left}"
    assert out.exists(), f"no result:\n{res.stdout}\n{res.stderr}"
    result = json.loads(out.read_text())
    assert result["violations"] == [], json.dumps(result["violations"][:5], indent=1)
    assert res.returncode == 0, res.stderr
    faults = result["faults"]
    assert len(faults) >= 3, faults
    assert {f["kind"] for f in faults} >= {"kill", "freeze", "loss"}, faults
    burst = next(f for f in faults if f["kind"] == "loss")
    assert burst["target"].startswith("link:") and 0 < burst["loss"] < 1, burst
    assert all(f["recovered_in"] is not None for f in faults), faults
    # The observer heard the convoy throughout: commands, feedback, truth and statuses.
    seen = result["messages_seen"]
    assert min(seen.get(s, 0) for s in ("cmd", "encoder", "truth", "status")) > 100, seen
