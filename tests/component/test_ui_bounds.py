"""The page's state and what each page is sent are bounded: trails for the first 64 robots only,
at most 5,000 series rows a snapshot (a new page catches up over several), references for at most
8 leaders (the page's own leader always kept) with at most 200 waypoints each."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import pytest

pytest.importorskip("aiohttp", reason="the ui extra")
from convoy.agents.nodes.ground import GroundStation
from convoy.agents.nodes.ui import (
    MAX_REF_WAYPOINTS,
    MAX_REFS,
    MAX_ROBOTS,
    MAX_SNAPSHOT_ROWS,
    UiOptions,
    UiServer,
)
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Path, Pose
from convoy.protocol.robot import RobotSpec


@dataclass
class Rec:
    message: Any


def ui() -> UiServer:
    net = MemoryNetwork()
    st = GroundStation(net.bus("ground"), "lab", spec=RobotSpec())
    return UiServer(st, UiOptions(http="127.0.0.1:0", require_token=False, leader="L"))


def test_trails_for_the_first_robots_only_and_snapshots_capped() -> None:
    page = ui().state
    for n in range(MAX_ROBOTS + 36):
        for k in range(100):  # 10 s at the kept 10 Hz
            page.on_message("pose", f"R{n}", Rec(Pose(x=0.0, y=0.0, theta=0.0, robot_time=0.1 * k)))
    assert page.ignored == 36 * 100
    cursor: dict[str, int] = {}
    got = 0
    sizes = []
    for _ in range(10):
        snap, _ = page.snapshot(cursor, -1)
        rows = sum(len(r) for by in snap["series"].values() for r in by.values())
        sizes.append(len(json.dumps(snap)))
        assert rows <= MAX_SNAPSHOT_ROWS
        got += rows
        if rows == 0:
            break
    assert got == MAX_ROBOTS * 100  # every kept row, over two snapshots, none twice
    assert sizes[0] < 400_000, sizes


def test_references_for_a_few_leaders_the_pages_own_kept_and_waypoints_thinned() -> None:
    page = ui().state
    own = Path(path_id=1, shape="circle", size=1.0, speed=0.2)
    page.set_reference("L", own)
    for n in range(50):
        page.set_reference(f"X{n}", Path(path_id=100 + n, shape="circle", size=1.0, speed=0.2))
    _, version = page.snapshot({}, -1)
    snap, _ = page.snapshot({}, -1)
    assert len(snap["refs"]) == MAX_REFS and "L" in snap["refs"]
    assert "X49" in snap["refs"] and "X0" not in snap["refs"]  # the newest others are kept
    # Not sent when the caller holds them back (a page is sent them once a second at most).
    held, same = page.snapshot({}, version - 1, refs=False)
    assert "refs" not in held and same == version - 1
    # A circle of 3 m radius through 1,999 waypoints.
    points = tuple(
        (
            round(3 * math.cos(2 * math.pi * i / 2000), 4),
            round(3 * math.sin(2 * math.pi * i / 2000), 4),
        )
        for i in range(1999)
    )
    long = Path(path_id=2, shape="waypoints", size=0.0, speed=0.05, points=points)
    page.set_reference("L", long)
    snap, _ = page.snapshot({}, -1)
    assert snap["refs"]["L"]["path_id"] == 2
    wps = snap["refs"]["L"]["waypoints"]
    assert len(wps) == MAX_REF_WAYPOINTS and wps[0] == [3.0, 0.0]
    assert wps[-1] == list(points[-1])  # the end is always among them
