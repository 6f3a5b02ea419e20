"""Networks that misbehave, for real: the fleet across network namespaces, loss and a partition.

The base namespace runs the fleet's router; each robot (L, F1, F2) has a namespace of its own
holding a local router connected to the base's over the host's veth link, and its driver
(``convoy sim --id driver-<id>`` for that one robot) and its agent, both clients of that local
router, with the deploy/zenoh files, as on real machines (deploy/README.md): a robot's own
control loop stays on board, and only what other machines subscribe to crosses its link. The test
process watches through the router's Unix socket (see ``netns.py``). One fleet serves the whole
module, phase after phase, in real time (loss cannot be lockstepped):

1. clean links, then 10 % and then 30 % loss on F1's link (both directions);
2. F1 cut from the router for 3 s, then restored.

Figures are recorded on board: each robot's truth, reference, commands and feedback come from a
session on its own router (its Unix socket), as a robot's own log would, so the lossy link under
test does not also starve the measurement (at 30 % loss both ways, TCP's retransmission backoff
stalled F1's link for a whole 5 s window once, and the base then had no sample of F1 to judge).
What the fleet sees (status, liveliness, the partition's "heard again") goes through the base.

Figures: tracking of each robot per phase (rms distance of its true position from the reference
point its agent chose for that step, and from the leader's path), every wheel speed commanded and
measured against the path's own wheel-speed profile, and the partition's detection and rejoin
times. Loss and the cut last a wall time (what a network fault is); what the robots did is judged
on each one's own clock (its driver's robot time, placed in wall time by the driver's own stamps),
so every window covers the same stretch of each robot's run on an idle machine and a loaded one.
Each test prints its figures and writes them to ``netns_figures.json`` in its tmp dir
(docs/faults.md quotes them).
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from agent_helpers import (
    NS,
    REPO,
    Procs,
    Watcher,
    latched,
    long_circle,
    pose_arg,
    resume_all,
    robot_time_at,
    wait_until,
)
from convoy.agents.core.controllers import to_wheels
from convoy.agents.core.trajectories import Trajectory, trajectory_from_path
from convoy.agents.tools.track import chain_layout, start_poses
from convoy.protocol import keys
from convoy.protocol.bus import Received, Subscription
from convoy.protocol.config import ZenohConfig
from convoy.protocol.errors import BusError
from convoy.protocol.messages import EncoderFeedback, Pose, WheelCommand
from convoy.protocol.robot import PROFILES
from convoy.protocol.zenoh_bus import ZenohBus, open_bus
from netns import Lab, unavailable_reason

_WHY = unavailable_reason()
pytestmark = [
    pytest.mark.integration,
    pytest.mark.slow,
    pytest.mark.skipif(_WHY is not None, reason=f"network namespaces unusable: {_WHY}"),
]

IDS = ("L", "F1", "F2")
LOSSY = "F1"
CLIENT = str(REPO / "deploy" / "zenoh" / "client.json5")
ROUTER = str(REPO / "deploy" / "zenoh" / "router.json5")
ROBOT_ROUTER = str(REPO / "deploy" / "zenoh" / "robot-router.json5")
ON_BOARD = "tcp/127.0.0.1:7448"  # the robot router's listener (robot-router.json5)
START = 3.0  # s of robot time after the path is acknowledged: every follower is on the circle
WINDOW = 5.0  # s of each robot's own time measured per run
SPEC = PROFILES["default"]


def wheel_profile(traj: Trajectory, n: int = 4000) -> float:
    """The largest wheel speed (rad/s) the reference itself asks for."""
    peak = 0.0
    for t in np.linspace(0.0, traj.duration, n):
        ref = traj.sample(float(t))
        left, right = to_wheels(SPEC, ref.v, ref.w)
        peak = max(peak, abs(left), abs(right))
    return peak


@dataclass(frozen=True)
class Span:
    """One robot's measured window: robot times ``t0``-``t1`` of its own driver, and the wall
    times its driver stamped on the first and the last truth of it."""

    t0: float
    t1: float
    w0: int
    w1: int


@dataclass
class Fleet:
    lab: Lab
    procs: Procs
    watcher: Watcher
    traj: Trajectory
    profile: float
    out: Path
    #: Per robot, its own streams subscribed on its own router (see the module doc).
    subs: dict[str, dict[str, Subscription[Any]]] = field(default_factory=dict)
    truth: dict[str, list[Received[Pose]]] = field(default_factory=lambda: defaultdict(list))
    ref: dict[str, dict[int, Received[Pose]]] = field(default_factory=lambda: defaultdict(dict))
    cmd: dict[str, list[Received[WheelCommand]]] = field(default_factory=lambda: defaultdict(list))
    enc: dict[str, list[Received[EncoderFeedback]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    go_ns: int = 0

    def poll(self) -> None:
        self.watcher.poll()
        for rid, subs in self.subs.items():
            self.truth[rid] += subs["truth"].drain()
            for rec in subs["ref"].drain():
                self.ref[rid][rec.message.step] = rec
            self.cmd[rid] += subs["cmd"].drain()
            self.enc[rid] += subs["enc"].drain()

    def wait(self, pred: Any, timeout: float, what: str) -> float:
        def check() -> bool:
            self.poll()
            self.procs.check_running()
            return bool(pred())

        return wait_until(check, timeout, what)

    def robot_time(self, rid: str, wall_ns: int) -> float | None:
        """``rid``'s robot time at the wall time ``wall_ns``, from its on-board truth."""
        return robot_time_at(self.truth[rid], wall_ns)

    def ran(self, rid: str, wall_ns: int, seconds: float) -> bool:
        """Whether ``rid``'s driver has run ``seconds`` of robot time past ``wall_ns``."""
        t = self.robot_time(rid, wall_ns)
        return t is not None and self.truth[rid][-1].message.robot_time >= t + seconds - 1e-9

    def run_for(self, wall_ns: int, seconds: float, what: str) -> None:
        """Wait until every robot's driver has run ``seconds`` of robot time past ``wall_ns``."""
        self.wait(lambda: all(self.ran(r, wall_ns, seconds) for r in IDS), seconds + 30.0, what)

    def span(self, rid: str, wall_ns: int, start: float, length: float) -> Span:
        """``rid``'s window from ``start`` to ``start + length`` s of robot time past ``wall_ns``
        (every sample of it on board: see :meth:`run_for`)."""
        t = self.robot_time(rid, wall_ns)
        assert t is not None, f"no truth of {rid} after the window's start"
        t0, t1 = t + start, t + start + length
        inside = [r.message for r in self.truth[rid] if t0 <= r.message.robot_time <= t1]
        assert inside, f"no truth of {rid} in robot time {t0:.2f}-{t1:.2f}"
        return Span(t0, t1, inside[0].header.stamp_ns, inside[-1].header.stamp_ns)

    def truth_in(self, rid: str, span: Span) -> list[Pose]:
        """``rid``'s true poses in robot time ``span`` (a sample delayed by the lossy link still
        counts in the window it belongs to)."""
        return [r.message for r in self.truth[rid] if span.t0 <= r.message.robot_time <= span.t1]

    def tracking(self, rid: str, span: Span) -> dict[str, float]:
        truth = self.truth_in(rid, span)
        assert len(truth) > 50, f"{rid}: only {len(truth)} truth samples in the window"
        refs = self.ref[rid]
        to_ref = [
            math.hypot(p.x - refs[p.step].message.x, p.y - refs[p.step].message.y)
            for p in truth
            if p.step in refs
        ]
        lateral = [self.traj.lateral_distance(p.x, p.y) for p in truth]
        return {
            "rms_to_ref_m": float(np.sqrt(np.mean(np.square(to_ref)))) if to_ref else math.nan,
            "rms_path_m": float(np.sqrt(np.mean(np.square(lateral)))),
            "ref_coverage": len(to_ref) / len(truth),
            "samples": len(truth),
        }

    def peak_wheel(self, since_ns: dict[str, int] | int = 0) -> dict[str, float]:
        """Per robot: the largest wheel speed commanded or measured from the wall time
        ``since_ns`` on (one for all, or one per robot), by its sender's stamp."""
        peaks: dict[str, float] = {}
        for rid in IDS:
            since = since_ns if isinstance(since_ns, int) else since_ns[rid]
            speeds = [
                max(abs(c.message.left), abs(c.message.right))
                for c in self.cmd[rid]
                if c.message.header.stamp_ns >= since
            ]
            speeds += [
                max(abs(e.message.left_speed), abs(e.message.right_speed))
                for e in self.enc[rid]
                if e.message.header.stamp_ns >= since
            ]
            peaks[rid] = round(max(speeds, default=0.0), 3)
        return peaks

    def all_tracking_and_moving(self, since_ns: int) -> bool:
        return all(
            self.watcher.state(r) == "tracking" and self.watcher.moving(r, since_ns) for r in IDS
        )


def _on_board(lab: Lab, fleet: str, rid: str) -> tuple[ZenohBus, dict[str, Subscription[Any]]]:
    """A session on ``rid``'s own router and its streams' subscriptions. Concrete keys only:
    nothing of the other robots is asked for, so nothing more crosses the link under test."""
    sock = f"unixsock-stream/{lab.sockdir / f'{rid}.sock'}"
    bus = open_bus(ZenohConfig(mode="client", connect=(sock,)), source=f"onboard-{rid}")
    streams = {
        "truth": (keys.truth_key, Pose),
        "ref": (keys.ref_key, Pose),
        "cmd": (keys.cmd_key, WheelCommand),
        "enc": (keys.encoder_key, EncoderFeedback),
    }
    subs: dict[str, Subscription[Any]] = {
        name: bus.subscribe(builder(fleet, rid), cls, mode="queue", maxlen=200_000)
        for name, (builder, cls) in streams.items()
    }
    return bus, subs


def _connect_watcher(fleet: str, endpoint: str, timeout: float = 20.0) -> Watcher:
    give_up = time.monotonic() + timeout
    while True:
        try:
            return Watcher(fleet, client_of=endpoint)
        except BusError:
            if time.monotonic() > give_up:
                raise
            time.sleep(0.1)  # polling for the router's listener, not synchronising data


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Lab, Path]]:
    """The namespaces and the router, shared by every run of the module."""
    out = tmp_path_factory.mktemp("netns")
    lab = Lab()
    procs = Procs(out)
    try:
        for rid in IDS:
            lab.add_host(rid)
        procs.spawn(
            "router",
            *("router", "-c", ROUTER, "-l", "tcp/0.0.0.0:7447", "-l", lab.router_socket),
            wrap=lab.base_prefix(),
        )
        _connect_watcher("probe", lab.router_socket).close()
        for rid, h in lab.hosts.items():
            # Its Unix socket is the test's readiness probe (the namespace's loopback is not
            # reachable from here); the robot's own processes use the loopback listener.
            sock = f"unixsock-stream/{lab.sockdir / f'{rid}.sock'}"
            procs.spawn(
                f"router-{rid}",
                *("router", "-c", ROBOT_ROUTER, "-e", f"tcp/{h.base_addr}:7447"),
                *("-l", ON_BOARD, "-l", sock),
                wrap=h.exec_prefix(),
            )
            _connect_watcher("probe", sock).close()
        yield lab, out
    finally:
        procs.close()
        lab.close()


@contextlib.contextmanager
def run_fleet(lab: Lab, out: Path, name: str) -> Iterator[Fleet]:
    """A fresh fleet ``name`` (its own key space), tracking a circle, every robot on it."""
    (out / name).mkdir()
    procs = Procs(out / name)
    w = _connect_watcher(name, lab.router_socket)
    sessions: list[ZenohBus] = []
    try:
        subs: dict[str, dict[str, Subscription[Any]]] = {}
        for rid in IDS:
            bus, subs[rid] = _on_board(lab, name, rid)
            sessions.append(bus)
        path = long_circle()
        traj = trajectory_from_path(path, SPEC)
        f = Fleet(lab, procs, w, traj, wheel_profile(traj), out, subs)
        layout = chain_layout(len(IDS) - 1, 0.30, "predecessor")
        poses = start_poses(len(IDS) - 1, 0.30, (0.0, 0.0, math.pi / 2))
        for (rid, follows, gap), pose in zip(layout, poses, strict=True):
            h = lab.hosts[rid]
            conn = ["--fleet", name, "-m", "client", "-e", ON_BOARD, "-c", CLIENT]
            driver = ["sim", "--id", f"driver-{rid}", "--robot", f"{rid}@{pose_arg(pose)}"]
            procs.spawn(f"driver-{rid}", *driver, "--seed", "3", *conn, wrap=h.exec_prefix())
            common = ["--id", rid, f"--start={pose_arg(pose)}", "--no-bootstrap", *conn]
            common += ["--log-level", "INFO"]
            if follows is None:
                procs.spawn(rid, "leader", *common, wrap=h.exec_prefix())
            else:
                follow = ["--follow", follows, "--gap", f"{gap:.9g}"]
                procs.spawn(rid, "follower", *common, *follow, wrap=h.exec_prefix())
        want = set(IDS) | {f"driver-{r}" for r in IDS}
        f.wait(lambda: want <= set(w.alive_ids()), 60.0, f"{sorted(want)} alive")
        w.send_path("L", path)
        f.go_ns = time.time_ns()
        f.wait(lambda: f.all_tracking_and_moving(f.go_ns), 30.0, "the fleet tracking and moving")
        yield f
    finally:
        for h in lab.hosts.values():
            h.heal()
        procs.close()
        for bus in sessions:
            bus.close()
        w.close()


def _figures(f: Fleet, spans: dict[str, Span], since: int) -> dict[str, Any]:
    return {
        "tracking": {rid: f.tracking(rid, spans[rid]) for rid in IDS},
        "peak_wheel_rad_s": f.peak_wheel({rid: spans[rid].w0 for rid in IDS}),
        "start_peak_wheel_rad_s": f.peak_wheel(),
        "profile_rad_s": f.profile,
        "states": {rid: sorted({r.message.state for r in f.watcher.status[rid]}) for rid in IDS},
        # What each robot said other than tracking from the loss on (s from the window's start,
        # by the agent's stamp; negative: before it): a hold (a retransmission stall past the
        # deadline) explains a gap to the reference in the window.
        "not_tracking_in_window": {
            rid: [
                (
                    round((h.stamp_ns - spans[rid].w0) / NS, 2),
                    r.message.state,
                    r.message.detail[:60],
                )
                for r in f.watcher.status[rid]
                if since <= (h := r.message.header).stamp_ns <= spans[rid].w1
                and r.message.state != "tracking"
            ][:8]
            for rid in IDS
        },
    }


def _measure(f: Fleet, loss: float) -> dict[str, Any]:
    """Track for WINDOW s of each robot's own time from START s after the path was acknowledged
    (loss on F1's link from before the window starts)."""
    lossy = f.lab.hosts[LOSSY]
    loss_ns = time.time_ns()
    if loss > 0:
        lossy.loss(loss)
    f.run_for(f.go_ns, START + WINDOW, "the measured window of every robot's own time")
    lossy.heal()
    spans = {rid: f.span(rid, f.go_ns, START, WINDOW) for rid in IDS}
    # Statuses cross the lossy link: wait for one stamped after each window (they come in order).
    f.wait(
        lambda: all(
            any(r.message.header.stamp_ns > spans[rid].w1 for r in f.watcher.status[rid])
            for rid in IDS
        ),
        20.0,
        "every robot's statuses of the window",
    )
    f.procs.check_running()
    return _figures(f, spans, since=loss_ns)


def _partition(f: Fleet) -> dict[str, Any]:
    """Cut F1 from the router for 3 s, then restore; detection, travel and rejoin figures."""
    w, host = f.watcher, f.lab.hosts[LOSSY]
    n_f2 = len(w.status["F2"])
    host.partition()
    cut_ns = time.time_ns()
    detect = f.wait(
        lambda: any(r.message.state == "holding" for r in w.status["F2"][n_f2:]),
        5.0,
        "F2 to hold behind the cut-off F1",
    )
    f.wait(lambda: time.time_ns() >= cut_ns + 3 * NS, 5.0, "3 s of partition")
    # (on board: L's own record, which the cut does not touch)
    leader_moving = any(
        r.message.v > 0.02 for r in f.truth["L"] if r.message.header.stamp_ns >= cut_ns + NS
    )
    n_truth = len(w.truth[LOSSY])
    host.heal()
    heal_ns = time.time_ns()
    heard = f.wait(lambda: len(w.truth[LOSSY]) > n_truth, 15.0, "F1's driver heard again")
    # An outage past --rearm-after (2 s) latches a hold in F1 (L's poses did not reach it) and
    # F2 (F1's did not reach it): they wait for an operator's Resume naming the latches.
    f.wait(lambda: all(latched(w, r) for r in ("F1", "F2")), 10.0, "F1 and F2 to latch their holds")
    held = {r: (w.state(r), w.status[r][-1].message.detail) for r in ("F1", "F2")}
    # Still from the heal to 1 s of each one's own time past the latch, by its on-board truth.
    f.run_for(time.time_ns(), 1.0, "1 s of every robot's own time latched")
    still = not any(
        r.message.v > 0.02
        for rid in (LOSSY, "F2")
        for r in f.truth[rid]
        if r.message.header.stamp_ns >= heal_ns
    )
    resume_ns = time.time_ns()
    resume_all(w, IDS)
    rejoin = f.wait(lambda: f.all_tracking_and_moving(resume_ns), 20.0, "the fleet rejoined")
    # 2 s of each robot's own time back on the circle, for a sprint to show in the peaks
    f.run_for(time.time_ns(), 2.0, "2 s of every robot's own time after the rejoin")
    f.procs.check_running()
    # Where F1 was when the cut began and when it ended, by its driver's own stamps: the
    # watcher may lag the fleet on a busy machine, so the last sample received is not "now".
    stamped = [r.message for r in f.truth[LOSSY]]
    at_cut = [p for p in stamped if p.header.stamp_ns <= cut_ns][-1]
    at_heal = next(p for p in stamped if p.header.stamp_ns >= heal_ns)
    return {
        "f2_holding_after_s": round(detect, 3),
        "leader_moving_during_cut": leader_moving,
        "f1_travel_during_cut_m": round(at_heal.arc_length - at_cut.arc_length, 3),
        "f1_speed_at_heal_m_s": round(at_heal.v, 3),
        "f1_heard_after_heal_s": round(heard, 3),
        "held_after_heal": held,
        "still_until_resume": still,
        "rejoin_after_resume_s": round(rejoin, 3),
        "peak_wheel_after_cut_rad_s": f.peak_wheel(cut_ns),
        "profile_rad_s": f.profile,
    }


def _record(out: Path, name: str, value: Any) -> None:
    path = out / "netns_figures.json"
    figures = json.loads(path.read_text()) if path.exists() else {}
    figures[name] = value
    path.write_text(json.dumps(figures, indent=2))
    print(f"\n{name}: {json.dumps(value)}")


@pytest.fixture(scope="module")
def clean(lab: tuple[Lab, Path]) -> dict[str, Any]:
    """The clean run's figures, then a 3 s partition of F1 in the same run."""
    with run_fleet(*lab, "nclean") as f:
        figures = _measure(f, 0.0)
        _record(lab[1], "clean", figures)
        figures["partition"] = _partition(f)
    _record(lab[1], "partition", figures["partition"])
    return figures


@pytest.fixture(scope="module")
def loss10(lab: tuple[Lab, Path]) -> dict[str, Any]:
    with run_fleet(*lab, "nloss10") as f:
        figures = _measure(f, 0.10)
    _record(lab[1], "loss10", figures)
    return figures


@pytest.fixture(scope="module")
def loss30(lab: tuple[Lab, Path]) -> dict[str, Any]:
    with run_fleet(*lab, "nloss30") as f:
        figures = _measure(f, 0.30)
    _record(lab[1], "loss30", figures)
    return figures


def _over(
    figures: dict[str, Any], factor: float, key: str = "peak_wheel_rad_s"
) -> dict[str, float]:
    limit = factor * figures["profile_rad_s"]
    return {rid: v for rid, v in figures[key].items() if v > limit}


def _over_profile(figures: dict[str, Any], key: str = "peak_wheel_rad_s") -> dict[str, float]:
    return _over(figures, 1.1, key)


def test_clean_links_track_within_the_wheel_profile(clean: dict[str, Any]) -> None:
    for rid in IDS:
        assert clean["tracking"][rid]["rms_path_m"] < 0.05, clean
    assert _over_profile(clean) == {}, clean


#: The least of the 10 % loss run's allowance over the clean run (m).
SLACK_M = 0.005


def test_10pct_loss_on_a_follower_link_tracks_within_twice_the_clean_run(
    lab: tuple[Lab, Path], clean: dict[str, Any], loss10: dict[str, Any]
) -> None:
    """F1 stays on its path within 2x the clean run, and within 2x of its reference unless it
    held. Random loss over TCP now and then stalls the lossy link past the agent's deadline (in
    about half the first runs: the retransmission of a retransmission); F1 then holds, as it
    must on stale data, and closes the gap no faster than its governor allows (the sprint and
    profile tests below bound that), so its distance to the reference in that run measures the
    hold, not its tracking (3.1-4.7 cm against 0.5-0.7 cm clean: in 6 module runs each of the 4
    misses had held, none of the 4 passing runs had)."""

    def bound(clean_m: float) -> float:
        # Twice the clean run, but never under it plus 5 mm: a clean run a few mm off its path
        # varies by that much between runs of the same code on a busy machine.
        return max(2 * clean_m, clean_m + SLACK_M)

    def within(figures: dict[str, Any]) -> bool:
        lossy, ref = figures["tracking"][LOSSY], clean["tracking"][LOSSY]
        if lossy["rms_path_m"] > bound(ref["rms_path_m"]):
            return False
        held = any(s == "holding" for _, s, _ in figures["not_tracking_in_window"][LOSSY])
        return held or lossy["rms_to_ref_m"] <= bound(ref["rms_to_ref_m"])

    if within(loss10):
        return
    # Up to two fresh runs decide; a link that costs more than 2x every time still fails.
    runs = [loss10]
    for tag in ("nloss10b", "nloss10c"):
        with run_fleet(*lab, tag) as f:
            again = _measure(f, 0.10)
        _record(lab[1], "loss10_again", again)
        if within(again):
            return
        runs.append(again)
    raise AssertionError((runs, clean))


def test_10pct_loss_on_a_follower_link_leaves_the_leader_undisturbed(
    clean: dict[str, Any], loss10: dict[str, Any]
) -> None:
    assert loss10["tracking"]["L"]["rms_path_m"] <= 2 * clean["tracking"]["L"]["rms_path_m"]
    assert loss10["tracking"][LOSSY]["rms_path_m"] < 0.1, loss10


#: No sprint: before the follower's governor, F1 and F2 closed a lost gap at the wheel cap
#: (16.7 rad/s, 2.36x the profile). This coarser bound stays beside the profile + 10 % tests
#: below, so a regression shows which of the two it broke.
NO_SPRINT = 1.5


def test_no_follower_sprints_to_catch_up_after_loss_or_a_partition(
    clean: dict[str, Any], loss10: dict[str, Any], loss30: dict[str, Any]
) -> None:
    assert _over(loss10, NO_SPRINT) == {}, loss10
    assert _over(loss30, NO_SPRINT) == {}, loss30
    assert _over(clean["partition"], NO_SPRINT, "peak_wheel_after_cut_rad_s") == {}, clean


def test_10pct_loss_never_drives_a_wheel_beyond_the_profile(loss10: dict[str, Any]) -> None:
    assert _over_profile(loss10) == {}, loss10


def test_30pct_loss_never_drives_a_wheel_beyond_the_profile(loss30: dict[str, Any]) -> None:
    assert _over_profile(loss30) == {}, loss30


def test_30pct_loss_leader_ahead_undisturbed_lossy_follower_never_runs_away(
    clean: dict[str, Any], loss30: dict[str, Any]
) -> None:
    # Loss on F1's link must not disturb the leader ahead of it, and F1 stays on the path.
    assert loss30["tracking"]["L"]["rms_path_m"] <= 2 * clean["tracking"]["L"]["rms_path_m"]
    assert loss30["tracking"][LOSSY]["rms_path_m"] < 0.15, loss30


def test_partitioned_follower_stops_its_successor_holds_and_both_rejoin(
    clean: dict[str, Any],
) -> None:
    part = clean["partition"]
    assert part["f2_holding_after_s"] < 1.0, part
    # Cut off from the fleet (its driver and agent still talk through its own router), F1 holds
    # on its stale predecessor; had it kept going it would have covered 0.6 m in the 3 s.
    assert part["f1_travel_during_cut_m"] < 0.15, part
    assert abs(part["f1_speed_at_heal_m_s"]) < 0.01, part
    assert part["still_until_resume"], part
    assert all(state == "holding" for state, _ in part["held_after_heal"].values()), part
    assert part["rejoin_after_resume_s"] < 10.0, part


def test_partitioned_follower_rejoins_without_a_wheel_beyond_the_profile(
    clean: dict[str, Any],
) -> None:
    assert _over_profile(clean["partition"], "peak_wheel_after_cut_rad_s") == {}, clean
