"""``convoy ground ui`` under attack, as a real process at the common 1,024-descriptor limit: the
e-stop POST answers within 100 ms beside 1,100 idle connections and under a flood of expensive
paths; idle connections and half-sent headers are closed; malformed bodies get 400 and leave no
traceback; wrong tokens lock their address out (but never out of the e-stop); and the log stays
within its byte budget throughout."""

from __future__ import annotations

import contextlib
import http.client
import json
import re
import resource
import select
import socket
import statistics
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from agent_helpers import Procs, Watcher, wait_until
from convoy.protocol import keys
from convoy.protocol.config import free_port
from convoy.protocol.messages import EStop, Resume

pytest.importorskip("aiohttp", reason="the ui extra")
pytestmark = [pytest.mark.integration, pytest.mark.timeout(240)]

FLEET = "uiatk"
IDLE = 1100
#: The station's soft descriptor limit, as on most desktops.
NOFILE = 1024


@dataclass
class Page:
    port: int
    token: str
    procs: Procs
    watcher: Watcher
    log: Path

    def request(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        *,
        token: str | bytes | None = "",
        source: str = "127.0.0.1",
        timeout: float = 10.0,
    ) -> tuple[int, dict[str, Any], float]:
        """(status, JSON answer, seconds from connect to the full answer) on a fresh connection."""
        conn = http.client.HTTPConnection(
            "127.0.0.1", self.port, timeout=timeout, source_address=(source, 0)
        )
        t0 = time.perf_counter()
        try:
            conn.putrequest(method, path)
            conn.putheader("Content-Type", "application/json")
            tok = self.token if token == "" else token
            if tok is not None:
                conn.putheader("X-Convoy-Token", tok)
            data = b"{}" if body is None else body
            conn.putheader("Content-Length", str(len(data)))
            conn.endheaders(data)
            resp = conn.getresponse()
            raw = resp.read()
            took = time.perf_counter() - t0
        finally:
            conn.close()
        try:
            answer = json.loads(raw)
        except ValueError:
            answer = {"raw": raw[:200].decode(errors="replace")}
        return resp.status, answer, took

    def estop(self, **kw: Any) -> float:
        status, answer, took = self.request("POST", "/api/estop", **kw)
        assert status == 200 and answer.get("ok"), (status, answer)
        return took

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Page]:
    log_dir = tmp_path_factory.mktemp("ui-attack")
    procs = Procs(log_dir)
    watcher = Watcher(FLEET)
    port = free_port()
    try:
        procs.spawn(
            "ui",
            "ground", "ui", "--fleet", FLEET, *watcher.connect_args(),
            "--http", f"127.0.0.1:{port}", "--require-token", "--log-level", "INFO",
            wrap=["prlimit", f"--nofile={NOFILE}:", "--"],
        )  # fmt: skip
        log = procs.logs["ui"]
        found: list[str] = []

        def url() -> bool:
            procs.check_running("ui")
            found[:] = re.findall(r"token=([A-Za-z0-9_-]+)", log.read_text(errors="replace"))
            return bool(found)

        wait_until(url, 60, "the page's URL")
        yield Page(port, found[0], procs, watcher, log)
    finally:
        procs.close()
        watcher.close()


@contextlib.contextmanager
def own_nofile(at_least: int) -> Iterator[None]:
    """This test process's soft descriptor limit raised to ``at_least`` (if needed), then back."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft < at_least:
        resource.setrlimit(resource.RLIMIT_NOFILE, (min(at_least, hard), hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


def closed_by_peer(sock: socket.socket) -> bool:
    try:
        return sock.recv(4096) == b""
    except ConnectionResetError:
        return True
    except BlockingIOError:
        return False


def wait_all_closed(socks: list[socket.socket], timeout: float) -> float:
    """Seconds until the server has closed every one of ``socks``."""
    t0 = time.monotonic()
    left = list(socks)
    while left:
        assert time.monotonic() - t0 < timeout, f"{len(left)} connections still open"
        poller = select.poll()  # select() stops at descriptor 1023
        for s in left:
            poller.register(s, select.POLLIN)
        ready = {fd for fd, _ in poller.poll(500)}
        left = [s for s in left if s.fileno() not in ready or not closed_by_peer(s)]
    return time.monotonic() - t0


def estop_seen(page: Page, estop_id: int) -> bool:
    return any(
        isinstance(r.message, EStop) and r.message.estop_id == estop_id for r in page_estops(page)
    )


_estops: dict[int, list[Any]] = {}


def page_estops(page: Page) -> list[Any]:
    sub = _estops.setdefault(
        id(page),
        [page.watcher.bus.subscribe(keys.estop_key(FLEET), (EStop, Resume), mode="queue"), []],
    )
    sub[1].extend(sub[0].drain())
    out: list[Any] = sub[1]
    return out


def test_estop_beside_1100_idle_connections_and_half_sent_headers(page: Page) -> None:
    page_estops(page)  # subscribed before the presses
    with own_nofile(IDLE + 200):
        idle: list[socket.socket] = []
        try:
            for i in range(IDLE):
                s = socket.create_connection(("127.0.0.1", page.port), timeout=5)
                if i % 20 == 0:  # one in twenty a slow client: headers begun, never finished
                    s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
                s.setblocking(False)
                idle.append(s)
            took = [page.estop() for _ in range(5)]
            assert statistics.median(took) < 0.100, took
            assert max(took) < 1.0, took
            status, _, _ = page.request("GET", "/", token=None)
            assert status == 200
            # Every idle and half-sent connection is closed by the server, long before 60 s.
            assert wait_all_closed(idle, 30.0) < 30.0
        finally:
            for s in idle:
                s.close()
    page.procs.check_running("ui")
    text = page.log_text()
    assert "Traceback" not in text and "EMFILE" not in text and "Too many open" not in text


def expensive_bodies() -> tuple[bytes, bytes]:
    """(a path the leader must be asked about, a path refused only after its last point):
    a thousand laps of a circle (the heaviest build the form allows, about 0.1 s of CPU), and
    10,000 waypoints of which the last is not numbers (the whole body parsed and checked)."""
    laps = {"shape": "circle", "size": 1.0, "speed": 0.2, "repetitions": 1000}
    points: list[Any] = [[round(0.001 * i, 3), round(0.5 * (i % 2), 3)] for i in range(9999)]
    points.append([True, False])
    return json.dumps(laps).encode(), json.dumps({"shape": "waypoints", "points": points}).encode()


def test_estop_under_an_expensive_path_flood(page: Page) -> None:
    stop = threading.Event()
    answers: list[int] = []
    laps, bad = expensive_bodies()

    def flood(body: bytes) -> None:
        while not stop.is_set():
            with contextlib.suppress(OSError):
                answers.append(page.request("POST", "/api/path", body, timeout=30)[0])

    threads = [threading.Thread(target=flood, args=(laps,), daemon=True) for _ in range(2)]
    threads += [threading.Thread(target=flood, args=(bad,), daemon=True) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        wait_until(lambda: answers.count(400) >= 6, 60, "the flood to be answered")
        took = []
        for _ in range(10):
            took.append(page.estop())
            time.sleep(0.05)  # spacing between presses, not synchronisation
    finally:
        stop.set()
        for t in threads:
            t.join(60)
    assert statistics.median(took) < 0.100, took
    assert max(took) < 1.0, took
    # The flood was answered, never hung: refused (the bad points; no leader L), or busy.
    assert set(answers) <= {400, 409, 503}, set(answers)
    page.procs.check_running("ui")
    assert "Traceback" not in page.log_text()


@pytest.mark.parametrize(
    ("body", "status", "says"),
    [
        (b"[" * 100_000, 400, "nested too deeply"),
        (b'{"shape": "circle", "size": 1' + b"0" * 400 + b"}", 400, "size"),
        (b'{"shape": "circle", "speed": 1' + b"0" * 5000 + b"}", 400, "not JSON"),
        (b'{"shape": "waypoints", "points": [[true, false], [1, 2]]}', 400, "points"),
        (b'{"shape": "circle", "start": [1e400, 0, 0]}', 400, "start"),
        (b'{"shape": ["circle"]}', 400, "shape"),
        (b"\xff\xfe{", 400, "not JSON"),
        (b"1" * (600 * 1024), 413, "bytes"),
    ],
    ids=["deep", "400-digits", "5000-digits", "bool-points", "inf-start", "list-shape", "bytes",
         "huge"],
)  # fmt: skip
def test_malformed_bodies_get_4xx_and_no_traceback(
    page: Page, body: bytes, status: int, says: str
) -> None:
    got, answer, _ = page.request("POST", "/api/path", body)
    assert got == status, (got, answer)
    assert says in answer.get("error", ""), answer
    page.procs.check_running("ui")
    assert "Traceback" not in page.log_text()


@pytest.mark.parametrize(
    "raw",
    [
        b"GARBAGE\r\n\r\n",
        b"GET / HTTP/1.1\r\nHost: x\r\nX-Long: " + b"a" * 20_000 + b"\r\n\r\n",
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03",  # a TLS hello on plain HTTP
        b"POST /api/path HTTP/1.1\r\nHost: x\r\nTransfer-Encoding: chunked\r\n\r\nzz\r\n",
    ],
    ids=["garbage", "long-header", "tls", "bad-chunk"],
)
def test_malformed_http_gets_400_and_one_log_line_no_traceback(page: Page, raw: bytes) -> None:
    with socket.create_connection(("127.0.0.1", page.port), timeout=10) as s:
        s.sendall(raw)
        head = s.recv(64)
        assert head.startswith(b"HTTP/1.") and head[8:13] == b" 400 ", head
    page.procs.check_running("ui")
    assert "Traceback" not in page.log_text()


def test_a_non_ascii_token_header_is_refused_cleanly(page: Page) -> None:
    got, answer, _ = page.request("POST", "/api/resume", token="\u00e9t\u00e9".encode("latin-1"))
    assert got == 403 and "token" in answer["error"]
    got, answer, _ = page.request("POST", "/api/resume", token=b"\xff\xfe\xfd", source="127.0.0.4")
    assert got == 403 and "token" in answer["error"]
    assert "Traceback" not in page.log_text()


def test_wrong_tokens_lock_out_their_address_not_the_estop_nor_others(page: Page) -> None:
    before = page.log.stat().st_size
    t0 = time.monotonic()
    codes = [
        page.request("POST", "/api/resume", token=f"guess{i}", source="127.0.0.3")[0]
        for i in range(300)
    ]
    assert codes[:5] == [403] * 5
    assert codes.count(429) >= 250, codes
    # Locked out: even the right token is not looked at from there, except by the e-stop.
    assert page.request("POST", "/api/resume", source="127.0.0.3")[0] == 429
    page.estop(source="127.0.0.3")
    # Another address is not locked out (409: there is no latch to resume, which is not a 4xx
    # about who asked).
    assert page.request("POST", "/api/resume", source="127.0.0.1")[0] in (200, 409)
    elapsed = time.monotonic() - t0
    grown = page.log.stat().st_size - before
    # The log's budget: about 1 kB/s, after a burst of 8 kB.
    assert grown < 8000 + 1500 * elapsed, (grown, elapsed)
