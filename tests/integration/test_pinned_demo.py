"""Performance work must not change results: a seeded lockstep ``convoy demo`` (1 leader + 3
followers, one process each) reports the same metrics as before the optimisations, to 1e-9
relative (issue 12; the ``convoy track`` cases are pinned in tests/unit/test_pinned_metrics.py).

Re-capture only for an intended change of behaviour, and say so in the commit:

    .venv/bin/python tests/integration/test_pinned_demo.py --write
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import tempfile
from pathlib import Path
from typing import Any

import pytest

DATA = Path(__file__).parents[1] / "unit" / "data" / "pinned_metrics.json"
FLAGS = ("--lockstep", "--followers", "3", "--duration", "6", "--seed", "0")
REL = 1e-9
ABS = 1e-15

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def figures(report: dict[str, Any]) -> dict[str, Any]:
    plotted = {k: report[k] for k in ("reference", "trails")}
    digest = hashlib.sha256(json.dumps(plotted, sort_keys=True).encode()).hexdigest()
    return {"robots": report["robots"], "steps": report["steps"], "plotted_sha256": digest}


def close(got: Any, want: Any) -> bool:
    if isinstance(want, dict):
        return (
            isinstance(got, dict)
            and set(got) == set(want)
            and all(close(got[k], want[k]) for k in want)
        )
    if isinstance(want, float):
        if math.isnan(want):
            return isinstance(got, float) and math.isnan(got)
        return isinstance(got, (int, float)) and abs(got - want) <= max(ABS, REL * abs(want))
    return bool(got == want)


def run(tmp: Path) -> dict[str, Any]:
    from agent_helpers import run_convoy

    report = tmp / "demo.json"
    res = run_convoy(
        "demo", *FLAGS, "--report", str(report), "--log-dir", str(tmp / "logs"), "--quiet",
        "--fleet", f"pin{tmp.name[-8:].replace('_', '')}", timeout=120.0,
    )  # fmt: skip
    assert res.returncode == 0, f"demo failed:\n{res.stdout}\n{res.stderr}"
    rep: dict[str, Any] = json.loads(report.read_text())
    return figures(rep)


def test_lockstep_demo_metrics_unchanged(tmp_path: Path) -> None:
    want = json.loads(DATA.read_text())["demo"]
    got = run(tmp_path)
    assert got["steps"] == want["steps"]
    for rid, metrics in want["robots"].items():
        for key, value in metrics.items():
            assert close(got["robots"][rid][key], value), (rid, key, got["robots"][rid][key], value)
    assert got["plotted_sha256"] == want["plotted_sha256"]


def test_close_catches_a_change() -> None:
    assert close({"a": 1.0 + 1e-12}, {"a": 1.0})
    assert not close({"a": 1.0 + 1e-8}, {"a": 1.0})


if __name__ == "__main__" and "--write" in sys.argv:
    sys.path.insert(0, str(Path(__file__).parent))
    data = json.loads(DATA.read_text())
    with tempfile.TemporaryDirectory() as d:
        data["demo"] = run(Path(d))
    DATA.write_text(json.dumps(data, indent=1, sort_keys=True) + "\n")
    print(f"wrote {DATA}")
