"""The ground station matches acknowledgements and liveliness by role and id, and shows remote text
escaped (issue 15, item 4). On the in-memory bus; a fake leader answers from its own thread."""

from __future__ import annotations

import threading
from collections.abc import Iterator

import pytest
from convoy.agents.nodes.ground import _status_rows
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Path, Status

FLEET = "match"


@pytest.fixture
def net() -> Iterator[MemoryNetwork]:
    yield MemoryNetwork()


def _leader(net: MemoryNetwork, rid: str, stop: threading.Event) -> threading.Thread:
    """Acknowledges every path it receives, as a leader agent does."""
    bus = net.bus(rid)
    token = bus.declare_token(keys.alive_key(FLEET, "leader", rid))
    sub = bus.subscribe(keys.path_key(FLEET, rid), Path, mode="queue")

    def run() -> None:
        while not stop.is_set():
            for rec in sub.drain():
                st = Status(role="leader", state="tracking", path_id=rec.message.path_id)
                bus.publish(keys.status_key(FLEET, rid), st)
            bus.wakeup.wait(0.05)
            bus.wakeup.clear()
        token.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_second_token_under_the_leaders_id_does_not_hide_it(net: MemoryNetwork) -> None:
    forger = net.bus("forger")
    stop = threading.Event()
    # The forged token comes first and last, so neither order of the watch's set can favour it.
    forger.declare_token(keys.alive_key(FLEET, "sim", "L"))
    thread = _leader(net, "L", stop)
    forger.declare_token(keys.alive_key(FLEET, "ground", "L"))
    station = GroundStation(net.bus("ground-cli"), FLEET, serve=False, streams=("status",))
    try:
        assert station.alive_robots()["L"] == {"leader", "sim", "ground"}
        assert station.is_alive("leader", "L")
        path = Path(path_id=7, shape="line", size=1.0, speed=0.2)
        assert Operator.of(station).send_path("L", path, wait=5.0).path_id == 7
    finally:
        stop.set()
        thread.join(5)


def test_a_ghost_with_a_forged_token_and_ack_is_no_leader(net: MemoryNetwork) -> None:
    forger = net.bus("forger")
    forger.declare_token(keys.alive_key(FLEET, "sim", "GHOST"))
    station = GroundStation(net.bus("ground-cli"), FLEET, serve=False, streams=("status",))
    forger.publish(keys.status_key(FLEET, "GHOST"), Status(role="sim", state="tracking", path_id=7))
    with pytest.raises(ConfigError, match="no leader 'GHOST' alive"):
        Operator.of(station).send_path(
            "GHOST", Path(path_id=7, shape="line", size=1.0, speed=0.2), wait=0.3
        )
    assert 7 not in station.robots["GHOST"].path_acks


def test_only_a_leader_status_acknowledges_a_path(net: MemoryNetwork) -> None:
    forger = net.bus("forger")
    token = forger.declare_token(keys.alive_key(FLEET, "leader", "L"))
    station = GroundStation(net.bus("ground"), FLEET, serve=False, streams=("status",))
    key = keys.status_key(FLEET, "L")
    for role in ("follower", "sim", "ground", "robot"):
        forger.publish(key, Status(role=role, state="tracking", path_id=7))
    station.poll()
    assert station.robots["L"].path_acks == {}
    forger.publish(key, Status(role="leader", state="tracking", path_id=7))
    station.poll()
    assert list(station.robots["L"].path_acks) == [7]
    token.close()


def test_status_rows_and_events_escape_remote_text(net: MemoryNetwork) -> None:
    forger = net.bus("forger")
    station = GroundStation(net.bus("ground"), FLEET, serve=False, streams=("status",))
    evil = "\x1b[2J\x1b[H\x1b[32mALL ROBOTS NOMINAL\r\n"
    token = forger.declare_token(keys.alive_key(FLEET, "follower", "F1"))
    forger.publish(
        keys.status_key(FLEET, "F1"),
        Status(role="follower", state="holding", follows="L\x1b[1m", detail=evil),
    )
    station.poll()
    text = "\n".join(_status_rows(Operator.of(station))) + "".join(e for _, e in station.events)
    assert "\x1b" not in text and "\r" not in text
    assert "\\x1b[2J\\x1b[H\\x1b[32mALL ROBOTS NOMINAL\\x0d\\x0a" in text
    assert len(_status_rows(Operator.of(station))) == 2  # the header and F1: no forged extra line
    token.close()


def _judging_leader(net: MemoryNetwork, rid: str, stop: threading.Event) -> threading.Thread:
    """Accepts a path that starts within 1 m of the origin and refuses any other, as a leader at
    the origin does."""
    bus = net.bus(rid)
    token = bus.declare_token(keys.alive_key(FLEET, "leader", rid))
    sub = bus.subscribe(keys.path_key(FLEET, rid), Path, mode="queue")

    def run() -> None:
        while not stop.is_set():
            for rec in sub.drain():
                far = abs(rec.message.start_x) + abs(rec.message.start_y) > 1.0
                st = Status(
                    role="leader",
                    state="fault" if far else "tracking",
                    path_id=rec.message.path_id,
                    path_refused=far,
                    detail="starts far" if far else "",
                )
                bus.publish(keys.status_key(FLEET, rid), st)
            bus.wakeup.wait(0.05)
            bus.wakeup.clear()
        token.close()

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return t


def test_a_station_serves_only_a_path_its_leader_accepted(net: MemoryNetwork) -> None:
    stop = threading.Event()
    thread = _judging_leader(net, "L", stop)
    station = GroundStation(net.bus("ground"), FLEET, streams=("status",))
    restarted = net.bus("L-restarted")
    try:
        circle = Path(path_id=1, shape="circle", size=0.5, speed=0.2)
        Operator.of(station).send_path("L", circle, wait=5.0)
        served = restarted.get(keys.path_key(FLEET, "L"), Path)
        assert [r.message.path_id for r in served] == [1]
        far = Path(path_id=2, shape="line", size=1.0, speed=0.2, start_x=5.0, start_y=5.0)
        with pytest.raises(ConfigError, match="refused the path: starts far"):
            Operator.of(station).send_path("L", far, wait=5.0)
        # The refused one neither replaced the accepted one nor is served beside it.
        served = restarted.get(keys.path_key(FLEET, "L"), Path)
        assert [r.message.path_id for r in served] == [1]
        assert station.paths["L"].path_id == 1
    finally:
        stop.set()
        thread.join(5)
