"""Protocol benchmark: codec cost, and one-way Pose latency through the bus vs raw zenoh.

Run: ``.venv/bin/python benchmarks/bench_protocol.py [--pairs 2000] [--period 0.002]``
(``--codec-only``: the codec figures alone)

1. encode and decode CPU time per message type, a Path of 1,000 waypoints among them (best of 7
   timeit repeats), and what a finiteness check in ``__post_init__`` would add to a Pose
   (``--codec-only`` stops there).
2. A child process publishes, interleaved at a fixed period, a Pose through ``Bus.publish`` and the
   same encoded bytes through two raw zenoh publishers on the same session (with the send time in
   the attachment). The parent measures one-way latency on its receiving side, both on one machine
   and so one wall clock:
   - raw:       raw zenoh callback time - time just before ``put``;
   - raw+decode: the same raw put, its callback decoding it with convoy's codec and setting a
     wake-up, the time after that: the floor of any decoded delivery in Python;
   - msgpack:   the clock, then msgpack's own pack of the same envelope and a raw put; its
     callback only unpacks it and sets a wake-up: what a msgpack message costs between two Python
     processes before any type, check, header or hand-over of convoy's (its wire is msgpack);
   - bus:       ``Received.recv_ns`` - ``header.stamp_ns`` (stamp, encode, put, zenoh);
   - bus->slot: when the decoded message is stored in the subscription and the loop's wake-up
     set (adds decode; ``--split`` also prints bus->stored, before the wake-up);
   - bus->loop: the parent's own loop, woken by ``bus.wakeup``, after ``take()`` - stamp_ns.
   The target is bus median < 1.25 x raw median. This file imports zenoh only for the raw baseline.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import struct
import sys
import tempfile
import threading
import time
import timeit
from functools import partial
from typing import Any

import msgpack
import msgspec
import zenoh
from convoy.agents.runtime.processes import spawn_logged, stop_groups, tail
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Received
from convoy.protocol.codec import decode, encode
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.messages import (
    EncoderFeedback,
    EStop,
    Header,
    Message,
    Path,
    Pose,
    Resume,
    SpecMessage,
    Status,
    WheelCommand,
)
from convoy.protocol.robot import RobotSpec
from convoy.protocol.zenoh_bus import _QOS, open_bus

FLEET = "bench"
RAW_KEY = f"convoy/v1/{FLEET}/raw/pose"
#: The same raw put, received by a callback that decodes it with convoy's codec and sets a
#: wake-up: the least a decoded, delivered message can cost over raw zenoh in Python.
FLOOR_KEY = f"convoy/v1/{FLEET}/floor/pose"
#: Packed at send time with msgpack alone and only unpacked on receipt (see the module doc).
PACK_KEY = f"convoy/v1/{FLEET}/msgpack/pose"
BUS_KEY = keys.pose_key(FLEET, "child")


def codec_cases() -> tuple[tuple[str, Message, int], ...]:
    """(name, message, calls per timing) for every message type, as agents send them."""
    hdr = Header(source="r1", epoch=2**62 + 5, seq=42, stamp_ns=1_700_000_000_123_456_789)
    pose = Pose(
        x=1.25, y=-0.5, theta=0.3, v=0.2, w=0.1, quality=0.9, arc_length=3.0, step=7, header=hdr
    )
    pts = tuple((0.01 * i, 0.5 * (i % 7)) for i in range(1000))
    path = Path(path_id=1, shape="waypoints", size=0.0, speed=0.2, points=pts, header=hdr)
    status = Status(
        role="follower", state="tracking", follows="L", tracking_error=0.01, robot_time=12.5,
        rejected={"future": 1, "replay": 3}, detail="following L", latches=(7,), path_id=3,
        wheel_envelope=7.5, header=hdr,
    )  # fmt: skip
    return (
        ("Pose", pose, 20_000),
        ("EncoderFeedback", EncoderFeedback(
            left_ticks=1234, right_ticks=-567, ticks_per_rev=360, robot_time=12.5, step=625,
            heading=1.2, left_speed=3.5, right_speed=3.25, header=hdr), 20_000),
        ("WheelCommand", WheelCommand(left=3.0, right=-4.5, ttl=0.3, step=8, header=hdr), 20_000),
        ("Status", status, 20_000),
        ("Path(circle)", Path(path_id=7, shape="circle", size=1.0, speed=0.2, header=hdr), 20_000),
        ("Path(1000 pts)", path, 200),
        ("EStop", EStop(reason="operator", estop_id=12345, header=hdr), 20_000),
        ("Resume", Resume(reason="clear", clears=(12345, 678), header=hdr), 20_000),
        ("SpecMessage", SpecMessage(spec=RobotSpec(), header=hdr), 20_000),
    )  # fmt: skip


def codec_figures() -> None:
    for name, msg, number in codec_cases():
        payload = encode(msg)
        decode(payload)  # the header's source is known from then on, as on a running receiver
        # CPU time of this process: on a shared machine, wall time also counts the others' load.
        cpu = time.process_time
        enc = min(timeit.repeat(partial(encode, msg), cpu, number=number, repeat=7)) / number
        dec = min(timeit.repeat(partial(decode, payload), cpu, number=number, repeat=7)) / number
        print(
            f"codec {name:15s} {len(payload):7d} B   encode {enc * 1e6:8.2f} us   "
            f"decode {dec * 1e6:8.2f} us   encode+decode {(enc + dec) * 1e6:8.2f} us"
        )


class _CheckedPose(Pose, frozen=True, kw_only=True):
    """A Pose that checks its floats' finiteness in Python, on construction and on decode."""

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.theta, self.v, self.w, self.quality, self.arc_length)
        if not all(map(math.isfinite, values)):
            raise ValueError("Pose: non-finite value")


def finiteness_figures() -> None:
    """What a finiteness check of one's own costs against the bounds msgspec checks anyway (which
    refuse NaN and +-inf too): a Pose decoded and built with and without a ``__post_init__``."""
    cpu = time.process_time
    body = msgspec.msgpack.encode(Pose(x=1.25, y=-0.5, theta=0.3, v=0.2, w=0.1, arc_length=3.0))
    for name, cls in (("bounds only", Pose), ("bounds + __post_init__", _CheckedPose)):
        dec = msgspec.msgpack.Decoder(cls).decode
        d = min(timeit.repeat(partial(dec, body), cpu, number=20_000, repeat=7)) / 20_000
        make = partial(cls, x=1.25, y=-0.5, theta=0.3, v=0.2, w=0.1, arc_length=3.0)
        c = min(timeit.repeat(make, cpu, number=20_000, repeat=7)) / 20_000
        print(f"finiteness {name:24s} decode {d * 1e9:6.0f} ns   construct {c * 1e9:6.0f} ns")


def child(port: int, pairs: int, period: float) -> None:
    with open_bus(loopback_peer(None, [port]), "child") as bus:
        session: Any = bus._session  # benchmark only: the raw baseline shares the bus's session
        raw_pub = session.declare_publisher(RAW_KEY, **_QOS[QoS.STATE])
        floor_pub = session.declare_publisher(FLOOR_KEY, **_QOS[QoS.STATE])
        pack_pub = session.declare_publisher(PACK_KEY, **_QOS[QoS.STATE])
        watch = bus.watch_alive(keys.alive_key(FLEET, "ground", "parent"))
        deadline = time.monotonic() + 20
        while not watch.alive() and time.monotonic() < deadline:
            bus.wakeup.wait(0.05)
            bus.wakeup.clear()
        pose = Pose(x=1.25, y=-0.5, theta=0.3, v=0.2, w=0.1, quality=0.9, arc_length=3.0, step=7)
        raw_payload = encode(bus.publish(BUS_KEY, pose))  # same bytes as a bus Pose
        envelope = msgpack.unpackb(raw_payload)
        pack = msgpack.Packer().pack
        for i in range(pairs):
            # Rotate which goes first so none always follows the same sleep.
            for step in range(4):
                kind = (i + step) % 4
                if kind == 0:
                    bus.publish(BUS_KEY, pose)
                elif kind == 3:
                    t0 = time.time_ns()
                    pack_pub.put(pack(envelope), attachment=struct.pack("<q", t0))
                else:
                    pub = raw_pub if kind == 1 else floor_pub
                    pub.put(raw_payload, attachment=struct.pack("<q", time.time_ns()))
                time.sleep(period / 2)
        bus.publish(keys.estop_key(FLEET), EStop(reason="done"), QoS.COMMAND)
        time.sleep(0.2)  # let the last message leave before the session closes


def pct(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(q * len(s)))]


def parent(pairs: int, period: float, split: bool = False) -> dict[str, float]:
    """Prints the figures and returns the medians (us) and their ratios to raw zenoh's.

    ``split`` also times the moment the message is stored, before the loop's wake-up is set
    (``bus->stored``): the difference to ``bus->slot`` is the wake-up's cost on the receiving
    thread. It adds a clock read to each delivery, so the suite does not ask for it."""
    port = free_port()
    raw_lat: list[float] = []
    lock = threading.Lock()
    with open_bus(loopback_peer(port), "parent") as bus:
        session: Any = bus._session

        def since_put(sample: zenoh.Sample, t1: int, into: list[float]) -> None:
            att = sample.attachment
            if att is not None:
                (t0,) = struct.unpack("<q", att.to_bytes())
                with lock:
                    into.append((t1 - t0) / 1e3)

        def on_raw(sample: zenoh.Sample) -> None:
            since_put(sample, time.time_ns(), raw_lat)

        raw_sub = session.declare_subscriber(RAW_KEY, zenoh.handlers.Callback(on_raw))
        floor_lat: list[float] = []
        floor_wake = threading.Event()

        def on_floor(sample: zenoh.Sample) -> None:
            decode(sample.payload.to_bytes(), Pose)
            floor_wake.set()
            since_put(sample, time.time_ns(), floor_lat)

        floor_sub = session.declare_subscriber(FLOOR_KEY, zenoh.handlers.Callback(on_floor))
        pack_lat: list[float] = []
        unpackb = msgpack.unpackb

        def on_pack(sample: zenoh.Sample) -> None:
            unpackb(sample.payload.to_bytes())
            floor_wake.set()
            since_put(sample, time.time_ns(), pack_lat)

        pack_sub = session.declare_subscriber(PACK_KEY, zenoh.handlers.Callback(on_pack))
        poses = bus.subscribe(BUS_KEY, Pose)
        slot_lat: list[float] = []
        stored_lat: list[float] = []
        stored_at = [0]
        deliver = poses.deliver
        wake = poses._wake

        def timed_wake() -> None:
            stored_at[0] = time.time_ns()
            wake()

        def timed_deliver(item: Received[Pose]) -> None:  # instrumentation: decoded and stored
            deliver(item)
            stamp = item.message.header.stamp_ns
            slot_lat.append((time.time_ns() - stamp) / 1e3)
            if split:
                stored_lat.append((stored_at[0] - stamp) / 1e3)

        poses.deliver = timed_deliver  # type: ignore[method-assign]
        if split:
            poses._wake = timed_wake
        done = bus.subscribe(keys.estop_key(FLEET), EStop)
        bus.declare_token(keys.alive_key(FLEET, "ground", "parent"))
        logs = tempfile.TemporaryDirectory()
        child_log = os.path.join(logs.name, "child.log")
        proc = spawn_logged(
            [sys.executable, __file__, "--child", str(port), "--pairs", str(pairs),
             "--period", str(period)],
            child_log,
        )  # fmt: skip
        bus_lat: list[float] = []
        loop_lat: list[float] = []
        try:
            deadline = time.monotonic() + 30 + pairs * period * 3
            while done.latest() is None and time.monotonic() < deadline:
                bus.wakeup.wait(0.5)
                bus.wakeup.clear()
                item = poses.take()
                if item is not None:
                    now = time.time_ns()
                    stamp = item.message.header.stamp_ns
                    bus_lat.append((item.recv_ns - stamp) / 1e3)
                    loop_lat.append((now - stamp) / 1e3)
            proc.wait(timeout=10)
            if proc.returncode != 0:
                print(f"the child failed ({proc.returncode}):\n{tail(child_log)}", file=sys.stderr)
        finally:
            stop_groups([[proc]], grace=0.0)
            logs.cleanup()
            raw_sub.undeclare()
            floor_sub.undeclare()
            pack_sub.undeclare()
    warm = 100  # discard the start: connection set-up, first allocations
    raw, bus_only, loop = raw_lat[warm:], bus_lat[warm:], loop_lat[warm:]
    floor = floor_lat[warm:]
    packed = pack_lat[warm:]
    slot = slot_lat[warm:]
    if not raw or not bus_only:
        raise SystemExit("no latency samples: did the child connect?")
    size = len(encode(Pose(x=0, y=0, theta=0)))
    print(
        f"latency one way, Pose {size} B, {len(raw)} raw / {len(bus_only)} bus samples, "
        f"period {period * 1e3:.1f} ms:"
    )
    rows: tuple[tuple[str, list[float]], ...] = (
        ("raw zenoh", raw),
        ("msgpack", packed),
        ("raw+decode", floor),
        ("bus", bus_only),
        ("bus->slot", slot),
        ("bus->loop", loop),
    )
    if split:
        rows = (*rows[:3], ("bus->stored", stored_lat[warm:]), *rows[3:])
    for name, data in rows:
        print(
            f"  {name:11s} median {statistics.median(data):7.1f} us   p99 {pct(data, 0.99):7.1f} us"
        )
    for name, data in (("bus", bus_only), ("bus->slot", slot)):
        ratio = statistics.median(data) / statistics.median(raw)
        ratio99 = pct(data, 0.99) / pct(raw, 0.99)
        verdict = "OK" if ratio < 1.25 else "ABOVE TARGET"
        print(
            f"  {name} / raw: median x{ratio:.2f} (target < x1.25: {verdict}), p99 x{ratio99:.2f}"
        )
    pack_ratio = statistics.median(packed) / statistics.median(raw)
    print(
        f"  msgpack / raw: median x{pack_ratio:.2f} (msgpack's pack before the put, its unpack and "
        "a wake-up in the callback: any msgpack message between Python processes)"
    )
    floor_ratio = statistics.median(floor) / statistics.median(raw)
    print(
        f"  raw+decode / raw: median x{floor_ratio:.2f} (raw zenoh, then convoy's decode and a "
        "wake-up in its callback: the least any decoded delivery costs)"
    )
    loop_ratio = statistics.median(loop) / statistics.median(raw)
    print(f"  bus->loop / raw: median x{loop_ratio:.2f} (includes the wake-up of the agent loop)")
    return {
        "raw_median_us": statistics.median(raw),
        "bus_median_us": statistics.median(bus_only),
        "slot_median_us": statistics.median(slot),
        "loop_median_us": statistics.median(loop),
        "floor_median_us": statistics.median(floor),
        "msgpack_median_us": statistics.median(packed),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--pairs", type=int, default=2000)
    parser.add_argument("--period", type=float, default=0.002, help="s between bus messages")
    parser.add_argument("--split", action="store_true", help="also time bus->stored (see parent)")
    parser.add_argument("--codec-only", action="store_true", help="only the codec figures")
    parser.add_argument("--child", type=int, metavar="PORT", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        child(args.child, args.pairs, args.period)
        return
    codec_figures()
    finiteness_figures()
    if not args.codec_only:
        parent(args.pairs, args.period, args.split)


if __name__ == "__main__":
    main()
