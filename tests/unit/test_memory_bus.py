"""MemoryBus: the Bus semantics (latest/take/snapshot/drain, wildcards, liveliness, serve/get,
rejected counting), checked without any network."""

from __future__ import annotations

import logging

import pytest
from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS, Subscription
from convoy.protocol.codec import encode
from convoy.protocol.errors import BusError, InvalidKeyError
from convoy.protocol.keys import ANY
from convoy.protocol.memory import MemoryBus, MemoryNetwork, key_matches
from convoy.protocol.messages import EStop, Message, Path, Pose, Resume, SpecMessage, Status
from convoy.protocol.robot import RobotSpec

F = "lab"


def pose(x: float) -> Pose:
    return Pose(x=x, y=0.0, theta=0.0)


@pytest.fixture
def net() -> MemoryNetwork:
    return MemoryNetwork()


def test_satisfies_the_protocol(net: MemoryNetwork) -> None:
    bus: Bus = net.bus("r1")
    sub: Subscription[Pose] = bus.subscribe(keys.pose_key(F, "r1"), Pose)
    assert sub.latest() is None


def test_publish_stamps_header_and_delivers(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("ground")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose)
    sent = [a.publish(keys.pose_key(F, "r1"), pose(float(i))) for i in range(3)]
    assert [m.header.seq for m in sent] == [1, 2, 3]
    assert {m.header.source for m in sent} == {"r1"} and sent[0].header.epoch == a.epoch
    assert sent[0].header.stamp_ns <= sent[2].header.stamp_ns
    got = sub.latest()
    assert got is not None and got.message == sent[2] and got.key == keys.pose_key(F, "r1")
    assert got.recv_ns >= sent[2].header.stamp_ns
    assert b.wakeup.is_set()
    assert a.epoch != b.epoch


def test_latest_take_drain_latest_mode(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose)
    assert sub.take() is None and sub.drain() == []
    for i in range(3):
        a.publish(keys.pose_key(F, "r1"), pose(float(i)))
    taken = sub.take()
    assert taken is not None and taken.message.x == 2.0
    assert sub.take() is None  # nothing new
    assert sub.latest() is taken  # latest is not consumed
    a.publish(keys.pose_key(F, "r1"), pose(5.0))
    drained = sub.drain()
    assert [r.message.x for r in drained] == [5.0]  # latest mode: backlog of one
    assert sub.drain() == [] and sub.take() is None


def test_queue_mode_drain_and_overflow(net: MemoryNetwork) -> None:
    a, b = net.bus("ground"), net.bus("r1")
    sub = b.subscribe(keys.status_key(F, ANY), Status, mode="queue", maxlen=3)
    for i in range(5):
        a.publish(keys.status_key(F, "r1"), Status(role="leader", state="idle", follows=None,
                                                   tracking_error=float(i)))  # fmt: skip
    drained = sub.drain()
    assert [r.message.tracking_error for r in drained] == [2.0, 3.0, 4.0]  # oldest dropped
    assert sub.dropped == 2  # type: ignore[attr-defined]
    assert b.rejected() == {"overflow": 2}
    assert sub.drain() == []
    a.publish(keys.status_key(F, "r1"), Status(role="leader", state="idle", follows=None))
    assert sub.take() is not None and sub.drain() == []  # take consumes the backlog too


def test_a_polled_subscription_stores_everything_and_never_wakes(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose, mode="queue", polled=True)
    for i in range(3):
        a.publish(keys.pose_key(F, "r1"), pose(float(i)))
    assert not b.wakeup.is_set()
    assert [r.message.x for r in sub.drain()] == [0.0, 1.0, 2.0]
    woken = b.subscribe(keys.pose_key(F, "r1"), Pose)  # the same stream, not polled: wakes
    a.publish(keys.pose_key(F, "r1"), pose(3.0))
    assert b.wakeup.is_set() and woken.latest() is not None


def test_wake_when_filters_the_wakeup_never_the_data(
    net: MemoryNetwork, caplog: pytest.LogCaptureFixture
) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose, mode="queue")
    sub.wake_when(lambda rec: rec.message.x >= 2.0)
    for i in range(2):
        a.publish(keys.pose_key(F, "r1"), pose(float(i)))
    assert not b.wakeup.is_set()
    assert [r.message.x for r in sub.drain()] == [0.0, 1.0]  # stored all the same
    a.publish(keys.pose_key(F, "r1"), pose(2.0))
    assert b.wakeup.is_set()
    b.wakeup.clear()
    sub.wake_when(None)  # back to waking on everything
    a.publish(keys.pose_key(F, "r1"), pose(0.0))
    assert b.wakeup.is_set()
    b.wakeup.clear()

    def broken(rec: object) -> bool:
        raise RuntimeError("bug in a test")

    sub.wake_when(broken)
    with caplog.at_level(logging.ERROR, logger="convoy.bus"):
        a.publish(keys.pose_key(F, "r1"), pose(0.0))
    assert b.wakeup.is_set() and "wake_when test failed" in caplog.text  # woken, not lost
    assert [r.message.x for r in sub.drain()] == [2.0, 0.0, 0.0]


def test_wildcards_and_snapshot(net: MemoryNetwork) -> None:
    a, b, g = net.bus("r1"), net.bus("r2"), net.bus("ground")
    poses = g.subscribe(keys.pose_key(F, ANY), Pose)
    everything: Subscription[Message] = g.subscribe(
        f"convoy/v1/{F}/**", (Pose, EStop, Resume), mode="queue"
    )
    a.publish(keys.pose_key(F, "r1"), pose(1.0))
    b.publish(keys.pose_key(F, "r2"), pose(2.0))
    a.publish(keys.pose_key(F, "r1"), pose(3.0))
    g.publish(keys.estop_key(F), EStop(reason="test"), QoS.COMMAND)
    snap = poses.snapshot()
    assert {k: r.message.x for k, r in snap.items()} == {
        keys.pose_key(F, "r1"): 3.0,
        keys.pose_key(F, "r2"): 2.0,
    }
    assert [type(r.message).__name__ for r in everything.drain()] == ["Pose"] * 3 + ["EStop"]
    other = net.bus("other").subscribe(keys.pose_key("fleet2", ANY), Pose)
    assert other.latest() is None


def test_wrong_type_is_rejected_not_raised(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.estop_key(F), EStop)
    a.publish(keys.estop_key(F), Resume(reason="go"))  # a Resume where only EStop is expected
    assert sub.latest() is None and b.rejected() == {"unexpected": 1}
    both: Subscription[Message] = b.subscribe(keys.estop_key(F), (EStop, Resume))
    a.publish(keys.estop_key(F), Resume())
    assert both.latest() is not None


def test_malformed_payload_counted_logged_dropped(
    net: MemoryNetwork, caplog: pytest.LogCaptureFixture
) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose)
    key = keys.pose_key(F, "r1")
    with caplog.at_level(logging.WARNING, logger="convoy.bus"):
        for _ in range(5):
            net.inject(key, b"\xc1garbage")
        net.inject(key, encode(Path(path_id=1, shape="line", size=1.0, speed=1.0)))
    assert b.rejected() == {"msgpack": 5, "unexpected": 1}
    assert len([r for r in caplog.records if key in r.getMessage()]) == 1  # rate-limited
    a.publish(key, pose(1.0))  # valid traffic still flows
    got = sub.take()
    assert got is not None and got.message.x == 1.0


def test_liveliness(net: MemoryNetwork) -> None:
    r1, g = net.bus("r1"), net.bus("ground")
    early = r1.declare_token(keys.alive_key(F, "leader", "r1"))
    watch = g.watch_alive(keys.alive_key(F, ANY, ANY))
    assert watch.alive() == {keys.alive_key(F, "leader", "r1")}  # existed before the watch
    r2 = net.bus("r2")
    r2.declare_token(keys.alive_key(F, "follower", "r2"))
    assert g.wakeup.is_set()
    assert watch.alive() == {keys.alive_key(F, "leader", "r1"), keys.alive_key(F, "follower", "r2")}
    followers = g.watch_alive(keys.alive_key(F, "follower", ANY))
    assert followers.alive() == {keys.alive_key(F, "follower", "r2")}
    g.wakeup.clear()
    early.close()
    assert g.wakeup.is_set() and watch.alive() == {keys.alive_key(F, "follower", "r2")}
    r2.close()  # a process exit: its tokens vanish
    assert watch.alive() == set()
    assert g.subscribe(f"convoy/v1/{F}/**", Pose).latest() is None  # ** never matches @alive


def test_serve_and_get(net: MemoryNetwork) -> None:
    leader, late = net.bus("r1"), net.bus("ground")
    current: list[Path] = []
    leader.serve(keys.path_key(F, "r1"), lambda: current[-1] if current else None)
    leader.serve(keys.spec_key(F, "r1"), lambda: SpecMessage(spec=RobotSpec()))
    assert late.get(keys.path_key(F, ANY), Path) == []  # handler returned None: no reply
    stamped = leader.publish(keys.path_key(F, "r1"), Path(path_id=3, shape="line", size=1.0,
                                                           speed=0.1), QoS.COMMAND)  # fmt: skip
    current.append(stamped)  # type: ignore[arg-type]
    got = late.get(keys.path_key(F, ANY), Path)
    assert [r.message for r in got] == [stamped] and got[0].key == keys.path_key(F, "r1")
    spec = late.get(keys.spec_key(F, "r1"), SpecMessage)
    assert spec[0].message.header.source == "r1"  # unstamped snapshot gets the server's source
    assert late.get(keys.spec_key(F, "r1"), Path) == []  # wrong type: counted, dropped
    assert late.rejected() == {"unexpected": 1}


def test_broken_serve_handler_is_counted(net: MemoryNetwork) -> None:
    server, client = net.bus("r1"), net.bus("r2")

    def broken() -> Path:
        raise RuntimeError("boom")

    server.serve(keys.path_key(F, "r1"), broken)
    assert client.get(keys.path_key(F, "r1"), Path) == []
    assert server.rejected() == {"error": 1}


def test_close_semantics(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("r2")
    sub = b.subscribe(keys.pose_key(F, "r1"), Pose)
    a.publish(keys.pose_key(F, "r1"), pose(1.0))
    sub.close()
    a.publish(keys.pose_key(F, "r1"), pose(2.0))
    latest = sub.latest()
    assert latest is not None and latest.message.x == 1.0  # closed: no more deliveries
    with a:
        pass
    with pytest.raises(BusError):
        a.publish(keys.pose_key(F, "r1"), pose(3.0))
    a.close()  # idempotent


@pytest.mark.parametrize(
    "bad", ["", "a//b", "/a", "a/", "a b", "a/*x", "a/$*", "a?b", "convoy/v1/lab/robot/*/pose"]
)
def test_bad_concrete_keys(net: MemoryNetwork, bad: str) -> None:
    with pytest.raises(InvalidKeyError):
        net.bus("r1").publish(bad, pose(0.0))


def test_bad_source_and_mode(net: MemoryNetwork) -> None:
    with pytest.raises(InvalidKeyError):
        net.bus("r 1")
    with pytest.raises(ValueError):
        net.bus("r1").subscribe(keys.pose_key(F, "r1"), Pose, mode="fifo")  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        net.bus("r1").subscribe(keys.pose_key(F, "r1"), Pose, mode="queue", maxlen=0)


@pytest.mark.parametrize(
    ("expr", "key", "match"),
    [
        ("a/b", "a/b", True),
        ("a/*", "a/b", True),
        ("a/*", "a/b/c", False),
        ("a/**", "a", True),
        ("a/**", "a/b/c", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/x/y/c", True),
        ("a/*/c", "a/@x/c", False),
        ("a/**", "a/@alive/x", False),
        ("a/@alive/*", "a/@alive/x", True),
        ("**", "x/y", True),
        ("a/b", "a/c", False),
    ],
)
def test_key_matching(expr: str, key: str, match: bool) -> None:
    assert key_matches(expr, key) is match


def test_memory_bus_type() -> None:
    assert isinstance(MemoryNetwork().bus("x"), MemoryBus)


def test_a_corked_bus_holds_its_state_puts_until_the_uncork(net: MemoryNetwork) -> None:
    """Held puts are stamped when made and sent together, in order, at the uncork; lockstep and
    command puts are never held."""
    a, b = net.bus("r1"), net.bus("ground")
    poses = b.subscribe(keys.pose_key(F, "r1"), Pose, mode="queue")
    refs = b.subscribe(keys.ref_key(F, "r1"), Pose, mode="queue")
    stops = b.subscribe(keys.estop_key(F), EStop, mode="queue")
    a.cork()
    a.cork()  # corking a corked bus changes nothing
    sent = [a.publish(keys.pose_key(F, "r1"), pose(float(i))) for i in range(3)]
    step = a.publish(keys.ref_key(F, "r1"), pose(9.0), QoS.LOCKSTEP)
    a.publish(keys.estop_key(F), EStop(reason="now"))
    assert poses.drain() == []
    assert [r.message for r in refs.drain()] == [step]
    assert [r.message.reason for r in stops.drain()] == ["now"]
    a.uncork()
    got = poses.drain()
    assert [r.message for r in got] == sent  # headers (seq, stamp) as at the put
    assert [r.message.header.seq for r in got] == [1, 2, 3]
    a.uncork()  # nothing held: nothing sent
    a.publish(keys.pose_key(F, "r1"), pose(4.0))
    assert [r.message.x for r in poses.drain()] == [4.0]


def test_a_cork_holds_only_the_corking_threads_puts(net: MemoryNetwork) -> None:
    import threading

    a, b = net.bus("r1"), net.bus("ground")
    poses = b.subscribe(keys.pose_key(F, ANY), Pose, mode="queue")
    a.cork()
    other = threading.Thread(target=lambda: a.publish(keys.pose_key(F, "r2"), pose(2.0)))
    other.start()
    other.join()
    a.publish(keys.pose_key(F, "r1"), pose(1.0))
    assert [r.key for r in poses.drain()] == [keys.pose_key(F, "r2")]
    failed: list[BaseException] = []

    def uncork_elsewhere() -> None:
        try:
            a.uncork()
        except RuntimeError as exc:
            failed.append(exc)

    other = threading.Thread(target=uncork_elsewhere)
    other.start()
    other.join()
    assert failed and "another thread" in str(failed[0])
    a.uncork()
    assert [r.key for r in poses.drain()] == [keys.pose_key(F, "r1")]


def test_a_corked_pass_sends_what_it_holds_every_cork_max_s_and_at_its_end(
    net: MemoryNetwork, monkeypatch: pytest.MonkeyPatch
) -> None:
    import time

    from convoy.protocol.bus import CORK_MAX_S, CorkedPass

    now = [100.0]
    monkeypatch.setattr(time, "monotonic", lambda: now[0])
    a, b = net.bus("r1"), net.bus("ground")
    poses = b.subscribe(keys.pose_key(F, "r1"), Pose, mode="queue")
    with CorkedPass(a) as held:
        a.publish(keys.pose_key(F, "r1"), pose(1.0))
        held.tick()  # no time has passed: still held
        assert poses.drain() == []
        now[0] += 1.5 * CORK_MAX_S
        a.publish(keys.pose_key(F, "r1"), pose(2.0))
        held.tick()  # held longer than that: both go, and holding goes on
        assert [r.message.x for r in poses.drain()] == [1.0, 2.0]
        a.publish(keys.pose_key(F, "r1"), pose(3.0))
        assert poses.drain() == []
    assert [r.message.x for r in poses.drain()] == [3.0]
    a.publish(keys.pose_key(F, "r1"), pose(4.0))  # after the pass: not held
    assert [r.message.x for r in poses.drain()] == [4.0]


def test_a_publisher_is_wanted_only_while_a_subscription_matches(net: MemoryNetwork) -> None:
    a, b = net.bus("r1"), net.bus("ground")
    pub = a.publisher(keys.ref_key(F, "r1"))
    assert not pub.wanted()
    sub = b.subscribe(keys.ref_key(F, ANY), Pose)
    assert pub.wanted()
    assert not a.publisher(keys.ref_key("other", "r1")).wanted()
    sub.close()
    assert not pub.wanted()
