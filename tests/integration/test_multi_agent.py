"""``convoy agents``: a chain's agents in one process reproduce ``convoy track`` in lockstep."""

from __future__ import annotations

import json
import signal
import subprocess
from pathlib import Path
from typing import Any

import pytest
from convoy.agents.runtime.processes import convoy_command
from convoy.agents.tools.track import RunSetup, run_track
from convoy.protocol.config import free_port
from helpers import Processes, run_grouped, wait_for

pytestmark = pytest.mark.integration

FLEET = "multi"
DURATION = 6.0


def _start(procs: Processes, name: str, args: list[str]) -> subprocess.Popen[bytes]:
    return procs.spawn(name, *args, "--fleet", FLEET)


def _send_path(net: list[str]) -> None:
    """``convoy ground path`` to the leader L; it returns once L has acknowledged the path."""
    path = run_grouped(
        convoy_command(["ground", "path", *net, "--fleet", FLEET, "--leader", "L", "--wait", "30"]),
        timeout=60,
    )
    assert path.returncode == 0, path.stderr


def test_one_process_hosting_a_chain_matches_track(tmp_path: Path, processes: Processes) -> None:
    port = free_port()
    here = f"tcp/127.0.0.1:{port}"
    net = ["--connect", here, "--listen", "tcp/127.0.0.1:0"]
    layout = ["L", "F1:L:0.3", "F2:F1:0.3", "F3:F2:0.3"]
    poses = ["0,0,90", "0,-0.3,90", "0,-0.6,90", "0,-0.9,90"]
    report = tmp_path / "report.json"
    ground = ["ground", "run", "--listen", here, "--report", str(report)]
    for r in layout:
        ground += ["--robot", r]
    _start(processes, "ground", ground)
    host = ["agents", *net, "--lockstep"]
    for r, p in zip(layout, poses, strict=True):
        ident = r.split(":")[0] + (":" + r.split(":")[1] if ":" in r else "")
        host += ["--robot", f"{ident}@{p}"]
    agents = _start(processes, "agents", host)
    _send_path(net)
    sim = ["sim", *net, "--lockstep", "--duration", str(DURATION)]
    for r, p in zip(layout, poses, strict=True):
        sim += ["--robot", f"{r.split(':')[0]}@{p}"]
    simp = _start(processes, "sim", sim)
    assert simp.wait(timeout=120) == 0, processes.log("sim")
    assert agents.poll() is None, "the agents host died"
    processes.signal("ground", signal.SIGTERM)  # the station writes its report on the way out
    assert processes.procs["ground"].wait(timeout=30) == 0
    got = json.loads(report.read_text())
    assert got["steps"] == int(DURATION / 0.02)  # exactly the run's steps, as in convoy track
    want = run_track(RunSetup(followers=3, duration=DURATION)).report
    for rid in ("L", "F1", "F2", "F3"):
        for key in ("rms_position_m", "rms_lateral_m"):
            a, b = got["robots"][rid][key], want["robots"][rid][key]
            assert abs(a - b) <= 0.1 * b + 1e-4, (rid, key, a, b)


def _lockstep_demo(tmp_path: Path, *flags: str) -> dict[str, Any]:
    """A 3 s lockstep demo of a leader and two followers; its report."""
    report = tmp_path / "r.json"
    res = run_grouped(
        convoy_command(["demo", "--lockstep", *flags,
         "--followers", "2", "--duration", "3", "--report", str(report), "--quiet",
         "--log-dir", str(tmp_path / "logs")]),
        timeout=180, grace=10,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    got: dict[str, Any] = json.loads(report.read_text())
    return got


def test_demo_with_one_agent_process_matches_track(tmp_path: Path) -> None:
    got = _lockstep_demo(tmp_path, "--one-agent-process")
    assert set(got["pids"]) == {"ground", "agents", "sim"}
    for pid in got["pids"].values():
        assert not Path(f"/proc/{pid}").exists(), f"process {pid} left behind"
    want = run_track(RunSetup(followers=2, duration=3.0)).report
    for rid in ("L", "F1", "F2"):
        a, b = got["robots"][rid]["rms_lateral_m"], want["robots"][rid]["rms_lateral_m"]
        assert abs(a - b) <= 0.1 * b + 1e-4, (rid, a, b)


def test_demo_in_two_agent_processes_splits_the_chain_and_matches_track(tmp_path: Path) -> None:
    got = _lockstep_demo(tmp_path, "--agent-processes", "2")
    assert set(got["pids"]) == {"ground", "agents1", "agents2", "sim"}
    # L and F1 in the first, F2 in the second (host_groups): F2 follows F1 across processes
    want = run_track(RunSetup(followers=2, duration=3.0)).report
    for rid in ("L", "F1", "F2"):
        a, b = got["robots"][rid]["rms_lateral_m"], want["robots"][rid]["rms_lateral_m"]
        assert abs(a - b) <= 0.1 * b + 1e-4, (rid, a, b)


@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--agent-processes", "5"], "more processes than the 3 robots"),
        (["--agent-processes", "2", "--one-agent-process"], "give one of them"),
        (["--agent-processes", "x"], "--agent-processes must be a whole number"),
    ],
)
def test_demo_refuses_a_bad_agent_process_count_before_starting(
    tmp_path: Path, flags: list[str], says: str
) -> None:
    res = run_grouped(
        convoy_command(["demo", "--lockstep", "--followers", "2",
         "--duration", "1", "--quiet", "--log-dir", str(tmp_path / "logs"), *flags]),
        timeout=60, grace=10,
    )  # fmt: skip
    assert res.returncode != 0 and says in res.stderr, res.stderr
    assert not (tmp_path / "logs").exists() or not list((tmp_path / "logs").iterdir())


def test_a_real_time_host_records_its_corked_steps_and_holds_when_the_feedback_stops(
    tmp_path: Path, processes: Processes
) -> None:
    """In real time the host corks each pass (STATE puts leave together): the station still
    records the run's steps from every robot. When the simulator stops, nothing arrives for the
    hosted agents, and the host's sweep alone must spin them into holding (no feedback)."""
    from convoy.protocol import keys
    from convoy.protocol.config import loopback_peer
    from convoy.protocol.messages import Status
    from convoy.protocol.zenoh_bus import open_bus

    port = free_port()
    here = f"tcp/127.0.0.1:{port}"
    net = ["--connect", here, "--listen", "tcp/127.0.0.1:0"]
    layout = ["L", "F1:L:0.3", "F2:F1:0.3"]
    poses = ["0,0,90", "0,-0.3,90", "0,-0.6,90"]
    report = tmp_path / "report.json"
    ground = ["ground", "run", "--listen", here, "--report", str(report)]
    for r in layout:
        ground += ["--robot", r]
    _start(processes, "ground", ground)
    host = ["agents", *net]
    for r, p in zip(layout, poses, strict=True):
        host += ["--robot", f"{r}@{p}"]
    agents = _start(processes, "agents", host)
    _send_path(net)
    duration = 4.0
    with open_bus(loopback_peer(None, [port]), "watcher") as bus:
        statuses = bus.subscribe(keys.status_key(FLEET, keys.ANY), Status, mode="queue")
        state: dict[str, Status] = {}

        def all_say(want: str, detail: str = "") -> bool:
            for rec in statuses.drain():
                state[rec.key.split("/")[-2]] = rec.message
            return all(
                rid in state and state[rid].state == want and detail in state[rid].detail
                for rid in ("L", "F1", "F2")
            )

        sim = ["sim", *net, "--duration", str(duration)]
        for r, p in zip(layout, poses, strict=True):
            sim += ["--robot", f"{r.split(':')[0]}@{p}"]
        simp = _start(processes, "sim", sim)
        wait_for(bus, lambda: all_say("tracking"), 60.0, f"every hosted robot tracking: {state}")
        assert simp.wait(timeout=120) == 0, processes.log("sim")
        wait_for(
            bus,
            lambda: all_say("holding", "no feedback"),
            15.0,
            f"every hosted robot holding without feedback: {state}",
        )
    assert agents.poll() is None, "the agents host died"
    processes.signal("ground", signal.SIGTERM)  # the station writes its report on the way out
    assert processes.procs["ground"].wait(timeout=30) == 0
    got = json.loads(report.read_text())
    # Real time on a shared machine: a late pass can lose a step (each robot counts the feedback
    # it dropped, by reason, in its status), but held puts must all go: every step no robot says
    # it dropped is recorded, but for a rare best-effort loss on the way.
    steps = round(duration / 0.02)
    drops = ("superseded_feedback", "stale_feedback", "feedback_time_jump")
    dropped = sum(n for st in state.values() for why, n in st.rejected.items() if why in drops)
    assert 0.99 * steps <= got["steps"] + dropped and got["steps"] <= steps, (got["steps"], state)
