"""In-memory bus: every :class:`MemoryBus` of one :class:`MemoryNetwork` sees the others' traffic.

For unit and component tests. Delivery is synchronous inside ``publish`` (on the publisher's
thread), but every message still goes through :func:`~convoy.protocol.codec.encode` and
:func:`~protocol.codec.decode`, so what a test sees is what the wire would carry, and hostile bytes
can be injected with :meth:`MemoryNetwork.inject`. Key expressions match like Zenoh's for
whole-chunk ``*`` (one chunk) and ``**`` (any number of chunks); neither matches a chunk starting
with ``@``. Closing a bus is what a process exit looks like to the others: its tokens vanish, its
queryables and subscriptions are gone.
"""

from __future__ import annotations

import functools
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any, Literal, TypeVar, cast

from convoy.protocol.bus import (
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
    received,
)
from convoy.protocol.codec import decode, encode
from convoy.protocol.errors import BusError, DecodeError
from convoy.protocol.keys import qos_of, validate_id
from convoy.protocol.messages import Message, random_bits63

__all__ = ["MemoryBus", "MemoryNetwork", "key_matches"]

M = TypeVar("M", bound=Message)


@functools.lru_cache(maxsize=4096)
def key_matches(expr: str, key: str) -> bool:
    """True when the concrete ``key`` matches ``expr`` (chunks, ``*``, ``**``; ``@`` verbatim)."""
    e, k = expr.split("/"), key.split("/")

    def match(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        chunk = e[i]
        if chunk == "**":
            if match(i + 1, j):
                return True
            return j < len(k) and not k[j].startswith("@") and match(i, j + 1)
        if j == len(k):
            return False
        if chunk == "*":
            return not k[j].startswith("@") and match(i + 1, j + 1)
        return chunk == k[j] and match(i + 1, j + 1)

    return match(0, 0)


class _MemorySubscription(SubscriptionState[M]):
    def __init__(self, bus: MemoryBus, key_expr: str, expect: Any, mode: Any, maxlen: int) -> None:
        super().__init__(mode, maxlen, bus.wakeup, bus._rejects)
        self.bus = bus
        self.key_expr = key_expr
        self.expect = expect

    def close(self) -> None:
        self.bus.network._remove(self)


class _MemoryPublisher:
    def __init__(self, bus: MemoryBus, key: str, qos: QoS) -> None:
        self.key = key
        self.qos = qos
        self._bus = bus
        self._stamper = Stamper(bus.source, bus.epoch, bus.clock)

    def put(self, msg: Message) -> Message:
        if self._bus.closed:
            raise BusError(f"bus {self._bus.source!r} is closed")
        payload, seq, stamp_ns = self._stamper.encode(msg)
        cork = self._bus._cork
        if cork.owner is not None and cork.holds(self.qos):
            cork.hold(self._send, payload, self.key)
        else:
            self._bus.network.inject(self.key, payload)
        return self._stamper.stamped(msg, seq, stamp_ns)

    def _send(self, payload: bytes) -> None:
        self._bus.network.inject(self.key, payload)

    def wanted(self) -> bool:
        return self._bus.network.has_subscriber(self.key)


class _Handle:
    """Token / queryable / watch handle: close removes it from the network."""

    def __init__(self, network: MemoryNetwork, kind: str, bus: MemoryBus, key: str) -> None:
        self.network, self.kind, self.bus, self.key = network, kind, bus, key

    def close(self) -> None:
        self.network._remove(self)


class _MemoryAliveWatch(_Handle):
    def alive(self) -> set[str]:
        return {k for k in self.network._token_keys() if key_matches(self.key, k)}


class MemoryNetwork:
    """A set of in-memory buses that see each other (one per simulated process)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._subs: list[_MemorySubscription[Any]] = []
        # key -> its subscriptions; emptied whenever _subs changes
        self._routes: dict[str, list[_MemorySubscription[Any]]] = {}
        self._tokens: list[_Handle] = []
        self._watches: list[_MemoryAliveWatch] = []
        self._queryables: list[tuple[_Handle, Callable[[], Message | None]]] = []

    def bus(self, source: str, clock: Callable[[], int] | None = None) -> MemoryBus:
        """A new bus on this network with header source ``source`` and (for skewed-clock tests)
        its own wall ``clock``, used for its stamps and receipt times."""
        return MemoryBus(self, source, clock)

    def inject(self, key: str, payload: bytes) -> None:
        """Deliver raw bytes on a concrete key to every matching subscription (as a transport
        would; tests use it to send hostile payloads)."""
        with self._lock:
            subs = self._routes.get(key) if type(key) is str else None
            if subs is None:
                check_key_expr(key, concrete=True)  # once per key: a routed key was valid
                subs = [s for s in self._subs if key_matches(s.key_expr, key)]
                if len(self._routes) >= 4096:  # bounded: a test flooding keys is not a leak
                    self._routes.clear()
                self._routes[key] = subs
        for sub in subs:
            try:
                msg = decode(payload, sub.expect)
            except DecodeError as exc:
                sub.bus._rejects.count(exc.reason, key, exc)
                continue
            sub.deliver(received(key, msg, sub.bus.clock()))

    def has_subscriber(self, key: str) -> bool:
        """Whether a subscription matches the concrete ``key``."""
        with self._lock:
            return any(key_matches(s.key_expr, key) for s in self._subs)

    # --- registry (private to this module) --------------------------------------------------------

    def _token_keys(self) -> list[str]:
        with self._lock:
            return [t.key for t in self._tokens]

    def _liveliness_changed(self, key: str) -> None:
        with self._lock:
            watches = [w for w in self._watches if key_matches(w.key, key)]
        for w in watches:
            w.bus.wakeup.set()

    def _add(self, item: Any) -> None:
        with self._lock:
            if isinstance(item, _MemorySubscription):
                self._subs.append(item)
                self._routes.clear()
            elif isinstance(item, _MemoryAliveWatch):
                self._watches.append(item)
            elif isinstance(item, _Handle):
                self._tokens.append(item)
        if isinstance(item, _Handle) and item.kind == "token":
            self._liveliness_changed(item.key)

    def _add_queryable(self, handle: _Handle, handler: Callable[[], Message | None]) -> None:
        with self._lock:
            self._queryables.append((handle, handler))

    def _remove(self, item: Any) -> None:
        with self._lock:
            was_token = any(t is item for t in self._tokens)
            self._subs = [s for s in self._subs if s is not item]
            self._routes.clear()
            self._tokens = [t for t in self._tokens if t is not item]
            self._watches = [w for w in self._watches if w is not item]
            self._queryables = [q for q in self._queryables if q[0] is not item]
        if was_token:
            self._liveliness_changed(cast(_Handle, item).key)

    def _remove_bus(self, bus: MemoryBus) -> None:
        with self._lock:
            gone = [t.key for t in self._tokens if t.bus is bus]
            self._subs = [s for s in self._subs if s.bus is not bus]
            self._routes.clear()
            self._tokens = [t for t in self._tokens if t.bus is not bus]
            self._watches = [w for w in self._watches if w.bus is not bus]
            self._queryables = [q for q in self._queryables if q[0].bus is not bus]
        for key in gone:
            self._liveliness_changed(key)

    def _query(self, requester: MemoryBus, key_expr: str, expect: type[M]) -> list[Received[M]]:
        with self._lock:
            targets = [q for q in self._queryables if key_matches(key_expr, q[0].key)]
        out: list[Received[M]] = []
        for handle, handler in targets:
            try:
                msg = handler()
                if msg is None:
                    continue
                payload = encode(handle.bus._snapshot_stamper.stamp_snapshot(msg))
            except Exception as exc:  # a broken handler must not break the querier
                handle.bus._rejects.count("error", handle.key, repr(exc))
                continue
            try:
                got = Received(handle.key, decode(payload, expect), requester.clock())
            except DecodeError as exc:
                requester._rejects.count(exc.reason, handle.key, exc)
                continue
            out.append(got)
        return out


class MemoryBus:
    """A :class:`~convoy.protocol.bus.Bus` on a :class:`MemoryNetwork`. See the Bus protocol for the
    semantics of each method; only delivery timing differs (synchronous, on the publisher's
    thread)."""

    def __init__(
        self, network: MemoryNetwork, source: str, clock: Callable[[], int] | None = None
    ) -> None:
        # Looked up per call by default so a test that patches time.time_ns moves every bus.
        self.clock: Callable[[], int] = clock or (lambda: time.time_ns())
        self.network = network
        self.source = validate_id(source, "source")
        self.epoch = random_bits63()
        self.wakeup: threading.Event = Wakeup()
        self.closed = False
        self._rejects = RejectCounter()
        self._publishers: PublisherCache[_MemoryPublisher] = PublisherCache()
        self._snapshot_stamper = Stamper(self.source, self.epoch, self.clock)
        self._cork = Cork()

    def _check_open(self) -> None:
        if self.closed:
            raise BusError(f"bus {self.source!r} is closed")

    def rejected(self) -> dict[str, int]:
        return self._rejects.snapshot()

    def publisher(self, key: str, qos: QoS | None = None) -> _MemoryPublisher:
        self._check_open()
        key = check_key_expr(key, concrete=True)
        return _MemoryPublisher(self, key, qos_of(key) if qos is None else qos)

    def publish(self, key: str, msg: Message, qos: QoS | None = None) -> Message:
        return self._publishers.get(key, lambda: self.publisher(key, qos)).put(msg)

    def cork(self) -> None:
        self._cork.cork()

    def uncork(self) -> None:
        held = self._cork.release()
        if self.closed:
            return  # what a closed bus held is gone with it, as a put would have raised
        for send, payload, _key in held:
            send(payload)

    def subscribe(
        self,
        key_expr: str,
        expect: type[M] | tuple[type, ...],
        *,
        mode: Literal["latest", "queue"] = "latest",
        maxlen: int = 256,
        polled: bool = False,
    ) -> _MemorySubscription[M]:
        self._check_open()
        sub: _MemorySubscription[M] = _MemorySubscription(
            self, check_key_expr(key_expr, concrete=False), expect, mode, maxlen
        )
        if polled:  # stored at once, as ever here; only the wake-up goes
            sub.wake_when(never)
        self.network._add(sub)
        return sub

    def declare_token(self, key: str) -> _Handle:
        self._check_open()
        handle = _Handle(self.network, "token", self, check_key_expr(key, concrete=True))
        self.network._add(handle)
        return handle

    def watch_alive(self, key_expr: str) -> _MemoryAliveWatch:
        self._check_open()
        watch = _MemoryAliveWatch(
            self.network, "watch", self, check_key_expr(key_expr, concrete=False)
        )
        self.network._add(watch)
        return watch

    def serve(self, key: str, handler: Callable[[], Message | None]) -> _Handle:
        self._check_open()
        handle = _Handle(self.network, "queryable", self, check_key_expr(key, concrete=True))
        self.network._add_queryable(handle, handler)
        return handle

    def get(self, key_expr: str, expect: type[M], timeout: float = 1.0) -> list[Received[M]]:
        self._check_open()
        return self.network._query(self, check_key_expr(key_expr, concrete=False), expect)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.network._remove_bus(self)

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
