"""How long the page's e-stop POST takes to answer while the page is attacked, against a real
``convoy ground ui`` at a 1,024-descriptor soft limit (as most desktops have), on loopback.

    .venv/bin/python benchmarks/bench_ui_attack.py                 # every scenario
    .venv/bin/python benchmarks/bench_ui_attack.py --presses 50 --idle 2000

Scenarios, each timed over ``--presses`` e-stop POSTs on fresh connections (connect to the whole
answer read): ``quiet``; ``idle``, beside ``--idle`` idle connections of which one in twenty has
sent half its headers (then the seconds until the station has closed them all); ``flood``, beside
two clients posting thousand-lap circles and four posting 10,000-waypoint bodies whose last point
is bad; ``tokens``, 3,000 wrong tokens from one address (the time they take and how many were
locked out). For each: median, 90th percentile and worst press in ms, and the bytes the station
logged a second while it ran.
"""

from __future__ import annotations

import argparse
import contextlib
import http.client
import json
import os
import re
import resource
import select
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]

from convoy.protocol.config import free_port  # noqa: E402


class Station:
    def __init__(self, log: Path, nofile: int) -> None:
        self.log = log
        self.port = free_port()
        zport = free_port()
        with open(log, "wb") as fh:
            self.proc = subprocess.Popen(
                ["prlimit", f"--nofile={nofile}:", "--", sys.executable, "-m", "convoy.agents.cli",
                 "ground", "ui", "--fleet", f"bua{os.getpid()}", "--listen",
                 f"tcp/127.0.0.1:{zport}", "--http", f"127.0.0.1:{self.port}",
                 "--require-token"],
                cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                start_new_session=True,
            )  # fmt: skip
        give_up = time.monotonic() + 60
        while True:
            found = re.findall(r"token=([A-Za-z0-9_-]+)", log.read_text(errors="replace"))
            if found:
                self.token = found[0]
                return
            if self.proc.poll() is not None or time.monotonic() > give_up:
                raise SystemExit(f"the station did not start:\n{log.read_text()[-2000:]}")
            time.sleep(0.05)  # polling the station's log for its URL

    def post(
        self, path: str, body: bytes = b"{}", token: str | None = None, source: str = "127.0.0.1"
    ) -> tuple[int, float]:
        conn = http.client.HTTPConnection(
            "127.0.0.1", self.port, timeout=30, source_address=(source, 0)
        )
        t0 = time.perf_counter()
        try:
            conn.request(
                "POST",
                path,
                body,
                {"Content-Type": "application/json", "X-Convoy-Token": token or self.token},
            )
            resp = conn.getresponse()
            resp.read()
            return resp.status, time.perf_counter() - t0
        finally:
            conn.close()

    def presses(self, n: int) -> list[float]:
        out = []
        for _ in range(n):
            status, took = self.post("/api/estop")
            if status != 200:
                raise SystemExit(f"e-stop answered {status}")
            out.append(took)
            time.sleep(0.02)  # spacing between presses
        return out

    def log_size(self) -> int:
        return self.log.stat().st_size

    def stop(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()


def summary(took: list[float]) -> dict[str, float]:
    ms = sorted(t * 1000 for t in took)
    return {
        "median_ms": round(statistics.median(ms), 1),
        "p90_ms": round(ms[int(0.9 * (len(ms) - 1))], 1),
        "max_ms": round(ms[-1], 1),
    }


@contextlib.contextmanager
def logged(st: Station, out: dict[str, Any]) -> Iterator[None]:
    size, t0 = st.log_size(), time.monotonic()
    yield
    out["log_B_per_s"] = round((st.log_size() - size) / (time.monotonic() - t0))


def quiet(st: Station, presses: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with logged(st, out):
        out |= summary(st.presses(presses))
    return out


def idle(st: Station, presses: int, n: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (min(hard, max(soft, n + 256)), hard))
    socks: list[socket.socket] = []
    try:
        with logged(st, out):
            for i in range(n):
                s = socket.create_connection(("127.0.0.1", st.port), timeout=5)
                if i % 20 == 0:
                    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                s.setblocking(False)
                socks.append(s)
            t0 = time.monotonic()
            out |= summary(st.presses(presses))
            left = list(socks)
            while left and time.monotonic() - t0 < 120:
                poller = select.poll()
                for s in left:
                    poller.register(s, select.POLLIN)
                ready = {fd for fd, _ in poller.poll(200)}
                left = [s for s in left if s.fileno() not in ready or not _closed(s)]
            out["all_closed_after_s"] = round(time.monotonic() - t0, 1) if not left else None
    finally:
        for s in socks:
            s.close()
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
    return out


def _closed(s: socket.socket) -> bool:
    try:
        return s.recv(4096) == b""
    except ConnectionResetError:
        return True
    except BlockingIOError:
        return False


def _flood_client(port: int, token: str, body: bytes, until: float, out: Any) -> None:
    """One flooding client, in a process of its own: threads here would share the benchmark's
    interpreter lock with the presses and slow the client, not the station."""
    codes: dict[int, int] = {}
    while time.time() < until:
        conn = http.client.HTTPConnection("127.0.0.1", port, timeout=30)
        try:
            conn.request("POST", "/api/path", body,
                         {"Content-Type": "application/json", "X-Convoy-Token": token})  # fmt: skip
            resp = conn.getresponse()
            resp.read()
            codes[resp.status] = codes.get(resp.status, 0) + 1
        except OSError:
            pass
        finally:
            conn.close()
    out.put(codes)


def flood(st: Station, presses: int) -> dict[str, Any]:
    import multiprocessing

    laps = json.dumps({"shape": "circle", "size": 1.0, "speed": 0.2, "repetitions": 1000})
    points: list[Any] = [[round(0.001 * i, 3), round(0.5 * (i % 2), 3)] for i in range(9999)]
    bad = json.dumps({"shape": "waypoints", "points": [*points, [True, False]]})
    ctx = multiprocessing.get_context("spawn")
    results: Any = ctx.Queue()
    until = time.time() + 3.0 + presses * 0.05  # the presses take about 30 ms each
    bodies = [laps.encode()] * 2 + [bad.encode()] * 4
    clients = [
        ctx.Process(target=_flood_client, args=(st.port, st.token, b, until, results))
        for b in bodies
    ]
    out: dict[str, Any] = {}
    with logged(st, out):
        for c in clients:
            c.start()
        time.sleep(2.0)  # the clients' start-up, then the flood at its pace
        out |= summary(st.presses(presses))
        codes: dict[int, int] = {}
        for _ in clients:
            for k, v in results.get(timeout=60).items():
                codes[k] = codes.get(k, 0) + v
        for c in clients:
            c.join(30)
    out["flood_codes"] = {str(c): codes[c] for c in sorted(codes)}
    return out


def tokens(st: Station, tries: int = 3000) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with logged(st, out):
        t0 = time.monotonic()
        codes = [st.post("/api/resume", token=f"guess{i}", source="127.0.0.3")[0]
                 for i in range(tries)]  # fmt: skip
        out["tries_s"] = round(time.monotonic() - t0, 2)
    out["codes"] = {str(c): codes.count(c) for c in sorted(set(codes))}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presses", type=int, default=30)
    ap.add_argument("--idle", type=int, default=1100)
    ap.add_argument("--nofile", type=int, default=1024, help="the station's soft descriptor limit")
    ap.add_argument("--only", choices=["quiet", "idle", "flood", "tokens"], action="append")
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        st = Station(Path(tmp) / "station.log", ns.nofile)
        try:
            scenarios: dict[str, Callable[[], dict[str, Any]]] = {
                "quiet": lambda: quiet(st, ns.presses),
                "idle": lambda: idle(st, ns.presses, ns.idle),
                "flood": lambda: flood(st, ns.presses),
                "tokens": lambda: tokens(st),
            }
            results = {k: f() for k, f in scenarios.items() if not ns.only or k in ns.only}
            text = st.log.read_text(errors="replace")
            results["station"] = {
                "alive": st.proc.poll() is None,
                "tracebacks": text.count("Traceback"),
                "log_bytes": len(text.encode()),
            }
        finally:
            st.stop()
    if ns.json:
        print(json.dumps(results, indent=2))
        return
    for name, r in results.items():
        print(f"{name:8s} " + "  ".join(f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
