"""A relative sensor over the wire: in a lockstep demo the simulator publishes each follower's
measurements of its predecessor on ``robot/<id>/relative`` and the followers' agents fuse them,
with the same figures as ``convoy track --relative`` to 1e-9."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import run_convoy

pytestmark = pytest.mark.integration


def _numbers(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _numbers(v, f"{prefix}{k}.")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[prefix + k] = float(v)
    return out


def _run(tmp_path: Path, command: str, *flags: str) -> dict[str, Any]:
    report = tmp_path / f"{command}-{len(flags)}.json"
    extra = ["--log-dir", str(tmp_path / "logs"), "--fleet", f"r{tmp_path.name[-8:]}"]
    res = run_convoy(
        command,
        *flags,
        "--report",
        str(report),
        *(extra if command == "demo" else ["--quiet"]),
        timeout=180.0,
    )
    assert res.returncode == 0, f"{command} failed:\n{res.stdout}\n{res.stderr}"
    data: dict[str, Any] = json.loads(report.read_text())
    return data


@pytest.mark.slow
@pytest.mark.parametrize("sensor", ["camera", "lidar"])
def test_lockstep_demo_with_a_relative_sensor_equals_track(tmp_path: Path, sensor: str) -> None:
    flags = ("--followers", "2", "--duration", "6", "--relative", sensor, "--seed", "3")
    rep = _run(tmp_path, "demo", "--lockstep", *flags)
    ref = _run(tmp_path, "track", *flags)
    got, want = _numbers(rep["robots"]), _numbers(ref["robots"])
    assert set(got) == set(want) and want["L.samples"] == 300
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-9, abs=1e-15), name
    # The sensor was on: without it the followers' figures differ.
    blind = _numbers(_run(tmp_path, "track", *flags[:-4], "--seed", "3")["robots"])
    assert blind["F1.rms_lateral_m"] != pytest.approx(want["F1.rms_lateral_m"], rel=1e-3)
    assert ref["relative"]["F1"]["delivered"] > 0
    # The demo's report gives each follower's spacing beside the desired one, the same as the
    # report command reads from track's trails.
    from convoy.agents.tools.report import spacing

    assert set(rep["spacing"]) == {"F1", "F2"}
    for rid, sp in spacing(ref).items():
        for key, value in sp.items():
            assert rep["spacing"][rid][key] == pytest.approx(value, abs=1e-9), (rid, key)
        assert sp["desired_m"] == pytest.approx(0.30, abs=1e-4)
