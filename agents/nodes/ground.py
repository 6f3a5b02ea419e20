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

import argparse
import json
import logging
import math
import sys
import threading
import time
from array import array
from collections import Counter, OrderedDict, defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from convoy.agents.core.safety import new_latch_id
from convoy.agents.runtime.agent import (
    AgentContext,
    EStopLatch,
    StatusPublisher,
    add_agent_args,
    install_stop_signals,
    open_bus_from_args,
)
from convoy.agents.runtime.flags import add_path_args, count, positive
from convoy.protocol import keys
from convoy.protocol.bus import Bus, Publisher, Received, Subscription
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import (
    CONTROLLERS,
    EStop,
    Message,
    Path,
    Pose,
    Resume,
    Status,
    WheelCommand,
)
from convoy.protocol.robot import PROFILES, RobotSpec
from convoy.protocol.text import printable

__all__ = [
    "GroundStation",
    "RobotEntry",
    "add_station_args",
    "outstanding_latches",
    "parse_robot_entry",
    "resume_latches",
    "send_estop",
    "send_path",
    "send_resume",
    "status_table",
]

log = logging.getLogger("convoy.ground")

#: Steps of every robot kept for the run's metrics: 2 h at 50 Hz, a few hundred MB at most.
MAX_RECORDED_STEPS = 360_000

#: Station events (state changes, e-stops) kept for the tools: a flood of them must not grow memory.
MAX_EVENTS = 1000

#: The per-robot streams a station can follow.
STREAMS = ("pose", "truth", "ref", "status", "cmd", "path")
#: Streams that arrive every step or often. A station that drains them once a period (its own
#: loop) takes them polled: they do not wake it, and each message costs no callback thread's
#: hand-over (waking per message, a thread switch and a GIL hand-over each, was most of the
#: station's CPU; the hand-over alone about 50 us a message).
PERIODIC_STREAMS = ("pose", "truth", "ref", "cmd", "status")


@dataclass(frozen=True)
class RobotEntry:
    """A robot the station expects, for metrics: id, whom it follows, and its desired gap."""

    robot_id: str
    follows: str | None = None
    gap: float = 0.0


def parse_robot_entry(text: str) -> RobotEntry:
    """'ID' (a leader) or 'ID:FOLLOWS:GAP' (a follower, gap in m of arc)."""
    parts = text.split(":")
    rid = keys.validate_id(parts[0])
    if len(parts) == 1:
        return RobotEntry(rid)
    if len(parts) != 3:
        raise ConfigError(f"--robot expects ID or ID:FOLLOWS:GAP, got {text!r}")
    try:
        gap = float(parts[2])
    except ValueError:
        raise ConfigError(f"--robot {text!r}: GAP must be a number of metres") from None
    if not (math.isfinite(gap) and gap > 0):
        raise ConfigError(f"--robot {text!r}: GAP must be positive")
    return RobotEntry(rid, keys.validate_id(parts[1], "followed id"), gap)


#: The streams a report records per step, and the fields it keeps of each message.
RECORDED_STREAMS = ("pose", "truth", "ref")
RECORDED_FIELDS = ("robot_time", "x", "y", "theta", "arc_length")
Row = tuple[float, float, float, float, float]


class StepLog:
    """One robot's recorded steps: per stream, the step numbers and the fields of
    :data:`RECORDED_FIELDS` in flat arrays of machine numbers.

    Not a dict of messages per step: those were 13 objects a robot-step for the cyclic garbage
    collector to walk, so each full collection took longer as the run went on (24 ms 4 s into a
    50-robot recording, 86 ms at 20 s, seconds for an hour), a core held by the station while the
    robots' loops wanted it; and about 0.5 KB a message against 48 bytes here."""

    __slots__ = ("_steps", "_values")

    def __init__(self) -> None:
        self._steps = {name: array("q") for name in RECORDED_STREAMS}
        self._values = {name: array("d") for name in RECORDED_STREAMS}

    def add(self, stream: str, msg: Pose) -> None:
        self._steps[stream].append(msg.step)
        self._values[stream].extend((msg.robot_time, msg.x, msg.y, msg.theta, msg.arc_length))

    def count(self, stream: str) -> int:
        return len(self._steps[stream])

    def rows(self, stream: str) -> dict[int, Row]:
        """step -> the fields of :data:`RECORDED_FIELDS` (a step heard twice: its last)."""
        v = self._values[stream]
        return {
            step: (v[j], v[j + 1], v[j + 2], v[j + 3], v[j + 4])
            for step, j in zip(self._steps[stream], range(0, len(v), 5), strict=True)
        }


@dataclass
class RobotView:
    status: Status | None = None
    #: the last pose from this robot's own agent (its status's source and epoch, its token
    #: alive): the only pose served to a restarting agent
    vouched_pose: Pose | None = None
    #: a path heard on the key but not yet accepted by the leader: never served
    pending_path: Path | None = None
    status_ns: int = 0
    pose: Pose | None = None
    truth: Pose | None = None
    #: path_id -> the first status that answered it (``Status.path_id``; ``path_refused`` says
    #: whether the leader refused it).
    path_acks: dict[int, Status] = field(default_factory=dict)
    recorded: StepLog = field(default_factory=StepLog)


#: Robots a station keeps (``--max-robots``): the least recently heard is dropped past it, so
#: statuses from 50,000 made-up ids cost a table of this size, not 50,000 rows.
DEFAULT_MAX_ROBOTS = 256
#: Path answers kept per robot (the newest).
MAX_PATH_ACKS = 16


class RobotTable(OrderedDict[str, RobotView]):
    """id -> RobotView, created on first use, least recently used dropped past ``maxlen`` (with
    ``on_evict(id)`` called so what was served for it is withdrawn)."""

    def __init__(self, maxlen: int, on_evict: Callable[[str], None]) -> None:
        super().__init__()
        self.maxlen = maxlen
        self.on_evict = on_evict
        self.evicted = 0

    def __missing__(self, rid: str) -> RobotView:
        view = self[rid] = RobotView()
        while len(self) > self.maxlen:
            old, _ = self.popitem(last=False)
            self.evicted += 1
            self.on_evict(old)
        return view


class GroundStation:
    """Subscribes to every robot's streams of one fleet; keeps what the tools and metrics need.

    It serves (to agents restarting mid-run) only what it can vouch for: a pose published by the
    robot's own agent (the source and epoch of that robot's leader/follower status, with its
    token alive) and a path the leader has accepted. Its robot table is bounded (``max_robots``,
    least recently heard dropped) and so is every queue and log it keeps. ``ref_robots`` names
    the robots whose reference it follows (None: every robot's). ``polled``: its loop calls
    ``poll`` once a period, so it takes the per-step streams polled (see ``Bus.subscribe``).
    """

    def __init__(
        self,
        bus: Bus,
        fleet: str,
        *,
        spec: RobotSpec | None = None,
        record_steps: bool = False,
        serve: bool = True,
        streams: tuple[str, ...] = STREAMS,
        max_robots: int = DEFAULT_MAX_ROBOTS,
        ref_robots: tuple[str, ...] | None = None,
        polled: bool = False,
    ) -> None:
        self.bus = bus
        self.fleet = fleet
        self.spec = spec or RobotSpec()
        self.record_steps = record_steps
        self.recording_full = False
        self.serve_state = serve
        any_ = keys.ANY
        table: dict[str, tuple[Any, Any, int]] = {
            "pose": (keys.pose_key, Pose, 4096),
            "truth": (keys.truth_key, Pose, 4096),
            "ref": (keys.ref_key, Pose, 4096),
            "status": (keys.status_key, Status, 1024),
            "cmd": (keys.cmd_key, WheelCommand, 4096),
            "path": (keys.path_key, Path, 64),
        }
        unknown = set(streams) - set(table)
        if unknown:
            raise ConfigError(f"GroundStation: unknown streams {sorted(unknown)}")
        # Each stream costs a decode per message: a tool that only needs statuses asks for those,
        # and a station whose report reads only the leaders' references follows only theirs.
        self.subs: list[tuple[str, Subscription[Any]]] = [
            (
                name,
                bus.subscribe(
                    builder(fleet, rid),
                    cls,
                    mode="queue",
                    maxlen=maxlen,
                    polled=polled and name in PERIODIC_STREAMS,
                ),
            )
            for name, (builder, cls, maxlen) in table.items()
            if name in streams
            for rid in (ref_robots if name == "ref" and ref_robots is not None else (any_,))
        ]
        self.estop_sub: Subscription[Any] = bus.subscribe(
            keys.estop_key(fleet), (EStop, Resume), mode="queue"
        )
        self.alive = bus.watch_alive(keys.alive_key(fleet, any_, any_))
        self.robots = RobotTable(max_robots, self._forget)
        self.paths: dict[str, Path] = {}
        self._served: dict[str, Any] = {}
        self._pose_served: set[str] = set()
        self._robot_of: dict[str, str] = {}
        self._lock = threading.Lock()
        #: Messages the station refused after decoding, by reason (the bus counts the rest).
        self.rejected: Counter[str] = Counter()
        self.events: deque[tuple[float, str]] = deque(maxlen=MAX_EVENTS)
        self.listeners: list[Any] = []
        self._alive_now: dict[str, frozenset[str]] = {}
        self._alive_keys: set[str] | None = None
        self._alive_cached: dict[str, frozenset[str]] = {}

    # -- serving --------------------------------------------------------------------------------
    def _serve(self, key: str, getter: Any) -> None:
        if self.serve_state and key not in self._served:
            self._served[key] = self.bus.serve(key, getter)

    def remember_path(self, robot: str, path: Path) -> None:
        with self._lock:
            self.paths[robot] = path
        self._serve(keys.path_key(self.fleet, robot), lambda: self.paths.get(robot))

    def _last_pose(self, robot: str) -> Pose | None:
        with self._lock:
            view = self.robots.get(robot)
            return None if view is None else view.vouched_pose

    def _forget(self, robot: str) -> None:
        """A robot dropped from the table: withdraw what was served for it."""
        self.rejected["robot_table_full"] += 1
        self.paths.pop(robot, None)
        self._pose_served.discard(robot)
        for key in (keys.pose_key(self.fleet, robot), keys.path_key(self.fleet, robot)):
            handle = self._served.pop(key, None)
            if handle is not None:
                handle.close()

    def _agent_of(self, view: RobotView, rid: str) -> tuple[str, int] | None:
        """(source, epoch) of the robot's own agent: its leader/follower status's, while it holds
        the token for that role and id."""
        st = view.status
        if st is None or st.role not in ("leader", "follower"):
            return None
        if st.role not in self._alive_now.get(rid, ()):
            return None
        return st.header.source, st.header.epoch

    # -- ingest ---------------------------------------------------------------------------------
    def poll(self) -> None:
        """Apply everything received since the last poll."""
        self._alive_now = self.alive_robots()  # once per poll, not per message
        for stream, sub in self.subs:
            for rec in sub.drain():
                self._ingest(stream, rec)
        for rec in self.estop_sub.drain():
            msg = rec.message
            kind = "E-STOP" if isinstance(msg, EStop) else "RESUME"
            self.events.append(
                (time.time(), f"{kind} from {msg.header.source}: {printable(msg.reason)}")
            )
            for lst in self.listeners:
                lst.on_event(kind, msg)

    def _ingest(self, stream: str, rec: Received[Any]) -> None:
        # A fleet has few keys and every message repeats one: parse each key once.
        rid = self._robot_of.get(rec.key)
        if rid is None:
            try:
                rid = keys.parse_key(rec.key).robot or "?"
            except ConvoyError:
                return
            if len(self._robot_of) < 4096:  # bounded: a flood of distinct keys is not a leak
                self._robot_of[rec.key] = rid
        view = self.robots[rid]
        self.robots.move_to_end(rid)
        if stream == "path":
            # Served only once the leader has accepted it (whoever put it on the key).
            ack = view.path_acks.get(rec.message.path_id)
            if ack is not None and not ack.path_refused:
                self.remember_path(rid, rec.message)
            else:
                view.pending_path = rec.message
        elif stream == "pose":
            h = rec.message.header
            with self._lock:
                view.pose = rec.message
                vouched = self._agent_of(view, rid) == (h.source, h.epoch)
                if vouched:
                    view.vouched_pose = rec.message
                else:
                    self.rejected["pose_unvouched"] += 1
            # A queryable only for a pose worth serving: declaring one per made-up id would make
            # a flood of ids a flood of declarations.
            if vouched and rid not in self._pose_served:
                self._pose_served.add(rid)
                self._serve(keys.pose_key(self.fleet, rid), lambda: self._last_pose(rid))
        elif stream == "truth":
            view.truth = rec.message
        elif stream == "status":
            own_row = rec.message.header.source == rid and "ground" in self._alive_now.get(rid, ())
            if rec.message.role == "ground" and not own_row:
                # A station publishes only its own row (on its id, holding a station token):
                # anything else claiming the role is not to be shown.
                self.rejected["status_role"] += 1
                return
            old = view.status
            view.status, view.status_ns = rec.message, rec.recv_ns
            # Only a leader acknowledges paths: a status on this key claiming another role (a
            # forger, or a misconfigured process) is no answer from the leader.
            if rec.message.role == "leader" and rec.message.path_id >= 0:
                view.path_acks.setdefault(rec.message.path_id, rec.message)
                while len(view.path_acks) > MAX_PATH_ACKS:
                    del view.path_acks[next(iter(view.path_acks))]
                pending = view.pending_path
                if pending is not None and pending.path_id == rec.message.path_id:
                    view.pending_path = None
                    if not rec.message.path_refused and self._agent_of(view, rid) is not None:
                        self.remember_path(rid, pending)
            if old is None or old.state != rec.message.state:
                self.events.append(
                    (
                        time.time(),
                        f"{rid}: {old.state if old else '-'} -> {rec.message.state} "
                        f"({printable(rec.message.detail)})",
                    )
                )
        if self.record_steps and stream in RECORDED_STREAMS:
            if view.recorded.count(stream) < MAX_RECORDED_STEPS:
                view.recorded.add(stream, rec.message)
            elif not self.recording_full:
                self.recording_full = True
                log.warning("metrics cover the first %d steps only", MAX_RECORDED_STEPS)
        for lst in self.listeners:
            lst.on_message(stream, rid, rec)

    def alive_robots(self) -> dict[str, frozenset[str]]:
        """id -> the roles it holds a liveliness token for. A set, not one role: a second token
        under the same id (``@alive/sim/L`` beside ``@alive/leader/L``) must not hide the first."""
        now = self.alive.alive()
        if now == self._alive_keys:
            # Tokens come and go rarely and the loop asks every period: parse only on a change.
            return dict(self._alive_cached)
        out: dict[str, set[str]] = defaultdict(set)
        for k in now:
            try:
                p = keys.parse_key(k)
            except ConvoyError:
                continue
            if p.robot:
                out[p.robot].add(p.role or "?")
        self._alive_cached = {rid: frozenset(roles) for rid, roles in out.items()}
        self._alive_keys = now
        return dict(self._alive_cached)

    def is_alive(self, role: str, robot: str) -> bool:
        """Whether an agent holds the token for exactly this role and id."""
        return role in self.alive_robots().get(robot, ())

    # -- metrics --------------------------------------------------------------------------------
    def report(self, layout: list[RobotEntry]) -> dict[str, Any]:
        """The ``convoy track`` report from the steps every robot recorded (truth and estimate)."""
        from convoy.agents.core.metrics import MetricsRecorder
        from convoy.agents.core.trajectories import trajectory_from_path

        rec = MetricsRecorder()
        logs = {
            e.robot_id: {
                name: self.robots[e.robot_id].recorded.rows(name) for name in RECORDED_STREAMS
            }
            for e in layout
        }
        steps: set[int] | None = None
        for e in layout:
            log_ = logs[e.robot_id]
            have = log_["truth"].keys() & log_["pose"].keys()
            steps = have if steps is None else steps & have
        common = sorted(steps or ())
        for e in layout:
            traj = None
            if e.follows is None and e.robot_id in self.paths:
                traj = trajectory_from_path(self.paths[e.robot_id], self.spec)
            s = rec.robot(
                e.robot_id,
                "leader" if e.follows is None else "follower",
                e.follows,
                gap=e.gap,
                start_gap=e.gap,
                reference=traj,
            )
            truth, pose, refs = (logs[e.robot_id][name] for name in ("truth", "pose", "ref"))
            for k in common:
                # RECORDED_FIELDS: robot_time, x, y, theta, arc_length
                t, p = truth[k], pose[k]
                r = refs.get(k)
                ref = (r[1], r[2], r[3]) if (r is not None and e.follows is None) else None
                s.add(t[0], t[1:], p[1:], ref)
        out = rec.report()
        out["steps"] = len(common)
        return out


# -- one-shot tools -------------------------------------------------------------------------------
def wait_for(predicate: Any, station: GroundStation, timeout: float) -> bool:
    give_up = time.monotonic() + timeout
    while True:
        station.poll()
        if predicate():
            return True
        if time.monotonic() > give_up:
            return False
        station.bus.wakeup.wait(0.05)
        station.bus.wakeup.clear()


def send_path(station: GroundStation, leader: str, path: Path, *, wait: float = 5.0) -> Path:
    """Validate ``path`` for the robot, check the leader is alive, send it, wait for the ack.

    Raises ConfigError/InfeasibleError (before anything is sent) with a message for the user.
    The station serves the path to a restarting leader only once the leader has accepted it: a
    refused, unanswered or unsendable one leaves the path served before as it was.
    """
    from convoy.agents.core.trajectories import trajectory_from_path

    trajectory_from_path(path, station.spec)  # refuses an infeasible path with the limit
    if not wait_for(lambda: station.is_alive("leader", leader), station, wait):
        alive = station.alive_robots()
        seen = ", ".join(f"{k} ({'/'.join(sorted(v))})" for k, v in sorted(alive.items())) or "none"
        raise ConfigError(
            f"no leader {leader!r} alive in fleet {station.fleet!r} after {wait:.1f} s "
            f"(alive agents: {seen})"
        )

    def acked() -> bool:
        return path.path_id in station.robots[leader].path_acks

    # A just-started leader's subscription may not have reached us yet, so a put can find no
    # route: resend until acknowledged (the leader ignores a path_id it already has).
    give_up = time.monotonic() + wait
    while True:
        sent = station.bus.publish(keys.path_key(station.fleet, leader), path)
        if wait_for(acked, station, min(0.5, max(0.0, give_up - time.monotonic()))):
            break
        if time.monotonic() >= give_up:
            raise ConfigError(f"leader {leader!r} did not acknowledge path {path.path_id}")
    st = station.robots[leader].path_acks[path.path_id]
    if st.path_refused:
        raise ConfigError(f"leader {leader!r} refused the path: {printable(st.detail)}")
    station.remember_path(leader, path)
    return sent  # type: ignore[return-value]


def path_from_args(ns: argparse.Namespace) -> Path:
    from convoy.agents.core.trajectories import load_waypoints

    points: tuple[tuple[float, float], ...] = ()
    shape = ns.shape
    if ns.waypoints:
        shape, points = "waypoints", tuple(load_waypoints(ns.waypoints))
    try:
        return Path(
            path_id=time.time_ns() // 1000,
            shape=shape,
            size=ns.size,
            speed=ns.speed,
            repetitions=max(1, ns.repetitions),
            points=points,
            controller=getattr(ns, "controller", None),
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc


def _station(ns: argparse.Namespace, source: str, **kw: Any) -> tuple[Bus, GroundStation]:
    bus = open_bus_from_args(ns, source=source)
    return bus, GroundStation(bus, ns.fleet, spec=PROFILES[ns.robot_profile], **kw)


def cmd_path(ns: argparse.Namespace) -> int:
    path = path_from_args(ns)
    from convoy.agents.core.trajectories import trajectory_from_path

    traj = trajectory_from_path(path, PROFILES[ns.robot_profile])  # refuse before connecting
    bus, st = _station(ns, "ground-cli", serve=False, streams=("status",))
    with bus:
        send_path(st, keys.validate_id(ns.leader), path, wait=ns.wait)
    print(
        f"path {path.path_id} ({path.shape}, size {path.size} m, {path.speed} m/s, "
        f"{traj.length:.2f} m, {traj.duration:.1f} s) accepted by {ns.leader}"
    )
    return 0


#: A row whose last status is older than this (s, on the station's clock) shows ``stale``.
STALE_AFTER = 2.0


def status_table(st: GroundStation, now_ns: int | None = None) -> list[dict[str, Any]]:
    """One row per process the station knows: its last status, how old it is, and the state to
    show: ``lost`` when its liveliness token is gone, ``stale`` when its last status is older than
    :data:`STALE_AFTER` s, else the state it reported (``-`` before any status)."""
    now = time.time_ns() if now_ns is None else now_ns
    alive = st.alive_robots()
    ids = sorted(set(alive) | {k for k, v in st.robots.items() if v.status is not None})
    rows: list[dict[str, Any]] = []
    for rid in ids:
        view = st.robots.get(rid)
        s = view.status if view is not None else None
        age = None if s is None or view is None else max(0.0, (now - view.status_ns) / 1e9)
        if rid not in alive and s is not None:
            shown = "lost"
        elif age is not None and age > STALE_AFTER:
            shown = "stale"
        else:
            shown = s.state if s is not None else "-"
        rows.append(
            {
                "id": rid,
                "role": s.role if s else "/".join(sorted(alive.get(rid, ()))) or "?",
                "alive": rid in alive,
                "state": shown,
                "reported_state": s.state if s else None,
                "age_s": None if age is None else round(age, 3),
                "follows": s.follows if s else None,
                "tracking_error_m": s.tracking_error if s else None,
                "detail": s.detail if s else "",
                "latches": list(s.latches) if s else [],
                "rejected": dict(s.rejected) if s else {},
            }
        )
    return rows


def _status_rows(st: GroundStation) -> list[str]:
    rows = [
        f"{'id':<8} {'role':<9} {'alive':<6} {'state':<9} {'age':>6} {'follows':<8} "
        f"{'error':>9}  detail"
    ]
    for r in status_table(st):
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


def cmd_status(ns: argparse.Namespace) -> int:
    bus, st = _station(ns, "ground-cli", serve=False, streams=("status",))
    with bus:
        wait_for(lambda: False, st, ns.wait)
        if ns.json:
            print(json.dumps(status_table(st), indent=2))
        else:
            print("\n".join(_status_rows(st)))
    return 0


def cmd_watch(ns: argparse.Namespace) -> int:
    bus, st = _station(ns, "ground-watch", serve=False, streams=("status", "pose"))
    stop = threading.Event()
    install_stop_signals(stop, bus)
    end = None if ns.duration is None else time.monotonic() + ns.duration
    tty = sys.stdout.isatty() and not ns.json
    with bus:
        while not stop.is_set() and (end is None or time.monotonic() < end):
            wait_for(lambda: stop.is_set(), st, ns.period)
            if ns.json:  # one JSON object per refresh, one per line
                poses = {
                    rid: {"x": v.pose.x, "y": v.pose.y, "theta": v.pose.theta, "v": v.pose.v}
                    for rid, v in sorted(st.robots.items())
                    if v.pose is not None
                }
                line = {"fleet": ns.fleet, "time": time.time(), "robots": status_table(st)}
                print(json.dumps({**line, "poses": poses}), flush=True)
                continue
            rows = _status_rows(st)
            rows.insert(0, f"fleet {ns.fleet}  {time.strftime('%H:%M:%S')}")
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


def _put3(bus: Bus, fleet: str, msg: Message, publisher: Publisher | None) -> None:
    # Sent a few times: a wireless stop request must survive a lost packet (one id: one latch).
    for _ in range(3):
        if publisher is not None:
            publisher.put(msg)
        else:
            bus.publish(keys.estop_key(fleet), msg)


def send_estop(bus: Bus, fleet: str, reason: str, publisher: Publisher | None = None) -> EStop:
    """Stop every robot of ``fleet``: one new latch, sent three times. A long-lived caller passes
    its own COMMAND ``publisher`` on the e-stop key, declared ahead: a fresh one first waits (up
    to 0.5 s) to match its subscribers."""
    msg = EStop(reason=reason, estop_id=new_latch_id())
    _put3(bus, fleet, msg, publisher)
    return msg


def send_resume(
    bus: Bus,
    fleet: str,
    ids: tuple[int, ...],
    reason: str = "operator",
    publisher: Publisher | None = None,
) -> None:
    """Clear the latches ``ids`` (a Resume names what it clears), sent three times."""
    _put3(bus, fleet, Resume(reason=reason, clears=ids), publisher)


def cmd_estop(ns: argparse.Namespace) -> int:
    bus, _st = _station(ns, "ground-cli", serve=False, streams=())
    with bus:
        msg = send_estop(bus, ns.fleet, ns.reason)
    print(f"e-stop {msg.estop_id} sent to fleet {ns.fleet}")
    return 0


def outstanding_latches(station: GroundStation) -> dict[int, list[str]]:
    """latch id -> the live processes reporting it, from the statuses the station has."""
    alive = station.alive_robots()
    out: dict[int, list[str]] = {}
    for rid, view in sorted(station.robots.items()):
        if view.status is not None and rid in alive:
            for latch in view.status.latches:
                out.setdefault(latch, []).append(rid)
    return out


def resume_latches(station: GroundStation, wait: float) -> tuple[int, ...]:
    """Listen until every live process has reported its status (at most ``wait`` s), then send a
    Resume naming every latch they report; return those ids (nothing sent when there are none).

    An e-stop that arrives after this look is not named, so it stays in force.
    """
    start = time.time_ns()

    def heard_everyone() -> bool:
        alive = station.alive_robots()
        heard = {r for r, v in station.robots.items() if v.status_ns >= start}
        return bool(alive) and set(alive) <= heard

    wait_for(heard_everyone, station, wait)
    ids = tuple(sorted(outstanding_latches(station)))
    if ids:
        send_resume(station.bus, station.fleet, ids)
    return ids


def cmd_resume(ns: argparse.Namespace) -> int:
    bus, st = _station(ns, "ground-cli", serve=False, streams=("status",))
    with bus:
        if ns.latch:
            ids = tuple(ns.latch)
            send_resume(bus, ns.fleet, ids, ns.reason)
        else:
            ids = resume_latches(st, ns.wait)
    if not ids:
        print(f"nothing to resume in fleet {ns.fleet}: no live process reports a latch")
    else:
        print(f"resume sent to fleet {ns.fleet}: clears {len(ids)} latch(es)")
    return 0


#: The station's loop takes in the per-step streams once per this many s (the latency it adds to
#: a recorded step, a status row or a served pose; an e-stop is handled on arrival).
STATION_PERIOD = 0.02


def _station_state(st: GroundStation, latch: EStopLatch) -> tuple[str, str]:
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


def cmd_run(ns: argparse.Namespace, web_page: Callable[..., Any] | None = None) -> int:
    """The station's loop. ``web_page(station, ns)``, when given, starts a page served beside it
    (``convoy ground ui``): its ``run_pending()`` runs on this loop and ``close()`` at the end."""
    layout = [parse_robot_entry(r) for r in ns.robot]
    # Before anything listens: a SIGTERM while the viewer server or the session is starting must
    # end the run cleanly (exit 0, report written), not by the default action.
    stop = threading.Event()
    install_stop_signals(stop)
    rrd, mcap = _recording_files(ns)
    foxglove = getattr(ns, "foxglove", None)
    if foxglove:
        from convoy.agents.nodes.foxglove_view import open_foxglove, parse_address

        parse_address(foxglove)  # refused before anything starts
    serve = ns.serve
    if serve is None and getattr(ns, "ground_command", None) == "view" and not foxglove:
        serve = VIEW_SERVE  # `ground view` alone hosts the Rerun server
    sinks: list[Any] = []  # listeners that record or show the run: every stream to each
    if rrd or serve is not None:
        from convoy.agents.nodes.dashboard import open_sink

        spec = PROFILES[ns.robot_profile]
        sinks.append(open_sink(rrd=rrd, serve=serve, layout=layout, spec=spec))
    if mcap:
        from convoy.agents.nodes.mcap_recorder import open_mcap

        sinks.append(open_mcap(mcap, layout=layout, spec=PROFILES[ns.robot_profile]))
    if foxglove:
        sinks.append(open_foxglove(foxglove, layout=layout, spec=PROFILES[ns.robot_profile]))
    sink = sinks or None
    streams = STREAMS if sink is not None else tuple(x for x in STREAMS if x != "cmd")
    # The report reads a reference for leaders only: without a dashboard or a page to draw the
    # followers' references, not receiving them saves a third of what the station decodes.
    leaders = tuple(dict.fromkeys(e.robot_id for e in layout if e.follows is None))
    bus, st = _station(
        ns,
        "ground",
        record_steps=bool(ns.report) or bool(layout and sink),
        streams=streams,
        max_robots=max(1, ns.max_robots),
        ref_robots=None if sink is not None or web_page is not None else leaders,
        polled=True,
    )
    install_stop_signals(stop, bus)  # the same event; now a signal also wakes the loop
    st.listeners.extend(sinks)
    end = None if ns.duration is None else time.monotonic() + ns.duration
    with bus:
        token = bus.declare_token(keys.alive_key(ns.fleet, "ground", "ground"))
        ctx = AgentContext(bus, ns.fleet, "ground", "ground", stop=stop)
        latch = EStopLatch(bus, ns.fleet)
        own = StatusPublisher(ctx, "ground", None, latches=latch)
        web = web_page(st, ns) if web_page is not None else None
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
            rep = st.report(layout) if (ns.report or sink is not None) and layout else None
            if rep is not None and ns.report:
                rep["ground_rejected"] = dict(Counter(bus.rejected()) + st.rejected)
                with open(ns.report, "w") as fh:
                    json.dump(rep, fh, indent=2)
            for each in sinks:
                if rep is not None:
                    each.log_report(rep)
                each.close()
    return 0


#: Where ``convoy ground view`` hosts its Rerun server unless told otherwise.
VIEW_SERVE = "127.0.0.1:9876"


def _recording_files(ns: argparse.Namespace) -> tuple[str | None, str | None]:
    """(Rerun file, MCAP file) the station records to: ``record FILE`` follows FILE's extension
    (``.rrd`` or ``.mcap``), ``--rrd`` and ``--mcap`` name one each."""
    rrd, mcap = ns.rrd, getattr(ns, "mcap", None)
    if getattr(ns, "ground_command", None) == "record":
        if rrd.endswith(".mcap"):
            if mcap:
                raise ConfigError(f"convoy ground record {rrd}: --mcap {mcap} names a second one")
            rrd, mcap = None, rrd
        elif not rrd.endswith(".rrd"):
            raise ConfigError(
                f"convoy ground record {rrd}: FILE must end in .rrd (Rerun) or .mcap (ROS 2 MCAP)"
            )
    return rrd, mcap


def add_station_args(p: argparse.ArgumentParser, name: str) -> None:
    """The flags of the long-running station (``ground run|record|view|ui``)."""
    add_agent_args(p)
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    if name == "record":
        p.add_argument("rrd", metavar="FILE", help="FILE.rrd (Rerun) or FILE.mcap (ROS 2 MCAP)")
    else:
        p.add_argument("--rrd", metavar="FILE.rrd", default=None)
    p.add_argument(
        "--mcap", metavar="FILE", default=None, help="also record an MCAP file with ROS 2 types"
    )
    p.add_argument(
        "--serve",
        nargs="?",
        const=VIEW_SERVE,
        default=None,
        metavar="ADDR",
        help=f"host a Rerun gRPC server on ADDR (default {VIEW_SERVE}; ground view hosts one "
        "unless --foxglove is given)",
    )
    p.add_argument(
        "--foxglove",
        nargs="?",
        const="127.0.0.1:8765",
        default=None,
        metavar="IP:PORT",
        help="serve a live Foxglove view (WebSocket) on IP:PORT (default 127.0.0.1:8765)",
    )
    p.add_argument("--robot", action="append", default=[], metavar="ID[:FOLLOWS:GAP]")
    p.add_argument("--report", metavar="JSON", help="write the run's metrics at exit")
    p.add_argument("--duration", type=positive("--duration"), default=None)
    p.add_argument(
        "--max-robots",
        type=count("--max-robots", 100_000),
        default=DEFAULT_MAX_ROBOTS,
        help=f"robots kept, least recently heard dropped past it (default {DEFAULT_MAX_ROBOTS})",
    )


def register(sub: Any) -> Any:
    """Add ``convoy ground ACTION``; returns the actions' subparsers (``ground ui`` joins them)."""
    g = sub.add_parser("ground", help="ground station: path, status, watch, estop, resume, run")
    gs = g.add_subparsers(dest="ground_command", required=True, metavar="ACTION")

    def common(p: argparse.ArgumentParser) -> None:
        add_agent_args(p)
        p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))

    p = gs.add_parser("path", help="send a path to a leader (refused if none alive or infeasible)")
    common(p)
    add_path_args(p)
    p.add_argument("--leader", default="L", help="leader id (default L)")
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=None,
        help="the law the leader drives this path with (default: its own; goto: point to point)",
    )
    p.add_argument("--wait", type=positive("--wait"), default=5.0, help="s to wait for the leader")
    p.set_defaults(func=cmd_path)

    p = gs.add_parser("status", help="live robots, roles, who follows whom, state, error")
    common(p)
    p.add_argument(
        "--wait", type=positive("--wait"), default=1.5, help="s to listen before printing"
    )
    p.add_argument("--json", action="store_true", help="print the rows as JSON")
    p.set_defaults(func=cmd_status)

    p = gs.add_parser("watch", help="live terminal view of every robot")
    common(p)
    p.add_argument("--period", type=positive("--period"), default=0.5)
    p.add_argument("--json", action="store_true", help="one JSON object per refresh (JSON lines)")
    p.add_argument("--duration", type=positive("--duration"), default=None)
    p.set_defaults(func=cmd_watch)

    p = gs.add_parser("estop", help="stop every robot (latched until a resume names it)")
    common(p)
    p.add_argument("--reason", default="operator")
    p.set_defaults(func=cmd_estop)

    p = gs.add_parser(
        "resume", help="explicit resume: clears every latch the live processes report"
    )
    common(p)
    p.add_argument("--reason", default="operator")
    p.add_argument(
        "--wait", type=positive("--wait"), default=2.0, help="s to listen for statuses (default 2)"
    )
    p.add_argument(
        "--latch",
        type=count("--latch", 2**63 - 1),
        action="append",
        default=[],
        metavar="ID",
        help="clear only this latch id (repeatable)",
    )
    p.set_defaults(func=cmd_resume)

    for name, helptext in (
        ("run", "the station: serve path and last poses, record metrics and dashboard"),
        ("record", "the station, recording a run: convoy ground record FILE.rrd|FILE.mcap"),
        ("view", "the station, hosting a Rerun server (or with --foxglove a Foxglove one)"),
    ):
        p = gs.add_parser(name, help=helptext)
        add_station_args(p, name)
        p.set_defaults(func=cmd_run)
    return gs
