"""``convoy ground ui``: the paper's GUI in a browser, served by the ground station.

The station (:func:`convoy.agents.nodes.ground.cmd_run`) runs as ever; this module adds a small
aiohttp server on its own thread and event loop, serving one page (``ui_static/``, vendored: no
CDN) and pushing live state over a WebSocket. Threads and who owns what::

    station loop (main thread)          web thread (asyncio)
    --------------------------          --------------------
    GroundStation.poll()  ->  UiState.on_message (listener: trails, plots, table rows)
    run_pending(): queued paths         GET /, /static/*, WS /ws (snapshots at 10 Hz)
      -> Operator.send_path (ack wait)  POST /api/path  -> validate, queue, await the result
                                        POST /api/estop -> Operator.estop, at once
                                        POST /api/resume -> Operator.resume, at once

E-stop and resume never queue behind a path send (which can wait seconds for an ack): they publish
from the web thread, through their own single-thread executor. Resume names the latches the live
robots reported in their last statuses (:meth:`Operator.latches`, computed on the
station's thread); a latch reported after that look stays in force.

Safety of a control page. Bound to loopback by default. Any other address (or ``--require-token``)
requires a random token, printed at start in the page's URL as Jupyter does, on every command and
on the WebSocket. Every command must be a JSON POST; a request whose ``Origin`` is not this server,
or whose ``Host`` is not an address of it (DNS rebinding), is refused with 403. Nothing a browser
does or fails to do moves a robot: there is no session and no heartbeat, so a dropped page changes
nothing; the robots' own command time-to-live and the agents' staleness checks are what stop them.
"""

from __future__ import annotations

import collections
import concurrent.futures
import contextlib
import ipaddress
import itertools
import json
import logging
import math
import queue
import re
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from importlib import resources
from typing import TYPE_CHECKING, Any, cast

from convoy.agents.core.metrics import leader_minus, tracking_error
from convoy.agents.runtime.operator import Operator
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import CONTROLLERS, SHAPES, Path, Pose

if TYPE_CHECKING:
    import asyncio

    from convoy.agents.nodes.ground import GroundStation

__all__ = ["UiOptions", "UiServer", "UiState", "parse_http", "start_ui"]

log = logging.getLogger("convoy.ui")

DEFAULT_HTTP = "127.0.0.1:8080"
#: Points kept per robot and series: 10 Hz for 10 minutes.
MAX_POINTS = 6000
#: Robot-clock spacing (s) of the kept samples (the page does not need 50 Hz).
SAMPLE_DT = 0.1
#: Push period (s) of the WebSocket snapshots.
PUSH_DT = 0.1
#: Rows and latches are recomputed at most this often (s), on the station's thread.
TABLE_DT = 0.2
#: Largest request body accepted (bytes): a 10,000-point waypoint path is about 200 kB.
MAX_BODY = 512 * 1024
#: Most waypoints a page's path may have.
MAX_FORM_POINTS = 10_000
#: Largest magnitude of a number in the form (m, m/s, rad): far beyond any robot, within a float.
MAX_FORM_NUMBER = 1e6
#: Connections kept open at most (fewer under a low descriptor limit: :func:`connection_cap`).
MAX_CONNECTIONS = 256
#: Below this many connections the page refuses to start (descriptor limit under 4x this).
MIN_CONNECTIONS = 8
#: A connection with no request in a handler for this long (s) is closed: idle keep-alives and
#: half-sent headers alike.
IDLE_TIMEOUT = 5.0
#: How often (s) idle connections are looked for.
SWEEP_DT = 0.5
#: A request body must arrive within this (s).
BODY_TIMEOUT = 5.0
#: A WebSocket frame must be taken by the page within this (s), or the page is dropped.
SEND_TIMEOUT = 5.0
#: Path requests being read, checked or sent at once; more are answered 503 at once.
MAX_PATH_REQUESTS = 4
#: Share of one CPU the checking of paths may take (their JSON parse and build, measured on the
#: worker thread), and the most CPU seconds it may take at once: past that, paths get 503
#: unread until the budget refills, so a flood of expensive paths costs the station a bounded
#: share of its time, and cheap requests are never held back by it.
PATH_CPU_SHARE = 0.05
PATH_CPU_BURST = 0.25
#: Pages (WebSockets) open at once.
MAX_PAGES = 16
#: Header lines a request may have.
MAX_HEADERS = 64
#: The listening socket's accept queue.
BACKLOG = 128
#: Wrong tokens an address may send in a burst, and how many a second it earns back.
TOKEN_BURST = 10
TOKEN_REFILL = 0.5
#: Addresses whose wrong tokens are remembered (the oldest forgotten first).
MAX_TRACKED_CLIENTS = 4096
#: Robots the page keeps series for (the first ones seen; the status table is the station's).
MAX_ROBOTS = 64
#: Series rows one snapshot carries at most: a new page catches up on the history over several
#: pushes instead of in one frame of megabytes.
MAX_SNAPSHOT_ROWS = 5000
#: Leaders whose reference the page draws (the page's own leader always among them).
MAX_REFS = 8
#: Waypoints of a reference sent for drawing at most (a long path's are thinned evenly).
MAX_REF_WAYPOINTS = 200
#: A page is sent the references at most this often (s), however often paths change.
REF_PUSH_DT = 1.0


def parse_http(text: str) -> tuple[str, int]:
    """'HOST:PORT' (IPv6 in brackets) -> (host, port); ConfigError naming --http otherwise."""
    host, sep, port_s = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port_s.isdigit() or not 0 <= int(port_s) <= 65535:
        raise ConfigError(f"--http expects HOST:PORT (e.g. {DEFAULT_HTTP}), got {text!r}")
    return host, int(port_s)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True, kw_only=True)
class UiOptions:
    """The web page's options.

    Attributes:
        http: where it listens, ``HOST:PORT`` (port 0 picks a free one).
        leader: the leader it sends paths to.
        require_token: require the token on loopback too (any other address always does).
    """

    http: str = DEFAULT_HTTP
    leader: str = "L"
    require_token: bool = False


# -- live state, fed by the station ---------------------------------------------------------------
@dataclass
class _Series:
    """A bounded, append-only series with absolute indices, so each client asks for what is new."""

    rows: deque[list[float]] = field(default_factory=lambda: deque(maxlen=MAX_POINTS))
    total: int = 0
    last_t: float = -math.inf

    def add(self, t: float, row: list[float]) -> None:
        self.rows.append(row)
        self.total += 1
        self.last_t = t

    def since(self, index: int, limit: int) -> tuple[int, list[list[float]]]:
        """(the index after the rows returned, at most ``limit`` rows from ``index`` on)."""
        first = self.total - len(self.rows)
        start = max(index, first)
        rows = list(itertools.islice(self.rows, start - first, start - first + limit))
        return start + len(rows), rows


#: A follower's status detail opens with its measured spacing beside the desired one
#: (``spacing 0.301 m (desired 0.300); ...``, FollowerLogic) when a relative sensor is on.
_SPACING = re.compile(r"^spacing (-?\d+(?:\.\d+)?) m \(desired (\d+(?:\.\d+)?)\)")


def spacing_of(detail: str) -> tuple[float, float] | None:
    """(measured, desired) spacing in m from a follower's status detail, or None without one."""
    m = _SPACING.match(detail or "")
    return (float(m.group(1)), float(m.group(2))) if m else None


def with_spacing(row: dict[str, Any]) -> dict[str, Any]:
    """A status row with ``spacing_m`` and ``desired_spacing_m`` (None when not reported)."""
    sp = spacing_of(str(row.get("detail") or ""))
    return {**row, "spacing_m": sp[0] if sp else None, "desired_spacing_m": sp[1] if sp else None}


def _r(v: float, nd: int = 4) -> float:
    return round(v, nd)


class UiState:
    """What the page shows, kept by a station listener: thread-safe snapshots for the web thread.

    Series per robot, sampled every :data:`SAMPLE_DT` s of robot time: ``pose`` and ``truth``
    [t, x, y, theta]; ``err`` [t, |pose - ref|] (the tracking error, against the reference of the
    same step); ``diff`` [t, dx, dy, dtheta], the leader's pose minus this follower's (the paper's
    figures 4-6; the leader is the head of the follower's chain). The table rows and the
    outstanding latches come from the operator client (:meth:`Operator.status_table`,
    :meth:`Operator.latches`).
    """

    def __init__(self, station: GroundStation, leader: str) -> None:
        self.station = station
        self.leader = leader
        self._lock = threading.Lock()
        self._series: dict[str, dict[str, _Series]] = {}
        self._last: dict[str, dict[str, Pose]] = {}
        self._follows: dict[str, str | None] = {}
        self._awaiting_ref: dict[str, dict[int, tuple[float, float, float]]] = {}
        self._rows: list[dict[str, Any]] = []
        self._latches: tuple[int, ...] = ()
        self.table_at = 0.0
        self._refs: dict[str, dict[str, Any]] = {}
        self._ref_version = 0
        self._events: deque[str] = deque(maxlen=20)
        self._notice = ""
        self._robots: set[str] = set()
        #: Messages about robots beyond the first :data:`MAX_ROBOTS`, not shown.
        self.ignored = 0

    def _admit(self, rid: str) -> bool:
        if rid in self._robots:
            return True
        if len(self._robots) >= MAX_ROBOTS:
            self.ignored += 1
            return False
        self._robots.add(rid)
        return True

    # listener interface (station thread) ------------------------------------------------------
    def on_message(self, stream: str, rid: str, rec: Any) -> None:
        msg = rec.message
        if stream not in ("path", "status", "pose", "truth", "ref") or not self._admit(rid):
            pass
        elif stream == "path":
            self.set_reference(rid, msg)
        elif stream == "status":
            self._follows[rid] = msg.follows if msg.role == "follower" else None
        elif stream in ("pose", "truth", "ref"):
            self._on_pose(stream, rid, msg)
        now = time.monotonic()
        if now - self.table_at >= TABLE_DT:
            self.refresh_table()

    def on_event(self, kind: str, msg: Any) -> None:
        with self._lock:
            self._events.append(f"{time.strftime('%H:%M:%S')} {kind} ({msg.header.source})")

    def refresh_table(self) -> None:
        """Recompute the status rows and latches (call on the station's thread)."""
        op = Operator.of(self.station)
        rows = [with_spacing(r) for r in op.status_table()]
        latches = tuple(sorted(op.latches()))
        with self._lock:
            self._rows, self._latches = rows, latches
            self.table_at = time.monotonic()

    def _chain_head(self, rid: str) -> str | None:
        seen = {rid}
        cur = self._follows.get(rid)
        while cur is not None and self._follows.get(cur) is not None and cur not in seen:
            seen.add(cur)
            cur = self._follows.get(cur)
        return cur

    def _on_pose(self, stream: str, rid: str, p: Pose) -> None:
        last = self._last.setdefault(rid, {})
        last[stream] = p
        # A kept pose waits for the reference of its own step, which a poll may deliver after it.
        waiting = self._awaiting_ref.setdefault(rid, {})
        if stream == "ref":
            kept = waiting.pop(p.step, None)
            if kept is not None:
                with self._lock:
                    e = tracking_error((kept[1], kept[2]), (p.x, p.y))
                    self._series[rid].setdefault("err", _Series()).add(
                        kept[0], [_r(kept[0], 3), _r(e, 5)]
                    )
            return
        with self._lock:
            series = self._series.setdefault(rid, {})
            s = series.setdefault(stream, _Series())
            t = p.robot_time
            if t < s.last_t:  # a restarted robot clock: start its trail afresh
                s.last_t = -math.inf
            if t - s.last_t < SAMPLE_DT - 1e-6:  # tolerant of float steps of the robot clock
                return
            s.add(t, [_r(t, 3), _r(p.x), _r(p.y), _r(p.theta)])
            if stream != "pose":
                return
            ref = last.get("ref")
            if ref is not None and ref.step == p.step:
                e = tracking_error((p.x, p.y), (ref.x, ref.y))
                series.setdefault("err", _Series()).add(t, [_r(t, 3), _r(e, 5)])
            else:
                waiting[p.step] = (t, p.x, p.y)
                while len(waiting) > 64:
                    del waiting[next(iter(waiting))]
            head = self._chain_head(rid)
            lead = self._last.get(head, {}).get("pose") if head else None
            if lead is not None:
                # Paired with the head's newest pose, not by step: robots on hosts of their own
                # count their steps apart.
                dx, dy, dth = leader_minus((lead.x, lead.y, lead.theta), (p.x, p.y, p.theta))
                series.setdefault("diff", _Series()).add(t, [_r(t, 3), _r(dx), _r(dy), _r(dth)])

    # from either thread -------------------------------------------------------------------------
    def set_reference(self, leader: str, path: Path) -> None:
        """The polyline the page draws for a leader's path (nothing when it is infeasible)."""
        from convoy.agents.core.trajectories import trajectory_from_path

        try:
            traj = trajectory_from_path(path, self.station.spec)
        except ConvoyError:
            return
        pts = [[_r(float(x)), _r(float(y))] for x, y in traj.points(600)]
        wps = path.points
        if len(wps) > MAX_REF_WAYPOINTS:
            step = math.ceil(len(wps) / MAX_REF_WAYPOINTS)
            wps = (*wps[::step][: MAX_REF_WAYPOINTS - 1], wps[-1])
        with self._lock:
            if self._refs.get(leader, {}).get("path_id") == path.path_id:
                return
            self._ref_version += 1
            self._refs.pop(leader, None)  # re-inserted last: the most recently changed
            self._refs[leader] = {
                "path_id": path.path_id,
                "shape": path.shape,
                "controller": path.controller,
                "points": pts,
                "waypoints": [[_r(x), _r(y)] for x, y in wps],
            }
            while len(self._refs) > MAX_REFS:
                oldest = next(k for k in self._refs if k != self.leader)
                del self._refs[oldest]

    def notice(self, text: str) -> None:
        with self._lock:
            self._events.append(f"{time.strftime('%H:%M:%S')} {text}")

    def latches(self) -> tuple[int, ...]:
        with self._lock:
            return self._latches

    def snapshot(
        self, cursor: dict[str, int], ref_version: int, refs: bool = True
    ) -> tuple[dict[str, Any], int]:
        """What is new since ``cursor`` (series key -> index; updated in place), at most
        :data:`MAX_SNAPSHOT_ROWS` rows (the rest comes in the next ones), and, when ``refs``,
        the reference polylines if their version moved past ``ref_version``."""
        with self._lock:
            series: dict[str, dict[str, list[list[float]]]] = {}
            budget = MAX_SNAPSHOT_ROWS
            for rid, by in self._series.items():
                for name, s in by.items():
                    if budget <= 0:
                        break
                    key = f"{rid}/{name}"
                    cursor[key], rows = s.since(cursor.get(key, 0), budget)
                    budget -= len(rows)
                    if rows:
                        series.setdefault(rid, {})[name] = rows
            out: dict[str, Any] = {
                "robots": self._rows,
                "latches": list(self._latches),
                "series": series,
                "events": list(self._events),
                "leader": self.leader,
                "fleet": self.station.fleet,
            }
            if not refs:
                return out, ref_version
            if self._ref_version != ref_version:
                out["refs"] = dict(self._refs)
            return out, self._ref_version


# -- commands ---------------------------------------------------------------------------------
def parse_json_body(body: bytes) -> Any:
    """A request body as JSON; ConfigError (a 400) for anything that is not, nested too deeply
    included, so no malformed body reaches a traceback."""
    try:
        return json.loads(body)
    except RecursionError:
        raise ConfigError("the request body is JSON nested too deeply") from None
    except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError, or a 5,000-digit number
        raise ConfigError(f"the request body is not JSON: {exc}") from None


def _number(v: Any) -> float | None:
    """``v`` as a float when it is a JSON number (not a boolean) within :data:`MAX_FORM_NUMBER`."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    if isinstance(v, int) and abs(v) > MAX_FORM_NUMBER:  # float() of a 400-digit int overflows
        return None
    f = float(v)
    return f if math.isfinite(f) and abs(f) <= MAX_FORM_NUMBER else None


def path_from_form(form: dict[str, Any], spec: Any) -> Path:
    """A validated Path from the page's form; ConfigError/InfeasibleError say what is wrong."""
    from convoy.agents.core.trajectories import trajectory_from_path

    if not isinstance(form, dict):
        raise ConfigError("the request body must be a JSON object")
    shape = form.get("shape")
    if not isinstance(shape, str) or shape not in SHAPES:
        raise ConfigError(f"shape must be one of {', '.join(SHAPES)}, got {_short(shape)}")
    controller = form.get("controller") or None
    if controller is not None and (
        not isinstance(controller, str) or controller not in CONTROLLERS
    ):
        raise ConfigError(
            f"controller must be one of {', '.join(CONTROLLERS)}, got {_short(controller)}"
        )

    def num(name: str, default: float) -> float:
        v = _number(form.get(name, default))
        if v is None:
            raise ConfigError(
                f"{name} must be a finite number within +-{MAX_FORM_NUMBER:g}, "
                f"got {_short(form.get(name))}"
            )
        return v

    reps = form.get("repetitions", 1)
    if isinstance(reps, bool) or not isinstance(reps, int) or not 1 <= reps <= 1000:
        raise ConfigError(f"repetitions must be an integer in 1..1000, got {_short(reps)}")
    raw = form.get("points") or []
    if not isinstance(raw, list) or len(raw) > MAX_FORM_POINTS:
        raise ConfigError(f"points must be a list of at most {MAX_FORM_POINTS} [x, y] numbers")
    points: list[tuple[float, float]] = []
    for p in raw:
        xy = [_number(c) for c in p] if isinstance(p, list) and len(p) == 2 else [None]
        if None in xy:
            raise ConfigError(
                f"points must be a list of [x, y] numbers (m, within +-{MAX_FORM_NUMBER:g}), "
                f"got {_short(p)}"
            )
        points.append((float(xy[0] or 0.0), float(xy[1] or 0.0)))
    start = form.get("start")
    sx, sy, sth = 0.0, 0.0, math.pi / 2
    if start is not None:
        pose = [_number(c) for c in start] if isinstance(start, list) and len(start) == 3 else []
        if len(pose) != 3 or None in pose:
            raise ConfigError("start must be [x, y, theta] numbers (m, m, rad)")
        sx, sy, sth = (float(c or 0.0) for c in pose)
    try:
        path = Path(
            path_id=time.time_ns() // 1000,
            shape=shape,
            size=num("size", 0.0 if shape == "waypoints" else 1.0),
            speed=num("speed", 0.2),
            repetitions=reps,
            points=tuple(points) if shape == "waypoints" else (),
            controller=controller,
            start_x=sx,
            start_y=sy,
            start_theta=sth,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    trajectory_from_path(path, spec)  # an infeasible path is refused here, with its limit
    return path


def _short(v: Any) -> str:
    """A form value for an error message, cut short (a refusal must not echo a megabyte)."""
    import reprlib

    return reprlib.repr(v)


@dataclass
class _Pending:
    path: Path
    leader: str
    done: concurrent.futures.Future[dict[str, Any]]


def connection_cap(soft_limit: int) -> int:
    """Connections the page keeps open at most, for a soft descriptor limit: a quarter of it, so
    that zenoh, the station and a flood's half-accepted sockets never take the last descriptor
    (and accept() never fails with EMFILE), and at most :data:`MAX_CONNECTIONS`."""
    return max(0, min(MAX_CONNECTIONS, soft_limit // 4))


def _descriptor_limit() -> int:
    import resource

    soft, _hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    return 1 << 20 if soft == resource.RLIM_INFINITY else int(soft)


class _Conn:
    """One accepted connection: the aiohttp protocol behind it, and whether a handler holds it.

    aiohttp has no limit on connections and no timeout for headers, so every connection passes
    through this wrapper: the server counts them, evicts the one longest silent when full, and
    closes any that has not brought a request into a handler for :data:`IDLE_TIMEOUT` s (an
    idle keep-alive and a half-sent header alike, however slowly its bytes trickle in)."""

    def __init__(self, server: UiServer, inner: Any) -> None:
        self.server = server
        self.inner = inner
        self.transport: Any = None
        self.busy = 0
        #: Since when no handler has held it (its connect, or its last answer): the idle clock.
        self.since = time.monotonic()
        #: When bytes last came: a press on an old keep-alive connection is not the one evicted.
        self.active = self.since

    def connection_made(self, transport: Any) -> None:
        self.transport = transport
        admitted = self.server._admit(self)
        self.inner.connection_made(transport)
        if not admitted:
            transport.abort()

    def data_received(self, data: bytes) -> None:
        self.active = time.monotonic()
        self.inner.data_received(data)

    def eof_received(self) -> bool | None:
        result: bool | None = self.inner.eof_received()
        return result

    def connection_lost(self, exc: BaseException | None) -> None:
        self.server._conns.pop(self.transport, None)
        self.inner.connection_lost(exc)

    def pause_writing(self) -> None:
        self.inner.pause_writing()

    def resume_writing(self) -> None:
        self.inner.resume_writing()


class _FailedTokens:
    """Wrong tokens per client address: a bucket of :data:`TOKEN_BURST` tries refilled at
    :data:`TOKEN_REFILL` a second; an empty bucket locks the address out until it refills."""

    def __init__(self) -> None:
        self._by: collections.OrderedDict[str, tuple[float, float]] = collections.OrderedDict()

    def _level(self, client: str, now: float) -> float:
        tries, at = self._by.get(client, (float(TOKEN_BURST), now))
        return min(float(TOKEN_BURST), tries + (now - at) * TOKEN_REFILL)

    def locked(self, client: str) -> bool:
        return client in self._by and self._level(client, time.monotonic()) < 1.0

    def failed(self, client: str) -> None:
        now = time.monotonic()
        left = max(0.0, self._level(client, now) - 1.0)
        self._by[client] = (left, now)
        self._by.move_to_end(client)
        while len(self._by) > MAX_TRACKED_CLIENTS:
            self._by.popitem(last=False)


class UiServer:
    """The web page's server; :meth:`run_pending` runs queued path sends on the station's thread.

    What no request can do to an e-stop (docs/ui.md, "Under load"): connections are bounded
    (:func:`connection_cap`, the longest-idle one evicted for a newcomer) and closed when idle or
    slow; a path's JSON parse and build run on a worker thread, one at a time, with at most
    :data:`MAX_PATH_REQUESTS` in flight (more get 503 before their body is read); each page's
    snapshots are built off the event loop; e-stop and resume read no body and publish from a
    thread of their own. Wrong tokens lock their address out for a while (429), except from the
    e-stop, which always checks the token: a neighbour on the same address must not be able to
    take the stop button away by guessing.
    """

    def __init__(self, station: GroundStation, opts: UiOptions) -> None:
        import secrets

        self.station = station
        self.host, self.port = parse_http(opts.http)
        self.leader = keys.validate_id(opts.leader, "--leader")
        self.wait = 5.0
        self.token: str | None = (
            secrets.token_urlsafe(24)
            if (opts.require_token or not is_loopback(self.host))
            else None
        )
        self.descriptor_limit = _descriptor_limit()
        self.max_connections = connection_cap(self.descriptor_limit)
        if self.max_connections < MIN_CONNECTIONS:
            raise ConfigError(
                f"--http: the descriptor limit (ulimit -n) is {self.descriptor_limit}; the page "
                f"needs at least {4 * MIN_CONNECTIONS} to keep its e-stop reachable"
            )
        self.state = UiState(station, self.leader)
        station.listeners.append(self.state)
        self._pending: queue.Queue[_Pending] = queue.Queue(maxsize=MAX_PATH_REQUESTS)
        # Its e-stop publisher is declared now, not at the first press: a fresh COMMAND
        # publisher waits to match its subscribers.
        self.operator = Operator.of(
            station, publisher=station.bus.publisher(keys.estop_key(station.fleet))
        )
        # One thread each, so a stop never waits behind anything else the page asked for.
        self._stop_pool = concurrent.futures.ThreadPoolExecutor(1, "convoy-ui-estop")
        self._work_pool = concurrent.futures.ThreadPoolExecutor(1, "convoy-ui-work")
        self._push_pool = concurrent.futures.ThreadPoolExecutor(1, "convoy-ui-push")
        self._conns: dict[Any, _Conn] = {}
        self._paths_in_flight = 0
        self._path_cpu, self._path_cpu_at = PATH_CPU_BURST, time.monotonic()
        self._pages = 0
        self._failed = _FailedTokens()
        #: Connections closed to make room, closed idle or slow, refused (all busy): for tests.
        self.counts: collections.Counter[str] = collections.Counter()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: Any = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._closing: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._serve, name="convoy-ui", daemon=True)
        self.url = ""

    # station thread -------------------------------------------------------------------------
    def run_pending(self) -> None:
        if time.monotonic() - self.state.table_at >= TABLE_DT:
            self.state.refresh_table()  # also when no robot speaks: the table shows them gone
        while True:
            try:
                job = self._pending.get_nowait()
            except queue.Empty:
                return
            try:
                self.operator.send_path(job.leader, job.path, wait=self.wait)
                self.state.set_reference(job.leader, job.path)
                self.state.notice(f"path {job.path.path_id} accepted by {job.leader}")
                job.done.set_result({"ok": True, "path_id": job.path.path_id})
            except ConvoyError as exc:
                self.state.notice(f"path refused: {exc}")
                job.done.set_result({"ok": False, "error": str(exc)})
            except Exception as exc:
                log.exception("path send failed")
                job.done.set_result({"ok": False, "error": f"internal error: {exc}"})

    # lifecycle --------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()
        self._ready.wait(30.0)
        if self._error is not None:
            raise ConfigError(f"--http {self.host}:{self.port}: {self._error}") from self._error
        if not self.url:
            raise ConfigError(f"--http {self.host}:{self.port}: the web server did not start")

    def close(self) -> None:
        loop, closing = self._loop, self._closing
        if loop is not None and closing is not None and loop.is_running():
            loop.call_soon_threadsafe(closing.set)
        self._thread.join(10.0)
        for pool in (self._stop_pool, self._work_pool, self._push_pool):
            pool.shutdown(wait=False, cancel_futures=True)

    def _serve(self) -> None:
        import asyncio

        try:
            asyncio.run(self._main())
        except BaseException as exc:
            self._error = exc
            self._ready.set()

    async def _main(self) -> None:
        import asyncio

        from aiohttp import web

        self._loop = asyncio.get_running_loop()
        self._closing = asyncio.Event()
        app = web.Application(middlewares=[self._guard], client_max_size=MAX_BODY)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{name}", self._static)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/favicon.ico", self._no_icon)
        app.router.add_post("/api/path", self._path)
        app.router.add_post("/api/estop", self._estop)
        app.router.add_post("/api/resume", self._resume)
        from convoy.agents.runtime.ratelog import OneLineFilter

        # aiohttp logs each malformed request it is sent with a traceback: one line will do.
        http_log = logging.getLogger("convoy.ui.http")
        if not any(isinstance(f, OneLineFilter) for f in http_log.filters):
            http_log.addFilter(OneLineFilter())
        self._runner = web.AppRunner(
            app,
            logger=http_log,
            access_log=None,
            handle_signals=False,
            keepalive_timeout=IDLE_TIMEOUT,
            max_headers=MAX_HEADERS,
            lingering_time=1.0,
        )
        await self._runner.setup()
        factory = self._runner.server
        assert factory is not None
        # _Conn quacks as a protocol; it cannot subclass one without importing asyncio here.
        server = await self._loop.create_server(
            lambda: cast("asyncio.Protocol", _Conn(self, factory())),
            self.host,
            self.port,
            backlog=BACKLOG,
        )
        # Port 0 asks the kernel for a free port: read back the one it gave.
        if server.sockets:
            self.port = server.sockets[0].getsockname()[1]
        sweeper = asyncio.ensure_future(self._sweep())
        host = f"[{self.host}]" if ":" in self.host else self.host
        self.url = f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")
        log.info(
            "page: at most %d connections (descriptor limit %d)",
            self.max_connections,
            self.descriptor_limit,
        )
        self._ready.set()
        await self._closing.wait()
        sweeper.cancel()
        server.close()
        for conn in list(self._conns.values()):
            conn.transport.abort()
        await self._runner.cleanup()

    # connections ------------------------------------------------------------------------------
    def _admit(self, conn: _Conn) -> bool:
        """Count ``conn`` in; at the cap, the longest-idle connection makes room for it, and when
        every one is inside a handler the newcomer is refused (False)."""
        if len(self._conns) >= self.max_connections:
            idle = [c for c in self._conns.values() if not c.busy]
            if not idle:
                self.counts["refused"] += 1
                log.warning("page: %d connections, all busy: a new one refused", len(self._conns))
                return False
            victim = min(idle, key=lambda c: c.active)
            self._conns.pop(victim.transport, None)
            victim.transport.abort()
            self.counts["evicted"] += 1
            if self.counts["evicted"] % 1000 == 1:
                log.warning(
                    "page: at its %d connections, closing the longest idle for each new one "
                    "(%d so far)",
                    self.max_connections,
                    self.counts["evicted"],
                )
        self._conns[conn.transport] = conn
        return True

    async def _sweep(self) -> None:
        import asyncio

        while True:
            await asyncio.sleep(SWEEP_DT)
            cutoff = time.monotonic() - IDLE_TIMEOUT
            for conn in [c for c in self._conns.values() if not c.busy and c.since < cutoff]:
                self._conns.pop(conn.transport, None)
                conn.transport.abort()
                self.counts["idle_closed"] += 1

    # request guard ----------------------------------------------------------------------------
    def _hosts(self) -> set[str]:
        port = str(self.port)
        names = {self.host, "localhost", "127.0.0.1", "::1", "[::1]"}
        if not is_loopback(self.host):
            names = {self.host}
        return {f"{n}:{port}" for n in names} | {f"[{self.host}]:{port}"}

    def _check(self, request: Any) -> tuple[int, str] | None:
        """(HTTP status, why) when a request must be refused; None when it may proceed."""
        import hmac
        from urllib.parse import urlsplit

        wildcard = self.host in ("0.0.0.0", "::")
        host = request.headers.get("Host", "")
        if not wildcard and host not in self._hosts():
            return 403, f"Host {host!r} is not this server"
        origin = request.headers.get("Origin")
        if origin is not None:
            try:
                o = urlsplit(origin)
                netloc = o.netloc
            except ValueError:
                return 403, f"cross-origin request from {origin!r} refused"
            if o.scheme != "http" or netloc != host:
                return 403, f"cross-origin request from {origin!r} refused"
        if request.path.startswith("/api/") or request.path == "/ws":
            if request.path.startswith("/api/") and request.content_type != "application/json":
                return 403, "commands must be JSON (Content-Type: application/json)"
            if self.token is not None:
                client = request.remote or "?"
                if request.path != "/api/estop" and self._failed.locked(client):
                    return 429, "too many wrong tokens from this address: try again later"
                given = request.headers.get("X-Convoy-Token") or request.query.get("token", "")
                if not given.isascii() or not hmac.compare_digest(
                    given.encode("ascii"), self.token.encode("ascii")
                ):
                    self._failed.failed(client)
                    return 403, "missing or wrong token (see the URL printed at start)"
        return None

    def _refusal(self, request: Any) -> str | None:
        """Why a request must be refused (None: it may proceed)."""
        check = self._check(request)
        return None if check is None else check[1]

    async def _guard_impl(self, request: Any, handler: Any) -> Any:
        from aiohttp import web

        conn = self._conns.get(request.transport)
        if conn is not None:
            conn.busy += 1
        try:
            check = self._check(request)
            if check is not None:
                status, why = check
                # Logged and shown through the rate limit; a locked-out flood is not shown.
                log.warning("refused %s %s: %s", request.method, request.path, why)
                if status != 429:
                    self.state.notice(f"refused {request.method} {request.path}: {why}")
                return web.json_response({"ok": False, "error": why}, status=status)
            try:
                resp = await handler(request)
            except web.HTTPException:
                raise
            except Exception:
                log.exception("page: %s %s failed", request.method, request.path)
                return web.json_response({"ok": False, "error": "internal error"}, status=500)
            resp.headers.setdefault("Cache-Control", "no-store")
            resp.headers.setdefault("X-Frame-Options", "DENY")
            resp.headers.setdefault("X-Content-Type-Options", "nosniff")
            return resp
        finally:
            if conn is not None:
                conn.busy -= 1
                conn.since = time.monotonic()

    @property
    def _guard(self) -> Any:
        from aiohttp import web

        @web.middleware
        async def guard(request: Any, handler: Any) -> Any:
            return await self._guard_impl(request, handler)

        return guard

    # handlers ---------------------------------------------------------------------------------
    async def _index(self, request: Any) -> Any:
        return self._file("index.html", "text/html")

    async def _no_icon(self, request: Any) -> Any:
        from aiohttp import web

        return web.Response(status=204)

    async def _static(self, request: Any) -> Any:
        from aiohttp import web

        name = request.match_info["name"]
        types = {".js": "text/javascript", ".css": "text/css", ".txt": "text/plain"}
        ext = name[name.rfind(".") :] if "." in name else ""
        if ext not in types or "/" in name or name.startswith("."):
            raise web.HTTPNotFound()
        return self._file(name, types[ext])

    def _file(self, name: str, content_type: str) -> Any:
        from aiohttp import web

        res = resources.files("convoy.agents.nodes").joinpath("ui_static", name)
        if not res.is_file():
            raise web.HTTPNotFound()
        return web.Response(body=res.read_bytes(), content_type=content_type, charset="utf-8")

    def _parse_path(self, body: bytes, spent: list[float]) -> Path:
        """The worker thread's part of a path request: JSON, then the form, then the build
        (its CPU seconds appended to ``spent``)."""
        t0 = time.thread_time()
        try:
            return path_from_form(parse_json_body(body), self.station.spec)
        finally:
            spent.append(time.thread_time() - t0)

    async def _path(self, request: Any) -> Any:
        import asyncio

        from aiohttp import web

        def answer(status: int, error: str) -> Any:
            return web.json_response({"ok": False, "error": error}, status=status)

        if self._paths_in_flight >= MAX_PATH_REQUESTS:
            return answer(503, "busy: paths being checked or sent; try again")
        now = time.monotonic()
        elapsed, self._path_cpu_at = now - self._path_cpu_at, now
        self._path_cpu = min(PATH_CPU_BURST, self._path_cpu + elapsed * PATH_CPU_SHARE)
        if self._path_cpu <= 0:
            return answer(503, "busy: checking paths takes too much of the station; try again")
        self._paths_in_flight += 1
        try:
            try:
                body = await asyncio.wait_for(request.read(), BODY_TIMEOUT)
            except TimeoutError:
                return answer(408, f"the request body did not arrive within {BODY_TIMEOUT:g} s")
            except web.HTTPRequestEntityTooLarge:
                return answer(413, f"the request body is over {MAX_BODY} bytes")
            loop = asyncio.get_running_loop()
            spent: list[float] = []
            try:
                path = await loop.run_in_executor(self._work_pool, self._parse_path, body, spent)
            except ConvoyError as exc:
                return answer(400, str(exc))
            finally:
                self._path_cpu -= sum(spent)
            job = _Pending(path, self.leader, concurrent.futures.Future())
            try:
                self._pending.put_nowait(job)
            except queue.Full:
                return answer(503, "busy: paths queued")
            self.station.bus.wakeup.set()
            result = await asyncio.wrap_future(job.done)
            return web.json_response(result, status=200 if result["ok"] else 409)
        finally:
            self._paths_in_flight -= 1

    async def _estop(self, request: Any) -> Any:
        import asyncio

        from aiohttp import web

        loop = asyncio.get_running_loop()
        msg = await loop.run_in_executor(self._stop_pool, self.operator.estop, "web page")
        self.state.notice(f"E-STOP {msg.estop_id} sent")
        return web.json_response({"ok": True, "estop_id": msg.estop_id})

    async def _resume(self, request: Any) -> Any:
        import asyncio

        from aiohttp import web

        ids = self.state.latches()
        if not ids:
            return web.json_response(
                {"ok": False, "error": "nothing to resume: no live robot reports a latch"},
                status=409,
            )
        loop = asyncio.get_running_loop()
        await loop.run_in_executor(self._stop_pool, self.operator.resume, ids, "web page")
        self.state.notice(f"RESUME sent, clears {len(ids)} latch(es)")
        return web.json_response({"ok": True, "clears": list(ids)})

    def _snapshot_text(
        self, cursor: dict[str, int], version: int, refs: bool
    ) -> tuple[str, int, bool]:
        snap, version = self.state.snapshot(cursor, version, refs)
        return json.dumps(snap, allow_nan=False), version, "refs" in snap

    async def _ws(self, request: Any) -> Any:
        from aiohttp import web

        if self._pages >= MAX_PAGES:
            return web.json_response(
                {"ok": False, "error": f"busy: {MAX_PAGES} pages are open already"}, status=503
            )
        self._pages += 1
        try:
            return await self._ws_pushes(request)
        finally:
            self._pages -= 1

    async def _ws_pushes(self, request: Any) -> Any:
        import asyncio

        from aiohttp import web

        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        cursor: dict[str, int] = {}
        version = -1
        limits = {
            "max_wheel_speed": self.station.spec.max_wheel_speed,
            "max_linear_speed": self.station.spec.max_linear_speed,
            "half_track": self.station.spec.half_track,
            "shapes": list(SHAPES),
            "controllers": list(CONTROLLERS),
        }
        loop = asyncio.get_running_loop()
        try:
            await asyncio.wait_for(ws.send_str(json.dumps({"hello": limits})), SEND_TIMEOUT)
            refs_at = -math.inf
            while not ws.closed:
                refs_due = time.monotonic() - refs_at >= REF_PUSH_DT
                text, version, sent_refs = await loop.run_in_executor(
                    self._push_pool, self._snapshot_text, cursor, version, refs_due
                )
                if sent_refs:
                    refs_at = time.monotonic()
                # A page that does not read is dropped, not buffered for.
                await asyncio.wait_for(ws.send_str(text), SEND_TIMEOUT)
                with contextlib.suppress(asyncio.TimeoutError):
                    msg = await ws.receive(timeout=PUSH_DT)
                    if msg.type in (web.WSMsgType.CLOSE, web.WSMsgType.ERROR):
                        break
        except (TimeoutError, ConnectionError, RuntimeError):
            pass  # a dropped browser: nothing to do, nothing on the robots changes
        finally:
            with contextlib.suppress(ConnectionError, RuntimeError, asyncio.TimeoutError):
                await asyncio.wait_for(ws.close(), SEND_TIMEOUT)
        return ws


def start_ui(station: GroundStation, opts: UiOptions) -> UiServer:
    """Start the web page for ``station``; prints its URL (with the token when one is needed)."""
    try:
        import aiohttp  # noqa: F401
    except ImportError:
        raise ConfigError(
            "convoy ground ui needs aiohttp: pip install 'zenoh-convoy[ui]'"
        ) from None
    from convoy.agents.runtime.ratelog import limit_handlers

    limit_handlers()  # a flood of requests must not become a flood of log lines
    server = UiServer(station, opts)
    server.start()
    note = " (token required)" if server.token else ""
    print(f"convoy ui: {server.url}{note}", flush=True)
    return server
