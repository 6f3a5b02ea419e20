"""Helpers for the multi-process agent tests: a watcher session in the test process that the
children connect to, the chain's start-up, and (from tests/helpers.py) ``convoy`` processes in
their own process groups, always killed as a whole, and condition waits with timeouts."""

from __future__ import annotations

import math
import os
import subprocess
import sys
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path as FsPath
from typing import Any

from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.processes import convoy_command
from convoy.agents.runtime.station import GroundStation
from convoy.agents.tools.track import chain_layout, start_poses
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Received, Subscription
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import Path, Pose, Resume, Status
from convoy.protocol.zenoh_bus import ZenohBus, open_bus

# Scripts that put only this directory on sys.path (benchmarks/scale_hosts.py) still find the
# suite's helpers; under pytest tests/ is on it already.
if str(FsPath(__file__).resolve().parents[1]) not in sys.path:
    sys.path.append(str(FsPath(__file__).resolve().parents[1]))

from helpers import REPO as REPO
from helpers import Processes
from helpers import run_grouped as run_grouped
from helpers import wait_until as wait_until

NS = 1_000_000_000


def convoy_argv(*args: str) -> list[str]:
    return convoy_command(args)


def run_convoy(*args: str, timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """Run a one-shot ``convoy`` command to completion in its own process group."""
    return run_grouped(convoy_argv(*args), timeout)


def pid_gone(pid: int) -> bool:
    """True when no process (not even a zombie) has this pid."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return not os.path.exists(f"/proc/{pid}")


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


#: The suite's process manager under the name these tests have always used.
Procs = Processes


def robot_time_at(truth: Sequence[Received[Pose]], wall_ns: int) -> float | None:
    """Robot time of a world at the wall time ``wall_ns``, from its truth in arrival order: that
    of the last pose its simulator stamped at or before ``wall_ns`` (the step under way when the
    test acted), or of the first one after it when there is none of the same simulator before
    (None: none stamped after it has arrived yet, so the step under way is not known)."""
    before: Pose | None = None
    for r in truth:
        p = r.message
        if p.header.stamp_ns <= wall_ns:
            before = p
            continue
        same = before is not None and before.header.epoch == p.header.epoch
        return before.robot_time if same and before is not None else p.robot_time
    return None


@dataclass(frozen=True)
class RobotWindow:
    """A stretch of one robot's truth by its own clock: ``t0`` the robot time when the test acted,
    ``poses`` the true poses from ``t0`` to the window's end, in step order."""

    t0: float
    poses: list[Pose]

    def after(self, seconds: float) -> list[Pose]:
        """The poses from ``seconds`` of robot time past ``t0`` to the window's end."""
        return [p for p in self.poses if p.robot_time >= self.t0 + seconds - 1e-9]

    def moved(self, speed: float = 0.02, since: float = 0.0) -> bool:
        """Whether the robot went faster than ``speed`` m/s from ``since`` s past ``t0`` on."""
        return any(p.v > speed for p in self.after(since))

    def still_from(self, eps: float = 0.005) -> Pose | None:
        """The first pose from which |v| stays below ``eps`` to the window's end (None: never)."""
        first: Pose | None = None
        for p in self.poses:
            if abs(p.v) >= eps:
                first = None
            elif first is None:
                first = p
        return first

    def travel(self, since: float = 0.0) -> float:
        """Distance between the first and the last position from ``since`` s past ``t0`` on."""
        poses = self.after(since)
        if len(poses) < 2:
            return 0.0
        return math.hypot(poses[-1].x - poses[0].x, poses[-1].y - poses[0].y)


class Watcher:
    """A zenoh session in the test process: the hub the children connect to (peer, loopback,
    gossip on, multicast off), recording truth and status of one fleet with receive times."""

    def __init__(self, fleet: str, *, port: int | None = None, client_of: str | None = None):
        from convoy.protocol.config import ZenohConfig

        self.fleet = fleet
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        if client_of is None:
            config = loopback_peer(self.port)
        else:
            config = ZenohConfig(mode="client", connect=(client_of,))
        self.bus: ZenohBus = open_bus(config, source="watcher")
        any_ = keys.ANY
        self.truth_sub: Subscription[Pose] = self.bus.subscribe(
            keys.truth_key(fleet, any_), Pose, mode="queue", maxlen=200_000
        )
        self.status_sub: Subscription[Status] = self.bus.subscribe(
            keys.status_key(fleet, any_), Status, mode="queue", maxlen=100_000
        )
        self.alive = self.bus.watch_alive(keys.alive_key(fleet, any_, any_))
        self.truth: dict[str, list[Received[Pose]]] = defaultdict(list)
        self.status: dict[str, list[Received[Status]]] = defaultdict(list)
        self._operator: Operator | None = None

    def connect_args(self) -> list[str]:
        return ["--connect", self.endpoint, "--listen", "tcp/127.0.0.1:0"]

    def poll(self) -> None:
        for rec in self.truth_sub.drain():
            self.truth[keys.parse_key(rec.key).robot or "?"].append(rec)
        for srec in self.status_sub.drain():
            self.status[keys.parse_key(srec.key).robot or "?"].append(srec)

    def wait(self, pred: Callable[[], bool], timeout: float, what: str) -> float:
        def check() -> bool:
            self.poll()
            return pred()

        return wait_until(check, timeout, what)

    def alive_ids(self) -> dict[str, str]:
        out: dict[str, str] = {}
        for k in self.alive.alive():
            p = keys.parse_key(k)
            if p.robot:
                out[p.robot] = p.role or "?"
        return out

    def state(self, rid: str) -> str | None:
        s = self.status.get(rid)
        return s[-1].message.state if s else None

    def last_truth(self, rid: str) -> Pose | None:
        t = self.truth.get(rid)
        return t[-1].message if t else None

    def moving(self, rid: str, since_ns: int, speed: float = 0.02) -> bool:
        """Whether a truth faster than ``speed`` was received since ``since_ns``: a condition to
        wait for. That nothing moved is judged over :meth:`robot_window`, not by this."""
        return any(r.message.v > speed for r in self.truth.get(rid, []) if r.recv_ns >= since_ns)

    def truth_since(self, rid: str, wall_ns: int) -> list[Pose]:
        """``rid``'s true poses that the simulator stamped at or after the wall time ``wall_ns``
        (its header's stamp: the simulator's own clock on this host, so a sample published before
        an event but received after it stays before it, however loaded the machine)."""
        return [r.message for r in self.truth.get(rid, []) if r.message.header.stamp_ns >= wall_ns]

    def robot_time_at(self, rid: str, wall_ns: int) -> float | None:
        """Robot time of ``rid``'s world at ``wall_ns`` (see :func:`robot_time_at`)."""
        return robot_time_at(self.truth.get(rid, []), wall_ns)

    def robot_window(
        self, rid: str, wall_ns: int, seconds: float, timeout: float, what: str = ""
    ) -> RobotWindow:
        """Wait until ``rid``'s world has run ``seconds`` of its own robot time past the wall time
        ``wall_ns``; return exactly that window of its truth. A check that nothing happened (or
        that something did) then covers the same stretch of simulated motion on any machine: a
        loaded one takes longer to get there, a fast one cannot look too early."""
        out: list[RobotWindow] = []

        def reached() -> bool:
            t0 = self.robot_time_at(rid, wall_ns)
            if t0 is None:
                return False
            poses = [p for p in self.truth_since(rid, wall_ns) if p.robot_time >= t0]
            if not poses or poses[-1].robot_time < t0 + seconds - 1e-9:
                return False
            out.append(RobotWindow(t0, [p for p in poses if p.robot_time <= t0 + seconds + 1e-9]))
            return True

        self.wait(reached, timeout, what or f"{seconds:g} s of {rid}'s robot time")
        return out[0]

    def send_path(self, leader: str, path: Path, timeout: float = 15.0) -> None:
        """What ``convoy ground path`` does (the operator client's own code): wait for the leader,
        send until its answer arrives, and raise on a refusal or an answer that cannot be
        trusted."""
        self.operator.send_path(leader, path, wait=timeout)

    @property
    def operator(self) -> Operator:
        """The operator client on this session, with a station that only listens (made on first
        use: most tests send no path)."""
        if self._operator is None:
            station = GroundStation(self.bus, self.fleet, serve=False)
            self._operator = Operator.of(station)
        return self._operator

    def close(self) -> None:
        self.bus.close()


def latched(watcher: Watcher, rid: str) -> tuple[int, ...]:
    s = watcher.status.get(rid)
    return s[-1].message.latches if s else ()


def resume_all(watcher: Watcher, ids: Sequence[str]) -> tuple[int, ...]:
    """What ``convoy ground resume`` does: a Resume naming every latch these robots report."""
    latches = tuple(sorted({i for r in ids for i in latched(watcher, r)}))
    watcher.bus.publish(keys.estop_key(watcher.fleet), Resume(clears=latches), QoS.COMMAND)
    return latches


def long_circle(path_id: int = 7, repetitions: int = 20) -> Path:
    return Path(
        path_id=path_id,
        shape="circle",
        size=1.0,
        speed=0.2,
        start_x=0.0,
        start_y=0.0,
        start_theta=math.pi / 2,
        repetitions=repetitions,
    )


def pose_arg(p: tuple[float, float, float]) -> str:
    return f"{p[0]:.9g},{p[1]:.9g},{math.degrees(p[2]):.12g}"


def start_convoy(
    procs: Procs,
    watcher: Watcher,
    followers: int,
    *,
    lockstep: bool = False,
    ground: bool = False,
    sim_duration: float | None = None,
    extra: Sequence[str] = (),
    path: Path | None = None,
) -> list[tuple[str, str | None, float]]:
    """Leader + followers (+ ground station), wait for them, send a path, start the simulator."""
    fleet = ["--fleet", watcher.fleet]
    conn = watcher.connect_args()
    lock = ["--lockstep"] if lockstep else []
    layout = chain_layout(followers, 0.30, "predecessor")
    poses = start_poses(followers, 0.30, (0.0, 0.0, math.pi / 2))
    if ground:
        procs.spawn("ground", "ground", "run", *fleet, *conn)
    for i, (rid, follows, gap) in enumerate(layout):
        common = ["--id", rid, f"--start={pose_arg(poses[i])}", *fleet, *conn, *lock, *extra]
        if not ground:
            common.append("--no-bootstrap")
        if follows is None:
            procs.spawn(rid, "leader", *common)
        else:
            procs.spawn(rid, "follower", *common, "--follow", follows, "--gap", f"{gap:.9g}")
    want = {rid for rid, _, _ in layout} | ({"ground"} if ground else set())

    def up() -> bool:
        procs.check_running()
        return want <= set(watcher.alive_ids())

    watcher.wait(up, 60.0, f"agents {sorted(want)} alive")
    watcher.send_path(layout[0][0], path or long_circle())
    sim = ["sim", *fleet, *conn, *lock, "--seed", "3"]
    if sim_duration is not None:
        sim += ["--duration", f"{sim_duration:g}"]
    for i, (rid, _, _) in enumerate(layout):
        sim += ["--robot", f"{rid}@{pose_arg(poses[i])}"]
    procs.spawn("sim", *sim)
    return layout


def status_rejected(rec: Received[Status]) -> dict[str, int]:
    return dict(rec.message.rejected)


def all_tracking(watcher: Watcher, ids: Sequence[str]) -> bool:
    return all(watcher.state(r) == "tracking" for r in ids)


def describe(watcher: Watcher, ids: Sequence[str]) -> dict[str, Any]:
    return {r: (watcher.state(r), watcher.last_truth(r)) for r in ids}
