"""A convoy across four hosts (network namespaces), the short version of
benchmarks/scale_hosts.py: 4 hosts x 2 robots, each host with its router, its simulator and one
``convoy agents``, the chain crossing every host boundary, the station on the base.

One run of the script at niceness -10 (one lab of namespaces and routers for both phases):

1. 15 s of simulated time at 20 Hz: the station records nearly every control step with every
   robot's truth and pose, and every robot is tracking near the end (the 99 % target is the
   benchmark's figure, on an otherwise idle machine: docs/scale.md; here the machine may be
   running anything, and a loop woken late skips a real-time step);
2. host 2 cut off its link for 3 s while the convoy tracks: host 1's robots keep tracking and
   moving (their statuses and truth still reach the base), nothing of host 2 is heard and its
   robots stand, host 3's first robot (its predecessor is across the cut) holds and every robot
   after it stops behind it; after the heal the robots that lost their predecessor have latched
   their holds, and one resume naming the latches brings every robot back to tracking.
"""

from __future__ import annotations

import json
import subprocess
import sys
from typing import Any

import pytest
from agent_helpers import REPO, run_grouped
from netns import unavailable_reason

_WHY = unavailable_reason()
pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(_WHY is not None, reason=f"network namespaces unusable: {_WHY}"),
]


@pytest.fixture(scope="module")
def figures(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("scale")
    argv = [sys.executable, str(REPO / "benchmarks" / "scale_hosts.py")]
    argv += ["--hosts", "4", "--per-host", "2", "--control-dt", "0.05", "--duration", "15"]
    argv += ["--partition", "--cut-host", "2", "--json", str(out / "figures.json")]
    # Ahead of the machine's other work, as on machines of their own: the four hosts share two
    # cores with whatever else runs, and a loop woken late skips a step (docs/scale.md).
    argv += ["--nice", "-10", "--keep-logs", str(out / "logs")]
    done = run_grouped(argv, timeout=240.0, grace=20.0)
    assert done.returncode == 0, f"{done.stdout[-3000:]}\n{done.stderr[-5000:]}"
    print(done.stdout)
    result: dict[str, Any] = json.loads((out / "figures.json").read_text())
    return result


def test_four_hosts_deliver_nearly_every_step_at_20_hz(figures: dict[str, Any]) -> None:
    (run,) = figures["delivery"]
    assert run["robots"] == 8 and run["hosts"] == 4, run
    assert run["delivered"] >= 0.9, run
    assert run["not_tracking_at_end"] == {}, run


def test_a_partitioned_host_holds_only_itself_and_its_successors(figures: dict[str, Any]) -> None:
    part = figures["partition"]
    assert part["robots_before"] == 2 and part["robots_after"] == 4, part
    # The cut is real: nothing of host 2 reached the base while it lasted.
    assert part["cut_host_statuses_during_cut"] == 0, part
    # Upstream of the cut: heard all along, tracking all along, still driving at its end.
    assert part["before_states_during_cut"] == ["tracking"], part
    assert part["before_silent_during_cut"] == [], part
    assert all(part["before_moving_last_s_of_cut"].values()), part
    # The cut host's robots stood (at 0.2 m/s they would have covered 0.6 m in the 3 s).
    assert all(m < 0.3 for m in part["cut_host_travel_during_cut_m"].values()), part
    # Downstream: the robot whose predecessor is across the cut holds; every robot after it
    # has stopped behind it by the end of the cut.
    assert set(part["first_after_holding_within_s"]) == {"F4"}, part
    assert all(v < 0.01 for v in part["after_peak_speed_last_half_s_of_cut"].values()), part


def test_the_held_robots_latch_and_rejoin_after_one_resume(figures: dict[str, Any]) -> None:
    part = figures["partition"]
    # Host 2's first robot and host 3's: each one's predecessor was across the cut.
    assert {"F2", "F4"} <= set(part["latched_after_heal"]), part
    assert "L" not in part["latched_after_heal"], part
    assert part["resume_cleared"], part
    assert part["rejoin_after_resume_s"] < 15.0, part


def test_no_namespace_of_the_lab_is_left(figures: dict[str, Any]) -> None:
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=20)
    assert listed.returncode == 0, listed.stderr
    ours = [line for line in listed.stdout.splitlines() if line.startswith(f"{figures['lab']}-")]
    assert ours == [], ours
