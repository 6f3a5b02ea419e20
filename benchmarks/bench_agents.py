"""Agent-level benchmark (a script that prints numbers, not a test).

In one run:

1. pose publish -> receive latency between two processes through the Bus (``protocol.zenoh_bus``,
   STATE QoS, one-way: receiver's ``recv_ns`` minus the header's ``stamp_ns``, one machine so one
   clock), against raw zenoh ping-pong of the same payload size (RTT and RTT/2);
2. lockstep speed of ``convoy demo --lockstep`` with 1 leader + 3 followers, in simulated seconds
   per wall second (marginal: the difference of two durations, so process start-up is excluded);
3. the longest chain that holds 50 Hz real time with one process per robot (real-time demos of
   increasing length; a length holds when the ground station received >= 95 % of the steps from
   every robot and every robot ends ``tracking``);
4. RSS per agent process (VmRSS of the demo's children while running, the maximum seen).

5. the same chains with every robot's agent in one ``convoy agents`` process
   (``convoy demo --one-agent-process``).

    .venv/bin/python benchmarks/bench_agents.py            # full (about 3 minutes)
    .venv/bin/python benchmarks/bench_agents.py --tiny     # smoke sizes
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import msgspec

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from convoy.agents.runtime.processes import (  # noqa: E402
    convoy_command,
    spawn_logged,
    stop_groups,
    tail,
)
from convoy.protocol import keys  # noqa: E402
from convoy.protocol.codec import encode  # noqa: E402
from convoy.protocol.config import free_port, loopback_peer  # noqa: E402
from convoy.protocol.messages import Pose  # noqa: E402

FLEET = "bench"


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))] if s else float("nan")


def _pose() -> Pose:
    return Pose(x=1.234, y=-0.5, theta=0.7, v=0.2, w=0.1, arc_length=3.2, robot_time=12.3, step=615)


# -- 1. latency ------------------------------------------------------------------------------------
def child_bus_recv(port: int, count: int, out: str) -> None:
    from convoy.protocol.zenoh_bus import open_bus

    with open_bus(loopback_peer(None, [port]), source="recv") as bus:
        sub = bus.subscribe(keys.pose_key(FLEET, "L"), Pose, mode="queue", maxlen=100_000)
        token = bus.declare_token(keys.alive_key(FLEET, "follower", "recv"))
        lat: list[float] = []
        give_up = time.monotonic() + 60
        while len(lat) < count and time.monotonic() < give_up:
            bus.wakeup.wait(0.1)
            bus.wakeup.clear()
            for rec in sub.drain():
                if rec.message.step >= 1:
                    lat.append((rec.recv_ns - rec.message.header.stamp_ns) / 1e3)
        token.close()
    Path(out).write_text(json.dumps(lat))  # a file of its own: the log holds stderr too


def bench_bus_latency(n: int, rate: float) -> dict[str, float]:
    from convoy.protocol.zenoh_bus import open_bus

    port = free_port()
    warm = 50
    with open_bus(loopback_peer(port), source="pub") as bus, tempfile.TemporaryDirectory() as tmp:
        alive = bus.watch_alive(keys.alive_key(FLEET, keys.ANY, "recv"))
        result = Path(tmp, "lat.json")
        argv = [sys.executable, __file__, "--child", "bus-recv", str(port), str(n), str(result)]
        proc = spawn_logged(argv, Path(tmp, "recv.log"), cwd=str(ROOT))
        try:
            give_up = time.monotonic() + 30
            while not alive.alive():
                if time.monotonic() > give_up:
                    raise RuntimeError("receiver did not come up")
                bus.wakeup.wait(0.1)
                bus.wakeup.clear()
            pub = bus.publisher(keys.pose_key(FLEET, "L"))
            base = _pose()
            for _ in range(warm):
                pub.put(msgspec.structs.replace(base, step=0))
                time.sleep(1 / rate)
            t0 = time.perf_counter()
            for i in range(n + n // 10):  # a few spare: STATE is best effort
                pub.put(base)
                # pacing the publisher at `rate` (not synchronisation)
                lag = t0 + (i + 1) / rate - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                if proc.poll() is not None:
                    break
            proc.wait(timeout=30)
            out = result.read_text() if result.exists() else ""
        finally:
            stop_groups([[proc]], grace=0.0)
    lat = json.loads(out or "[]")
    return {
        "n": len(lat),
        "p50_us": _pct(lat, 0.5),
        "p99_us": _pct(lat, 0.99),
        "mean_us": statistics.fmean(lat) if lat else float("nan"),
    }


def child_raw_pong(port: int) -> None:
    import zenoh
    from convoy.protocol.zenoh_bus import to_zenoh_config

    with zenoh.open(to_zenoh_config(loopback_peer(None, [port]))) as s:
        pub = s.declare_publisher("bench/pong", express=True)

        def on(sample: zenoh.Sample) -> None:
            pub.put(sample.payload)  # the zenoh z_pong example's way

        sub = s.declare_subscriber("bench/ping", zenoh.handlers.Callback(on))
        tok = s.liveliness().declare_token("bench/@alive/pong")
        signal.pause()  # until the parent's SIGTERM (main() turns it into SystemExit)
        del sub, tok


def bench_raw_pingpong(n: int, size: int) -> dict[str, float]:
    import zenoh
    from convoy.protocol.zenoh_bus import to_zenoh_config

    port = free_port()
    got = threading.Event()
    with zenoh.open(to_zenoh_config(loopback_peer(port))) as s:

        def on_pong(_sample: zenoh.Sample) -> None:
            got.set()

        sub = s.declare_subscriber("bench/pong", zenoh.handlers.Callback(on_pong))
        logs = tempfile.TemporaryDirectory()
        argv = [sys.executable, __file__, "--child", "raw-pong", str(port)]
        proc = spawn_logged(argv, Path(logs.name, "pong.log"), cwd=str(ROOT))
        try:
            pub = s.declare_publisher("bench/ping", express=True)
            payload = b"\x01" * size
            give_up = time.monotonic() + 30
            # Ping until the first pong: the subscription has propagated.
            while not got.wait(0.05):
                if time.monotonic() > give_up:
                    raise RuntimeError("no pong")
                pub.put(payload)
            rtt: list[float] = []
            for _ in range(n + 50):
                got.clear()
                t = time.perf_counter_ns()
                pub.put(payload)
                if got.wait(1.0):
                    rtt.append((time.perf_counter_ns() - t) / 1e3)
            rtt = rtt[50:]
        finally:
            stop_groups([[proc]], grace=5.0)
            logs.cleanup()
        del sub
    return {"n": len(rtt), "rtt_p50_us": _pct(rtt, 0.5), "rtt_p99_us": _pct(rtt, 0.99)}


# -- 2-4. demos ------------------------------------------------------------------------------------
def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as fh:
                    ppid = int(fh.read().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
            if ppid == pid:
                out.append(int(d))
    return out


def _name(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            argv = fh.read().decode(errors="replace").split("\0")
    except OSError:
        return "?"
    if "--id" in argv:
        return argv[argv.index("--id") + 1]
    for role in ("sim", "ground", "agents"):
        if role in argv:
            return role
    return "?"


def _rss_kib(pid: int, field: str = "VmRSS") -> int:
    """A memory field of the process's ``/proc`` status, KiB (``VmHWM``: its peak); 0 once gone."""
    try:
        with open(f"/proc/{pid}/status") as fh:
            for line in fh:
                if line.startswith(f"{field}:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process (0 once it is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _listen_port(pid: int) -> int | None:
    """The loopback port a child listens on (the station's, which everyone connects to)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as fh:
            argv = fh.read().decode(errors="replace").split("\0")
    except OSError:
        return None
    if "--listen" not in argv:
        return None
    end = argv[argv.index("--listen") + 1]
    port = end.rsplit(":", 1)[-1]
    return int(port) if port.isdigit() and port != "0" else None


class Observer:
    """A raw zenoh session beside the demo, recording every encoder, pose and command.

    Samples go to zenoh ring channels (no Python callback per message, never blocking a
    publisher) and are decoded after the run, so the run pays only for one more subscriber on
    those keys. Gives what the station cannot: where a step was lost (the sim never published it,
    an agent skipped it, or the station missed it) and each command's age when the sim applied
    it."""

    STREAMS = ("encoder", "pose", "cmd")

    def __init__(self, port: int, fleet: str) -> None:
        import zenoh
        from convoy.protocol.zenoh_bus import to_zenoh_config

        self._session = zenoh.open(to_zenoh_config(loopback_peer(None, [port])))
        builders = {"encoder": keys.encoder_key, "pose": keys.pose_key, "cmd": keys.cmd_key}
        self._subs = {
            name: self._session.declare_subscriber(
                builders[name](fleet, keys.ANY), zenoh.handlers.RingChannel(1_000_000)
            )
            for name in self.STREAMS
        }
        self.raw: dict[str, list[tuple[str, bytes]]] = {name: [] for name in self.STREAMS}

    def drain(self) -> None:
        for name, sub in self._subs.items():
            out = self.raw[name]
            while (sample := sub.try_recv()) is not None:
                out.append((str(sample.key_expr), sample.payload.to_bytes()))

    def close(self) -> None:
        self.drain()
        for sub in self._subs.values():
            sub.undeclare()  # type: ignore[no-untyped-call]
        self._session.close()  # type: ignore[no-untyped-call]

    def analyse(self, robots: int) -> dict[str, Any]:
        """Per stream, the steps seen from every robot; per robot and sim step, the age in
        control steps of the newest command the sim had when it applied its commands (the sim
        publishes step k's feedback, then applies what it has: the command answering step k
        arrives after that, so 1 is the best age a real-time loop can have)."""
        from convoy.protocol.codec import decode
        from convoy.protocol.messages import EncoderFeedback, Message, WheelCommand

        types: dict[str, type[Message]] = {
            "encoder": EncoderFeedback,
            "pose": Pose,
            "cmd": WheelCommand,
        }
        steps: dict[str, dict[str, set[int]]] = {name: {} for name in self.STREAMS}
        stamped: dict[str, dict[str, list[tuple[int, int]]]] = {n: {} for n in ("encoder", "cmd")}
        for name, raw in self.raw.items():
            for key, payload in raw:
                try:
                    msg: Any = decode(payload, types[name])
                except Exception:
                    continue
                rid = key.split("/")[-2]
                steps[name].setdefault(rid, set()).add(msg.step)
                if name in stamped:
                    stamped[name].setdefault(rid, []).append((msg.header.stamp_ns, msg.step))
        ages: list[int] = []
        for rid, fbs in stamped["encoder"].items():
            cmds = sorted(stamped["cmd"].get(rid, []))
            if not cmds:
                continue
            j, newest = 0, None
            for stamp, k in sorted(fbs):
                while j < len(cmds) and cmds[j][0] < stamp:
                    newest = cmds[j][1] if newest is None else max(newest, cmds[j][1])
                    j += 1
                if newest is not None:
                    ages.append(k - newest)

        def common(name: str) -> int:
            got = list(steps[name].values())
            if len(got) < robots:
                return 0
            return len(set.intersection(*got)) if got else 0

        return {
            "steps_every_robot": {name: common(name) for name in self.STREAMS},
            "steps_per_robot_mean": {
                name: statistics.fmean(len(v) for v in steps[name].values()) if steps[name] else 0
                for name in self.STREAMS
            },
            "cmd_age_steps": {
                "n": len(ages),
                "median": _pct([float(a) for a in ages], 0.5),
                "p99": _pct([float(a) for a in ages], 0.99),
                "max": max(ages) if ages else float("nan"),
            },
        }


def run_demo(
    followers: int,
    duration: float,
    lockstep: bool,
    one_process: bool = False,
    observe: bool = False,
) -> dict[str, Any]:
    """One ``convoy demo``; returns its report plus wall time and max RSS per child (and, with
    ``observe``, what an :class:`Observer` saw, under ``observed``)."""
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "r.json")
        fleet = f"b{os.getpid()}"
        args = ["demo", "--followers", str(followers), "--duration",
                f"{duration:g}", "--report", report, "--log-dir", os.path.join(tmp, "logs"),
                "--fleet", fleet, "--quiet"]  # fmt: skip
        if lockstep:
            args.append("--lockstep")
        if one_process:
            args.append("--one-agent-process")
        t0 = time.perf_counter()
        demo_log = os.path.join(tmp, "demo.log")
        proc = spawn_logged(convoy_command(args), demo_log, cwd=str(ROOT))
        rss: dict[str, int] = {}
        cpu: list[tuple[int, float]] = []  # (wall ns, CPU s of every child so far)
        seen_cpu: dict[int, float] = {}  # pid -> its CPU s, the last seen
        by_name: dict[str, float] = {}  # CPU s of each child, the last seen
        at_sim: dict[str, float] = {}  # ... when the simulator was first seen
        sim_end: dict[str, float] = {}  # ... when it was gone (its run over)
        observer: Observer | None = None
        try:
            while proc.poll() is None:
                now, names = time.time_ns(), set()
                for c in _children(proc.pid):
                    name, kib = _name(c), _rss_kib(c)
                    names.add(name)
                    if observe and observer is None and name == "ground":
                        port = _listen_port(c)
                        if port is not None:
                            observer = Observer(port, fleet)
                    if name != "?" and kib > 0:
                        rss[name] = max(rss.get(name, 0), kib)
                    used = _cpu_s(c)
                    if name != "?":
                        by_name[name] = max(by_name.get(name, 0.0), used)
                    # A child that exited keeps its last CPU in the total: the sum of the
                    # children alive at a sample fell when one left, and a window ending
                    # between two samples then came out short (2.4 against 6-8 ms a step).
                    seen_cpu[c] = max(seen_cpu.get(c, 0.0), used)
                if not at_sim and "sim" in by_name:
                    at_sim = dict(by_name)
                if at_sim and not sim_end and "sim" not in names:
                    sim_end = dict(by_name)
                cpu.append((now, sum(seen_cpu.values())))
                if observer is not None:
                    observer.drain()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=0.5)  # sampling interval
            wall = time.perf_counter() - t0
            proc.wait(timeout=60)
        finally:
            stop_groups([[proc]], grace=10.0)
            if observer is not None:
                observer.close()
        if proc.returncode != 0:
            raise RuntimeError(f"demo failed ({proc.returncode}):\n{tail(demo_log)}")
        with open(report) as fh:
            rep: dict[str, Any] = json.load(fh)
    rep["wall_s"] = wall
    rep["rss_kib"] = rss
    rep["cpu_samples"] = cpu
    if observe:
        if observer is None:
            raise RuntimeError("the observer never found the station's port")
        rep["observed"] = observer.analyse(followers + 1)
    rep["cpu_s_by_process"] = by_name
    # From the simulator's start to its exit: each process's CPU while the robots move (the
    # station's report and every shut-down excluded).
    end = sim_end or by_name
    rep["cpu_s_while_sim"] = {k: v - at_sim.get(k, 0.0) for k, v in end.items()}
    return rep


def bench_lockstep(short: float, long: float) -> dict[str, float]:
    a = run_demo(3, short, lockstep=True)
    b = run_demo(3, long, lockstep=True)
    marginal = (long - short) / max(1e-9, b["wall_s"] - a["wall_s"])
    return {
        "short_wall_s": a["wall_s"],
        "long_wall_s": b["wall_s"],
        "overall_x": long / b["wall_s"],
        "marginal_x": marginal,
        "steps_long": b["steps"],
    }


def bench_chain(
    lengths: list[int], duration: float, one_process: bool = False
) -> tuple[list[dict[str, Any]], dict[str, int]]:
    rows: list[dict[str, Any]] = []
    rss: dict[str, int] = {}
    for n in lengths:
        rep = run_demo(n, duration, lockstep=False, one_process=one_process)
        want = round(duration / 0.02)
        states = rep["final_states"]
        ok_states = all(s == "tracking" for s in states.values()) and len(states) == n + 1
        frac = rep["steps"] / want
        worst = max(r["rms_position_m"] for r in rep["robots"].values())
        rows.append(
            {
                "followers": n,
                "processes": 3 if one_process else n + 3,
                "steps": rep["steps"],
                "steps_per_s": rep["steps"] / duration,
                "delivered": frac,
                "all_tracking": ok_states,
                "worst_rms_mm": 1000 * worst,
                "holds": frac >= 0.95 and ok_states,
            }
        )
        if not rss:
            rss = rep["rss_kib"]
        if not rows[-1]["holds"]:
            break
    return rows, rss


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--tiny", action="store_true", help="smoke-test sizes")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    ns = ap.parse_args()

    def on_term(signum: int, frame: Any) -> None:
        raise SystemExit(143)  # unwind so every finally kills the children it started

    signal.signal(signal.SIGTERM, on_term)
    if ns.child:
        if ns.child[0] == "bus-recv":
            child_bus_recv(int(ns.child[1]), int(ns.child[2]), ns.child[3])
        else:
            child_raw_pong(int(ns.child[1]))
        return
    size = len(encode(_pose()))
    n = 100 if ns.tiny else 3000
    print(f"== pose latency, two processes, {size} B payload, n={n}")
    bus = bench_bus_latency(n, rate=500.0)
    raw = bench_raw_pingpong(n, size)
    print(
        f"bus one-way (publish -> receive): p50 {bus['p50_us']:.0f} us  p99 {bus['p99_us']:.0f} us"
        f"  (n={bus['n']})"
    )
    print(
        f"raw zenoh ping-pong RTT:          p50 {raw['rtt_p50_us']:.0f} us  "
        f"p99 {raw['rtt_p99_us']:.0f} us  (RTT/2 p50 {raw['rtt_p50_us'] / 2:.0f} us)"
    )
    print(
        f"ratio bus one-way / raw RTT/2:    p50 {bus['p50_us'] / (raw['rtt_p50_us'] / 2):.2f}x  "
        f"p99 {bus['p99_us'] / (raw['rtt_p99_us'] / 2):.2f}x"
    )

    short, long = (1.0, 3.0) if ns.tiny else (5.0, 30.0)
    print(f"\n== lockstep speed, 1 leader + 3 followers ({short:g} s and {long:g} s runs)")
    lk = bench_lockstep(short, long)
    print(
        f"{long:g} s simulated in {lk['long_wall_s']:.1f} s wall: {lk['overall_x']:.1f}x overall "
        f"(with start-up); marginal {lk['marginal_x']:.1f}x sim s per wall s (target >= 10x); "
        f"{lk['steps_long']} steps"
    )

    lengths = [1] if ns.tiny else [2, 4, 6, 8, 12, 16, 24]
    duration = 2.0 if ns.tiny else 10.0
    print(f"\n== real-time 50 Hz chains, one process per robot ({duration:g} s each)")
    rows, rss = bench_chain(lengths, duration)
    print("followers  procs  steps/s  delivered  tracking  worst rms  holds")
    for r in rows:
        print(
            f"{r['followers']:>9}  {r['processes']:>5}  {r['steps_per_s']:7.1f}  "
            f"{100 * r['delivered']:8.1f}%  {('yes' if r['all_tracking'] else 'NO'):>8}  "
            f"{r['worst_rms_mm']:7.1f}mm  {'yes' if r['holds'] else 'NO'}"
        )
    held = [r["followers"] for r in rows if r["holds"]]
    limit = "limit not reached" if rows and rows[-1]["holds"] else "the next length failed"
    print(f"longest chain holding 50 Hz: {max(held) if held else 0} followers ({limit})")

    many = [2] if ns.tiny else [4, 8, 12, 16, 24, 32, 48]
    print(f"\n== real-time 50 Hz chains, every agent in one process ({duration:g} s each)")
    mrows, _ = bench_chain(many, duration, one_process=True)
    print("followers  procs  steps/s  delivered  tracking  worst rms  holds")
    for r in mrows:
        print(
            f"{r['followers']:>9}  {r['processes']:>5}  {r['steps_per_s']:7.1f}  "
            f"{100 * r['delivered']:8.1f}%  {('yes' if r['all_tracking'] else 'NO'):>8}  "
            f"{r['worst_rms_mm']:7.1f}mm  {'yes' if r['holds'] else 'NO'}"
        )
    mheld = [r["followers"] for r in mrows if r["holds"]]
    mlimit = "limit not reached" if mrows and mrows[-1]["holds"] else "the next length failed"
    print(f"longest chain holding 50 Hz in one agent process: {max(mheld) if mheld else 0} "
          f"followers ({mlimit})")  # fmt: skip

    print(f"\n== RSS per process (max VmRSS during the {lengths[0]}-follower real-time run)")
    for name, kib in sorted(rss.items()):
        print(f"{name:<8} {kib / 1024:6.1f} MiB")
    agents = [v for k, v in rss.items() if k not in ("sim", "ground")]
    if agents:
        print(f"agent mean {statistics.fmean(agents) / 1024:.1f} MiB")


if __name__ == "__main__":
    main()
