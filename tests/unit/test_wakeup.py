"""The buses' wake-up event: threading.Event's semantics on a plain lock."""

from __future__ import annotations

import threading
import time

from convoy.protocol import keys
from convoy.protocol.bus import RejectCounter, SubscriptionState, Wakeup, received
from convoy.protocol.memory import MemoryBus, MemoryNetwork
from convoy.protocol.messages import Pose


def _until(test: object, what: str, timeout: float = 5.0) -> None:
    deadline = time.monotonic() + timeout
    while not test():  # type: ignore[operator]
        assert time.monotonic() < deadline, what
        time.sleep(0.001)  # polling a condition, not waiting for a guessed delay


def test_flag_semantics() -> None:
    ev = Wakeup()
    assert isinstance(ev, threading.Event)
    assert not ev.is_set()
    assert ev.wait(0) is False
    assert ev.wait(0.001) is False
    assert ev._waiters == []  # a timed-out wait leaves nothing behind
    ev.set()
    ev.set()
    assert ev.is_set()
    assert ev.wait() is True
    assert ev.wait(0) is True
    ev.clear()
    assert not ev.is_set()
    assert ev.wait(-1.0) is False


def test_set_releases_every_waiter() -> None:
    ev = Wakeup()
    results: list[bool] = []
    lock = threading.Lock()

    def waiter(timeout: float | None) -> None:
        got = ev.wait(timeout)
        with lock:
            results.append(got)

    threads = [threading.Thread(target=waiter, args=(t,)) for t in (None, 30.0, 30.0)]
    for t in threads:
        t.start()
    _until(lambda: len(ev._waiters) == 3, "the three waiters block")
    ev.set()
    for t in threads:
        t.join(timeout=10)
        assert not t.is_alive()
    assert results == [True, True, True]
    assert ev._waiters == []


def test_a_wait_after_clear_blocks_until_the_next_set() -> None:
    ev = Wakeup()
    ev.set()
    ev.clear()
    done = threading.Event()

    def waiter() -> None:
        ev.wait()
        done.set()

    thread = threading.Thread(target=waiter)
    thread.start()
    _until(lambda: len(ev._waiters) == 1, "the waiter blocks")
    assert not done.is_set()
    ev.set()
    thread.join(timeout=10)
    assert done.is_set()


def test_buses_and_subscriptions_wake_through_it() -> None:
    bus = MemoryBus(MemoryNetwork(), "me")
    assert isinstance(bus.wakeup, Wakeup)
    key = keys.pose_key("f", "r1")
    sub = bus.subscribe(key, Pose)
    bus.publish(key, Pose(x=1.0, y=2.0, theta=0.0))
    assert bus.wakeup.is_set()
    taken = sub.take()
    assert taken is not None and taken.message.x == 1.0
    # A subscription fed with a plain Event (a hosted agent's view) still wakes it.
    plain = threading.Event()
    state: SubscriptionState[Pose] = SubscriptionState("latest", 4, plain, RejectCounter())
    state.deliver(received("k", Pose(x=0.0, y=0.0, theta=0.0), time.time_ns()))
    assert plain.is_set()
