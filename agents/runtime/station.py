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
from convoy.protocol.bus import Bus, Received, Subscription, SubscriptionState
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import EStop, Path, Pose, Resume, Status, WheelCommand
from convoy.protocol.robot import RobotSpec
from convoy.protocol.text import printable

__all__ = [
    "DEFAULT_MAX_ROBOTS",
    "DEFAULT_MAX_UNVOUCHED",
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
    #: (role, source, epoch) of the robot's own agent: the first sender of a status claiming a
    #: role while that role's token for this id is alive; kept until the token goes or the
    #: sender has been silent :data:`REBIND_AFTER` s. Only its statuses are this robot's.
    agent: tuple[str, str, int] | None = None
    #: when the bound agent's status was last heard, and since when it has been bound (ns)
    agent_heard_ns: int = 0
    agent_since_ns: int = 0
    #: the last other (source, epoch) to claim the bound agent's role on this key
    claimant: tuple[str, int] | None = None
    #: another sender claimed the role before the binding had lasted :data:`SETTLE_AFTER` s:
    #: which of the two holds the token cannot be told, so no answer of this binding is taken
    contested: bool = False


#: Robots a station keeps (``--max-robots``): vouched ones (a live token for the id, or an agent
#: the station has bound), the least recently heard dropped past it.
DEFAULT_MAX_ROBOTS = 256
#: Ids with neither: a table of their own, least recently heard dropped past it, so statuses
#: from 50,000 made-up ids cost this many rows and never push out a real robot.
DEFAULT_MAX_UNVOUCHED = 64
#: Messages of one vouched robot (or one with a live token) a stream holds between two polls:
#: its own backlog, which no other id's traffic can push out (``SubscriptionState.queue_per_key``).
KEPT_DEPTH = {"pose": 256, "truth": 256, "ref": 256, "status": 64, "cmd": 256, "path": 16}
#: Streams a vouched robot gets subscriptions of its own for (the others rely on the per-id
#: backlog alone): its row. Only a rare stream: messages of one subscription and another come
#: in no known order, and a listener pairs one robot's pose with another's of the same step.
OWN_STREAMS = ("status",)
#: Other ids a stream holds between two polls, at least (``max_unvouched`` when larger): the
#: least recently heard dropped past it, so a flood of made-up ids is bounded before decoding
#: piles up.
MIN_UNVOUCHED_KEYS = 256
#: Path answers kept per robot (the newest).
MAX_PATH_ACKS = 16
#: s a bound agent may be silent on its status key before another sender of its role may take
#: over: a restart whose token gap this station missed (its status period is 0.5 s).
REBIND_AFTER = 2.0
#: s a binding must have lasted, with every sender of the role heard in that time, before an
#: answer from it is taken: one status period and a margin, so an agent heard first at the very
#: moment a forger answers is not outrun by it (see :meth:`GroundStation.agent_conflict`).
SETTLE_AFTER = 0.75


class RobotTable(OrderedDict[str, RobotView]):
    """Vouched ids -> RobotView (iterating the table gives only these), with the unvouched in
    :attr:`unvouched`, a small table of their own.

    Past ``maxlen`` the least recently heard vouched robot with no bound agent is dropped (else
    the least recently heard), with ``on_evict(id)`` called so what was served for it is
    withdrawn; an unvouched id never pushes out a vouched one. An unvouched id is promoted, with
    what it had, once it is vouched. ``table[rid]`` of an unknown id makes a vouched row (the
    operator asking about a leader it has seen alive)."""

    def __init__(
        self,
        maxlen: int,
        on_evict: Callable[[str], None],
        max_unvouched: int = DEFAULT_MAX_UNVOUCHED,
    ) -> None:
        super().__init__()
        self.maxlen = maxlen
        self.on_evict = on_evict
        self.max_unvouched = max_unvouched
        self.unvouched: OrderedDict[str, RobotView] = OrderedDict()
        #: vouched robots dropped (for other vouched ones), unvouched ids dropped
        self.evicted = 0
        self.unvouched_dropped = 0

    def __missing__(self, rid: str) -> RobotView:
        return self.view(rid, vouched=True)

    def view(self, rid: str, *, vouched: bool) -> RobotView:
        """``rid``'s row, made most recently heard; created in the table ``vouched`` says, and
        promoted from the unvouched one when ``vouched``."""
        view = self.get(rid)
        if view is not None:
            self.move_to_end(rid)
            return view
        if not vouched:
            view = self.unvouched.get(rid)
            if view is None:
                view = self.unvouched[rid] = RobotView()
                while len(self.unvouched) > self.max_unvouched:
                    self.unvouched.popitem(last=False)
                    self.unvouched_dropped += 1
            else:
                self.unvouched.move_to_end(rid)
            return view
        view = self.unvouched.pop(rid, None) or RobotView()
        self[rid] = view
        while len(self) > self.maxlen:
            old = next((k for k, v in self.items() if v.agent is None), None)
            if old is None:
                old = next(iter(self))
            del self[old]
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
        max_unvouched: int = DEFAULT_MAX_UNVOUCHED,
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
        # One backlog per id, so a flood on made-up ids never pushes a real robot's messages out
        # of a stream's queue before the vouching rules see them (transports whose subscriptions
        # have no per-key backlog keep the shared queue).
        self._keyed: list[tuple[Callable[[str, str], str], SubscriptionState[Any]]] = []
        for name, sub in self.subs:
            builder = table[name][0]
            if isinstance(sub, SubscriptionState) and not (
                name == "ref" and ref_robots is not None
            ):
                sub.queue_per_key(max(max_unvouched, MIN_UNVOUCHED_KEYS), KEPT_DEPTH[name])
                self._keyed.append((builder, sub))
        self._kept_rids: frozenset[str] = frozenset()
        # A polled transport takes a stream's samples first from one ring for every key, which a
        # flood refills faster than it is read: a vouched robot's statuses come on a
        # subscription of its own as well, and the wildcard one ignores its key.
        self._table, self._polled = table, polled
        self._wild = {
            name: sub
            for name, sub in self.subs
            if name in OWN_STREAMS and isinstance(sub, SubscriptionState)
        }
        self._own: dict[str, dict[str, Subscription[Any]]] = {}
        self.estop_sub: Subscription[Any] = bus.subscribe(
            keys.estop_key(fleet), (EStop, Resume), mode="queue"
        )
        self.alive = bus.watch_alive(keys.alive_key(fleet, any_, any_))
        self.robots = RobotTable(max_robots, self._forget, max_unvouched)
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
        """(source, epoch) of the robot's own leader/follower agent, while it holds the token for
        that role and id."""
        bound = view.agent
        if bound is None or bound[0] not in ("leader", "follower"):
            return None
        if bound[0] not in self._alive_now.get(rid, ()):
            return None
        return bound[1], bound[2]

    def agent_conflict(self, rid: str, now_ns: int | None = None, *, settle: bool = True) -> str:
        """Why an answer in ``rid``'s status cannot be taken as its agent's now ("" when it can):
        no agent bound yet, bound too recently for every sender of its role to have been heard
        (:data:`SETTLE_AFTER`), or another sender claiming its role before it had.
        Headers are not authenticated: this tells a forger with its own epoch from the agent,
        never one that copies the agent's source and epoch (the router's ACL stops that)."""
        now = time.time_ns() if now_ns is None else now_ns
        view = self.robots.get(rid)
        bound = None if view is None else view.agent
        if view is None or bound is None or bound[0] not in self._alive_now.get(rid, ()):
            return f"no status yet from the agent holding {rid}'s token"
        if view.contested and view.claimant is not None:
            src, epoch = view.claimant
            return (
                f"two senders claim to be {rid}'s {bound[0]} on its status key "
                f"({printable(bound[1])} epoch {bound[2]:x}, {printable(src)} epoch {epoch:x})"
            )
        if settle and not self.agent_settled(rid, now):
            return f"{rid}'s agent heard for under {SETTLE_AFTER:g} s"
        return ""

    def agent_settled(self, rid: str, now_ns: int | None = None) -> bool:
        """Whether ``rid``'s agent has been bound for :data:`SETTLE_AFTER` s."""
        view = self.robots.get(rid)
        now = time.time_ns() if now_ns is None else now_ns
        return bool(view and view.agent and now - view.agent_since_ns >= SETTLE_AFTER * 1e9)

    def _conflict(self, rid: str) -> str:
        # A long-running station's binding is old: it does not wait for one to settle.
        return self.agent_conflict(rid, settle=False)

    def _vouch_status(self, view: RobotView, rid: str, msg: Status, recv_ns: int) -> bool:
        """Whether ``msg`` is from ``rid``'s own process (see :attr:`RobotView.agent`); the rest
        is counted (``status_unvouched``)."""
        h = msg.header
        if msg.role == "ground" and h.source != rid:
            # A station publishes only its own row, on its own id.
            self.rejected["status_role"] += 1
            return False
        tokens = self._alive_now.get(rid, ())
        if msg.role not in tokens:
            self.rejected["status_role" if msg.role == "ground" else "status_unvouched"] += 1
            return False
        sender = (h.source, h.epoch)
        bound = view.agent
        if bound is not None and bound[0] == msg.role and (bound[1], bound[2]) == sender:
            view.agent_heard_ns = recv_ns
            return True
        if (
            bound is not None
            and bound[0] in tokens
            and recv_ns - view.agent_heard_ns <= REBIND_AFTER * 1e9
        ):
            if bound[0] == msg.role:
                view.claimant = sender
                if recv_ns - view.agent_since_ns < SETTLE_AFTER * 1e9:
                    view.contested = True
            self.rejected["status_unvouched"] += 1
            return False
        view.agent = (msg.role, h.source, h.epoch)
        view.agent_heard_ns = view.agent_since_ns = recv_ns
        view.contested = False
        return True

    # -- ingest ---------------------------------------------------------------------------------
    def poll(self) -> None:
        """Apply everything received since the last poll."""
        self._alive_now = self.alive_robots()  # once per poll, not per message
        self._keep_vouched()
        for stream, sub in self.subs:
            for rec in sub.drain():
                self._ingest(stream, rec)
            if stream in self._wild:
                # In the streams' order, as ever: a listener pairs a step's pose with its ref.
                for own in self._own.values():
                    sub_ = own.get(stream)
                    if sub_ is not None:
                        for rec in sub_.drain():
                            self._ingest(stream, rec)
        if self.robots.unvouched_dropped:
            self.rejected["unvouched_table_full"] = self.robots.unvouched_dropped
        for rec in self.estop_sub.drain():
            msg = rec.message
            kind = "E-STOP" if isinstance(msg, EStop) else "RESUME"
            self.events.append(
                (time.time(), f"{kind} from {msg.header.source}: {printable(msg.reason)}")
            )
            for lst in self.listeners:
                lst.on_event(kind, msg)

    def _keep_vouched(self) -> None:
        """Give every vouched robot, and every id with a live token (as many again at most, so
        forged tokens cannot grow it), a backlog of its own in each stream."""
        order = list(self.robots)
        rids = set(order)
        cap = 2 * self.robots.maxlen
        for rid in self._alive_now:
            if len(rids) >= cap:
                break
            if rid not in rids:
                rids.add(rid)
                order.append(rid)
        if rids == self._kept_rids:
            return
        self._kept_rids = frozenset(rids)
        self._subscribe_own(order[: self.robots.maxlen])
        for builder, sub in self._keyed:
            kept: set[str] = set()
            for rid in rids:
                try:
                    kept.add(builder(self.fleet, rid))
                except ConvoyError:  # an id no key can carry has no backlog to keep
                    continue
            sub.keep_keys(frozenset(kept))

    def _subscribe_own(self, rids: list[str]) -> None:
        """Subscriptions of their own for ``rids`` (and none for any other id)."""
        if not self._wild:
            return
        wanted = set(rids)
        for rid in [r for r in self._own if r not in wanted]:
            for stream, sub in self._own.pop(rid).items():
                for rec in sub.drain():  # what it had heard is still this robot's
                    self._ingest(stream, rec)
                sub.close()
        for rid in rids:
            if rid in self._own:
                continue
            own: dict[str, Subscription[Any]] = {}
            for name in self._wild:
                builder, cls, _ = self._table[name]
                try:
                    key = builder(self.fleet, rid)
                except ConvoyError:  # an id no key can carry
                    break
                sub = self.bus.subscribe(
                    key, cls, mode="queue", maxlen=KEPT_DEPTH[name], polled=self._polled
                )
                own[name] = sub
            self._own[rid] = own
        for name, wild in self._wild.items():
            builder = self._table[name][0]
            wild.ignore_keys(frozenset(builder(self.fleet, r) for r, o in self._own.items() if o))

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
        view = self.robots.view(rid, vouched=rid in self._alive_now)
        if stream == "path":
            # Served only once the leader has accepted it (whoever put it on the key).
            ack = view.path_acks.get(rec.message.path_id)
            if ack is not None and not ack.path_refused and not self._conflict(rid):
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
            if not self._vouch_status(view, rid, rec.message, rec.recv_ns):
                return  # neither shown nor taken as an answer, nor passed to the listeners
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
                    if not rec.message.path_refused and not self._conflict(rid):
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
        if rid in self.robots:
            # Made-up ids reach no listener: the page, a recording and the ROS 2 view show and
            # keep only robots the station vouches for.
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
        # A token gone ends its agent's binding: whoever holds it next is bound afresh.
        for rid, view in self.robots.items():
            if view.agent is not None and view.agent[0] not in self._alive_cached.get(rid, ()):
                view.agent = None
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
