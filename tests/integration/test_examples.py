"""Every script in examples/ runs, against real convoy processes where it needs a convoy."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import pytest
from agent_helpers import REPO, Procs, Watcher, run_grouped
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol.messages import Path as PathMsg

pytestmark = pytest.mark.integration

EXAMPLES = REPO / "examples"


def _example(name: str, *args: str, timeout: float = 60.0) -> str:
    res = run_grouped([sys.executable, str(EXAMPLES / name), *args], timeout)
    assert res.returncode == 0, f"{name} failed:\n{res.stdout}\n{res.stderr}"
    return res.stdout


def test_every_example_has_a_test() -> None:
    here = Path(__file__).read_text()
    for script in EXAMPLES.glob("*.py"):
        assert f'"{script.name}"' in here, f"examples/{script.name} is run by no test"


def test_track_in_process_prints_every_robots_metrics() -> None:
    out = _example("track_in_process.py", "--duration", "3", "--followers", "2")
    rows = {line.split()[0] for line in out.splitlines() if line.strip()}
    assert {"L", "F1", "F2"} <= rows, out


def test_send_path_and_watch_drives_a_running_convoy(tmp_path: Path) -> None:
    fleet = "example"
    w = Watcher(fleet)
    procs = Procs(tmp_path)
    net = ["--fleet", fleet, *w.connect_args()]
    try:
        procs.spawn("sim", "sim", "--robot", "L@0,0,90", *net)
        procs.spawn("L", "leader", "--id", "L", "--start", "0,0,90", *net)
        w.wait(lambda: "L" in w.alive_ids() and w.state("L") is not None, 30.0, "L up")
        out = _example(
            "send_path_and_watch.py", "--connect", w.endpoint, "--fleet", fleet,
            "--duration", "3",
        )  # fmt: skip
        assert re.search(r"^path \d+ accepted by L$", out, re.M), out
        assert re.search(r"^L: x [-+]\d\.\d{3} y [-+]\d\.\d{3} .*\(tracking\)$", out, re.M), out
        procs.check_running("sim", "L")
    finally:
        procs.close()
        w.close()


def test_a_custom_robot_is_driven_by_a_convoy_leader(tmp_path: Path) -> None:
    fleet = "custom"
    w = Watcher(fleet)
    procs = Procs(tmp_path)
    try:
        procs.spawn("L", "leader", "--id", "L", "--start", "0,0,90", "--fleet", fleet,
                    *w.connect_args())  # fmt: skip
        w.wait(lambda: "L" in w.alive_ids(), 30.0, "L up")
        # The path first: the robot's 12 s (600 of its own steps) then all go to the 5 s line,
        # however long the path took to be accepted on a loaded machine.
        station = GroundStation(w.bus, fleet, serve=False, streams=("status",))
        line = PathMsg(path_id=1, shape="line", size=1.0, speed=0.2)
        Operator.of(station).send_path("L", line, wait=15.0)
        robot = [sys.executable, str(EXAMPLES / "custom_robot.py"), "--connect", w.endpoint,
                 "--fleet", fleet, "--duration", "12"]  # fmt: skip
        assert procs.spawn_argv("robot", robot).wait(timeout=60) == 0
        out = procs.logs["robot"].read_text()
        m = re.search(r"robot L at x ([-+]\d+\.\d+) y ([-+]\d+\.\d+)", out)
        assert m, out
        # The line runs 1 m along the robot's heading (+y): the leader drove it to its end.
        x, y = float(m.group(1)), float(m.group(2))
        assert abs(x) < 0.1 and 0.9 < y < 1.1, (x, y)
    finally:
        procs.close()
        w.close()
