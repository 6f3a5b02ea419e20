"""``convoy launch`` with deploy/fleet.example.toml on loopback: three "machines", one router."""

from __future__ import annotations

import re
import signal
import socket
import time
from pathlib import Path

import pytest
from agent_helpers import REPO, Procs, Watcher, pid_gone, run_convoy, wait_until
from convoy.protocol.config import free_port

pytestmark = pytest.mark.integration

FLEET = str(REPO / "deploy" / "fleet.example.toml")


def _listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _vars(port: int, robot_ports: tuple[int, int] = (7448, 7449)) -> list[str]:
    """The base's router on ``port``; each robot's own router on its own loopback port (one
    machine here, so they cannot share the example's 7448)."""
    ep = f"tcp/127.0.0.1:{port}"
    out = ["--var", f"ROUTER={ep}", "--var", f"ROUTER_LISTEN={ep}"]
    for i, p in enumerate(robot_ports, start=1):
        out += ["--var", f"ROBOT{i}_ROUTER=tcp/127.0.0.1:{p}"]
    return out


@pytest.mark.slow
def test_launch_example_fleet_on_loopback_tracks(tmp_path: Path) -> None:
    port = free_port()
    robots = (free_port(), free_port())
    endpoint = f"tcp/127.0.0.1:{port}"
    procs = Procs(tmp_path)
    watcher: Watcher | None = None
    try:
        for host in ("base", "robot-1", "robot-2"):
            procs.spawn(
                host, "launch", FLEET, "--host", host, *_vars(port, robots),
                "--log-dir", str(tmp_path / "logs"), "--duration", "120",
            )  # fmt: skip
        wait_until(lambda: _listening(port), 20.0, "the router to listen")
        watcher = Watcher("yard", client_of=endpoint)
        w = watcher
        w.wait(lambda: {"L", "F1", "ground"} <= set(w.alive_ids()), 30.0, "L, F1, ground alive")
        res = run_convoy(
            "ground", "path", "--fleet", "yard", "--mode", "client", "--connect", endpoint,
            "--size", "1.0", "--speed", "0.2", "--wait", "10", timeout=30,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert "accepted by L" in res.stdout
        since = time.time_ns()
        w.wait(
            lambda: all(w.state(r) == "tracking" and w.moving(r, since) for r in ("L", "F1")),
            15.0,
            "L and F1 tracking",
        )
        assert w.status["F1"][-1].message.follows == "L"
        # SIGTERM ends a launcher as --duration does (a fixed duration raced a loaded machine's
        # start-up): it stops its agents first and exits 0.
        for name in procs.procs:
            procs.signal(name, signal.SIGTERM)
        for name, proc in procs.procs.items():
            assert proc.wait(timeout=30) == 0, procs.log(name)
        # Clients that start before the router exit and are restarted by the on-failure policy,
        # so an agent may have several pids; every one of them must be gone.
        log = "".join(procs.log(n) for n in procs.procs)
        runs = re.findall(r"started (\S+) \((\w+)\) pid (\d+)", log)
        names = {n for n, _, _ in runs}
        assert names == {"router", "robot-router", "ground", "driver-L", "driver-F1", "L", "F1"}, (
            log
        )
        started = [int(p) for _, _, p in runs]
        wait_until(lambda: all(pid_gone(p) for p in started), 10.0, "every agent gone")
    finally:
        procs.close()
        if watcher is not None:
            watcher.close()


def test_launch_dry_run_prints_each_agents_command() -> None:
    res = run_convoy("launch", FLEET, "--host", "robot-2", *_vars(7447), "--dry-run")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 3
    # The robot's own router first, up to the base; its driver and agent talk through it.
    assert lines[0].startswith("convoy router --connect tcp/127.0.0.1:7447")
    assert "--listen tcp/127.0.0.1:7449" in lines[0] and "robot-router.json5" in lines[0]
    assert lines[1].startswith("convoy sim --fleet yard --mode client")
    assert "--connect tcp/127.0.0.1:7449" in lines[1] and "--robot F1@0,-0.3,90" in lines[1]
    assert "convoy follower" in lines[2] and "--follow L" in lines[2] and "--gap 0.3" in lines[2]
    assert "--connect tcp/127.0.0.1:7449" in lines[2]


def test_launch_unknown_host_refused() -> None:
    res = run_convoy("launch", FLEET, "--host", "nowhere", "--dry-run")
    assert res.returncode == 2
    assert "no host 'nowhere'" in res.stderr and "robot-1" in res.stderr


@pytest.mark.parametrize(
    ("patch", "needle"),
    [
        (("gap = 0.30", "gap = -1"), "'gap' must be a positive"),
        (("seed = 2", "seed = 2\n  speed = 3"), "unknown field(s) ['speed']"),
        (('role = "leader"', 'role = "pilot"'), "'role' must be one of"),
    ],
)
def test_launch_bad_fleet_field_names_file_and_entry(
    tmp_path: Path, patch: tuple[str, str], needle: str
) -> None:
    text = Path(FLEET).read_text()
    assert patch[0] in text
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace(patch[0], patch[1], 1))
    res = run_convoy("launch", str(bad), "--host", "base", "--dry-run")
    assert res.returncode == 2
    assert str(bad) in res.stderr and "agent #" in res.stderr, res.stderr
    assert needle in res.stderr, res.stderr
