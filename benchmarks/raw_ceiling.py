"""Zenoh's own ceiling for a lockstep 1+3 step: convoy's message pattern with no convoy code.

Six processes in peer mode on loopback, the same roles and puts as a lockstep demo step:

* sim: puts feedback and truth for each of the 4 robots (8 puts), then waits for the 4 commands;
* agent r (4 of them): on its feedback puts a command, a pose and a reference (3 puts); a
  follower also subscribes to its predecessor's pose;
* station: subscribes to every pose, reference and truth.

Payloads are 150 bytes (a convoy Pose is about that). QoS as convoy's LOCKSTEP: reliable, BLOCK,
express. Whatever a convoy step costs beyond this is convoy's own Python.

    .venv/bin/python benchmarks/raw_ceiling.py [--steps 2000]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import threading
import time
from typing import Any

ROBOTS = 4
PAYLOAD = b"\x00" * 150


def _session(index: int, ports: list[int], extra: tuple[tuple[str, str], ...] = ()) -> Any:
    """A peer listening on its own port and connecting to every other (a full mesh); ``extra``:
    more (key, json5) settings."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{ports[index]}"]))
    others = [f"tcp/127.0.0.1:{p}" for i, p in enumerate(ports) if i != index]
    conf.insert_json5("connect/endpoints", json.dumps(others))
    conf.insert_json5("scouting/multicast/enabled", "false")
    for key, value in extra:
        conf.insert_json5(key, value)
    return zenoh.open(conf)


def _qos() -> dict[str, Any]:
    import zenoh

    return {
        "reliability": zenoh.Reliability.RELIABLE,
        "congestion_control": zenoh.CongestionControl.BLOCK,
        "express": True,
    }


def _matched(pubs: list[Any], timeout: float = 30.0) -> None:
    """Wait until every publisher has a matching subscriber: a put before that is lost."""
    give_up = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in pubs) and time.monotonic() < give_up:
        time.sleep(0.01)  # polling zenoh's matching status


def _join_all(procs: list[Any]) -> None:
    """Join the benchmark's processes, killing any that does not end within 10 s."""
    for p in procs:
        p.join(timeout=10)
        if p.is_alive():
            p.kill()
            p.join()


def _agent(r: int, ports: list[int], ready: Any, go: Any, stop: Any, cpu: Any) -> None:
    import zenoh

    with _session(1 + r, ports) as s:
        pubs = [s.declare_publisher(f"ceil/r{r}/{k}", **_qos()) for k in ("cmd", "pose", "ref")]

        def on_feedback(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            for p in pubs:
                p.put(data)

        subs = [s.declare_subscriber(f"ceil/r{r}/feedback", zenoh.handlers.Callback(on_feedback))]
        if r > 0:
            subs.append(s.declare_subscriber(f"ceil/r{r - 1}/pose", zenoh.handlers.Callback(
                lambda sample: sample.payload.to_bytes())))  # fmt: skip
        _matched(pubs)
        ready.release()
        go.wait()
        cpu0 = time.process_time()
        stop.wait()
        cpu.put((f"r{r}", time.process_time() - cpu0))
        del subs


def _station(ports: list[int], ready: Any, go: Any, stop: Any, cpu: Any) -> None:
    import zenoh

    with _session(1 + ROBOTS, ports) as s:
        subs = [
            s.declare_subscriber(
                f"ceil/*/{k}", zenoh.handlers.Callback(lambda sample: sample.payload.to_bytes())
            )
            for k in ("pose", "ref", "truth")
        ]
        ready.release()
        go.wait()
        cpu0 = time.process_time()
        stop.wait()
        cpu.put(("station", time.process_time() - cpu0))
        del subs


def _sim(steps: int, ports: list[int], ready: Any, go: Any, out: Any) -> None:
    import zenoh

    with _session(0, ports) as s:
        pubs = [
            (s.declare_publisher(f"ceil/r{r}/feedback", **_qos()),
             s.declare_publisher(f"ceil/r{r}/truth", **_qos()))
            for r in range(ROBOTS)
        ]  # fmt: skip
        cond = threading.Condition()
        got = [0]

        def on_cmd(_sample: zenoh.Sample) -> None:
            with cond:
                got[0] += 1
                cond.notify()

        sub = s.declare_subscriber("ceil/*/cmd", zenoh.handlers.Callback(on_cmd))
        _matched([p for pair in pubs for p in pair])
        ready.release()
        go.wait()
        cpu0 = time.process_time()

        def run(first: int, last: int) -> bool:
            for k in range(first, last):
                for fb, truth in pubs:
                    fb.put(PAYLOAD)
                    truth.put(PAYLOAD)
                with cond:
                    while got[0] < ROBOTS * (k + 1):
                        if not cond.wait(5.0):
                            return False
            return True

        # The first steps find the routes (every peer has connected); time only the rest.
        warm = min(100, steps // 4)
        ok = run(0, warm)
        t0 = time.perf_counter()
        ok = ok and run(warm, steps)
        out.put({"ok": ok, "steps": steps - warm, "wall_s": time.perf_counter() - t0,
                 "sim_cpu_s": time.process_time() - cpu0})  # fmt: skip
        del sub


def run(steps: int = 2000) -> dict[str, Any]:
    """Steps/s of the raw pattern, and the CPU of all six processes per step: each process's
    own CPU from the start of the first step to the end of the last (start-up and the sessions'
    opening excluded, as the lockstep row excludes convoy's), in total and per process."""
    from convoy.protocol.config import free_port

    ctx = mp.get_context("spawn")
    ports = [free_port() for _ in range(ROBOTS + 2)]
    ready, go, stop, out = ctx.Semaphore(0), ctx.Event(), ctx.Event(), ctx.Queue()
    cpu_q = ctx.Queue()
    procs = [
        ctx.Process(target=_agent, args=(r, ports, ready, go, stop, cpu_q)) for r in range(ROBOTS)
    ]
    procs.append(ctx.Process(target=_station, args=(ports, ready, go, stop, cpu_q)))
    sim = ctx.Process(target=_sim, args=(steps, ports, ready, go, out))
    for p in [*procs, sim]:
        p.start()
    try:
        for _ in range(ROBOTS + 2):
            if not ready.acquire(timeout=60):
                raise RuntimeError("raw ceiling: a process did not come up")
        go.set()
        res = out.get(timeout=60 + steps * 0.05)
        stop.set()
        per = {"sim": res["sim_cpu_s"]}
        for _ in procs:
            name, used = cpu_q.get(timeout=30)
            per[name] = used
    finally:
        stop.set()
        _join_all([sim, *procs])
    if not res["ok"]:
        raise RuntimeError("raw ceiling: a step timed out")
    rate = res["steps"] / res["wall_s"]
    per_ms = {k: 1e3 * v / steps for k, v in sorted(per.items())}
    return {
        "steps_per_s": rate,
        "realtime_x": rate * 0.02,
        "cpu_per_step_ms": sum(per_ms.values()),
        "cpu_per_step_ms_by_process": per_ms,
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=2000)
    print(json.dumps(run(ap.parse_args().steps)))
    os._exit(0)
