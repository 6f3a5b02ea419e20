"""One robot id, one agent: a second ``convoy leader --id L`` while L's agent is alive is refused
at start (exit 2, before it says anything on the bus), so its follower never sees two epochs; a
restart after ``kill -9`` is not refused (the killed agent's token goes within milliseconds)."""

from __future__ import annotations

from pathlib import Path

import pytest
from agent_helpers import Procs, Watcher, run_convoy, start_convoy, status_rejected

pytestmark = [pytest.mark.integration, pytest.mark.timeout(180)]


def test_a_second_agent_for_an_id_is_refused_and_a_restart_is_not(tmp_path: Path) -> None:
    watcher = Watcher("oneid")
    procs = Procs(tmp_path)
    try:
        start_convoy(procs, watcher, 1)
        watcher.wait(lambda: watcher.state("F1") == "tracking", 60, "F1 tracking")
        res = run_convoy(
            "leader", "--id", "L", "--fleet", "oneid", *watcher.connect_args(), "--no-bootstrap",
            timeout=60,
        )  # fmt: skip
        err = res.stderr.strip()
        assert res.returncode == 2, (res.returncode, err)
        assert "Traceback" not in err
        last = err.splitlines()[-1]
        assert "--id L" in last and "alive" in last, err
        # F1 never saw a second epoch on L's pose key, and tracks on.
        n = len(watcher.status["F1"])
        watcher.wait(lambda: len(watcher.status["F1"]) > n + 2, 10, "F1's next statuses")
        recent = watcher.status["F1"][n:]
        assert all(r.message.state == "tracking" for r in recent), [r.message for r in recent]
        assert status_rejected(watcher.status["F1"][-1]).get("epoch_conflict", 0) == 0
        procs.check_running("L", "F1")
        # kill -9 and restart: the new agent starts (and holds L's token) at once.
        procs.kill9("L")
        watcher.wait(lambda: "L" not in watcher.alive_ids(), 10, "the killed L's token to go")
        procs.spawn("L2", "leader", "--id", "L", "--fleet", "oneid", *watcher.connect_args())

        def back() -> bool:
            procs.check_running("L2")
            return watcher.alive_ids().get("L") == "leader"

        watcher.wait(back, 30, "the restarted L's token")
        assert "another agent" not in procs.log("L2")
    finally:
        procs.close()
        watcher.close()
