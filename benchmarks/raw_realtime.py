"""Zenoh's own ceiling for convoy's real-time rows: the same 50 Hz pattern with no convoy code.

The processes and puts of a real-time demo, in peer mode on loopback, with the transport settings
convoy's sessions use (``protocol.zenoh_bus``: zenoh's defaults and a data queue of
``TX_QUEUE_DATA``) and convoy's real-time QoS (STATE: best effort, DROP, batched):

* sim: every 20 ms of the wall clock puts feedback and truth for every robot, first reading the
  commands that arrived (a ring channel, as convoy's real-time simulator reads its own);
* agents: on a robot's feedback (a callback, so no hand-over to a loop: the cheapest a Python
  agent can be), put its command, pose and reference. One process per robot (the default), a
  follower also subscribed to its predecessor's pose; or every robot in one process on one
  wildcard subscription (``--one-process``, as ``convoy agents`` hosts them: a hosted follower
  gets its predecessor's pose without zenoh);
* station: pose, truth, reference and command of every robot, drained every 20 ms.

Payloads are 150 bytes (a convoy Pose is about that), the step number in the first 8. It prints
what the suite's real-time rows measure for convoy: the share of steps for which the station got
every robot's pose and truth, and each command's age when the sim applied it (control periods;
1 is the best a real-time loop can do), plus each process's CPU. Whatever convoy loses beyond
this, convoy's own Python loses.

    .venv/bin/python benchmarks/raw_realtime.py --robots 11 [--duration 20]
    .venv/bin/python benchmarks/raw_realtime.py --robots 50 --one-process
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import struct
import time
from typing import Any

from raw_ceiling import _join_all, _matched
from raw_ceiling import _session as _mesh_session

PERIOD = 0.02
PAD = b"\x00" * 142
STEP = struct.Struct("<q")


def _session(index: int, ports: list[int]) -> Any:
    """The full mesh convoy's peers end up in, with convoy's sessions' transport settings."""
    from convoy.protocol.zenoh_bus import _TX_QUEUE_KEY, TX_QUEUE_DATA

    return _mesh_session(index, ports, ((_TX_QUEUE_KEY, str(TX_QUEUE_DATA)),))


def _cores(cpu0: float, wall0: float) -> float:
    """This process's CPU since ``cpu0`` over the wall time since ``wall0``: cores used."""
    return (time.process_time() - cpu0) / max(1e-9, time.monotonic() - wall0)


def _qos() -> dict[str, Any]:
    """convoy's STATE class, as its sessions put it."""
    from convoy.protocol.bus import QoS
    from convoy.protocol.zenoh_bus import _QOS

    return _QOS[QoS.STATE]


def _agents(
    index: int, robots: list[int], ports: list[int], ready: Any, stop: Any, out: Any
) -> None:
    """The agents of ``robots`` in one process (one of them, or all)."""
    import zenoh

    with _session(index, ports) as s:
        pubs = {
            f"rt/r{r}/encoder": [
                s.declare_publisher(f"rt/r{r}/{k}", **_qos()) for k in ("cmd", "pose", "ref")
            ]
            for r in robots
        }

        def on_feedback(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            for p in pubs[str(sample.key_expr)]:
                p.put(data)

        subs = []
        if len(robots) == 1:
            r = robots[0]
            subs.append(
                s.declare_subscriber(f"rt/r{r}/encoder", zenoh.handlers.Callback(on_feedback))
            )
            if r > 0:
                subs.append(s.declare_subscriber(f"rt/r{r - 1}/pose", zenoh.handlers.Callback(
                    lambda sample: sample.payload.to_bytes())))  # fmt: skip
        else:
            subs.append(s.declare_subscriber("rt/*/encoder", zenoh.handlers.Callback(on_feedback)))
        _matched([p for ps in pubs.values() for p in ps])
        ready.release()
        cpu0, wall0 = time.process_time(), time.monotonic()
        stop.wait()
        out.put((f"agents{index}", _cores(cpu0, wall0)))
        del subs


def _station(index: int, n: int, ports: list[int], ready: Any, stop: Any, out: Any) -> None:
    import zenoh

    with _session(index, ports) as s:
        rings = {
            k: s.declare_subscriber(f"rt/*/{k}", zenoh.handlers.RingChannel(1 << 16))
            for k in ("pose", "truth", "ref", "cmd")
        }
        seen: dict[str, list[set[int]]] = {k: [set() for _ in range(n)] for k in ("pose", "truth")}
        ready.release()
        cpu0, wall0 = time.process_time(), time.monotonic()
        while not stop.is_set():
            time.sleep(PERIOD)  # the station's own 20 ms loop
            for k, ring in rings.items():
                sets = seen.get(k)
                while (sample := ring.try_recv()) is not None:
                    data = sample.payload.to_bytes()
                    if sets is not None:
                        r = int(str(sample.key_expr).split("/")[1][1:])
                        sets[r].add(STEP.unpack_from(data)[0])
        both = set.intersection(*seen["pose"], *seen["truth"])
        out.put(("station", _cores(cpu0, wall0)))
        out.put(("steps", sorted(both)))


def _sim(index: int, n: int, duration: float, ports: list[int], ready: Any, out: Any) -> None:
    import zenoh

    with _session(index, ports) as s:
        pubs = [
            (s.declare_publisher(f"rt/r{r}/encoder", **_qos()),
             s.declare_publisher(f"rt/r{r}/truth", **_qos()))
            for r in range(n)
        ]  # fmt: skip
        cmds = s.declare_subscriber("rt/*/cmd", zenoh.handlers.RingChannel(1 << 16))
        _matched([p for pair in pubs for p in pair])
        ready.release()
        newest = [-1] * n
        ages: list[int] = []
        steps = round(duration / PERIOD)
        warm = 50  # the first second finds the routes
        t0 = time.monotonic() + PERIOD
        cpu0 = wall0 = 0.0
        late = 0
        for k in range(steps + warm):
            if k == warm:
                cpu0, wall0 = time.process_time(), time.monotonic()
            delay = t0 + k * PERIOD - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                late += 1
            while (sample := cmds.try_recv()) is not None:
                r = int(str(sample.key_expr).split("/")[1][1:])
                newest[r] = max(newest[r], STEP.unpack_from(sample.payload.to_bytes())[0])
            if k > warm:
                ages.extend(k - c for c in newest if c >= 0)
            payload = STEP.pack(k) + PAD
            for fb, truth in pubs:
                fb.put(payload)
                truth.put(payload)
        out.put(("sim", _cores(cpu0, wall0)))
        out.put(("meta", {"first": warm, "last": steps + warm - 1, "ages": ages, "late": late}))
        del cmds


def run(robots: int, duration: float = 20.0, one_process: bool = False) -> dict[str, Any]:
    """The real-time rows' figures for raw zenoh: the share of the steps after the first second
    for which the station got every robot's pose and truth, command ages, CPU per process (s)."""
    from convoy.protocol.config import free_port

    ctx = mp.get_context("spawn")
    groups = [list(range(robots))] if one_process else [[r] for r in range(robots)]
    ports = [free_port() for _ in range(len(groups) + 2)]
    ready, stop, out = ctx.Semaphore(0), ctx.Event(), ctx.Queue()
    procs = [
        ctx.Process(target=_agents, args=(2 + i, g, ports, ready, stop, out))
        for i, g in enumerate(groups)
    ]
    procs.append(ctx.Process(target=_station, args=(1, robots, ports, ready, stop, out)))
    sim = ctx.Process(target=_sim, args=(0, robots, duration, ports, ready, out))
    results: dict[str, Any] = {}
    # The sim waits for its own publishers to match, so it starts after the others are up.
    for p in procs:
        p.start()
    try:
        for _ in procs:
            if not ready.acquire(timeout=120):
                raise RuntimeError("raw real-time: a process did not come up")
        sim.start()
        if not ready.acquire(timeout=120):
            raise RuntimeError("raw real-time: the sim did not come up")
        while "meta" not in results:
            name, value = out.get(timeout=60 + duration * 2)
            results[name] = value
        time.sleep(2 * PERIOD)  # the last step's messages on their way to the station
        stop.set()
        while "steps" not in results or len(results) < len(procs) + 3:
            name, value = out.get(timeout=60)
            results[name] = value
    finally:
        stop.set()
        _join_all([sim, *procs])
    meta = results.pop("meta")
    steps = results.pop("steps")
    wanted = range(meta["first"], meta["last"] + 1)
    got = len(set(steps).intersection(wanted))
    ages = sorted(meta["ages"])
    agents_cores = sum(v for k, v in results.items() if k.startswith("agents"))
    return {
        "robots": robots,
        "one_process": one_process,
        "delivered": got / len(wanted),
        "cmd_age_steps": {
            "median": statistics.median(ages) if ages else None,
            "p99": ages[min(len(ages) - 1, int(0.99 * len(ages)))] if ages else None,
            "max": ages[-1] if ages else None,
        },
        "sim_late_ticks": meta["late"],
        "cores": {"sim": results["sim"], "agents": agents_cores, "station": results["station"]},
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--robots", type=int, default=11, help="robots in all, the leader included")
    ap.add_argument("--duration", type=float, default=20.0, help="s of 50 Hz steps measured")
    ap.add_argument("--one-process", action="store_true", help="every agent in one process")
    a = ap.parse_args()
    if a.robots < 1:
        ap.error(f"--robots must be at least 1, got {a.robots}")
    if not a.duration >= 2 * PERIOD:
        ap.error(f"--duration must be at least {2 * PERIOD} s, got {a.duration}")
    print(json.dumps(run(a.robots, a.duration, a.one_process)))
    os._exit(0)
