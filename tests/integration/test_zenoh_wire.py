"""The wire over real zenoh between real processes on 127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from typing import Any

import pytest
import zenoh
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.codec import encode, with_header
from convoy.protocol.config import client_of, free_port, loopback_peer, router
from convoy.protocol.messages import (
    MESSAGE_TYPES,
    EncoderFeedback,
    EStop,
    Header,
    Message,
    Path,
    Pose,
    RelativeMeasurement,
    Resume,
    RobotSpec,
    SpecMessage,
    Status,
    WheelCommand,
)
from convoy.protocol.zenoh_bus import ZenohBus, open_bus, run_router, to_zenoh_config
from helpers import wait_for

pytestmark = pytest.mark.integration

FLEET = "itest"
ECHO = f"{FLEET}-echo"
Spawn = Callable[..., subprocess.Popen[bytes]]


def peer_args(port: int) -> list[str]:
    return ["--fleet", FLEET, "-e", f"tcp/127.0.0.1:{port}", "-l", "tcp/127.0.0.1:0"]


def start_peer(bus: ZenohBus, spawn: Spawn, args: list[str]) -> subprocess.Popen[bytes]:
    watch = bus.watch_alive(keys.alive_key(FLEET, "robot", "peer"))
    proc = spawn(*args)
    wait_for(bus, lambda: bool(watch.alive()), 20.0, "the echo peer's liveliness token")
    return proc


def cases() -> list[tuple[str, Message]]:
    pts = tuple((0.01 * i, math.cos(0.01 * i)) for i in range(10_000))
    return [
        (keys.path_key(FLEET, "a"), Path(path_id=1, shape="figure8", size=0.5, speed=0.2)),
        (
            keys.path_key(FLEET, "a"),
            Path(path_id=2, shape="waypoints", size=0, speed=0.2, points=pts),
        ),
        (
            keys.encoder_key(FLEET, "a"),
            EncoderFeedback(
                left_ticks=-5,
                right_ticks=2**40,
                ticks_per_rev=360,
                robot_time=1.5,
                step=3,
                heading=0.25,
            ),
        ),
        (keys.pose_key(FLEET, "a"), Pose(x=1.0, y=-1.0, theta=0.5, v=0.1, step=3)),
        (keys.truth_key(FLEET, "a"), Pose(x=1.01, y=-1.0, theta=0.49)),
        (keys.ref_key(FLEET, "a"), Pose(x=1.02, y=-1.0, theta=0.5, robot_time=1.5, step=3)),
        (keys.cmd_key(FLEET, "a"), WheelCommand(left=2.0, right=-2.0, ttl=0.5, step=3)),
        (
            keys.status_key(FLEET, "a"),
            Status(
                role="follower",
                state="tracking",
                follows="r0",
                rejected={"range": 2},
                detail="ok",
            ),
        ),
        (keys.spec_key(FLEET, "a"), SpecMessage(spec=RobotSpec(ticks_per_rev=2))),
        (
            keys.relative_key(FLEET, "a"),
            RelativeMeasurement(
                range=0.31,
                bearing=-0.05,
                range_std=0.01,
                bearing_std=0.017,
                robot_time=1.5,
                step=3,
                heading=0.02,
                heading_std=0.01,
                sensor="camera",
                target="r0",
            ),
        ),
        (keys.estop_key(FLEET), EStop(reason="button")),
        (keys.estop_key(FLEET), Resume(reason="cleared")),
    ]


def echoed(key: str) -> str:
    return key.replace(f"convoy/v1/{FLEET}/", f"convoy/v1/{ECHO}/", 1)


def same_body(a: Message, b: Message) -> bool:
    return type(a) is type(b) and with_header(a, Header()) == with_header(b, Header())


def test_every_message_type_crosses_processes(bus: ZenohBus, port: int, spawn: Spawn) -> None:
    back: Subscription[Message] = bus.subscribe(
        f"convoy/v1/{ECHO}/**", tuple(MESSAGE_TYPES.values()), mode="queue"
    )
    start_peer(bus, spawn, peer_args(port))
    todo = cases()
    assert {type(m) for _, m in todo} == set(MESSAGE_TYPES.values())
    sent = {i: bus.publish(key, msg, QoS.COMMAND) for i, (key, msg) in enumerate(todo)}
    got: dict[int, Message] = {}

    def all_back() -> bool:
        for item in back.drain():
            for i, (key, _) in enumerate(todo):
                if item.key == echoed(key) and same_body(item.message, sent[i]):
                    got[i] = item.message
        return len(got) == len(todo)

    wait_for(bus, all_back, 20.0, "every message type echoed back")
    for i, msg in got.items():
        assert msg.header.source == "peer" and msg.header.seq >= 1
        assert msg.header.epoch != sent[i].header.epoch
    assert bus.rejected() == {}


def test_malformed_payloads_are_counted_and_dropped(bus: ZenohBus, port: int, spawn: Spawn) -> None:
    status = bus.subscribe(keys.status_key(ECHO, "peer"), Status)
    poses = bus.subscribe(keys.pose_key(ECHO, "a"), Pose)
    start_peer(bus, spawn, peer_args(port))
    junk = [
        b"\xc1not msgpack",
        encode(Pose(x=1.0, y=1.0, theta=0.0))[:-4],  # truncated
        b"\x80" * 600_000,  # oversize
    ]
    conf = to_zenoh_config(loopback_peer(None, [port]))
    with zenoh.open(conf) as raw:
        pub = raw.declare_publisher(keys.pose_key(FLEET, "a"))
        raw_pub: Any = pub  # the stub says bool; 1.10 returns a status object (read .matching)
        wait_for(
            bus, lambda: bool(raw_pub.matching_status.matching), 10.0, "the raw publisher to match"
        )
        for payload in junk:
            pub.put(payload)
        # Our own subscriber (another session, this process) drops what it receives raw too.
        raw.put(keys.pose_key(ECHO, "a"), b"\x00")

        def peer_counted() -> bool:
            latest = status.latest()
            counts = dict(latest.message.rejected) if latest else {}
            return counts.get("msgpack", 0) >= 2 and counts.get("size", 0) >= 1

        wait_for(bus, peer_counted, 10.0, "the peer to report its rejections")
        wait_for(bus, lambda: bus.rejected().get("type", 0) >= 1, 10.0, "our own rejection")
        pub.undeclare()  # type: ignore[no-untyped-call]

    # Valid traffic keeps flowing on the same key after the garbage.
    sent = bus.publish(keys.pose_key(FLEET, "a"), Pose(x=4.0, y=2.0, theta=1.0), QoS.COMMAND)
    wait_for(
        bus,
        lambda: (r := poses.latest()) is not None and same_body(r.message, sent),
        10.0,
        "a valid pose after the junk",
    )


def test_token_disappears_when_peer_is_killed(bus: ZenohBus, port: int, spawn: Spawn) -> None:
    watch = bus.watch_alive(keys.alive_key(FLEET, keys.ANY, keys.ANY))
    proc = start_peer(bus, spawn, peer_args(port))
    expected = {keys.alive_key(FLEET, "robot", "peer")}
    wait_for(bus, lambda: watch.alive() == expected, 10.0, "the wildcard watch to see the peer")
    os.kill(proc.pid, signal.SIGKILL)
    waited = wait_for(bus, lambda: not watch.alive(), 10.0, "the token to vanish")
    assert proc.wait(timeout=10) == -signal.SIGKILL
    assert waited < 5.0


def test_late_watch_and_get_see_existing_state(bus: ZenohBus, port: int, spawn: Spawn) -> None:
    path = bus.publish(keys.path_key(FLEET, "r1"), Path(path_id=9, shape="line", size=2.0,
                                                         speed=0.1), QoS.COMMAND)  # fmt: skip
    bus.serve(keys.path_key(FLEET, "r1"), lambda: path)
    bus.declare_token(keys.alive_key(FLEET, "leader", "r1"))
    with open_bus(loopback_peer(None, [port]), "late") as late:
        watch = late.watch_alive(keys.alive_key(FLEET, "leader", keys.ANY))
        assert watch.alive() == {keys.alive_key(FLEET, "leader", "r1")}  # queried at declaration

        def got_path() -> bool:
            replies = late.get(keys.path_key(FLEET, keys.ANY), Path, timeout=1.0)
            return [r.message for r in replies] == [path]

        wait_for(late, got_path, 10.0, "the served path")


def test_clients_through_a_python_router(spawn: Spawn) -> None:
    rport = free_port()
    stop, ready = threading.Event(), threading.Event()
    thread = threading.Thread(
        target=run_router,
        args=(router([f"tcp/127.0.0.1:{rport}"]), stop),
        kwargs={"ready": ready},
        daemon=True,
    )
    thread.start()
    try:
        assert ready.wait(10.0), "router did not start"
        endpoint = f"tcp/127.0.0.1:{rport}"
        with open_bus(client_of(endpoint), "tester") as client:
            poses = client.subscribe(keys.pose_key(ECHO, "a"), Pose)
            start_peer(client, spawn, ["--fleet", FLEET, "-m", "client", "-e", endpoint])
            sent = client.publish(keys.pose_key(FLEET, "a"), Pose(x=0.5, y=0.0, theta=0.0),
                                  QoS.COMMAND)  # fmt: skip
            wait_for(
                client,
                lambda: (r := poses.latest()) is not None and same_body(r.message, sent),
                10.0,
                "a pose echoed through the router",
            )
    finally:
        stop.set()
        thread.join(timeout=10)


def test_a_polled_subscription_takes_everything_in_at_a_read_and_never_wakes(
    bus: ZenohBus, port: int, spawn: Spawn
) -> None:
    """A polled subscription (the station's per-step streams) over real zenoh from another
    process: every message, in order, at the reader's next read; a malformed one counted then;
    and its bus's wakeup never set by them (the station's loop is not woken per message)."""
    start_peer(bus, spawn, peer_args(port))
    with open_bus(loopback_peer(None, [port]), "poller") as quiet:
        poses: Subscription[Pose] = quiet.subscribe(
            keys.pose_key(ECHO, "a"), Pose, mode="queue", maxlen=4096, polled=True
        )
        probe = quiet.subscribe(keys.ref_key(ECHO, "a"), Pose)  # a woken stream, for the match
        probe.wake_when(lambda _item: True)
        wait_for(
            quiet,
            lambda: (
                bool(bus.publish(keys.ref_key(FLEET, "a"), Pose(x=0, y=0, theta=0)))
                and probe.latest() is not None
            ),
            20.0,
            "the poller to be reachable",
        )
        probe.close()
        quiet.wakeup.clear()
        # Reliable all the way and within the echo peer's queue (256): every one must arrive.
        n = 200
        for i in range(n):
            pose = Pose(x=float(i), y=0.0, theta=0.0, step=i)
            bus.publish(keys.pose_key(FLEET, "a"), pose, QoS.COMMAND)
        with zenoh.open(to_zenoh_config(loopback_peer(None, [port]))) as raw:
            junk: Any = raw.declare_publisher(keys.pose_key(ECHO, "a"))
            wait_for(bus, lambda: bool(junk.matching_status.matching), 10.0, "the junk to match")
            junk.put(b"\xc1not msgpack")
            junk.undeclare()
        got: list[int] = []

        def all_in() -> bool:
            got.extend(r.message.step for r in poses.drain())
            return len(got) >= n and quiet.rejected().get("msgpack", 0) >= 1

        start = time.monotonic()
        while not all_in():
            assert time.monotonic() - start < 20.0, f"only {len(got)} of {n} poses read"
            # The reader's own period, which is what a polled stream is for; a wake-up fails.
            assert not quiet.wakeup.wait(0.02), "a polled stream woke the loop"
        assert got == list(range(n))
        assert not quiet.wakeup.is_set()
        last = poses.latest()
        assert last is not None and last.message.step == n - 1


def test_a_publisher_is_wanted_once_another_process_subscribes(
    bus: ZenohBus, port: int, spawn: Spawn
) -> None:
    """``wanted`` reads zenoh's matching: nobody subscribes at first; the echo peer takes the
    fleet's keys, and a key outside them stays unwanted."""
    mine = bus.publisher(keys.ref_key(FLEET, "a"), QoS.STATE)
    nobody = bus.publisher(keys.ref_key(f"{FLEET}-nobody", "a"), QoS.STATE)
    assert not mine.wanted() and not nobody.wanted()
    start_peer(bus, spawn, peer_args(port))
    wait_for(bus, mine.wanted, 20.0, "the echo peer's subscription to match")
    assert not nobody.wanted()


def test_a_corked_bus_sends_its_state_puts_only_at_the_uncork(
    bus: ZenohBus, port: int, spawn: Spawn
) -> None:
    """Over real zenoh to another process: a pose put while corked stays here while a lockstep
    reference (never held) put after it goes; at the uncork the pose goes."""
    start_peer(bus, spawn, peer_args(port))
    poses: Subscription[Pose] = bus.subscribe(keys.pose_key(ECHO, "a"), Pose, mode="queue")
    refs: Subscription[Pose] = bus.subscribe(keys.ref_key(ECHO, "a"), Pose, mode="queue")
    pose_pub = bus.publisher(keys.pose_key(FLEET, "a"), QoS.STATE)
    ref_pub = bus.publisher(keys.ref_key(FLEET, "a"), QoS.LOCKSTEP)
    for sub, pub in ((poses, pose_pub), (refs, ref_pub)):
        wait_for(
            bus,
            lambda sub=sub, pub=pub: (  # type: ignore[misc]
                bool(pub.put(Pose(x=0, y=0, theta=0, step=0))) and sub.latest() is not None
            ),
            20.0,
            f"the echo of {pub.key}",
        )
    bus.cork()
    pose_pub.put(Pose(x=1.0, y=2.0, theta=0.5, step=7))
    ref_pub.put(Pose(x=0, y=0, theta=0, step=8))
    wait_for(
        bus,
        lambda: any(r.message.step == 8 for r in refs.drain()),
        20.0,
        "the reference put after the held pose",
    )
    # Sent at its put, the pose would be here by now: both are at the data priority (one queue
    # at each sender), and the peer republishes a pose before a reference it has in one pass.
    assert [r for r in poses.drain() if r.message.step == 7] == []
    bus.uncork()
    got: list[Pose] = []

    def arrived() -> bool:
        got.extend(r.message for r in poses.drain() if r.message.step == 7)
        return bool(got)

    wait_for(bus, arrived, 20.0, "the pose held until the uncork")
    assert [(p.x, p.y, p.theta, p.step) for p in got] == [(1.0, 2.0, 0.5, 7)]
    assert bus.rejected().get("put_failed", 0) == 0
