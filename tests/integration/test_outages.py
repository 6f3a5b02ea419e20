"""Outages across real processes, every one a client of a ``convoy router``: the router killed and
restarted or frozen (SIGSTOP), the simulator killed and restarted or frozen, the ground station
killed or frozen. Checked from the simulator's truth (what the wheels
did) and from a ground station's status table in the test process. The outages last a wall time
(that is what an outage is), but what the robots did meanwhile is judged over stretches of their
own robot time (``Watcher.robot_window``), so a loaded machine and an idle one judge alike."""

from __future__ import annotations

import math
import re
import signal
import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from agent_helpers import (
    NS,
    Procs,
    RobotWindow,
    Watcher,
    latched,
    long_circle,
    pose_arg,
    resume_all,
    run_convoy,
)
from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.station import GroundStation
from convoy.agents.tools.track import start_poses
from convoy.protocol.config import free_port
from convoy.protocol.robot import RobotSpec

pytestmark = [pytest.mark.integration, pytest.mark.slow]

SPEC = RobotSpec()
#: The path's own wheel-speed profile on the 1 m circle at 0.2 m/s, rad/s.
PROFILE_MAX = (0.2 + 0.2 * SPEC.half_track) / SPEC.wheel_radius
IDS = ["L", "F1"]


class Fleet:
    def __init__(self, procs: Procs, fleet: str) -> None:
        self.procs = procs
        self.fleet = fleet
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.start_router()
        self.w = Watcher(fleet, client_of=self.endpoint)
        self.station = GroundStation(self.w.bus, fleet, serve=False, streams=("status",))
        self.client = ["--fleet", fleet, "-m", "client", "-e", self.endpoint]
        self.poses = start_poses(1, 0.30, (0.0, 0.0, math.pi / 2))

    def start_router(self, name: str = "router") -> None:
        self.procs.spawn(name, "router", "-l", self.endpoint)
        port = int(self.endpoint.rsplit(":", 1)[1])

        def listening() -> bool:
            with socket.socket() as s:
                return s.connect_ex(("127.0.0.1", port)) == 0

        give_up = time.monotonic() + 20.0
        while not listening():  # a readiness poll on the router's port
            assert time.monotonic() < give_up, self.procs.log(name)
            time.sleep(0.05)

    def start_sim(self, name: str = "sim") -> None:
        args = ["sim", *self.client, "--seed", "3"]
        for rid, p in zip(IDS, self.poses, strict=True):
            args += ["--robot", f"{rid}@{pose_arg(p)}"]
        self.procs.spawn(name, *args)

    def start(self) -> None:
        for rid, p in zip(IDS, self.poses, strict=True):
            common = ["--id", rid, f"--start={pose_arg(p)}", *self.client, "--no-bootstrap"]
            if rid == "L":
                self.procs.spawn(rid, "leader", *common)
            else:
                self.procs.spawn(rid, "follower", *common, "--follow", "L", "--gap", "0.3")
        self.w.wait(lambda: set(IDS) <= set(self.w.alive_ids()), 60.0, "agents alive")
        self.w.send_path("L", long_circle())
        self.start_sim()
        self.running()

    def running(self, timeout: float = 30.0) -> None:
        def ok() -> bool:
            self.procs.check_running(*IDS)
            # The station hears the processes while their tokens are alive, as a running one
            # does: a status judged after its sender's token has gone is not believed.
            self.station.poll()
            recent = time.time_ns() - NS // 2
            return all(self.w.state(r) == "tracking" and self.w.moving(r, recent) for r in IDS)

        self.w.wait(ok, timeout, f"{IDS} tracking and moving")

    def rows(self) -> dict[str, dict[str, object]]:
        self.station.poll()
        return {r["id"]: r for r in Operator.of(self.station).status_table()}

    def window(self, wall_ns: int, seconds: float, what: str) -> dict[str, RobotWindow]:
        """Each robot's truth over ``seconds`` of its robot time from the wall time ``wall_ns``."""
        return {r: self.w.robot_window(r, wall_ns, seconds, 30.0, f"{what} ({r})") for r in IDS}

    def max_wheel(self, win: RobotWindow) -> float:
        """Largest wheel speed (rad/s) of the true motion in the window."""
        speeds = [(abs(p.v) + SPEC.half_track * abs(p.w)) / SPEC.wheel_radius for p in win.poses]
        assert speeds, "no truth in the window"
        return max(speeds)


@pytest.fixture
def fleet(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[Fleet]:
    procs = Procs(tmp_path)
    f: Fleet | None = None
    try:
        f = Fleet(procs, "o" + request.node.name.replace("_", "")[-12:])
        yield f
    finally:
        procs.close()
        if f is not None:
            f.w.close()


def test_router_outage_holds_until_resume_then_no_catch_up(fleet: Fleet) -> None:
    f = fleet
    f.start()
    normal = f.window(time.time_ns(), 2.0, "2 s of normal tracking")
    # Under realistic noise (slip, wheel-radius mismatch) steady tracking itself runs a little
    # above the nominal profile: the gap is judged against the larger of the two.
    before = {r: f.max_wheel(normal[r]) for r in IDS}
    kill_ns = f.procs.kill9("router")
    # Within 1 s the station shows no robot tracking (its rows go lost with the tokens).
    f.w.wait(lambda: all(f.rows()[r]["state"] != "tracking" for r in IDS), 1.0, "rows not tracking")
    out_ns = kill_ns + 5 * NS
    f.w.wait(lambda: time.time_ns() > out_ns, 10.0, "a 5 s outage")
    f.start_router("router2")
    # Back: each agent saw a 5 s+ outage, longer than --rearm-after, and holds for a resume.
    f.w.wait(lambda: all(latched(f.w, r) for r in IDS), 30.0, "the agents to latch their holds")
    for r in IDS:
        detail = f.w.status[r][-1].message.detail
        assert f.w.state(r) == "holding" and "waiting for resume" in detail, (r, detail)
        m = re.search(r"outage (\d+\.\d) s", detail)
        assert m is not None and float(m.group(1)) >= 5.0, detail
    held = f.window(time.time_ns(), 1.0, "1 s of robot time held")
    assert not any(held[r].moved() for r in IDS), "moved before the resume"
    assert all(f.w.state(r) == "holding" for r in IDS)
    for r in IDS:  # one line on loss, one on recovery
        log = f.procs.log(r)
        assert log.count("no feedback for 0.5 s: holding") == 1, log
        assert "feedback back after a" in log, log
    resume_ns = time.time_ns()
    resume_all(f.w, [*IDS, "sim"])
    f.running()
    resumed = f.window(resume_ns, 5.0, "5 s of robot time after the resume")
    after = {r: f.max_wheel(resumed[r]) for r in IDS}
    print(f"max wheel speed rad/s: before {before}, after resume {after}, profile {PROFILE_MAX}")
    for r in IDS:
        assert after[r] <= 1.1 * max(PROFILE_MAX, before[r]), (r, before, after, PROFILE_MAX)


def test_sim_killed_shows_holding_then_restart_is_a_fault_until_resume(fleet: Fleet) -> None:
    f = fleet
    f.start()
    kill_ns = f.procs.kill9("sim")
    waited = f.w.wait(
        lambda: all(f.rows()[r]["state"] in ("holding", "stale") for r in IDS),
        1.0,
        "the station to show the agents holding or stale",
    )
    print(f"station showed holding {waited:.2f} s after the kill")
    assert f.rows()["sim"]["state"] == "lost"
    assert all(str(f.rows()[r]["detail"]).startswith("no feedback for") for r in IDS)
    f.start_sim("sim2")
    f.w.wait(lambda: all(f.w.state(r) == "fault" for r in IDS), 30.0, "fault after the restart")
    assert all("robot restarted" in f.w.status[r][-1].message.detail for r in IDS)
    fault_ns = time.time_ns()
    faulted = f.window(fault_ns, 1.0, "1 s of robot time in fault")
    assert not any(faulted[r].moved() for r in IDS), "moved before the resume"
    assert kill_ns < fault_ns
    # The operator's tool: it names every latch the live processes report.
    res = run_convoy("ground", "resume", *f.client, "--wait", "3")
    assert res.returncode == 0 and "clears" in res.stdout, (res.stdout, res.stderr)
    f.running()
    assert all(not latched(f.w, r) for r in IDS)


def test_sim_sigstopped_briefly_holds_then_tracks_by_itself(fleet: Fleet) -> None:
    """Issue 11: the simulator (every robot's driver) frozen for 1 s, shorter than --rearm-after:
    the agents hold on their feedback deadline, then track again by themselves, no latch."""
    f = fleet
    f.start()
    normal = f.window(time.time_ns(), 2.0, "2 s of normal tracking")
    before = {r: f.max_wheel(normal[r]) for r in IDS}
    n_status = {r: len(f.w.status[r]) for r in IDS}
    f.procs.signal("sim", signal.SIGSTOP)
    stop_ns = time.time_ns()
    try:
        held = f.w.wait(
            lambda: all(
                any(s.message.state == "holding" for s in f.w.status[r][n_status[r] :]) for r in IDS
            ),
            3.0,
            "the agents to hold on their stale feedback",
        )
        f.w.wait(lambda: time.time_ns() > stop_ns + NS, 3.0, "1 s frozen")
    finally:
        f.procs.signal("sim", signal.SIGCONT)
    cont_ns = time.time_ns()
    back = f.w.wait(
        lambda: all(f.w.state(r) == "tracking" and f.w.moving(r, cont_ns) for r in IDS),
        10.0,
        "tracking again without a resume",
    )
    assert all(not latched(f.w, r) for r in IDS)
    thawed = f.window(cont_ns, 3.0, "3 s of robot time after")
    after = {r: f.max_wheel(thawed[r]) for r in IDS}
    print(f"sim SIGSTOP: held after {held:.2f} s, tracking {back:.2f} s after SIGCONT; "
          f"max wheel before {before}, after {after}")  # fmt: skip
    assert held < 1.0
    for r in IDS:
        assert after[r] <= 1.1 * max(PROFILE_MAX, before[r]), (r, before, after)


def test_router_sigstopped_holds_until_resume(fleet: Fleet) -> None:
    """Issue 11: the router frozen for 3 s (its links stay up until their lease): nothing moves
    while it is frozen (commands stop: the sim's ttl), and after it, the agents latch their holds
    (an outage past --rearm-after) until a resume names them."""
    f = fleet
    f.start()
    f.procs.signal("router", signal.SIGSTOP)
    stop_ns = time.time_ns()
    try:
        f.w.wait(lambda: time.time_ns() > stop_ns + 3 * NS, 6.0, "3 s frozen")
    finally:
        f.procs.signal("router", signal.SIGCONT)
    cont_ns = time.time_ns()
    f.w.wait(lambda: all(latched(f.w, r) for r in IDS), 30.0, "the agents to latch their holds")
    latched_s = (time.time_ns() - cont_ns) / NS
    # The sim's truth while the router was frozen arrives late; by robot time it shows the
    # robots stopped within the ttl of the last command that got through.
    frozen = [
        r.message
        for r in f.w.truth["L"]
        if r.message.header.stamp_ns > stop_ns + NS and r.message.header.stamp_ns < cont_ns
    ]
    assert frozen and all(abs(p.v) < 0.01 for p in frozen), [p.v for p in frozen][:5]
    held = f.window(time.time_ns(), 1.0, "1 s of robot time held")
    assert not any(held[r].moved() for r in IDS), "moved before the resume"
    resume_all(f.w, [*IDS, "sim"])
    resume_ns = time.time_ns()
    f.running()
    print(f"router SIGSTOP 3 s: {len(frozen)} truth samples from the freeze; "
          f"latched {latched_s:.2f} s after SIGCONT, "
          f"tracking {(time.time_ns() - resume_ns) / NS:.2f} s after the resume")  # fmt: skip


@pytest.mark.parametrize("how", ["kill9", "sigstop"])
def test_station_killed_or_frozen_leaves_the_fleet_tracking(fleet: Fleet, how: str) -> None:
    """Issue 11: the ground station is not in any control loop: kill -9 or SIGSTOP of it leaves
    every robot tracking (late joiners lose its pose and path service meanwhile)."""
    f = fleet
    f.procs.spawn("ground", "ground", "run", *f.client, "--robot", "L", "--robot", "F1:L:0.30")
    f.w.wait(lambda: "ground" in f.w.alive_ids(), 30.0, "the station alive")
    f.start()
    if how == "kill9":
        f.procs.kill9("ground")
    else:
        f.procs.signal("ground", signal.SIGSTOP)
    gone_ns = time.time_ns()
    try:
        without = f.window(gone_ns, 3.0, "3 s of robot time without the station")
        # still tracking and moving to the end of it, no hold
        for r in IDS:
            assert without[r].moved(since=2.5), (r, [p.v for p in without[r].after(2.5)][:5])
            assert all(s.message.state == "tracking" for s in f.w.status[r] if s.recv_ns > gone_ns)
            assert f.w.state(r) == "tracking"
    finally:
        if how == "sigstop":
            f.procs.signal("ground", signal.SIGCONT)
