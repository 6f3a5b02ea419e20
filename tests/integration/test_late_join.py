"""A leader that starts (or restarts) after the path was sent fetches it from the ground station's
queryable, and an agent resumes from the last pose the station holds for it."""

from __future__ import annotations

import re
import subprocess
import sys
import threading

import pytest
from convoy.protocol import keys
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import Path as PathMsg
from convoy.protocol.messages import Pose, Status
from convoy.protocol.zenoh_bus import open_bus
from helpers import Processes, wait_until

pytestmark = pytest.mark.integration

FLEET = "late"


def _convoy(procs: Processes, name: str, *args: str) -> subprocess.Popen[bytes]:
    return procs.spawn(name, *args, "--fleet", FLEET)


def test_restarted_leader_picks_up_the_current_path(
    processes: Processes,
) -> None:
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    net = ["--connect", ep, "--listen", "tcp/127.0.0.1:0"]
    _convoy(processes, "ground", "ground", "run", "--listen", ep)
    with open_bus(loopback_peer(connect_ports=[port]), source="watcher") as bus:
        status = bus.subscribe(keys.status_key(FLEET, "L"), Status, mode="queue", maxlen=256)
        # L's first life is played by this session: the station serves a restarting agent only
        # what came from that robot's own agent (the source and epoch of its leader status, its
        # token alive) and a path that agent accepted, so the pose and the acknowledgement come
        # from one session here, as they do from a real leader that was driving.
        first = open_bus(loopback_peer(connect_ports=[port]), source="L")
        token = first.declare_token(keys.alive_key(FLEET, "leader", "L"))
        paths = first.subscribe(keys.path_key(FLEET, "L"), PathMsg, mode="queue")
        first.publish(keys.status_key(FLEET, "L"), Status(role="leader", state="idle"))
        stop = threading.Event()

        def first_life() -> None:
            while not stop.is_set():
                for rec in paths.drain():
                    ack = Status(role="leader", state="tracking", path_id=rec.message.path_id)
                    first.publish(keys.status_key(FLEET, "L"), ack)
                first.publish(keys.pose_key(FLEET, "L"), Pose(x=0.42, y=-0.17, theta=0.5))
                stop.wait(0.05)

        life = threading.Thread(target=first_life, daemon=True)
        life.start()
        sent = subprocess.run(
            [sys.executable, "-m", "convoy.agents.cli", "ground", "path", *net, "--fleet", FLEET,
             "--leader", "L", "--shape", "square", "--size", "1.5", "--wait", "30"],
            capture_output=True, text=True, timeout=60, check=False,
        )  # fmt: skip
        assert sent.returncode == 0, sent.stderr
        m = re.search(r"path (\d+)", sent.stdout)
        assert m is not None, sent.stdout
        path_id = int(m.group(1))

        def station_holds_pose_and_path() -> bool:
            return bool(bus.get(keys.pose_key(FLEET, "L"), Pose, timeout=0.5)) and bool(
                bus.get(keys.path_key(FLEET, "L"), PathMsg, timeout=0.5)
            )

        wait_until(station_holds_pose_and_path, 10, "the station to hold L's pose and path")
        stop.set()
        life.join(5)
        token.close()
        first.close()
        status.drain()

        _convoy(processes, "L2", "leader", "--id", "L", *net, "--log-level", "INFO")
        seen: list[Status] = []

        def acknowledged() -> bool:
            seen.extend(r.message for r in status.drain())
            return any(s.path_id == path_id and not s.path_refused for s in seen)

        wait_until(acknowledged, 30, "the restarted leader to adopt the served path")
        log = processes.logs["L2"]
        wait_until(lambda: "resumed from last known pose" in log.read_text(), 10, "pose bootstrap")
        assert "0.420 -0.170" in log.read_text()
