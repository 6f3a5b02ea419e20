"""The ground station's model of a fleet: what every robot last said, what it may be served, and
the steps a report is made of.

A :class:`GroundStation` subscribes to every robot's streams of one fleet and keeps, bounded, what
the station's loop, the operator's client (:mod:`convoy.agents.runtime.operator`), the page and the
report need. It serves to an agent restarting mid-run only what it can vouch for: the last pose of
that robot's own agent and a path its leader accepted. It has no loop of its own and no command
line: ``convoy ground`` (:mod:`convoy.agents.nodes.ground`) drives it, and tools poll it.
"""

from __future__ import annotations

import logging
import threading
import time
from array import array
from collections import Counter, OrderedDict, defaultdict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from convoy.protocol import keys
from convoy.protocol.bus import Bus, Received, Subscription
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import EStop, Path, Pose, Resume, Status, WheelCommand
from convoy.protocol.robot import RobotSpec
from convoy.protocol.text import printable

__all__ = [
    "DEFAULT_MAX_ROBOTS",
    "MAX_RECORDED_STEPS",
    "RECORDED_STREAMS",
    "STREAMS",
    "GroundStation",
    "RobotEntry",
    "RobotView",
]

log = logging.getLogger("convoy.ground")

#: Steps of every robot kept for the run's metrics: 2 h at 50 Hz, a few hundred MB at most.
MAX_RECORDED_STEPS = 360_000

#: Station events (state changes, e-stops) kept for the tools: a flood of them must not grow memory.
MAX_EVENTS = 1000

#: The per-robot streams a station can follow.
STREAMS = ("pose", "truth", "ref", "status", "cmd", "path")
#: Streams that arrive every step or often. A station that drains them once a period (its own
#: loop) takes them polled: they do not wake it, and a message costs no thread switch and GIL
#: hand-over on arrival, which would otherwise be most of a station's work.
PERIODIC_STREAMS = ("pose", "truth", "ref", "cmd", "status")


@dataclass(frozen=True)
class RobotEntry:
    """A robot of a convoy's layout: id, whom it follows, its desired gap (m of arc) and where it
    starts (x m, y m, theta rad; None: unsaid). What one ``--robot`` flag says; the station keeps
    what it needs for metrics, a simulator and an agent host what they need."""

    robot_id: str
    follows: str | None = None
    gap: float = 0.0
    start: tuple[float, float, float] | None = None


#: The largest gap a layout entry may give, m (as ``--gap``).
MAX_GAP = 100.0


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
