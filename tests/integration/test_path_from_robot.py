"""``convoy ground path --from-robot`` starts the path where the leader is: after a restart far
from any path's default start, the operator sends one the leader accepts and drives from there."""

from __future__ import annotations

from pathlib import Path

import pytest
from agent_helpers import Procs, Watcher, run_convoy

pytestmark = pytest.mark.integration

FLEET = "fromrobot"


def test_a_path_from_the_robot_starts_where_the_leader_is(tmp_path: Path) -> None:
    w = Watcher(FLEET)
    procs = Procs(tmp_path)
    net = ["--fleet", FLEET, *w.connect_args()]
    try:
        procs.spawn("sim", "sim", "--robot", "L@2,1,0", *net)
        procs.spawn("L", "leader", "--id", "L", "--start", "2,1,0", "--no-bootstrap", *net)
        w.wait(lambda: w.state("L") is not None and w.last_truth("L") is not None, 30.0, "L up")
        line = ("--shape", "line", "--size", "0.4", "--speed", "0.2", "--leader", "L")
        # The default start, 0,0 heading 90: 2.24 m from the robot, so the leader refuses it.
        far = run_convoy("ground", "path", *line, "--wait", "10", *net, timeout=60)
        assert far.returncode != 0 and "starts 2.24 m from the robot" in far.stderr, far
        near = run_convoy("ground", "path", *line, "--from-robot", "--wait", "10", *net,
                          timeout=60)  # fmt: skip
        assert near.returncode == 0, near.stderr
        assert "accepted by L" in near.stdout
        # Driven from where it stood, along its own heading (+x), to the line's end: read from
        # the robot's own truth, however long a loaded machine takes to get it there.
        w.wait(
            lambda: (t := w.last_truth("L")) is not None and t.x > 2.35,
            90.0,
            "L near the line's end, 0.4 m along +x",
        )
        on_line = [r.message for r in w.truth["L"] if r.message.x > 2.0]
        assert max(abs(p.y - 1.0) for p in on_line) < 0.05, "left the line"
        end = w.last_truth("L")
        assert end is not None and end.x < 2.5, end
        procs.check_running("sim", "L")
    finally:
        procs.close()
        w.close()
