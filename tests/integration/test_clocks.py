"""Robots, station and operator whose clocks disagree (issue 29, item 1; docs/clocks.md), on a real
clock shift: libfaketime preloaded into real ``convoy`` processes, so ``time.time_ns()`` and
zenoh's own threads see the shifted wall clock while the monotonic clock stays the machine's
(``DONT_FAKE_MONOTONIC=1``, as on a machine whose wall clock is merely wrong).

One short real-time run per offset (-1 h, -10 s with 200 ppm slow drift, +3 s, +1 h with 200 ppm
fast drift): the leader's agent and this test's watcher keep the machine's clock; the follower's
agent, the simulator (the robots), the station and every operator tool run shifted. Each run
checks, in order: the shift is real (the follower's stamps), ``ground path`` is accepted,
both robots track, ``ground status`` answers in time with fresh rows, a frozen leader makes the
shifted follower hold and stop, ``ground estop`` stops every wheel and latches everywhere, and
``ground resume`` clears it and they track again. A lockstep run mixes four offsets at once.
"""

from __future__ import annotations

import itertools
import json
import math
import os
import re
import signal
import subprocess
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

import pytest
from agent_helpers import (
    NS,
    Procs,
    Watcher,
    convoy_argv,
    describe,
    pose_arg,
    run_grouped,
)
from convoy.agents.tools.track import start_poses
from convoy.protocol.messages import Pose

pytestmark = pytest.mark.slow

_LIBS = (
    "/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1",
    "/usr/lib/aarch64-linux-gnu/faketime/libfaketime.so.1",
    "/usr/lib/faketime/libfaketime.so.1",
)
LIBFAKETIME = next((p for p in _LIBS if os.path.exists(p)), None)
if LIBFAKETIME is None:
    pytest.skip(
        "libfaketime is not installed (scripts/system-deps installs Debian's faketime)",
        allow_module_level=True,
    )

IDS = ("L", "F1")

# libfaketime 0.9.10 with DONT_FAKE_MONOTONIC=1 answers clock_nanosleep on the monotonic clock,
# which time.sleep uses, with EINVAL; its timed waits on locks are right. The shifted processes
# sleep on one of those instead. Nothing else about them changes.
SHIM = """\
import threading
import time


def _sleep(seconds):
    threading.Event().wait(max(0.0, seconds))


time.sleep = _sleep
"""


def shifted(tmp: Path, faketime: str) -> list[str]:
    """The ``wrap`` that runs a command on a wall clock shifted by ``faketime`` (libfaketime's
    syntax: ``+1h``, ``-10s x0.9998`` for an offset and a rate)."""
    shim = tmp / "shim"
    shim.mkdir(exist_ok=True)
    (shim / "sitecustomize.py").write_text(SHIM)
    path = os.pathsep.join(p for p in (str(shim), os.environ.get("PYTHONPATH", "")) if p)
    return [
        "env",
        f"LD_PRELOAD={LIBFAKETIME}",
        f"FAKETIME={faketime}",
        "DONT_FAKE_MONOTONIC=1",
        f"PYTHONPATH={path}",
    ]


@pytest.fixture
def rig(tmp_path: Path, request: pytest.FixtureRequest) -> Iterator[tuple[Procs, Watcher]]:
    w = Watcher(f"clk{abs(hash(request.node.name)) % 10**6}")
    procs = Procs(tmp_path)
    try:
        yield procs, w
    finally:
        procs.close()
        w.close()


class OperatorTool:
    """``convoy ground ...`` one-shots on a shifted clock, each timed."""

    def __init__(self, w: Watcher, wrap: Sequence[str]) -> None:
        self.w, self.wrap = w, list(wrap)

    def __call__(
        self, *args: str, timeout: float = 30.0
    ) -> tuple[subprocess.CompletedProcess[str], float]:
        argv = [*args, "--fleet", self.w.fleet, *self.w.connect_args()]
        t0 = time.monotonic()
        res = run_grouped([*self.wrap, *convoy_argv("ground", *argv)], timeout)
        return res, time.monotonic() - t0


def _skew_s(w: Watcher, rid: str) -> float:
    rec = w.status[rid][-1]
    return (rec.message.header.stamp_ns - rec.recv_ns) / NS


def _spawn_convoy(
    procs: Procs,
    w: Watcher,
    wraps: dict[str, list[str]],
    *,
    lockstep: bool = False,
) -> None:
    """Station, leader and follower agents, each behind its own wrap (none: this machine's
    clock); the simulator is started later by the caller."""
    fleet = ["--fleet", w.fleet, *w.connect_args()]
    lock = ["--lockstep"] if lockstep else []
    poses = start_poses(1, 0.30, (0.0, 0.0, math.pi / 2))
    procs.spawn("ground", "ground", "run", *fleet, wrap=wraps.get("ground", []))
    procs.spawn(
        "L", "leader", "--id", "L", f"--start={pose_arg(poses[0])}", *fleet, *lock,
        wrap=wraps.get("L", []),
    )  # fmt: skip
    procs.spawn(
        "F1", "follower", "--id", "F1", "--follow", "L", "--gap", "0.3",
        f"--start={pose_arg(poses[1])}", *fleet, *lock, wrap=wraps.get("F1", []),
    )  # fmt: skip

    def up() -> bool:
        procs.check_running()
        return {"L", "F1", "ground"} <= set(w.alive_ids()) and all(w.status.get(r) for r in IDS)

    w.wait(up, 60.0, "station, L and F1 alive with a status each")


def _sim_args(w: Watcher, *extra: str) -> list[str]:
    poses = start_poses(1, 0.30, (0.0, 0.0, math.pi / 2))
    robots = [f"--robot={rid}@{pose_arg(p)}" for rid, p in zip(IDS, poses, strict=True)]
    return ["sim", "--fleet", w.fleet, *w.connect_args(), "--seed", "3", *robots, *extra]


def _window(w: Watcher, rid: str, since_ns: int, seconds: float, what: str) -> list[Pose]:
    """``seconds`` of ``rid``'s robot time from its first true pose this test received after
    ``since_ns`` (the test's clock: the simulator's stamps are on a shifted one)."""

    def after() -> list[Pose]:
        return [r.message for r in w.truth.get(rid, []) if r.recv_ns >= since_ns]

    def reached() -> bool:
        poses = after()
        return bool(poses) and poses[-1].robot_time - poses[0].robot_time >= seconds

    w.wait(reached, 20.0, what)
    poses = after()
    return [p for p in poses if p.robot_time <= poses[0].robot_time + seconds + 1e-9]


def _still_after(poses: list[Pose], eps: float = 0.005) -> float | None:
    """Robot time from the window's start until |v| stays below ``eps`` (None: never)."""
    first: Pose | None = None
    for p in poses:
        if abs(p.v) >= eps:
            first = None
        elif first is None:
            first = p
    return None if first is None else first.robot_time - poses[0].robot_time


def _tracking_since(w: Watcher, since_ns: int) -> bool:
    return all(w.state(r) == "tracking" and w.moving(r, since_ns) for r in IDS)


OFFSETS = [
    pytest.param("-1h", -3600.0, id="minus-1h"),
    pytest.param("-10s x0.9998", -10.0, id="minus-10s-slow-200ppm"),
    pytest.param("+3s", 3.0, id="plus-3s"),
    pytest.param("+1h x1.0002", 3600.0, id="plus-1h-fast-200ppm"),
]


@pytest.mark.parametrize(("faketime", "offset_s"), OFFSETS)
def test_a_convoy_whose_clocks_disagree(
    rig: tuple[Procs, Watcher], tmp_path: Path, faketime: str, offset_s: float
) -> None:
    procs, w = rig
    wrap = shifted(tmp_path, faketime)
    op = OperatorTool(w, wrap)
    _spawn_convoy(procs, w, {"ground": wrap, "F1": wrap})
    # The shift is real: the follower's stamps are the offset away from this clock.
    assert abs(_skew_s(w, "F1") - offset_s) < 1.0, _skew_s(w, "F1")
    assert abs(_skew_s(w, "L")) < 1.0

    # path: the operator's tool hears the leader's answer whatever its own clock says.
    res, took = op("path", "--leader", "L", "--shape", "circle", "--size", "1.0",
                   "--repetitions", "20", "--wait", "10")  # fmt: skip
    assert res.returncode == 0 and "accepted by L" in res.stdout, (res.stdout, res.stderr)
    start_ns = time.time_ns()
    procs.spawn("sim", *_sim_args(w), wrap=wrap)

    # tracking: a follower (and a simulator) with a clock off still drives.
    w.wait(lambda: _tracking_since(w, start_ns), 30.0, f"both tracking: {describe(w, IDS)}")

    # status: answers within its wait plus start-up, every row fresh on the operator's clock.
    res, took = op("status", "--json", "--wait", "2")
    assert res.returncode == 0, (res.stdout, res.stderr)
    rows = {r["id"]: r for r in json.loads(res.stdout)}
    # Aged on the operator's receive clock: neither an hour old nor refused as from the future
    # (a loaded machine may leave a heartbeat over the 1 s of `stale`).
    assert all(rows[r]["reported_state"] == "tracking" and rows[r]["age_s"] < 2.0 for r in IDS), [
        rows.get(r) for r in IDS
    ]
    assert took < 15.0
    print(f"{faketime}: ground status answered in {took:.1f} s")

    # staleness: the leader frozen, the shifted follower holds and its wheels stop.
    procs.signal("L", signal.SIGSTOP)
    try:
        w.wait(lambda: w.state("F1") == "holding", 5.0, f"F1 holding: {describe(w, IDS)}")
        held = _window(w, "F1", time.time_ns(), 1.0, "1 s of F1's robot time while it holds")
    finally:
        procs.signal("L", signal.SIGCONT)
    stopped = _still_after(held)
    assert stopped is not None and stopped < 0.5, f"F1 moved while holding ({stopped})"
    print(f"{faketime}: F1 held ({w.status['F1'][-1].message.detail!r}), still in {stopped:.2f} s")

    # estop: every wheel stops and every process latches the operator's id. The tool itself
    # exits 0 only once every live process reports the latch: a peer its session had not yet
    # connected to when it first sent hears a later send.
    res, took = op("estop", "--reason", "clock test")
    assert res.returncode == 0, (res.stdout, res.stderr)
    found = re.search(r"e-stop (\d+) sent", res.stdout)
    assert found, res.stdout
    estop_id, stop_ns = int(found.group(1)), time.time_ns()

    def latched() -> bool:
        last = {r: w.status[r][-1].message for r in (*IDS, "ground")}
        return all(m.state == "stopped" and estop_id in m.latches for m in last.values())

    try:
        w.wait(latched, 20.0, f"every process stopped with latch {estop_id}")
    except AssertionError as exc:
        said = {
            r: (m.state, m.latches, m.detail)
            for r in (*IDS, "ground")
            if (m := w.status[r][-1].message)
        }
        raise AssertionError(f"{exc}; what each said last: {said}") from None
    for rid in IDS:
        still = _still_after(_window(w, rid, stop_ns, 1.0, f"1 s of {rid}'s robot time"))
        assert still is not None and still < 0.3, f"{rid} did not stop on the e-stop ({still})"

    # resume: the tool says it cleared only once the robots' statuses show it, and they drive.
    res, took = op("resume", "--wait", "3")
    assert res.returncode == 0 and "clears" in res.stdout, (res.stdout, res.stderr)
    resume_ns = time.time_ns()
    w.wait(lambda: _tracking_since(w, resume_ns), 20.0, f"tracking again: {describe(w, IDS)}")
    assert all(estop_id not in w.status[r][-1].message.latches for r in IDS)
    procs.check_running()


def test_lockstep_across_four_clocks(rig: tuple[Procs, Watcher], tmp_path: Path) -> None:
    """The leader 3 s ahead, the follower an hour ahead and drifting, the simulator an hour
    behind, the station and the operator 10 s behind and drifting: every step is answered.

    Beside it, a ``ground status`` under libfaketime with the monotonic clock shifted too, where
    no timed wait of Python's returns (the state in which it once ran for minutes): the kernel's
    interval timer still ends it at three times ``--wait`` plus 20 s, saying what it heard."""
    procs, w = rig
    hung = ["env", f"LD_PRELOAD={LIBFAKETIME}", "FAKETIME=-10s"]
    # A fleet with no traffic: a message would wake its waits, which then return.
    fleet = ["--fleet", f"{w.fleet}quiet", *w.connect_args()]
    started = time.monotonic()
    status = procs.spawn("hung", "ground", "status", "--wait", "0.5", *fleet, wrap=hung)
    wraps = {
        "L": shifted(tmp_path, "+3s"),
        "F1": shifted(tmp_path, "+1h x1.0002"),
        "sim": shifted(tmp_path, "-1h"),
        "ground": shifted(tmp_path, "-10s x0.9998"),
    }
    _spawn_convoy(procs, w, wraps, lockstep=True)
    res, _ = OperatorTool(w, wraps["ground"])(
        "path", "--leader", "L", "--shape", "circle", "--size", "1.0", "--wait", "10"
    )
    assert res.returncode == 0, (res.stdout, res.stderr)
    sim = procs.spawn("sim", *_sim_args(w, "--lockstep", "--duration", "6"), wrap=wraps["sim"])
    try:
        sim.wait(timeout=60)
    except subprocess.TimeoutExpired:
        raise AssertionError(f"the lockstep world did not finish: {procs.log('sim')}") from None
    assert sim.returncode == 0, procs.log("sim")
    w.poll()
    for rid in IDS:
        steps = [r.message for r in w.truth[rid]]
        assert steps and steps[-1].robot_time >= 5.9, f"{rid}: {len(steps)} steps"
        travel = sum(math.hypot(b.x - a.x, b.y - a.y) for a, b in itertools.pairwise(steps))
        assert travel > 0.8, f"{rid} travelled {travel:.2f} m in 6 s of robot time"
        rejected = dict(w.status[rid][-1].message.rejected)
        assert rejected.get("lockstep_timeout", 0) == 0, rejected
    # Every step of the follower was decided on its predecessor's step before it.
    errors = [r.message.tracking_error for r in w.status["F1"] if r.message.state == "tracking"]
    assert errors and max(errors) < 0.05, max(errors or [math.inf])

    try:
        code = status.wait(timeout=60.0)
    except subprocess.TimeoutExpired:
        raise AssertionError("ground status outlived its deadline") from None
    took = time.monotonic() - started
    said = procs.log("hung")
    assert code == 1, said
    assert "convoy ground status: gave up after 21.5 s: no process of this fleet" in said, said
    assert took < 45.0
    print(f"ground status with every timed wait hung: exited 1 in {took:.1f} s")
