"""The ground station: choose the path, watch every robot, stop and resume the fleet, record runs.

Two kinds of command share this module:

* one-shot tools (``convoy ground path|status|watch|estop|resume``) that open a session, act, and
  leave;
* the station (``convoy ground run``, also ``record`` and ``view``), a long-running process that
  serves the current path of every leader on a queryable (a leader starting late picks it up) and
  the last pose of every robot (an agent restarting mid-run resumes from it), collects every robot's
  truth, estimate and reference by step for the run's metrics, and feeds the optional Rerun
  dashboard.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import signal
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

from convoy.agents.runtime.operator import Operator
from convoy.agents.runtime.session import (
    AgentContext,
    AgentLatches,
    BusOptions,
    StatusPublisher,
    install_stop_signals,
    open_bus,
)
from convoy.agents.runtime.station import (
    DEFAULT_MAX_ROBOTS,
    DEFAULT_MAX_UNVOUCHED,
    STREAMS,
    GroundStation,
    RobotEntry,
)
from convoy.protocol import keys
from convoy.protocol.bus import Bus
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Path
from convoy.protocol.robot import PROFILES
from convoy.protocol.text import printable

__all__ = [
    "GroundStation",
    "RobotEntry",
    "StationOptions",
]

log = logging.getLogger("convoy.ground")


@dataclass(frozen=True, kw_only=True)
class StationOptions:
    """``convoy ground ACTION``: the station's and its one-shot tools' options (each action uses
    its own; the rest keep their defaults). Times in s, distances in m.

    Attributes:
        bus: the fleet's bus.
        ground_command: the action (``path``, ``status``, ``watch``, ``estop``, ``resume``,
            ``run``, ``record``, ``view``, ``ui``).
        robot_profile: the robots' geometry and limits (paths are checked against it).
        shape, size, speed, waypoints, repetitions, controller, start, from_robot, leader,
            wait: ``path``: the path sent, to which leader, and how long to wait for it.
        json, period, duration: ``status``/``watch``: output as JSON, refresh period, how long.
        reason, latch: ``estop``/``resume``: the reason sent and the latch ids to clear.
        rrd, mcap, serve, foxglove, robots, report, max_robots, max_unvouched: the station's
            recordings, viewers, expected layout, report file, and bounds on robots kept and
            on ids kept that it cannot vouch for.
    """

    bus: BusOptions
    ground_command: str = "run"
    robot_profile: str = "default"
    shape: str = "circle"
    size: float = 1.0
    speed: float = 0.2
    waypoints: str | None = None
    repetitions: int = 1
    leader: str = "L"
    controller: str | None = None
    wait: float = 0.0
    start: tuple[float, float, float] | None = None
    from_robot: bool = False
    json: bool = False
    period: float = 0.5
    duration: float | None = None
    reason: str = "operator"
    latch: tuple[int, ...] = ()
    rrd: str | None = None
    mcap: str | None = None
    serve: str | None = None
    foxglove: str | None = None
    robots: tuple[RobotEntry, ...] = ()
    report: str | None = None
    max_robots: int = DEFAULT_MAX_ROBOTS
    max_unvouched: int = DEFAULT_MAX_UNVOUCHED


# -- one-shot tools -------------------------------------------------------------------------------
def path_of(opts: StationOptions, start: tuple[float, float, float] | None = None) -> Path:
    """The path the options describe, starting at ``start`` (else their ``start``, else 0,0,90)."""
    from convoy.agents.runtime.files import load_waypoints

    points: tuple[tuple[float, float], ...] = ()
    shape = opts.shape
    if opts.waypoints:
        shape, points = "waypoints", tuple(load_waypoints(opts.waypoints))
    sx, sy, sth = start or opts.start or (0.0, 0.0, math.pi / 2)
    try:
        return Path(
            path_id=time.time_ns() // 1000,
            shape=shape,
            size=opts.size,
            speed=opts.speed,
            repetitions=max(1, opts.repetitions),
            points=points,
            controller=opts.controller,
            start_x=sx,
            start_y=sy,
            start_theta=sth,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def _station(opts: StationOptions, source: str, **kw: Any) -> tuple[Bus, Operator]:
    bus = open_bus(opts.bus, source=source)
    op = Operator.of(GroundStation(bus, opts.bus.fleet, spec=PROFILES[opts.robot_profile], **kw))
    _OPENED.append(op)
    return bus, op


#: The operators this process's one-shot tool opened: what it heard is said if it gives up.
_OPENED: list[Operator] = []
#: A one-shot tool's hard deadline past its own waits (s): opening and closing the session.
DEADLINE_SLACK = 20.0


class _Overdue(Exception):
    pass


@contextlib.contextmanager
def _deadline(seconds: float, gave_up: Callable[[], None]) -> Iterator[None]:
    """Call ``gave_up`` and raise :class:`_Overdue` in the main thread once ``seconds`` of real
    time have passed, on the kernel's interval timer: whatever a wait inside does (a clock
    stepped under it, a peer that never answers), the tool ends. Closing the session on the way
    out gets :data:`DEADLINE_SLACK` more, then the process exits 1 at once."""

    def fire(signum: int, frame: Any) -> None:
        gave_up()
        signal.signal(signal.SIGALRM, lambda *_: os._exit(1))
        signal.setitimer(signal.ITIMER_REAL, DEADLINE_SLACK)
        raise _Overdue

    old = signal.signal(signal.SIGALRM, fire)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


def one_shot(func: Callable[[StationOptions], int]) -> Callable[[StationOptions], int]:
    """A ``convoy ground`` one-shot with a deadline: three times its ``--wait`` (``path
    --from-robot`` waits for a pose, the leader and its answer in turn) plus
    :data:`DEADLINE_SLACK`. Past it the tool says what it heard and exits 1."""

    def run(opts: StationOptions) -> int:
        limit = 3 * float(opts.wait) + DEADLINE_SLACK

        def gave_up() -> None:
            heard = _OPENED[-1].seen() if _OPENED else "no session opened"
            print(
                f"convoy ground {opts.ground_command}: gave up after {limit:.1f} s: {heard}",
                file=sys.stderr,
                flush=True,
            )

        try:
            with _deadline(limit, gave_up):
                return func(opts)
        except _Overdue:
            return 1

    return run


@one_shot
def cmd_path(opts: StationOptions) -> int:
    path = path_of(opts)
    from convoy.agents.core.trajectories import trajectory_from_path

    traj = trajectory_from_path(path, PROFILES[opts.robot_profile])  # refuse before connecting
    leader = keys.validate_id(opts.leader)
    streams = ("status", "pose") if opts.from_robot else ("status",)
    bus, op = _station(opts, "ground-cli", serve=False, streams=streams)
    with bus:
        if opts.from_robot:
            # The leader's own last pose (its agent's, not anyone's on the key): the path starts
            # where the robot believes it is, so it neither sprints nor turns round to a start.
            def located() -> bool:
                view = op.station.robots.get(leader)
                return view is not None and view.vouched_pose is not None

            if not op.wait(located, opts.wait):
                raise ConfigError(
                    f"--from-robot: no pose from leader {leader!r} in {opts.wait:g} s"
                )
            pose = op.station.robots[leader].vouched_pose
            assert pose is not None
            path = path_of(opts, start=(pose.x, pose.y, pose.theta))
            traj = trajectory_from_path(path, PROFILES[opts.robot_profile])
        op.send_path(leader, path, wait=opts.wait)
    print(
        f"path {path.path_id} ({path.shape}, size {path.size} m, {path.speed} m/s, "
        f"{traj.length:.2f} m, {traj.duration:.1f} s) accepted by {opts.leader}"
    )
    return 0


def _status_rows(op: Operator) -> list[str]:
    rows = [
        f"{'id':<8} {'role':<9} {'alive':<6} {'state':<9} {'age':>6} {'follows':<8} "
        f"{'error':>9}  detail"
    ]
    for r in op.status_table():
        age = "-" if r["age_s"] is None else f"{r['age_s']:5.1f}s"
        err = r["tracking_error_m"]
        detail = printable(r["detail"])
        if r["state"] in ("lost", "stale") and r["reported_state"]:
            detail = f"(last said {r['reported_state']}: {detail})"
        rows.append(
            f"{printable(r['id']):<8} {printable(r['role']):<9} "
            f"{'yes' if r['alive'] else 'NO':<6} {r['state']:<9} {age:>6} "
            f"{printable(r['follows'] or '-'):<8} "
            f"{(f'{1000 * err:7.1f}mm' if err is not None else '-'):>9}  {detail}"
        )
    return rows


@one_shot
def cmd_status(opts: StationOptions) -> int:
    bus, op = _station(opts, "ground-cli", serve=False, streams=("status",))
    with bus:
        op.wait(lambda: False, opts.wait)
        if opts.json:
            print(json.dumps(op.status_table(), indent=2))
        else:
            print("\n".join(_status_rows(op)))
    return 0


def cmd_watch(opts: StationOptions) -> int:
    bus, op = _station(opts, "ground-watch", serve=False, streams=("status", "pose"))
    st = op.station
    stop = threading.Event()
    install_stop_signals(stop, bus)
    end = None if opts.duration is None else time.monotonic() + opts.duration
    tty = sys.stdout.isatty() and not opts.json
    with bus:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            op.wait(lambda: stop.is_set(), opts.period)
            if opts.json:  # one JSON object per refresh, one per line
                poses = {
                    rid: {"x": v.pose.x, "y": v.pose.y, "theta": v.pose.theta, "v": v.pose.v}
                    for rid, v in sorted(st.robots.items())
                    if v.pose is not None
                }
                line = {"fleet": opts.bus.fleet, "time": time.time(), "robots": op.status_table()}
                print(json.dumps({**line, "poses": poses}), flush=True)
                continue
            rows = _status_rows(op)
            rows.insert(0, f"fleet {opts.bus.fleet}  {time.strftime('%H:%M:%S')}")
            for rid, v in sorted(st.robots.items()):
                if v.pose is not None:
                    p = v.pose
                    rows.append(
                        f"  {printable(rid):<6} x {p.x:+7.3f} y {p.y:+7.3f} "
                        f"th {math.degrees(p.theta):+7.1f}deg"
                        f" v {p.v:+5.2f} s {p.arc_length:7.2f} q {p.quality:.2f}"
                    )
            out = "\n".join(rows)
            print(("\x1b[2J\x1b[H" if tty else "") + out, flush=True)
    return 0


#: s ``ground estop`` re-sends its e-stop for, at most, until every live process reports it.
ESTOP_WAIT = 3.0


@one_shot
def cmd_estop(opts: StationOptions) -> int:
    bus, op = _station(opts, "ground-cli", serve=False, streams=("status",))
    with bus:
        msg = op.estop(opts.reason)
        left, contested = op.confirm_stopped(msg, ESTOP_WAIT)
        heard = op.seen() if left or contested else ""
    print(f"e-stop {msg.estop_id} sent to fleet {opts.bus.fleet}")
    if contested:
        # Two senders claim these ids: neither one's status is the robot's, so the tool cannot
        # say whether the robot latched; it sent to it for the whole wait and says so.
        print(
            f"convoy ground estop: cannot confirm {', '.join(map(printable, contested))}: two "
            f"senders claim its status (heard: {heard})",
            file=sys.stderr,
        )
    if left:
        print(
            f"convoy ground estop: e-stop {msg.estop_id} not reported after {ESTOP_WAIT:g} s by "
            f"{', '.join(map(printable, left))} (heard: {heard})",
            file=sys.stderr,
        )
        return 1
    return 0


@one_shot
def cmd_resume(opts: StationOptions) -> int:
    bus, op = _station(opts, "ground-cli", serve=False, streams=("status",))
    with bus:
        if opts.latch:
            ids = tuple(opts.latch)
            op.resume(ids, opts.reason)
        else:
            ids = op.resume_all(opts.wait, opts.reason)
        # Said only once the processes' own statuses show it: one that refused or missed the
        # Resume keeps its latch, and the tool says so rather than that the fleet resumed.
        left = op.confirm_resumed(ids, opts.wait) if ids else {}
        heard = op.seen() if left else ""
    if not ids:
        print(f"nothing to resume in fleet {opts.bus.fleet}: no live process reports a latch")
        return 0
    if left:
        held = "; ".join(f"{i} at {', '.join(map(printable, r))}" for i, r in sorted(left.items()))
        print(
            f"convoy ground resume: {len(left)} of {len(ids)} latch(es) still held after "
            f"{opts.wait:g} s: {held} (heard: {heard})",
            file=sys.stderr,
        )
        return 1
    print(f"resume sent to fleet {opts.bus.fleet}: clears {len(ids)} latch(es)")
    return 0


#: The station's loop takes in the per-step streams once per this many s (the latency it adds to
#: a recorded step, a status row or a served pose; an e-stop is handled on arrival).
STATION_PERIOD = 0.02


def _station_state(st: GroundStation, latch: AgentLatches) -> tuple[str, str]:
    """The station's own row: ``stopped`` while it knows of an e-stop, ``tracking`` while it serves
    a path to a live leader, else ``idle``."""
    if latch.stopped:
        return "stopped", f"e-stop: {latch.reason}"
    alive = st.alive_robots()
    live = [r for r in st.paths if "leader" in alive.get(r, ())]
    # status_table's rows marked alive, without building the table every period
    n = sum(1 for r in alive if r != "ground")
    if live:
        return "tracking", f"serving the path of {', '.join(sorted(live))}; {n} live processes"
    return "idle", f"no live leader with a path; {n} live processes"


def cmd_run(opts: StationOptions, web_page: Callable[[GroundStation], Any] | None = None) -> int:
    """The station's loop. ``web_page(station)``, when given, starts a page served beside it
    (``convoy ground ui``): its ``run_pending()`` runs on this loop and ``close()`` at the end."""
    layout = list(opts.robots)
    # Before anything listens: a SIGTERM while the viewer server or the session is starting must
    # end the run cleanly (exit 0, report written), not by the default action.
    stop = threading.Event()
    install_stop_signals(stop)
    rrd, mcap = _recording_files(opts)
    foxglove = opts.foxglove
    if foxglove:
        from convoy.agents.nodes.foxglove_view import open_foxglove, parse_address

        parse_address(foxglove)  # refused before anything starts
    serve = opts.serve
    if serve is None and opts.ground_command == "view" and not foxglove:
        serve = VIEW_SERVE  # `ground view` alone hosts the Rerun server
    sinks: list[Any] = []  # listeners that record or show the run: every stream to each
    if rrd or serve is not None:
        from convoy.agents.nodes.dashboard import open_sink

        spec = PROFILES[opts.robot_profile]
        sinks.append(open_sink(rrd=rrd, serve=serve, layout=layout, spec=spec))
    if mcap:
        from convoy.agents.nodes.mcap_recorder import open_mcap

        sinks.append(open_mcap(mcap, layout=layout, spec=PROFILES[opts.robot_profile]))
    if foxglove:
        sinks.append(open_foxglove(foxglove, layout=layout, spec=PROFILES[opts.robot_profile]))
    sink = sinks or None
    streams = STREAMS if sink is not None else tuple(x for x in STREAMS if x != "cmd")
    # The report reads a reference for leaders only: without a dashboard or a page to draw the
    # followers' references, not receiving them saves a third of what the station decodes.
    leaders = tuple(dict.fromkeys(e.robot_id for e in layout if e.follows is None))
    bus, op = _station(
        opts,
        "ground",
        record_steps=bool(opts.report) or bool(layout and sink),
        streams=streams,
        max_robots=max(1, opts.max_robots),
        max_unvouched=opts.max_unvouched,
        ref_robots=None if sink is not None or web_page is not None else leaders,
        polled=True,
    )
    st = op.station
    install_stop_signals(stop, bus)  # the same event; now a signal also wakes the loop
    st.listeners.extend(sinks)
    end = None if opts.duration is None else time.monotonic() + opts.duration
    with bus:
        token = bus.declare_token(keys.alive_key(opts.bus.fleet, "ground", "ground"))
        ctx = AgentContext(bus, opts.bus.fleet, "ground", "ground", stop=stop)
        latch = AgentLatches(bus, opts.bus.fleet)
        own = StatusPublisher(ctx, "ground", None, latches=latch)
        web = web_page(st) if web_page is not None else None
        try:
            while not stop.is_set() and (end is None or time.monotonic() < end):
                bus.wakeup.clear()  # before reading: what arrives from here on wakes the next turn
                st.poll()
                latch.poll()
                state, detail = _station_state(st, latch)
                own.update(state, detail=detail)
                if web is not None:
                    web.run_pending()
                # One turn a period drains what the streams brought meanwhile; anything else that
                # sets wakeup (an e-stop, a path, a token, the page, a signal) starts one at once.
                bus.wakeup.wait(STATION_PERIOD)
            st.poll()
        finally:
            own.update("stopped", detail="station exiting")
            if web is not None:
                web.close()
            token.close()
            rep = st.report(layout) if (opts.report or sink is not None) and layout else None
            if rep is not None and opts.report:
                rep["ground_rejected"] = dict(Counter(bus.rejected()) + st.rejected)
                with open(opts.report, "w") as fh:
                    json.dump(rep, fh, indent=2)
            for each in sinks:
                if rep is not None:
                    each.log_report(rep)
                each.close()
    return 0


#: Where ``convoy ground view`` hosts its Rerun server unless told otherwise.
VIEW_SERVE = "127.0.0.1:9876"


def _recording_files(opts: StationOptions) -> tuple[str | None, str | None]:
    """(Rerun file, MCAP file) the station records to: ``record FILE`` follows FILE's extension
    (``.rrd`` or ``.mcap``), ``--rrd`` and ``--mcap`` name one each."""
    rrd, mcap = opts.rrd, opts.mcap
    if opts.ground_command == "record" and rrd is not None:
        if rrd.endswith(".mcap"):
            if mcap:
                raise ConfigError(f"convoy ground record {rrd}: --mcap {mcap} names a second one")
            rrd, mcap = None, rrd
        elif not rrd.endswith(".rrd"):
            raise ConfigError(
                f"convoy ground record {rrd}: FILE must end in .rrd (Rerun) or .mcap (ROS 2 MCAP)"
            )
    return rrd, mcap
