"""The Zenoh implementation of :class:`protocol.bus.Bus`: the only module that imports ``zenoh``.

Every zenoh entity (publisher, subscriber, queryable, liveliness token and subscriber) is kept in
``ZenohBus._entities`` because zenoh undeclares what is garbage-collected. Callbacks are
``zenoh.handlers.Callback`` objects (the 0.x ``(callback, drop)`` tuple is gone in 1.x); each one
decodes, hands the message to a lock-protected :class:`~protocol.bus.SubscriptionState` and sets
``wakeup``; nothing in a callback blocks or calls back into zenoh (except ``query.reply``, which is
how a queryable answers). Zenoh errors are translated to :class:`~protocol.errors.BusError` here,
and a config value zenoh refuses to :class:`~convoy.protocol.errors.ConfigError`.

QoS per :class:`~convoy.protocol.bus.QoS`:

=========  =============  ===========  ===========  =======
QoS        reliability    congestion   priority     express
=========  =============  ===========  ===========  =======
STATE      best effort    DROP         DATA         no
LOCKSTEP   reliable       BLOCK        DATA         yes
COMMAND    reliable       BLOCK        REAL_TIME    yes
=========  =============  ===========  ===========  =======

Each link queues up to :data:`TX_QUEUE_DATA` batches at the data priority (zenoh's default: 2),
so a step's burst of state messages is not dropped at the sender on a busy machine.

STATE is not express. An express message is a batch of its own, and a link queues at most 16
batches (zenoh refuses more), so a step's burst of more than 16 state messages on one link (a
simulator's 50 robots put 100 on its link to the station) was dropped at the sender whenever that
link's thread was late. Without express, zenoh sends a message at once while the link is idle
and packs what queues behind it into shared batches. Raw zenoh-python in the 50-robot pattern
(``benchmarks/raw_realtime.py --robots 50 --one-process``): 31-59 % of steps reached the
station with express, 100 % without, at half the CPU. A one-way pose took 5-15 us longer, within
the noise of ``benchmarks/bench_protocol.py``.

Batched is not enough when the puts of a burst come a few encodes apart: each then finds the
link idle and goes as a write of its own. :meth:`ZenohBus.cork` holds the calling thread's STATE
puts (already encoded) until :meth:`ZenohBus.uncork` puts them back to back. A 50-robot
``convoy agents`` host corking its passes: its sending thread 0.11 -> 0.03 cores, the station's
receiving threads 0.18 -> 0.13, the simulator's 0.14 -> 0.08.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Literal, TypeVar

import zenoh
from convoy.protocol.bus import (
    AliveSet,
    Cork,
    PublisherCache,
    QoS,
    Received,
    RejectCounter,
    Stamper,
    SubscriptionState,
    Wakeup,
    check_key_expr,
    never,
)
from convoy.protocol.codec import decode, encode
from convoy.protocol.config import ZenohConfig, check_config_file
from convoy.protocol.errors import BusError, ConfigError, DecodeError
from convoy.protocol.keys import qos_of, validate_id
from convoy.protocol.messages import Message, random_bits63

__all__ = ["ZenohBus", "open_bus", "run_router", "to_zenoh_config"]

log = logging.getLogger("convoy.zenoh")

M = TypeVar("M", bound=Message)

#: Seconds a new COMMAND publisher waits for a matching subscriber before its first put.
COMMAND_MATCH_WAIT = 0.5

_QOS: dict[QoS, dict[str, Any]] = {
    QoS.STATE: {
        "reliability": zenoh.Reliability.BEST_EFFORT,
        "congestion_control": zenoh.CongestionControl.DROP,
        "priority": zenoh.Priority.DATA,
        # Batched: see the module's docstring.
        "express": False,
    },
    QoS.LOCKSTEP: {
        "reliability": zenoh.Reliability.RELIABLE,
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.DATA,
        "express": True,
    },
    QoS.COMMAND: {
        "reliability": zenoh.Reliability.RELIABLE,
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "priority": zenoh.Priority.REAL_TIME,
        "express": True,
    },
}


_PUT: Any = zenoh.SampleKind.PUT


#: Batches a link may queue at the data priority before a best-effort (DROP) put is dropped;
#: zenoh's default is 2. Every express message is a batch of its own, so a simulator's step (a
#: feedback and a truth per robot, in one burst) overflows 2 whenever the link's sending thread is
#: a millisecond late on a busy machine, and whole steps of a long chain are lost on the way
#: (docs/performance.md). Batches are allocated when used, so an idle queue costs nothing. 16 is
#: the most zenoh takes (a larger size panics its link set-up).
TX_QUEUE_DATA = 16
_TX_QUEUE_KEY = "transport/link/tx/queue/size/data"


def to_zenoh_config(config: ZenohConfig) -> zenoh.Config:
    """Translate a :class:`ZenohConfig`; the config file first, then the fields, then overrides.
    convoy's own default (:data:`TX_QUEUE_DATA`) applies unless the file or an override sets it."""
    if config.config_file:
        # Whoever names the file (a flag, the demo, a fleet file): small, regular, shallow.
        check_config_file(config.config_file, "config_file")
    try:
        conf = zenoh.Config.from_file(config.config_file) if config.config_file else zenoh.Config()
    except (zenoh.ZError, OSError) as exc:
        raise ConfigError(f"config_file: cannot load {config.config_file!r}: {exc}") from exc
    if conf.get_json(_TX_QUEUE_KEY) == zenoh.Config().get_json(_TX_QUEUE_KEY):
        conf.insert_json5(_TX_QUEUE_KEY, str(TX_QUEUE_DATA))

    def insert(field: str, key: str, value: str) -> None:
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as exc:
            raise ConfigError(f"{field}: zenoh refused {key} = {value}: {exc}") from exc

    if config.mode is not None:
        insert("mode", "mode", json.dumps(config.mode))
    if config.connect:
        insert("connect", "connect/endpoints", json.dumps(list(config.connect)))
    if config.listen:
        insert("listen", "listen/endpoints", json.dumps(list(config.listen)))
    insert(
        "multicast_scouting", "scouting/multicast/enabled", json.dumps(config.multicast_scouting)
    )
    insert("gossip", "scouting/gossip/enabled", json.dumps(config.gossip))
    insert("max_message_size", "transport/link/rx/max_message_size", str(config.max_message_size))
    if config.lease_ms is not None:
        insert("lease_ms", "transport/link/tx/lease", str(config.lease_ms))
    for key, value in config.overrides:
        insert(f"overrides[{key}]", key, value)
    _check_queue_sizes(conf, config)
    return conf


#: The most batches zenoh lets a link queue at one priority.
MAX_TX_QUEUE = 16


def _check_queue_sizes(conf: zenoh.Config, config: ZenohConfig) -> None:
    """zenoh refuses a queue size outside 1..16 in a config file, but takes one from an insert
    without a word and then panics on every link it sets up, leaving a session that reaches no
    one: refuse an override's here, naming it."""
    sizes = json.loads(conf.get_json(_TX_QUEUE_KEY.rsplit("/", 1)[0]))
    for priority, size in sizes.items():
        if not (isinstance(size, int) and 1 <= size <= MAX_TX_QUEUE):
            where = next(
                (k for k, _ in reversed(config.overrides) if k.startswith("transport/link/tx/q")),
                "transport/link/tx/queue",
            )
            raise ConfigError(
                f"overrides[{where}]: transport/link/tx/queue/size/{priority} = {size}: zenoh "
                f"takes 1..{MAX_TX_QUEUE} batches"
            )


#: Samples a polled subscription's channel holds between two reads: 1.6 s of a 50-robot fleet's
#: poses at 50 Hz, for a reader that reads every 20 ms.
POLLED_RING = 4096


class _ZenohSubscription(SubscriptionState[M]):
    def __init__(self, bus: ZenohBus, expect: Any, mode: Any, maxlen: int) -> None:
        super().__init__(mode, maxlen, bus.wakeup, bus._rejects)
        self._bus = bus
        self._clock = bus.clock
        self._expect = expect
        self._entity: Any = None

    def on_sample(self, sample: zenoh.Sample) -> None:
        # Runs on a zenoh thread: decode, hand over, return. Never raise into zenoh. Every
        # message's receive latency is this function: no lookup or call it can do without.
        recv_ns = self._clock()
        key = str(sample.key_expr)
        if key in self.ignored:  # taken by another subscription of this reader: no decode
            return
        try:
            payload = sample.payload.to_bytes()
            # A DELETE carries no payload (zenoh's delete takes none): only an empty one needs
            # its kind read, which saves two calls into zenoh per message.
            if not payload and sample.kind != _PUT:
                return
            msg = decode(payload, self._expect)
        except DecodeError as exc:
            self._rejects.count(exc.reason, key, exc)
            return
        except Exception as exc:  # a bug in our code, not in the payload: still never raise
            self._rejects.count("error", key, repr(exc))
            return
        self.deliver(Received(key, msg, recv_ns))

    def close(self) -> None:
        self._bus._undeclare(self._entity)


class _PolledZenohSubscription(_ZenohSubscription[M]):
    """Samples wait undecoded in zenoh's own channel until a read takes them in: no callback
    thread, so no thread switch and GIL hand-over per message (about 50 us of a station's CPU
    each), and no wake-up."""

    _channel: Any = None

    def _pull(self) -> None:
        channel = self._channel
        if channel is None:
            return
        on_sample = self.on_sample
        # At most a ring's worth a read: a flood that refills the ring as fast as it is decoded
        # would otherwise keep the reader here, its loop and every other stream waiting.
        for _ in range(POLLED_RING):
            sample = channel.try_recv()
            if sample is None:
                return
            on_sample(sample)

    def latest(self) -> Received[M] | None:
        self._pull()
        return super().latest()

    def take(self) -> Received[M] | None:
        self._pull()
        return super().take()

    def snapshot(self) -> dict[str, Received[M]]:
        self._pull()
        return super().snapshot()

    def drain(self) -> list[Received[M]]:
        self._pull()
        return super().drain()


class _ZenohPublisher:
    def __init__(self, bus: ZenohBus, key: str, qos: QoS) -> None:
        self.key = key
        self.qos = qos
        self._cork = bus._cork
        self._stamper = Stamper(bus.source, bus.epoch, bus.clock)
        self._pub = bus._declare(lambda s: s.declare_publisher(key, **_QOS[qos]), key)
        if qos is QoS.COMMAND:
            # A put made before a fresh publisher has matched its subscribers can find no route
            # and vanish; a rare command (path, e-stop) is worth a short wait for a match.
            give_up = time.monotonic() + COMMAND_MATCH_WAIT
            with contextlib.suppress(Exception):
                while not self._pub.matching_status.matching and time.monotonic() < give_up:
                    time.sleep(0.002)  # polling zenoh's matching status

    def put(self, msg: Message) -> Message:
        payload, seq, stamp_ns = self._stamper.encode(msg)
        if self._cork.owner is not None and self._cork.holds(self.qos):
            self._cork.hold(self._pub.put, payload, self.key)
            return self._stamper.stamped(msg, seq, stamp_ns)
        try:
            self._pub.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"put on {self.key} failed: {exc}") from exc
        return self._stamper.stamped(msg, seq, stamp_ns)

    def wanted(self) -> bool:
        # From the session's routing tables, as a put's route is: cheap enough for every step.
        try:
            return bool(self._pub.matching_status.matching)
        except zenoh.ZError:
            return True


class _RawPublisher:
    def __init__(self, key: str, pub: Any) -> None:
        self.key = key
        self._pub = pub

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        try:
            self._pub.put(payload, attachment=attachment)
        except zenoh.ZError as exc:
            raise BusError(f"put on {self.key} failed: {exc}") from exc


class _ZenohToken:
    def __init__(self, bus: ZenohBus, entity: Any) -> None:
        self._bus = bus
        self._entity = entity

    def close(self) -> None:
        self._bus._undeclare(self._entity)


class _ZenohAliveWatch(_ZenohToken):
    def __init__(self, bus: ZenohBus, alive: AliveSet) -> None:
        super().__init__(bus, None)
        self._alive = alive

    def alive(self) -> set[str]:
        return self._alive.alive()


class ZenohBus:
    """A :class:`~protocol.bus.Bus` over one zenoh session; create it with :func:`open_bus`."""

    def __init__(
        self, session: zenoh.Session, source: str, clock: Callable[[], int] = time.time_ns
    ) -> None:
        self.clock = clock
        self.source = source
        self.epoch = random_bits63()
        self.wakeup: threading.Event = Wakeup()
        self._session = session
        self._rejects = RejectCounter()
        self._lock = threading.Lock()
        self._entities: list[Any] = []  # strong references: zenoh undeclares on GC
        self._publishers: PublisherCache[_ZenohPublisher] = PublisherCache()
        self._snapshot_stamper = Stamper(source, self.epoch, clock)
        self._closed = False
        self._cork = Cork()

    # --- entity bookkeeping ---------------------------------------------------------------------

    def _declare(self, make: Callable[[zenoh.Session], Any], what: str) -> Any:
        with self._lock:
            if self._closed:
                raise BusError(f"bus {self.source!r} is closed")
            try:
                entity = make(self._session)
            except zenoh.ZError as exc:
                raise BusError(f"cannot declare {what}: {exc}") from exc
            self._entities.append(entity)
            return entity

    def _undeclare(self, entity: Any) -> None:
        with self._lock:
            if entity is None or not any(e is entity for e in self._entities):
                return
            self._entities = [e for e in self._entities if e is not entity]
        try:
            entity.undeclare()
        except zenoh.ZError as exc:  # already gone with the session: nothing to undo
            log.debug("undeclare failed: %s", exc)

    # --- Bus API --------------------------------------------------------------------------------

    def rejected(self) -> dict[str, int]:
        return self._rejects.snapshot()

    def cork(self) -> None:
        self._cork.cork()

    def uncork(self) -> None:
        for send, payload, key in self._cork.release():
            try:
                send(payload)
            except zenoh.ZError as exc:
                self._rejects.count("put_failed", key, exc)

    def publisher(self, key: str, qos: QoS | None = None) -> _ZenohPublisher:
        key = check_key_expr(key, concrete=True)
        return _ZenohPublisher(self, key, qos_of(key) if qos is None else qos)

    def publish(self, key: str, msg: Message, qos: QoS | None = None) -> Message:
        return self._publishers.get(key, lambda: self.publisher(key, qos)).put(msg)

    def subscribe(
        self,
        key_expr: str,
        expect: type[M] | tuple[type, ...],
        *,
        mode: Literal["latest", "queue"] = "latest",
        maxlen: int = 256,
        polled: bool = False,
    ) -> _ZenohSubscription[M]:
        check_key_expr(key_expr, concrete=False)
        if polled:
            psub: _PolledZenohSubscription[M] = _PolledZenohSubscription(self, expect, mode, maxlen)
            psub.wake_when(never)
            # A ring, not a FIFO: a reader that falls behind must never block zenoh's receive
            # thread (which also carries this process's e-stops); it loses the oldest instead.
            ring: Any = zenoh.handlers.RingChannel(POLLED_RING)
            entity = self._declare(lambda s: s.declare_subscriber(key_expr, ring), key_expr)
            psub._entity, psub._channel = entity, entity.handler
            return psub
        sub: _ZenohSubscription[M] = _ZenohSubscription(self, expect, mode, maxlen)
        handler = zenoh.handlers.Callback(sub.on_sample)
        sub._entity = self._declare(lambda s: s.declare_subscriber(key_expr, handler), key_expr)
        return sub

    def declare_token(self, key: str) -> _ZenohToken:
        check_key_expr(key, concrete=True)
        token = self._declare(lambda s: s.liveliness().declare_token(key), key)
        return _ZenohToken(self, token)

    def watch_alive(self, key_expr: str) -> _ZenohAliveWatch:
        check_key_expr(key_expr, concrete=False)
        alive = AliveSet(self.wakeup)

        def on_change(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            if sample.kind == zenoh.SampleKind.PUT:
                alive.put(key)
            else:
                alive.delete(key)

        watch = _ZenohAliveWatch(self, alive)
        watch._entity = self._declare(
            lambda s: s.liveliness().declare_subscriber(
                key_expr, zenoh.handlers.Callback(on_change), history=True
            ),
            key_expr,
        )
        # history=True reports existing tokens asynchronously; a liveliness query makes them
        # visible before this returns. seed() ignores keys the subscriber already reported, so a
        # token deleted meanwhile is not resurrected.
        try:
            for reply in self._session.liveliness().get(key_expr, timeout=1.0):
                if reply.ok is not None:
                    alive.seed(str(reply.ok.key_expr))
        except zenoh.ZError as exc:
            log.debug("liveliness query on %s failed: %s", key_expr, exc)
        return watch

    # --- raw samples, for another system's protocol (protocol.rmw_zenoh.RawTransport) -----------

    def zid(self) -> str:
        """This session's Zenoh id as Zenoh prints it (ROS 2 graph tokens carry it)."""
        return str(self._session.info.zid())

    def raw_publisher(self, key: str, *, reliable: bool = True) -> _RawPublisher:
        """A publisher of bytes with an optional attachment: periodic state (DROP), express."""
        check_key_expr(key, concrete=True)
        rel = zenoh.Reliability.RELIABLE if reliable else zenoh.Reliability.BEST_EFFORT
        pub = self._declare(
            lambda s: s.declare_publisher(
                key,
                reliability=rel,
                congestion_control=zenoh.CongestionControl.DROP,
                express=True,
            ),
            key,
        )
        return _RawPublisher(key, pub)

    def raw_subscribe(
        self, key_expr: str, on_sample: Callable[[str, bytes, bytes | None], None]
    ) -> _ZenohToken:
        """Call ``on_sample(key, payload, attachment)`` on zenoh's thread for every PUT, then set
        ``wakeup``; it must only hand data over. An exception in it is counted (``error``)."""
        check_key_expr(key_expr, concrete=False)

        def on_raw(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            try:
                if sample.kind != _PUT:
                    return
                att = sample.attachment
                on_sample(key, sample.payload.to_bytes(), None if att is None else att.to_bytes())
            except Exception as exc:  # never raise into zenoh
                self._rejects.count("error", key, repr(exc))
                return
            self.wakeup.set()

        handler = zenoh.handlers.Callback(on_raw)
        sub = self._declare(lambda s: s.declare_subscriber(key_expr, handler), key_expr)
        return _ZenohToken(self, sub)

    def serve(self, key: str, handler: Callable[[], Message | None]) -> _ZenohToken:
        check_key_expr(key, concrete=True)

        def on_query(query: zenoh.Query) -> None:
            try:
                msg = handler()
                if msg is not None:
                    query.reply(key, encode(self._snapshot_stamper.stamp_snapshot(msg)))
            except Exception as exc:  # a broken handler must not break zenoh's thread
                self._rejects.count("error", key, repr(exc))

        queryable = self._declare(
            lambda s: s.declare_queryable(key, zenoh.handlers.Callback(on_query), complete=True),
            key,
        )
        return _ZenohToken(self, queryable)

    def get(self, key_expr: str, expect: type[M], timeout: float = 1.0) -> list[Received[M]]:
        check_key_expr(key_expr, concrete=False)
        out: list[Received[M]] = []
        try:
            replies = self._session.get(key_expr, timeout=timeout)
            for reply in replies:
                sample = reply.ok
                if sample is None:
                    continue
                key = str(sample.key_expr)
                try:
                    msg = decode(sample.payload.to_bytes(), expect)
                except DecodeError as exc:
                    self._rejects.count(exc.reason, key, exc)
                    continue
                got = Received(key, msg, self.clock())
                out.append(got)
        except zenoh.ZError as exc:
            raise BusError(f"get on {key_expr} failed: {exc}") from exc
        return out

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
        for entity in reversed(entities):
            with contextlib.suppress(zenoh.ZError):
                entity.undeclare()
        try:
            self._session.close()  # type: ignore[no-untyped-call]
        except zenoh.ZError as exc:
            raise BusError(f"closing the session failed: {exc}") from exc

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


def open_bus(config: ZenohConfig, source: str, clock: Callable[[], int] = time.time_ns) -> ZenohBus:
    """Open a zenoh session for ``source`` (a valid id) and wrap it in a :class:`ZenohBus`.

    ``clock`` is the wall clock (ns) for stamps and receipt times; tests pass a skewed one.

    Raises:
        InvalidKeyError: ``source`` is not a valid id.
        ConfigError: zenoh refused a config value (names the field).
        BusError: the session could not be opened (e.g. a listen port in use).
    """
    validate_id(source, "source")
    conf = to_zenoh_config(config)
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as exc:
        raise BusError(f"cannot open a zenoh session ({config.mode}): {exc}") from exc
    return ZenohBus(session, source, clock)


def run_router(
    config: ZenohConfig, stop: threading.Event, *, ready: threading.Event | None = None
) -> None:
    """Run a zenoh router (the python library in ``mode: "router"``) until ``stop`` is set.

    ``ready`` (optional) is set once the router listens, so callers can wait for it.
    """
    if config.mode != "router":
        raise ConfigError(f"mode: run_router needs mode 'router', got {config.mode!r}")
    try:
        session = zenoh.open(to_zenoh_config(config))
    except zenoh.ZError as exc:
        raise BusError(f"cannot start the router: {exc}") from exc
    try:
        if ready is not None:
            ready.set()
        stop.wait()
    finally:
        session.close()  # type: ignore[no-untyped-call]
