"""``convoy demo`` end to end: every process up, path delivered, metrics, clean shutdown."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import pid_gone, run_convoy, wait_until

pytestmark = pytest.mark.integration

#: The reasons a robot counts for a feedback it did not act on (no pose, no command for its step).
FEEDBACK_DROPS = ("superseded_feedback", "stale_feedback", "feedback_time_jump")


def _demo(tmp_path: Path, *flags: str, timeout: float = 120.0) -> dict[str, Any]:
    report = tmp_path / "demo.json"
    res = run_convoy(
        "demo", *flags, "--report", str(report), "--log-dir", str(tmp_path / "logs"),
        "--fleet", f"d{tmp_path.name[-8:].replace('_', '')}", timeout=timeout,
    )  # fmt: skip
    assert res.returncode == 0, f"demo failed:\n{res.stdout}\n{res.stderr}"
    # It says first what it runs, and at the end how to see the run.
    first = res.stdout.splitlines()[0]
    assert first.startswith("demo: ") and " m/s" in first and "simulation" in first, first
    assert f"convoy report {report}" in res.stdout and "--ui" in res.stdout, res.stdout[-500:]
    data: dict[str, Any] = json.loads(report.read_text())
    return data


def _track(tmp_path: Path, *flags: str) -> dict[str, Any]:
    report = tmp_path / "track.json"
    res = run_convoy("track", *flags, "--report", str(report), "--quiet", timeout=60.0)
    assert res.returncode == 0, res.stderr
    data: dict[str, Any] = json.loads(report.read_text())
    return data


def _assert_clean_exit(rep: dict[str, Any]) -> None:
    pids = rep["pids"]
    assert {"ground", "sim", "L"} <= set(pids)
    # Every child was reaped by the demo: no process, not even a zombie, is left.
    wait_until(lambda: all(pid_gone(p) for p in pids.values()), 5.0, f"pids {pids} gone")


@pytest.mark.slow
def test_lockstep_demo_three_followers_matches_track(tmp_path: Path) -> None:
    flags = ("--followers", "3", "--duration", "10")
    rep = _demo(tmp_path, "--lockstep", *flags)
    ref = _track(tmp_path, *flags)
    ids = {"L", "F1", "F2", "F3"}
    assert set(rep["pids"]) == ids | {"ground", "sim"}
    assert rep["final_states"] == dict.fromkeys(ids, "tracking")
    # Lockstep delivers every step to the ground station: the whole run is in the metrics.
    assert rep["steps"] >= 500
    for rid in ids:
        got, want = rep["robots"][rid], ref["robots"][rid]
        assert got["samples"] >= 500
        for metric in ("rms_position_m", "rms_lateral_m"):
            assert got[metric] == pytest.approx(want[metric], rel=0.10), (rid, metric)
            # In fact nearly identical: the same code in the same step order.
            assert got[metric] == pytest.approx(want[metric], rel=0.02, abs=5e-4), (rid, metric)
    assert rep["robots"]["L"]["rms_position_m"] < 0.1
    _assert_clean_exit(rep)


@pytest.mark.slow
def test_realtime_demo_ten_seconds_every_robot_tracking(tmp_path: Path) -> None:
    rep = _demo(tmp_path, "--duration", "10", "--followers", "2")
    assert rep["mode"] == "realtime"
    assert rep["final_states"] == {"L": "tracking", "F1": "tracking", "F2": "tracking"}
    # Each robot's last rejected counts (superseded feedback among them) are in the report.
    assert set(rep["final_rejected"]) == {"L", "F1", "F2"}
    # 500 control steps at 50 Hz. A step is missing from the metrics when a robot dropped its
    # feedback (a loop late for it on a loaded machine: the robot counts it, by reason) or when
    # best-effort state was lost on the way to the station: the first is the run's own count, so
    # only the second is bounded here, and no machine's speed decides.
    dropped = sum(
        n
        for counts in rep["final_rejected"].values()
        for why, n in counts.items()
        if why in FEEDBACK_DROPS
    )
    assert rep["steps"] + dropped >= 0.99 * 500 and rep["steps"] <= 500, (
        rep["steps"],
        rep["final_rejected"],
    )
    for rid in ("L", "F1", "F2"):
        assert rep["robots"][rid]["rms_position_m"] < 0.15, rid
    _assert_clean_exit(rep)


@pytest.mark.slow
def test_lockstep_chain_of_five_followers_in_five_processes(tmp_path: Path) -> None:
    rep = _demo(tmp_path, "--lockstep", "--followers", "5", "--duration", "4")
    ids = {"L", "F1", "F2", "F3", "F4", "F5"}
    assert set(rep["pids"]) == ids | {"ground", "sim"}
    assert len(set(rep["pids"].values())) == len(ids) + 2  # one process per robot
    assert rep["final_states"] == dict.fromkeys(ids, "tracking")
    assert rep["steps"] >= 200
    assert rep["robots"]["F5"]["follows"] == "F4"
    assert rep["robots"]["F5"]["rms_position_m"] < 0.1
    _assert_clean_exit(rep)


@pytest.mark.parametrize(
    ("duration", "want"),
    [
        # One step, at robot time 0: no follower has its predecessor's pose of that step yet.
        ("0.02", {"L": "tracking", "F1": "holding", "F2": "holding"}),
        # Half a simulated second is a few hundredths of a wall second, far inside the agents'
        # status period: the states must be those of the last step, not of the first moments.
        ("0.5", {"L": "tracking", "F1": "tracking", "F2": "tracking"}),
    ],
)
def test_lockstep_final_states_are_the_last_steps(
    tmp_path: Path, duration: str, want: dict[str, str]
) -> None:
    rep = _demo(tmp_path, "--lockstep", "--followers", "2", "--duration", duration)
    assert rep["final_states"] == want
    # The counts come from each robot's status after the closing e-stop: every robot has one.
    assert set(rep["final_rejected"]) == set(want)
    _assert_clean_exit(rep)


def _numbers(d: dict[str, Any], prefix: str = "") -> dict[str, float]:
    out: dict[str, float] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _numbers(v, f"{prefix}{k}.")
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[prefix + k] = float(v)
    return out


# Each noise profile, controller and topology meets each of the others' values at least once
# (two followers, so the two topologies differ); one case runs every agent in one process.
EQUAL_CASES = [
    ("ideal", "smc", "predecessor", False),
    ("ideal", "kanayama", "leader", False),
    ("realistic", "pursuit", "predecessor", False),
    ("realistic", "smc", "leader", True),
    ("paper", "kanayama", "predecessor", False),
    ("paper", "pursuit", "leader", False),
    ("paper", "smc", "predecessor", True),
]


@pytest.mark.slow
@pytest.mark.parametrize(("noise", "controller", "topology", "one_process"), EQUAL_CASES)
def test_lockstep_demo_equals_track(
    tmp_path: Path, noise: str, controller: str, topology: str, one_process: bool
) -> None:
    flags = ("--noise", noise, "--controller", controller, "--topology", topology,
             "--followers", "2", "--duration", "2", "--shape", "figure8")  # fmt: skip
    rep = _demo(tmp_path, "--lockstep", *flags, *(["--one-agent-process"] if one_process else []))
    ref = _track(tmp_path, *flags)
    got, want = _numbers(rep["robots"]), _numbers(ref["robots"])
    assert set(got) == set(want)
    assert want["L.samples"] == 100
    for name, value in want.items():
        assert got[name] == pytest.approx(value, rel=1e-9, abs=1e-15), name
