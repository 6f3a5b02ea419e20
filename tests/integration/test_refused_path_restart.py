"""A path the leader refused never drives it, not even after a restart: the station serves only
what its leader accepted, and a restarted leader checks a served path's start as a live one.

The path comes from the operator's page (``convoy ground ui``), the way it came in the field: a
line whose start is 7 m from the robot. The leader is killed -9 and restarted with its bootstrap,
as ``convoy launch`` would restart it, and the simulated robot is watched for several seconds of
its own time.
"""

from __future__ import annotations

import json
import math
import re
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import Procs, Watcher, pose_arg
from convoy.protocol import keys
from convoy.protocol.messages import Path as PathMsg

pytestmark = pytest.mark.integration

FLEET = "refused"
#: Robot time the restarted leader is watched for (s): the refused path drove it 1.98 m in 15 s,
#: with wheels at 7 rad/s after a few seconds.
WATCH = 4.0


def _post(url: str, body: dict[str, Any]) -> tuple[int, dict[str, Any]]:
    req = urllib.request.Request(
        url,
        data=json.dumps(body).encode(),
        method="POST",
        headers={"Content-Type": "application/json"},
    )
    try:
        with urllib.request.urlopen(req, timeout=15) as resp:
            return resp.status, json.loads(resp.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def _page_url(procs: Procs, w: Watcher) -> str:
    found: list[str] = []

    def up() -> bool:
        m = re.search(r"^convoy ui: (\S+)", procs.log("ground"), re.M)
        if m:
            found.append(m.group(1))
        return bool(found)

    w.wait(up, 30.0, "the station's page")
    return found[0].split("?")[0].rstrip("/") + "/"


def test_a_path_refused_from_the_page_does_not_drive_a_restarted_leader(tmp_path: Path) -> None:
    w = Watcher(FLEET)
    procs = Procs(tmp_path)
    net = ["--fleet", FLEET, *w.connect_args()]
    start = pose_arg((0.0, 0.0, 90.0))
    try:
        procs.spawn("ground", "ground", "ui", "--http", "127.0.0.1:0", "--leader", "L", *net)
        procs.spawn("sim", "sim", "--robot", f"L@{start}", *net)
        procs.spawn("L", "leader", "--id", "L", "--start", start, *net)
        w.wait(lambda: {"L", "ground"} <= set(w.alive_ids()), 30.0, "station and leader alive")
        w.wait(lambda: w.state("L") is not None, 30.0, "a status from L")
        url = _page_url(procs, w)

        far = {"shape": "line", "size": 1.0, "speed": 0.2, "start": [5.0, 5.0, math.pi / 2]}
        code, reply = _post(url + "api/path", far)
        assert code == 409, reply
        assert "7.07 m from the robot" in json.dumps(reply), reply

        # Nothing is served for L: the refused path was never remembered.
        served = w.bus.get(keys.path_key(FLEET, "L"), PathMsg, timeout=1.0)
        assert served == [], [r.message for r in served]

        first_pid = procs.procs["L"].pid
        procs.kill9("L")
        w.wait(lambda: "L" not in w.alive_ids(), 10.0, "L's token gone")
        procs.spawn("L", "leader", "--id", "L", "--start", start, *net)
        assert procs.procs["L"].pid != first_pid
        w.wait(lambda: "L" in w.alive_ids(), 30.0, "the restarted L alive")
        w.poll()
        t0 = w.last_truth("L")
        assert t0 is not None
        # Watched in the robot's own time, from the restart on.
        w.wait(
            lambda: (t := w.last_truth("L")) is not None and t.robot_time >= t0.robot_time + WATCH,
            WATCH * 10 + 30.0,
            f"{WATCH} s of the robot's time after the restart",
        )
        after = [r.message for r in w.truth["L"] if r.message.robot_time >= t0.robot_time]
        assert max(abs(p.v) for p in after) < 1e-3, "the restarted leader drove"
        moved = math.hypot(after[-1].x - after[0].x, after[-1].y - after[0].y)
        assert moved < 1e-3, moved
        procs.check_running("ground", "sim", "L")
    finally:
        procs.close()
        w.close()
