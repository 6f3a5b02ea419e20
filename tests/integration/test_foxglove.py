"""The station's live Foxglove view, seen by a WebSocket client that convoy does not write
(``websockets`` speaking the Foxglove WebSocket protocol): channels advertised, and messages
flowing from a real station process fed over real Zenoh."""

from __future__ import annotations

import json
import re
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import Procs, wait_until
from convoy.protocol import keys
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import Pose
from convoy.protocol.zenoh_bus import open_bus

pytestmark = pytest.mark.integration

pytest.importorskip("foxglove")
pytest.importorskip("websockets")

FLEET = "fox"
OFFERED = ("foxglove.websocket.v1", "foxglove.sdk.v1")


def _listeners(port: int) -> set[str]:
    """Local addresses (hex, as /proc/net/tcp gives them) listening on ``port``."""
    out = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, _, hexport = local.rpartition(":")
            if state == "0A" and int(hexport, 16) == port:
                out.add(addr)
    return out


def _station(procs: Procs, zport: int, *flags: str) -> str:
    """Start ``convoy ground view`` with ``flags``; return the view's ws:// URL from its log."""
    procs.spawn(
        "ground", "ground", "view", "--fleet", FLEET, "--listen", f"tcp/127.0.0.1:{zport}",
        "--robot", "L", "--robot", "F1:L:0.3", "--duration", "120", *flags,
    )  # fmt: skip
    found: list[str] = []

    def announced() -> bool:
        procs.check_running("ground")
        m = re.search(r"foxglove live view on (ws://\S+)", procs.log("ground"))
        if m:
            found.append(m.group(1))
        return bool(m)

    wait_until(announced, 60.0, "the station's Foxglove server")
    return found[0]


def test_client_sees_channels_advertised_and_messages_flowing(tmp_path: Path) -> None:
    from websockets.sync.client import connect
    from websockets.typing import Subprotocol

    procs = Procs(tmp_path)
    zport = free_port()
    try:
        url = _station(procs, zport, "--foxglove", "127.0.0.1:0")
        ws_port = int(url.rsplit(":", 1)[1])
        assert _listeners(ws_port) == {"0100007F"}, "the view must bind loopback only"
        with (
            open_bus(loopback_peer(connect_ports=[zport]), "fox-test") as bus,
            connect(url, subprotocols=[Subprotocol(p) for p in OFFERED]) as ws,
        ):
            # foxglove-sdk 0.30 speaks the protocol under its new name only (the ops are those of
            # foxglove.websocket.v1); Foxglove's app offers both, as this client does.
            assert ws.subprotocol == "foxglove.sdk.v1"
            channels: dict[str, dict[str, Any]] = {}
            give_up = time.monotonic() + 30
            while not {"/convoy/scene", "/convoy/F1/leader_minus_follower"} <= set(channels):
                assert time.monotonic() < give_up, f"advertised only {sorted(channels)}"
                msg = json.loads(ws.recv(timeout=5))
                if msg.get("op") == "advertise":
                    channels |= {c["topic"]: c for c in msg["channels"]}
            assert channels["/convoy/scene"]["schemaName"] == "foxglove.SceneUpdate"
            assert channels["/convoy/F1/leader_minus_follower"]["encoding"] == "json"
            subs = {1: "/convoy/scene", 2: "/convoy/F1/leader_minus_follower"}
            ws.send(
                json.dumps(
                    {
                        "op": "subscribe",
                        "subscriptions": [
                            {"id": sid, "channelId": channels[t]["id"]} for sid, t in subs.items()
                        ],
                    }
                )
            )
            got: dict[str, list[bytes]] = {t: [] for t in subs.values()}
            # As the robots' agents would: the station shows only robots it can vouch for.
            bus.declare_token(keys.alive_key(FLEET, "leader", "L"))
            bus.declare_token(keys.alive_key(FLEET, "follower", "F1"))
            lead, follow = keys.truth_key(FLEET, "L"), keys.truth_key(FLEET, "F1")
            step = 0
            give_up = time.monotonic() + 45
            while len(got["/convoy/scene"]) < 3 or len(got[subs[2]]) < 3:
                assert time.monotonic() < give_up, {t: len(v) for t, v in got.items()}
                # One step of both robots: the follower 0.3 m behind and 0.1 m to the right.
                t = 0.02 * step
                bus.publish(lead, Pose(x=t, y=0.1, theta=0.25, step=step, robot_time=t))
                bus.publish(follow, Pose(x=t - 0.3, y=0.0, theta=0.05, step=step, robot_time=t))
                step += 1
                try:
                    frame = ws.recv(timeout=0.05)
                except TimeoutError:
                    continue
                if isinstance(frame, bytes) and frame[0] == 0x01:  # MessageData
                    sid, _stamp = struct.unpack_from("<IQ", frame, 1)
                    got[subs[sid]].append(frame[13:])
        minus = [json.loads(p) for p in got["/convoy/F1/leader_minus_follower"]]
        for row in minus:
            assert row["dx"] == pytest.approx(0.3, abs=1e-9)
            assert row["dy"] == pytest.approx(0.1, abs=1e-12)
            assert row["dtheta"] == pytest.approx(0.2, abs=1e-12)
        # The scene is protobuf: the robots' entity ids are in it as plain strings.
        scene = b"".join(got["/convoy/scene"])
        assert b"robot/L" in scene and b"robot/F1" in scene
    finally:
        procs.close()


def test_bad_address_exits_2_before_anything_starts(tmp_path: Path) -> None:
    from agent_helpers import run_convoy

    res = run_convoy("ground", "view", "--foxglove", "localhost:99999", "--duration", "1")
    assert res.returncode == 2
    assert "--foxglove expects IP:PORT" in res.stderr


def test_demo_passes_the_flag_to_its_station(tmp_path: Path) -> None:
    """A short lockstep demo with --foxglove: its station announces the view and ends cleanly."""
    from agent_helpers import run_convoy

    port = free_port()
    logs = tmp_path / "logs"
    res = run_convoy(
        "demo", "--lockstep", "--duration", "1", "--followers", "1", "--quiet",
        "--foxglove", f"127.0.0.1:{port}", "--log-dir", str(logs), "--fleet", "foxdemo",
        timeout=120.0,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert f"foxglove live view on ws://127.0.0.1:{port}" in (logs / "ground.log").read_text()
