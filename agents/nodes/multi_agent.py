"""``convoy agents``: many robots' agents in one process, on one Zenoh session.

One process per robot is what a real fleet runs (an agent beside each robot). A large simulated
convoy does not need hundreds of Python processes and Zenoh sessions, though: this host runs any
number of robot agents (:func:`~convoy.agents.nodes.robot_agent.make_agent`, the same agents as
``convoy leader`` and ``convoy follower``) on one :class:`HostExecutor`, each with its own
liveliness token, status and subscriptions, so to every other process they look exactly like
separate agents. The executor decides which agents a pass spins, in chain order (a robot after
the one it follows), and corks the bus around the pass.

The agents share their subscriptions (:class:`SharedBus`): one wildcard subscription per stream
(encoder, path) and one on the e-stop key serve every robot, routed by key on the loop's thread,
and one liveliness watch serves every follower. A hosted robot's pose and status go to the bus as
always and to its hosted follower straight from the publisher (the same stamped message the
follower would have decoded); only those of a predecessor hosted elsewhere come through zenoh.
Each zenoh subscription has its own Python callback thread: with one per robot and stream, a
large host would have hundreds of threads handing the GIL to each other on every message.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal, TypeVar

from convoy.agents.nodes.executor import Executor, Node
from convoy.agents.nodes.robot_agent import RobotOptions, make_agent, pacing_of, robot_config
from convoy.agents.runtime.session import AgentContext, BusOptions, install_stop_signals, open_bus
from convoy.agents.runtime.station import RobotEntry
from convoy.protocol import keys
from convoy.protocol.bus import (
    AliveWatch,
    Bus,
    CorkedPass,
    Publisher,
    QoS,
    Received,
    RejectCounter,
    Subscription,
    SubscriptionState,
    Token,
    never,
    received,
)
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Message, Pose, Status

__all__ = ["HostExecutor", "HostOptions", "SharedBus", "run_agents"]

M = TypeVar("M", bound=Message)

#: Every hosted agent is spun at least this often (s), whether or not anything arrived for it:
#: its supervision (feedback deadline, predecessor liveliness, status heartbeat) runs on the wall
#: clock.
SWEEP_S = 0.05
#: Backlog of one shared subscription between two passes of the loop (bounded, as every queue).
SHARED_MAXLEN = 100_000
#: How long a spec fetched for every robot at once answers a robot's own query, s.
SPEC_FRESH_S = 2.0


def _matches(pattern: tuple[str, ...], key: str) -> bool:
    """Whether a concrete key matches a key expression whose wildcards are whole ``*`` chunks."""
    chunks = key.split("/")
    return len(chunks) == len(pattern) and all(
        p == keys.ANY or p == c for p, c in zip(pattern, chunks, strict=True)
    )


class _View(Subscription[M]):
    """One agent's subscription on a concrete key, fed by a :class:`_Fanout` on the loop's thread.

    The bus's own storage (:class:`SubscriptionState`: a bounded queue dropping the oldest and
    counting it, or the latest value), without a thread of its own: its wake-up event is its own
    and unused, since views are filled on the thread that reads them."""

    def __init__(
        self, fanout: _Fanout, owner: int, mode: Literal["latest", "queue"], maxlen: int
    ) -> None:
        self._fanout = fanout
        self.owner = owner
        self._state: SubscriptionState[M] = SubscriptionState(
            mode, maxlen, threading.Event(), fanout.shared.overflow
        )
        self.closed = False

    @property
    def dropped(self) -> int:
        return self._state.dropped

    def push(self, rec: Received[M]) -> None:
        self._state.deliver(rec)

    def latest(self) -> Received[M] | None:
        self._fanout.pump()
        return self._state.latest()

    def take(self) -> Received[M] | None:
        self._fanout.pump()
        return self._state.take()

    def snapshot(self) -> dict[str, Received[M]]:
        self._fanout.pump()
        return self._state.snapshot()

    def drain(self) -> list[Received[M]]:
        self._fanout.pump()
        return self._state.drain()

    def close(self) -> None:
        self.closed = True


class _Fanout:
    """One subscription on the real bus (a wildcard, or a key every agent wants) routed by
    concrete key to the agents' views; with no ``key_expr``, only what :meth:`deliver` hands it
    (a hosted robot's pose, straight from its publisher)."""

    def __init__(
        self, shared: SharedBus, key_expr: str | None, expect: Any, *, touch: bool = True
    ) -> None:
        self.shared = shared
        self.touch = touch
        self.sub: Subscription[Any] | None = (
            None
            if key_expr is None
            else shared.bus.subscribe(key_expr, expect, mode="queue", maxlen=SHARED_MAXLEN)
        )
        self.routes: dict[str, list[_View[Any]]] = {}

    def view(
        self, key: str, owner: int, mode: Literal["latest", "queue"], maxlen: int
    ) -> _View[Any]:
        v: _View[Any] = _View(self, owner, mode, maxlen)
        self.routes.setdefault(key, []).append(v)
        return v

    def deliver(self, rec: Received[Any]) -> None:
        for v in self.routes.get(rec.key, ()):
            if not v.closed:
                v.push(rec)
                if self.touch:
                    self.shared.touched.add(v.owner)

    def pump(self) -> None:
        if self.sub is None:
            return
        routes, touched = self.routes, self.shared.touched
        for rec in self.sub.drain():
            for v in routes.get(rec.key, ()):
                if not v.closed:
                    v.push(rec)
                    touched.add(v.owner)


class _TeePublisher(Publisher):
    """A hosted robot's pose (or status) publisher: puts on the bus as any, and hands the stamped
    message to the hosted followers of that robot at once (no loop back through zenoh, no decode,
    no callback thread: half the messages a host of many robots received were its own poses)."""

    def __init__(self, pub: Publisher, local: _Fanout) -> None:
        self.key = pub.key
        self._pub = pub
        self._local = local

    def put(self, msg: Message) -> Message:
        stamped = self._pub.put(msg)
        self._local.deliver(received(self.key, stamped, time.time_ns()))
        return stamped

    def wanted(self) -> bool:
        return bool(self._local.routes.get(self.key)) or self._pub.wanted()


class _SharedAlive(AliveWatch):
    """A follower's watch of its predecessor's tokens, filtered from one watch of the fleet's."""

    def __init__(self, shared: SharedBus, key_expr: str) -> None:
        self._shared = shared
        self._pattern = tuple(key_expr.split("/"))
        self._seen: frozenset[str] | None = None
        self._mine: set[str] = set()

    def alive(self) -> set[str]:
        every = self._shared.alive_now()
        if every is not self._seen:
            self._seen = every
            self._mine = {k for k in every if _matches(self._pattern, k)}
        return set(self._mine)

    def close(self) -> None:
        pass


class SharedBus(Bus):
    """The bus as the hosted agents see it: subscriptions on their robots' streams are views of
    shared ones; everything else is the real bus's.

    ``owner`` is the index of the agent being built (its views report to it); :attr:`touched` is
    the set of owners something was routed to since the loop last took it. Views are pumped on
    the loop's thread only (a view's ``drain`` pumps its stream, so an agent waiting for its
    predecessor in lockstep sees it arrive)."""

    def __init__(self, bus: Bus, fleet: str, hosted: frozenset[str] = frozenset()) -> None:
        self.bus = bus
        self.source, self.epoch, self.wakeup = bus.source, bus.epoch, bus.wakeup
        self.owner = -1
        self.touched: set[int] = set()
        #: What the views dropped (their queues' overflow), beside the real bus's own counts.
        self.overflow = RejectCounter()
        self._fleet = fleet
        self._wild = {
            tuple(builder(fleet, keys.ANY).split("/")): builder(fleet, keys.ANY)
            for builder in (keys.encoder_key, keys.path_key)
        }
        # A hosted robot's pose and status reach its hosted followers from its publishers; a
        # robot hosted elsewhere has its own subscriptions (a chain may continue from another
        # process). A follower reads both at its own feedback (which spins it anyway; in lockstep
        # it waits for the pose there): they need not spin it.
        pose_feed = _Fanout(self, None, Pose, touch=False)
        status_feed = _Fanout(self, None, Status, touch=False)
        self._local: dict[str, tuple[type, _Fanout]] = {}
        for rid in hosted:
            self._local[keys.pose_key(fleet, rid)] = (Pose, pose_feed)
            self._local[keys.status_key(fleet, rid)] = (Status, status_feed)
        self._estop = keys.estop_key(fleet)
        self._fanouts: dict[tuple[str, Any], _Fanout] = {}
        self._alive_expr = keys.alive_key(fleet, keys.ANY, keys.ANY)
        self._alive: AliveWatch | None = None
        self._alive_at = -1.0
        self._alive_set: frozenset[str] = frozenset()
        self._spec_expr = keys.spec_key(fleet, keys.ANY)
        self._spec_pattern = tuple(self._spec_expr.split("/"))
        self._specs: dict[str, Received[Any]] = {}
        self._specs_at = -1e9

    def pump(self) -> set[int]:
        """Route everything received to the views; return (and reset) the owners touched."""
        for f in self._fanouts.values():
            f.pump()
        touched, self.touched = self.touched, set()
        return touched

    # -- shared liveliness --------------------------------------------------------------------
    def alive_now(self) -> frozenset[str]:
        """The fleet's live tokens, read from the one watch at most once per millisecond: a
        follower asks on every feedback, and tokens change on the scale of a lease."""
        now = time.monotonic()
        if now - self._alive_at >= 0.001:
            if self._alive is None:
                # Made at first use, after every hosted agent declared its token: the watch's
                # initial query then finds them all (as each agent's own watch did).
                self._alive = self.bus.watch_alive(self._alive_expr)
            got = frozenset(self._alive.alive())
            if got != self._alive_set:
                self._alive_set = got
            self._alive_at = now
        return self._alive_set

    # -- Bus ----------------------------------------------------------------------------------
    def rejected(self) -> dict[str, int]:
        out = dict(self.bus.rejected())
        for k, v in self.overflow.snapshot().items():
            out[k] = out.get(k, 0) + v
        return out

    def publisher(self, key: str, qos: QoS | None = None) -> Publisher:
        pub = self.bus.publisher(key, qos)
        local = self._local.get(key)
        return pub if local is None else _TeePublisher(pub, local[1])

    def publish(self, key: str, msg: Message, qos: QoS | None = None) -> Message:
        return self.bus.publish(key, msg, qos)

    def subscribe(
        self,
        key_expr: str,
        expect: type[M] | tuple[type, ...],
        *,
        mode: Literal["latest", "queue"] = "latest",
        maxlen: int = 256,
        polled: bool = False,
    ) -> Subscription[M]:
        local = self._local.get(key_expr)
        if local is not None and expect is local[0]:
            view: _View[M] = local[1].view(key_expr, self.owner, mode, maxlen)
            if polled:
                view.wake_when(never)
            return view
        chunks = key_expr.split("/")
        wild = None
        if key_expr == self._estop:
            wild = key_expr
        elif keys.ANY not in chunks:
            wild = next((w for p, w in self._wild.items() if _matches(p, key_expr)), None)
        if wild is None:
            return self.bus.subscribe(key_expr, expect, mode=mode, maxlen=maxlen, polled=polled)
        fan = self._fanouts.get((wild, expect))
        if fan is None:
            fan = self._fanouts[(wild, expect)] = _Fanout(self, wild, expect)
        shared: _View[M] = fan.view(key_expr, self.owner, mode, maxlen)
        if polled:
            shared.wake_when(never)
        return shared

    def cork(self) -> None:
        self.bus.cork()

    def uncork(self) -> None:
        self.bus.uncork()

    def declare_token(self, key: str) -> Token:
        return self.bus.declare_token(key)

    def watch_alive(self, key_expr: str) -> AliveWatch:
        if _matches(tuple(self._alive_expr.split("/")), key_expr.replace(keys.ANY, "x")):
            return _SharedAlive(self, key_expr)
        return self.bus.watch_alive(key_expr)

    def serve(self, key: str, handler: Callable[[], Message | None]) -> Token:
        return self.bus.serve(key, handler)

    def get(self, key_expr: str, expect: type[M], timeout: float = 1.0) -> list[Received[M]]:
        """A robot's spec comes from one query for every robot's (each agent asks on its first
        feedback, and 50 queries in a row held the loop for seconds)."""
        if keys.ANY in key_expr.split("/") or not _matches(self._spec_pattern, key_expr):
            return self.bus.get(key_expr, expect, timeout)
        if time.monotonic() - self._specs_at > SPEC_FRESH_S or key_expr not in self._specs:
            self._specs = {r.key: r for r in self.bus.get(self._spec_expr, expect, timeout)}
            self._specs_at = time.monotonic()
        rec = self._specs.get(key_expr)
        if rec is not None and not isinstance(rec.message, expect):
            return self.bus.get(key_expr, expect, timeout)
        return [] if rec is None else [rec]

    def close(self) -> None:
        self.bus.close()

    def __enter__(self) -> SharedBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


class HostExecutor(Executor):
    """Agents hosted on one :class:`SharedBus`, indexed in the order added (the bus's ``owner``
    while each was built). A pass spins only the agents something was routed to, plus every agent
    nothing spun for :data:`SWEEP_S`, in the order added: a robot after the one it follows, so in
    lockstep the pose of step k-1 a follower needs was published in the previous pass. A pass
    corks the bus (:class:`CorkedPass`): its robots' poses, references and commands, stamped as
    each robot decides, leave together at most :data:`~convoy.protocol.bus.CORK_MAX_S` later, in
    shared batches, not a write per message (and a wake-up per message in the simulator and the
    station)."""

    def __init__(self, bus: SharedBus, stop: threading.Event) -> None:
        super().__init__(stop)
        self.bus = bus
        self._sweep_due = 0.0
        self._spun: list[float] = []  # when each node was last spun

    def add(self, node: Node) -> None:
        """Add the node built while the shared bus's ``owner`` was its index."""
        if self.bus.owner != len(self.nodes):
            raise ValueError(
                f"node {len(self.nodes)} was built for the shared bus's owner {self.bus.owner}"
            )
        super().add(node)
        self._spun.append(0.0)

    def spin_once(self) -> None:
        bus, spun = self.bus, self._spun
        if not bus.touched:  # routed during the last pass: due now, whatever the event says
            wait = min(SWEEP_S, self._sweep_due - time.monotonic())
            bus.wakeup.wait(max(0.0, wait))
        bus.wakeup.clear()
        touched = bus.pump()
        now = time.monotonic()
        if now >= self._sweep_due:
            # Only the agents nothing has spun for a sweep: one fed every period is supervised
            # at each of its feedbacks (every agent at every sweep was many more passes of a
            # large host, for nothing).
            self._sweep_due = now + SWEEP_S
            touched.update(i for i, t in enumerate(spun) if now - t >= SWEEP_S)
        with CorkedPass(bus) as held:
            for i in sorted(touched):
                self.nodes[i].spin_once()
                spun[i] = time.monotonic()
                held.tick()


@dataclass(frozen=True, kw_only=True)
class HostOptions:
    """``convoy agents``: many robots' agents on one session.

    Attributes:
        bus: the fleet's bus.
        host_id: this host's id (its session's source).
        robots: the hosted robots (id, whom it follows, gap, start), in any order.
        robot: how each hosted agent drives (every option ``convoy leader``/``follower`` take).
    """

    bus: BusOptions
    host_id: str = "agents"
    robots: tuple[RobotEntry, ...] = ()
    robot: RobotOptions = field(default_factory=RobotOptions)


def _chain_order(entries: Sequence[RobotEntry]) -> list[RobotEntry]:
    by_id = {e.robot_id: e for e in entries}
    if len(by_id) != len(entries):
        raise ConfigError("--robot ids must be unique")
    order: list[RobotEntry] = []
    placed: set[str] = set()

    def place(e: RobotEntry, seen: tuple[str, ...]) -> None:
        if e.robot_id in placed:
            return
        if e.robot_id in seen:
            raise ConfigError(f"--robot: following loop through {' -> '.join(seen)}")
        if e.follows in by_id:
            place(by_id[e.follows], (*seen, e.robot_id))
        placed.add(e.robot_id)
        order.append(e)

    for e in entries:
        place(e, ())
    return order


def run_agents(opts: HostOptions) -> int:
    if not opts.robots:
        raise ConfigError("convoy agents needs at least one --robot ID[:FOLLOWS[:GAP]][@x,y,deg]")
    entries = _chain_order(opts.robots)
    robot = opts.robot
    real = open_bus(opts.bus, source=opts.host_id)
    stop = threading.Event()
    fleet = opts.bus.fleet
    with real:
        install_stop_signals(stop, real)
        bus = SharedBus(real, fleet, frozenset(e.robot_id for e in entries))
        host = HostExecutor(bus, stop)
        pacing = pacing_of(robot.lockstep, robot.lockstep_timeout)
        for i, e in enumerate(entries):
            bus.owner = i
            gap = e.gap if e.follows is not None else None  # a leader keeps no gap
            config = robot_config(robot, e.follows, e.start, gap=gap, hosted=True)
            role = "leader" if e.follows is None else "follower"
            ctx = AgentContext(bus, fleet, role, e.robot_id, stop=stop)
            host.add(
                make_agent(
                    ctx,
                    config,
                    pacing=pacing,
                    ttl=robot.ttl,
                    deadline=robot.deadline,
                    rearm_after=robot.rearm_after,
                    max_start_distance=robot.max_start_distance,
                    path_build_timeout=robot.path_build_timeout,
                )
            )
        host.spin(robot.duration)
    return 0
