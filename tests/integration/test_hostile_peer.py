"""Strangers never evict or forge (issue 28, items 2 and 3), across real processes.

A simulator, a leader L and a long-running station (``convoy ground run``) on loopback Zenoh,
and a hostile peer (tests/integration/hostile_peer.py: raw zenoh-python and msgpack, no convoy
code) that in turn

(b) replays one genuine encoder payload 0.2 s after it was sent, then floods L's encoder key
    under made-up epochs and sources: L latches no fault, counts them, and sends no more
    commands than its robot's own feedback asks for;
(a) answers, on ``robot/L/status``, a path L refuses with an accepted ack, and claims
    ``tracking`` at 20 Hz: ``convoy ground path`` does not report it accepted, the station does
    not serve it, and after an e-stop ``convoy ground status`` does not show L tracking;
(c) floods statuses and paths of 3,000 made-up ids: L stays in ``convoy ground status`` and the
    station still serves L's accepted path.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import Procs, Watcher, run_convoy
from convoy.protocol import keys
from convoy.protocol.bus import Subscription
from convoy.protocol.messages import Path as PathMsg
from convoy.protocol.messages import WheelCommand

pytestmark = pytest.mark.integration

FLEET = "strangers"
PEER = Path(__file__).with_name("hostile_peer.py")


def _peer(procs: Procs, w: Watcher, name: str, mode: str, *extra: str) -> None:
    argv = [sys.executable, str(PEER), mode, "--connect", w.endpoint, "--fleet", FLEET, *extra]
    procs.spawn_argv(name, argv)
    w.wait(lambda: "ready" in procs.log(name), 30.0, f"the hostile peer ({mode}) ready")


def _status_rows(net: list[str]) -> dict[str, dict[str, Any]]:
    done = run_convoy("ground", "status", "--json", "--wait", "2", *net)
    assert done.returncode == 0, done.stderr
    return {r["id"]: r for r in json.loads(done.stdout)}


def _served_path_id(w: Watcher) -> list[int]:
    return [r.message.path_id for r in w.bus.get(keys.path_key(FLEET, "L"), PathMsg, timeout=2.0)]


def test_a_hostile_peer_neither_faults_nor_forges_nor_evicts(tmp_path: Path) -> None:
    w = Watcher(FLEET)
    procs = Procs(tmp_path)
    net = ["--fleet", FLEET, *w.connect_args()]
    cmds: Subscription[WheelCommand] = w.bus.subscribe(
        keys.cmd_key(FLEET, "L"), WheelCommand, mode="queue", maxlen=100_000
    )
    try:
        procs.spawn("ground", "ground", "run", *net)
        procs.spawn("sim", "sim", "--robot", "L@0,0,90", *net)
        procs.spawn("L", "leader", "--id", "L", "--start", "0,0,90", *net)
        w.wait(lambda: {"L", "ground", "sim"} <= set(w.alive_ids()), 30.0, "processes alive")
        w.wait(lambda: w.state("L") is not None, 30.0, "a status from L")
        good = run_convoy(
            "ground", "path", "--shape", "circle", "--size", "0.5", "--speed", "0.15",
            "--repetitions", "20", "--wait", "15", *net,
        )  # fmt: skip
        assert good.returncode == 0 and "accepted by L" in good.stdout, good.stdout + good.stderr
        w.wait(lambda: w.state("L") == "tracking", 30.0, "L tracking")
        w.wait(lambda: len(_served_path_id(w)) == 1, 30.0, "the station serving L's path")
        accepted = _served_path_id(w)[0]

        # (b) a replayed payload and a stranger's feedback flood
        since = time.time_ns()
        cmds.drain()
        _peer(procs, w, "replay", "replay")
        w.wait(lambda: "replayed 6 flooded 2000" in procs.log("replay"), 30.0, "the replay")

        def counted() -> bool:
            st = w.status.get("L", [])
            rej = dict(st[-1].message.rejected) if st else {}
            return rej.get("feedback_replay", 0) >= 1 and rej.get("feedback_other_sender", 0) > 0

        def states() -> list[str]:
            return [r.message.state for r in w.status["L"] if r.recv_ns >= since]

        w.wait(lambda: counted() or "fault" in states(), 15.0, "L's status after the replay")
        later = time.time_ns()
        assert "fault" not in states(), states()
        assert w.state("L") == "tracking"
        # One command per step of the robot's own feedback: the sim's truth counts its steps.
        steps = len(
            [r for r in w.truth.get("L", []) if since <= r.message.header.stamp_ns <= later]
        )
        sent = len([r for r in cmds.drain() if since <= r.message.header.stamp_ns <= later])
        assert sent <= steps + 5, (sent, steps)

        # (a) a forged accepted ack for a path L refuses, and a forged "tracking"
        real = w.status["L"][-1].message.header.epoch

        def real_state() -> str:
            mine = [r for r in w.status["L"] if r.message.header.epoch == real]
            return mine[-1].message.state

        _peer(procs, w, "forge", "forge-ack")
        far = run_convoy(
            "ground", "path", "--shape", "line", "--size", "1", "--speed", "0.2",
            "--start", "5,5,90", "--wait", "5", *net,
        )  # fmt: skip
        assert far.returncode != 0, far.stdout
        assert "accepted" not in far.stdout, far.stdout
        assert _served_path_id(w) == [accepted]
        stop = run_convoy("ground", "estop", "--reason", "test", *net)
        assert stop.returncode == 0, stop.stderr
        w.wait(lambda: real_state() == "stopped", 15.0, "L stopped")
        rows = _status_rows(net)
        assert rows["L"]["state"] in ("stopped", "conflict"), rows["L"]
        procs.stop("forge")

        # (c) 3,000 made-up ids
        _peer(procs, w, "flood", "flood-ids", "--ids", "3000")
        w.wait(lambda: "X2999" in w.status, 60.0, "a whole round of the flood")
        rows = _status_rows(net)
        assert rows["L"]["state"] == "stopped", rows["L"]
        assert rows["sim"]["reported_state"] is not None, rows["sim"]
        assert not any(rid.startswith("X") for rid in rows), sorted(rows)[:5]
        assert _served_path_id(w) == [accepted]
        procs.check_running("ground", "sim", "L", "flood")
    finally:
        procs.close()
        w.bus.close()
