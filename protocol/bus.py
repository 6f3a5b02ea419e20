"""The transport seam: what agents, the simulator and the ground station use to talk.

Nothing here imports zenoh. Two implementations satisfy :class:`Bus`:

* :class:`protocol.memory.MemoryBus` (in-process, synchronous, for unit and component tests; it
  still encodes and decodes every message, so tests exercise the codec);
* :class:`convoy.protocol.zenoh_bus.ZenohBus` (real Zenoh; the only module that imports ``zenoh``).

Threading model. Transport callbacks (zenoh threads, or the publisher's thread for the memory bus)
only decode, hand the message over to a lock-protected slot or bounded deque, and set
:attr:`Bus.wakeup`. They never block and never raise: a payload that fails decoding is counted by
reason in :meth:`Bus.rejected`, logged at most once per second per key, and dropped. The agent's own
loop waits on ``wakeup``, clears it, and reads subscriptions with :meth:`Subscription.take` (latest
value) or :meth:`Subscription.drain` (queue). ``wakeup`` is a hint, not a count: after clearing it,
read every subscription the loop cares about.

Clocks. ``Received.recv_ns`` and ``Header.stamp_ns`` are wall-clock ``time.time_ns()`` (or the
``clock`` a bus was opened with, so tests can skew one process's clock), each on its own machine.
The bus never compares a sender's stamp with its own clock: machines' clocks may disagree by
hours (docs/clocks.md), and a message is delivered whatever its stamp. Ages are judged on the
receiver's clock (time since ``recv_ns``) or against the offset measured from each sender's own
stream (:class:`convoy.agents.core.safety.AgeMeter`); control uses the robot clock carried in the
message body.

The concrete helpers below (:class:`SubscriptionState`, :class:`AliveSet`, :class:`RejectCounter`,
:class:`Stamper`) are shared by both implementations so their semantics cannot drift.
"""

from __future__ import annotations

import _thread
import collections
import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Generic, Literal, Protocol, TypeVar

from convoy.protocol.codec import encode_stamped, with_header
from convoy.protocol.errors import ConfigError, InvalidKeyError
from convoy.protocol.keys import QoS
from convoy.protocol.messages import Header, Message
from msgspec import Struct

__all__ = [
    "CORK_MAX_S",
    "AliveSet",
    "AliveWatch",
    "Bus",
    "Cork",
    "CorkedPass",
    "Publisher",
    "PublisherCache",
    "QoS",
    "Received",
    "RejectCounter",
    "Stamper",
    "Subscription",
    "SubscriptionState",
    "Token",
    "Wakeup",
    "check_key_expr",
    "never",
    "received",
]

log = logging.getLogger("convoy.bus")

M = TypeVar("M", bound=Message)
M_co = TypeVar("M_co", bound=Message, covariant=True)
P = TypeVar("P")


class PublisherCache(Generic[P]):
    """The publishers a bus's one-off ``publish`` calls go through: one per key, made under a lock
    (two threads publishing on a new key at once would otherwise declare two), read without one."""

    def __init__(self) -> None:
        self._pubs: dict[str, P] = {}
        self._lock = threading.Lock()

    def get(self, key: str, make: Callable[[], P]) -> P:
        pub = self._pubs.get(key)
        if pub is None:
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = make()
        return pub


class Received(Struct, Generic[M_co], frozen=True):
    """One received message with the concrete key it arrived on.

    ``recv_ns`` is the receiver's wall clock (``time.time_ns()``) when the transport handed the
    payload over; compare it with ``message.header.stamp_ns`` only for staleness checks.
    """

    key: str
    message: M_co
    recv_ns: int


def received(key: str, message: M, recv_ns: int) -> Received[M]:
    """``Received(key, message, recv_ns)``."""
    return Received(key, message, recv_ns)


class Subscription(Protocol[M]):
    """Received messages of one subscription. Every method is thread-safe and non-blocking.

    ``latest`` mode keeps the newest message (overall and per key); ``queue`` mode also keeps a
    bounded FIFO of everything received, for streams where each message matters (status, path).
    """

    def latest(self) -> Received[M] | None:
        """The newest message received on any matching key; does not consume it."""
        ...

    def take(self) -> Received[M] | None:
        """The newest message not yet taken, marking everything received so far as taken.

        None when nothing arrived since the last ``take``/``drain``.
        """
        ...

    def snapshot(self) -> dict[str, Received[M]]:
        """The newest message per concrete key (for wildcard subscriptions); a copy."""
        ...

    def drain(self) -> list[Received[M]]:
        """Everything received since the last ``take``/``drain``, in arrival order.

        In ``queue`` mode the backlog is bounded by ``maxlen``: when full the oldest is dropped and
        counted (``dropped``, and the bus's ``rejected()["overflow"]``). In ``latest`` mode the
        backlog is at most the one newest message.
        """
        ...

    def close(self) -> None:
        """Undeclare; idempotent. The stored messages stay readable."""
        ...

    def wake_when(self, test: Callable[[Received[M]], bool] | None) -> None:
        """Set the bus's ``wakeup`` for a delivered message only when ``test(item)`` is true
        (None, the default: for every message). The message is stored either way.

        For a loop that needs a stream only at certain moments (a step's last answer, the pose it
        is waiting for), so it is not woken, to find nothing to do, once per message. ``test``
        runs on the transport thread after the message is stored: it must be fast and not raise.
        This default (for subscriptions that do not wake a loop themselves) ignores ``test``:
        waking for every message is always correct, only slower.
        """
        return None


class Publisher(Protocol):
    """A declared publisher on one concrete key."""

    key: str

    def put(self, msg: Message) -> Message:
        """Stamp ``msg``'s header (source, epoch, seq + 1, stamp_ns = time.time_ns()), encode and
        send it; return the stamped message. Raises ValueError for a message the codec refuses and
        BusError when the transport fails."""
        ...

    def wanted(self) -> bool:
        """Whether a put now would reach a subscriber (True when the transport cannot tell): a
        sender may skip building a message for a stream nobody takes. The transport drops such
        a put anyway; skipping it only saves the building, encoding and handing over."""
        ...


class Token(Protocol):
    """A declared liveliness token or queryable; ``close`` undeclares it (idempotent)."""

    def close(self) -> None: ...


class AliveWatch(Protocol):
    """The liveliness tokens currently alive that match an expression."""

    def alive(self) -> set[str]:
        """Keys of the live tokens (a copy)."""
        ...

    def close(self) -> None: ...


class Bus(Protocol):
    """One process's connection to the fleet.

    Attributes:
        source: this process's id, stamped in every published header (a valid key chunk).
        epoch: random per bus instance (so per process start), stamped in every header.
        wakeup: set by every subscription and liveliness callback on new data; the agent loop
            waits on it and clears it.
    """

    source: str
    epoch: int
    wakeup: threading.Event

    def rejected(self) -> dict[str, int]:
        """Payloads dropped so far by reason (codec REASONS, plus ``overflow`` for queue drops and
        ``error`` for a failing serve handler), across all subscriptions; a copy."""
        ...

    def publisher(self, key: str, qos: QoS | None = None) -> Publisher:
        """Declare a publisher on a concrete key (keep it: it is the cheapest way to publish).
        ``qos`` defaults to the key's class in the schema (:func:`~convoy.protocol.keys.qos_of`)."""
        ...

    def publish(self, key: str, msg: Message, qos: QoS | None = None) -> Message:
        """Publish once through a publisher cached per key (the first call's QoS wins; by
        default the key's class in the schema)."""
        ...

    def subscribe(
        self,
        key_expr: str,
        expect: type[M] | tuple[type, ...],
        *,
        mode: Literal["latest", "queue"] = "latest",
        maxlen: int = 256,
        polled: bool = False,
    ) -> Subscription[M]:
        """Subscribe to a key or wildcard expression; messages not of type ``expect`` are rejected
        (reason ``unexpected``).

        ``polled``: for a loop that reads this stream at its own pace (a period, or when another
        event wakes it). Such a subscription never sets ``wakeup``, and a transport may keep its
        samples undecoded until a read (``latest``/``take``/``snapshot``/``drain``) takes them
        in, so a message costs no thread hand-over on arrival; ``recv_ns`` is then the time of
        that read. The rest is as for any subscription."""
        ...

    def cork(self) -> None:
        """Hold this thread's :attr:`QoS.STATE` puts until :meth:`uncork`.

        Each held put is stamped and encoded when it is made (its header says when it was
        decided, and its sequence number keeps its place); they all go to the transport together
        at ``uncork``, in order. A loop that decides many robots in one pass corks it, so their
        messages leave in shared batches (one write on the link and one wake-up of each receiver
        for many messages) rather than one each. LOCKSTEP and COMMAND puts, and other threads'
        puts, are never held. Corking a corked bus is a no-op."""
        ...

    def uncork(self) -> None:
        """Send what this thread held, in order, and stop holding. A held put the transport
        refuses is counted (``put_failed`` in :meth:`rejected`) and the rest still go: they are
        best-effort state, which a transport may drop anyway."""
        ...

    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token: visible to watchers while this process is reachable."""
        ...

    def watch_alive(self, key_expr: str) -> AliveWatch:
        """Track live tokens matching ``key_expr``, including those declared before the watch."""
        ...

    def serve(self, key: str, handler: Callable[[], Message | None]) -> Token:
        """Answer ``get`` queries on a concrete key with ``handler()`` (None: no reply).

        The handler runs on a transport thread and must be fast: return a stored snapshot.
        A message with an empty header source is stamped with this bus's source and epoch.
        """
        ...

    def get(self, key_expr: str, expect: type[M], timeout: float = 1.0) -> list[Received[M]]:
        """Query the queryables matching ``key_expr``; valid replies, waiting at most ``timeout`` s.
        Invalid replies are counted in ``rejected()`` and dropped."""
        ...

    def close(self) -> None:
        """Undeclare everything and disconnect; idempotent."""
        ...

    def __enter__(self) -> Bus: ...

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


# --- shared implementation helpers ----------------------------------------------------------------


class RejectCounter:
    """Counts dropped payloads by reason; logs at most once per second per key."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._counts: collections.Counter[str] = collections.Counter()
        self._last_log: dict[str, float] = {}

    def count(self, reason: str, key: str, detail: object) -> None:
        now = time.monotonic()
        with self._lock:
            self._counts[reason] += 1
            last = self._last_log.get(key)
            due = last is None or now - last >= 1.0
            if due:
                if len(self._last_log) > 4096:  # bounded: a flood of distinct keys is not a leak
                    self._last_log.clear()
                self._last_log[key] = now
            total = self._counts[reason]
        if due:
            log.warning("dropped payload on %s (%s, %d so far): %s", key, reason, total, detail)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)


#: Distinct keys whose latest message one subscription keeps for :meth:`snapshot`.
MAX_SNAPSHOT_KEYS = 4096


class SubscriptionState(Generic[M]):
    """The storage behind a subscription, fed by :meth:`deliver` from a transport callback."""

    def __init__(
        self,
        mode: Literal["latest", "queue"],
        maxlen: int,
        wakeup: threading.Event,
        rejects: RejectCounter,
    ) -> None:
        if mode not in ("latest", "queue"):
            raise ConfigError(f"subscription mode must be 'latest' or 'queue', got {mode!r}")
        if not 1 <= maxlen <= 1_000_000:
            raise ConfigError(f"subscription maxlen must be in 1..1000000, got {maxlen}")
        self._lock = threading.Lock()
        self._wakeup = wakeup
        self._rejects = rejects
        self._queue = mode == "queue"
        self._maxlen = maxlen
        self._latest: Received[M] | None = None
        self._fresh = False
        self._per_key: dict[str, Received[M]] = {}
        self._pending: collections.deque[Received[M]] = collections.deque()
        self._wake_if: Callable[[Received[M]], bool] | None = None
        self._wake = wakeup.set if isinstance(wakeup, Wakeup) else _set_unless_set(wakeup)
        self.dropped = 0
        #: per-key queueing (see :meth:`queue_per_key`): the other keys' shared backlog, 0 for
        #: one queue for every key
        self._depth = 0
        self._kept_depth = 0
        self._max_keys = 0
        self._keep: frozenset[str] = frozenset()
        #: keys another subscription of the same reader takes (see :meth:`ignore_keys`)
        self.ignored: frozenset[str] = frozenset()
        #: (arrival number, message): a read gives every key's messages in arrival order
        self._kept_q: dict[str, collections.deque[tuple[int, Received[M]]]] = {}
        self._arrival = 0
        self._other_n = 0
        self._other_q: collections.OrderedDict[str, collections.deque[tuple[int, Received[M]]]] = (
            collections.OrderedDict()
        )

    def queue_per_key(self, max_keys: int, kept_depth: int) -> None:
        """Queue mode with a backlog of its own for each key named in :meth:`keep_keys` (its
        newest ``kept_depth``), the other keys sharing the ``maxlen`` backlog, at most
        ``max_keys`` of them held between two reads (the least recently heard key's oldest
        message dropped first). A flood on many keys then costs its own keys their messages,
        never a kept key its own."""
        if not self._queue:
            raise ConfigError("queue_per_key needs a subscription in 'queue' mode")
        for name, value in (("max_keys", max_keys), ("kept_depth", kept_depth)):
            if not 1 <= value <= 1_000_000:
                raise ConfigError(f"queue_per_key: {name} must be in 1..1000000, got {value}")
        with self._lock:
            self._depth, self._max_keys, self._kept_depth = self._maxlen, max_keys, kept_depth

    def keep_keys(self, keys: frozenset[str]) -> None:
        """The keys whose backlog no other key's traffic can push out (:meth:`queue_per_key`)."""
        with self._lock:
            self._keep = keys

    def ignore_keys(self, keys: frozenset[str]) -> None:
        """Keys this subscription drops on arrival, uncounted: a reader that also subscribed to
        each on its own (a wildcard beside one subscription per known robot) takes them there,
        out of reach of this one's traffic. A transport may drop them before decoding."""
        self.ignored = keys

    def _queue_keyed(self, key: str, item: Received[M]) -> int:
        """Queue ``item`` in its key's backlog (the lock held); how many messages were dropped."""
        lost = 0
        self._arrival += 1
        entry = (self._arrival, item)
        if key in self._keep:
            q = self._kept_q.get(key)
            if q is None:
                q = self._kept_q[key] = collections.deque(maxlen=self._kept_depth)
            if len(q) == q.maxlen:
                lost += 1
            q.append(entry)
            return lost
        others = self._other_q
        q = others.get(key)
        if q is None:
            if len(others) >= self._max_keys:
                n = len(others.popitem(last=False)[1])
                lost += n
                self._other_n -= n
            q = others[key] = collections.deque()
        else:
            others.move_to_end(key)
        q.append(entry)
        self._other_n += 1
        if self._other_n > self._depth:
            first = next(iter(others))
            oldest = others[first]
            oldest.popleft()
            if not oldest:
                del others[first]
            self._other_n -= 1
            lost += 1
        return lost

    def wake_when(self, test: Callable[[Received[M]], bool] | None) -> None:
        self._wake_if = test

    def deliver(self, item: Received[M]) -> None:
        # Every received message passes here on a transport thread, between the transport's
        # hand-over and the loop's wake-up: kept to the fewest calls.
        key = item.key
        if key in self.ignored:
            return
        overflow = False
        lost = 0
        with self._lock:
            self._latest = item
            self._fresh = True
            per_key = self._per_key
            if key not in per_key and len(per_key) >= MAX_SNAPSHOT_KEYS:
                # Bounded: a flood of made-up keys evicts the oldest key, never grows memory.
                del per_key[next(iter(per_key))]
            per_key[key] = item
            if self._depth:
                lost = self._queue_keyed(key, item)
                self.dropped += lost
            elif self._queue:
                if len(self._pending) >= self._maxlen:
                    self._pending.popleft()
                    self.dropped += 1
                    overflow = True
                self._pending.append(item)
        if overflow:
            self._rejects.count("overflow", key, "subscription queue full, oldest dropped")
        elif lost:
            # One log key for all of them: a flood of made-up keys is not a flood of log lines.
            for _ in range(lost):
                self._rejects.count("overflow", "(per-key backlog)", "oldest dropped")
        test = self._wake_if
        if test is not None:
            try:
                if not test(item):
                    return
            except Exception:  # a broken test must not lose a wake-up (nor raise into zenoh)
                log.exception("wake_when test failed on %s", key)
        self._wake()

    def latest(self) -> Received[M] | None:
        with self._lock:
            return self._latest

    def take(self) -> Received[M] | None:
        with self._lock:
            if not self._fresh:
                return None
            self._fresh = False
            self._pending.clear()
            self._kept_q, self._other_q = {}, collections.OrderedDict()
            self._other_n = 0
            return self._latest

    def snapshot(self) -> dict[str, Received[M]]:
        with self._lock:
            return dict(self._per_key)

    def drain(self) -> list[Received[M]]:
        with self._lock:
            if not self._fresh:
                return []
            self._fresh = False
            if not self._queue:
                assert self._latest is not None
                return [self._latest]
            if self._depth:
                kept, others = self._kept_q, self._other_q
                self._kept_q, self._other_q = {}, collections.OrderedDict()
                self._other_n = 0
                # In arrival order across keys, as one queue gives them: a reader may pair one
                # key's message with another's of the same step.
                return [m for _, m in heapq.merge(*others.values(), *kept.values())]
            out = list(self._pending)
            self._pending.clear()
            return out


class Wakeup(threading.Event):
    """The ``threading.Event`` a bus's ``wakeup`` is, with the same semantics, built on one plain
    lock instead of a Condition: ``set`` runs on a transport thread for every message, between
    the message being stored and the loop waking, and Event's Condition costs several Python
    calls there (``notify_all``, ``notify``, ``_is_owned``) besides the one release that wakes a
    waiter; each waiting thread blocks on a lock of its own, which ``set`` releases.
    """

    def __init__(self) -> None:
        super().__init__()
        self._state = _thread.allocate_lock()  # guards _flag and _waiters
        self._waiters: list[_thread.LockType] = []
        self._flag = False

    def is_set(self) -> bool:
        return self._flag

    def set(self) -> None:
        # Already set: the loop has not cleared it yet and reads everything after clearing, so
        # skipping the lock round trip is safe.
        if self._flag:
            return
        with self._state:
            self._flag = True
            waiters, self._waiters = self._waiters, []
        for waiter in waiters:
            waiter.release()

    def clear(self) -> None:
        with self._state:
            self._flag = False

    def wait(self, timeout: float | None = None) -> bool:
        with self._state:
            if self._flag:
                return True
            waiter = _thread.allocate_lock()
            waiter.acquire()
            self._waiters.append(waiter)
        if timeout is None:
            woken = waiter.acquire()
        elif timeout > 0:
            woken = waiter.acquire(True, timeout)
        else:
            woken = waiter.acquire(False)
        if not woken:
            with self._state:
                if waiter in self._waiters:
                    self._waiters.remove(waiter)
            return self._flag  # a set() racing the timeout still counts
        return True

    def _at_fork_reinit(self) -> None:
        super()._at_fork_reinit()  # type: ignore[misc]
        self._state = _thread.allocate_lock()
        self._waiters = []
        self._flag = False


def _set_unless_set(event: threading.Event) -> Callable[[], None]:
    """For a plain Event: skip the set (and its lock round trip) when it is already set."""

    def wake() -> None:
        if not event.is_set():
            event.set()

    return wake


class AliveSet:
    """The storage behind a liveliness watch, fed by put/delete events from a callback."""

    def __init__(self, wakeup: threading.Event) -> None:
        self._lock = threading.Lock()
        self._keys: set[str] = set()
        self._seen: set[str] = set()
        self._wakeup = wakeup

    def put(self, key: str) -> None:
        with self._lock:
            self._keys.add(key)
            self._seen.add(key)
        self._wakeup.set()

    def delete(self, key: str) -> None:
        with self._lock:
            self._keys.discard(key)
            self._seen.add(key)
        self._wakeup.set()

    def seed(self, key: str) -> None:
        """Add a key found by a query, unless a live event already said something about it."""
        with self._lock:
            if key in self._seen:
                return
            self._keys.add(key)
        self._wakeup.set()

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._keys)


class Cork:
    """The puts one thread holds back between :meth:`Bus.cork` and :meth:`Bus.uncork`.

    Only the corking thread's puts are held: another thread's put never waits for this loop (and
    cannot land in a list that ``release`` has already handed over)."""

    __slots__ = ("_held", "owner")

    def __init__(self) -> None:
        #: The corking thread's ident, or None when nothing is held.
        self.owner: int | None = None
        self._held: list[tuple[Callable[[bytes], object], bytes, str]] = []

    def cork(self) -> None:
        owner = _thread.get_ident()
        if self.owner is not None and self.owner != owner:
            raise RuntimeError("the bus is corked by another thread")
        self.owner = owner

    def holds(self, qos: QoS) -> bool:
        """Whether a put of ``qos`` on the calling thread is to be held. A publisher tests
        ``owner is not None`` first: uncorked (every single agent's put), that is all it costs."""
        return qos is QoS.STATE and self.owner == _thread.get_ident()

    def hold(self, send: Callable[[bytes], object], payload: bytes, key: str) -> None:
        self._held.append((send, payload, key))

    def release(self) -> list[tuple[Callable[[bytes], object], bytes, str]]:
        """What was held (for the bus to send, in order); holding stops."""
        if self.owner is not None and self.owner != _thread.get_ident():
            raise RuntimeError("the bus is corked by another thread")
        held, self._held, self.owner = self._held, [], None
        return held


#: The longest a pass holds its state puts before sending them (s): a remote follower or the
#: simulator waits at most this much longer for a corked robot's messages.
CORK_MAX_S = 0.002


class CorkedPass:
    """A loop's pass over many robots with ``bus`` corked, sending what it holds whenever it has
    held it :data:`CORK_MAX_S` (call :meth:`tick` after each robot) and at the end::

        with CorkedPass(bus) as held:
            for robot in robots:
                decide(robot)
                held.tick()
    """

    __slots__ = ("_at", "_bus")

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._at = 0.0

    def __enter__(self) -> CorkedPass:
        self._bus.cork()
        self._at = time.monotonic()
        return self

    def tick(self) -> None:
        now = time.monotonic()
        if now - self._at >= CORK_MAX_S:
            self._bus.uncork()
            self._bus.cork()
            self._at = now

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._bus.uncork()


def never(_item: Received[Any]) -> bool:
    """A ``wake_when`` test for a stream that never wakes its loop."""
    return False


class Stamper:
    """Stamps headers for one publisher: thread-safe ``seq`` counter starting at 1."""

    def __init__(self, source: str, epoch: int, clock: Callable[[], int] = time.time_ns) -> None:
        self._source = source
        self._epoch = epoch
        # next() on a count is one C call under the GIL, so it is atomic without a lock.
        self._seq = itertools.count(1)
        self._clock = clock

    def stamp(self, msg: M) -> M:
        return self.stamped(msg, next(self._seq), self._clock())

    def encode(self, msg: Message) -> tuple[bytes, int, int]:
        """The wire bytes of the next stamp of ``msg``, its ``seq`` and ``stamp_ns``: what a
        publisher puts, then returns as :meth:`stamped` (built after the put, not before it).
        The bytes are ``encode(self.stamp(msg))``'s, with the clock read after the field checks.
        """
        seq = next(self._seq)
        payload, stamp_ns = encode_stamped(msg, self._source, self._epoch, seq, self._clock)
        return payload, seq, stamp_ns

    def stamped(self, msg: M, seq: int, stamp_ns: int) -> M:
        """A copy of ``msg`` with this publisher's header for ``seq`` and ``stamp_ns``."""
        header = Header(source=self._source, epoch=self._epoch, seq=seq, stamp_ns=stamp_ns)
        return with_header(msg, header)

    def stamp_snapshot(self, msg: M) -> M:
        """For served snapshots: fill an empty source (seq 0), keep a stamped header as is."""
        if msg.header.source:
            return msg
        header = Header(source=self._source, epoch=self._epoch, seq=0, stamp_ns=self._clock())
        return with_header(msg, header)


def check_key_expr(expr: str, *, concrete: bool) -> str:
    """Refuse a malformed key (``concrete``: no wildcards) or key expression, the same way for
    every bus implementation: empty chunks, whitespace, and wildcards other than whole-chunk
    ``*``/``**`` (convoy never needs ``$*``). Raises InvalidKeyError."""
    if not isinstance(expr, str) or not expr:
        raise InvalidKeyError(f"key expression must be a non-empty string, got {expr!r}")
    for chunk in expr.split("/"):
        if not chunk:
            raise InvalidKeyError(f"key expression {expr!r}: empty chunk")
        if any(ch.isspace() or not ch.isprintable() for ch in chunk):
            raise InvalidKeyError(f"key expression {expr!r}: whitespace or control character")
        if chunk in ("*", "**"):
            if concrete:
                raise InvalidKeyError(f"key {expr!r}: wildcards are not allowed here")
            continue
        if any(ch in "*$#?" for ch in chunk):
            raise InvalidKeyError(f"key expression {expr!r}: bad chunk {chunk!r}")
    return expr
