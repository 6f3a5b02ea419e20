"""``convoy serial``: the host side of a real robot whose firmware talks a line protocol on a serial
port (docs/serial.md). It stands where ``convoy sim`` stands for a simulated robot, on the same
keys, so the robot's agent cannot tell them apart.

What it does for robot ``<id>`` (the robot obligations of docs/wire.md section 6):

* firmware ``E`` lines become :class:`EncoderFeedback` on ``robot/<id>/encoder`` (``step`` counts
  published feedback from 0; ``robot_time`` is the firmware clock, unwrapped);
* each valid :class:`WheelCommand` on ``robot/<id>/cmd`` newer than the last one of its sender is
  saturated to the robot's ``max_wheel_speed`` and sent as a ``C`` line with its ttl; when the ttl
  lapses without a newer command, or at an e-stop, it sends ``S`` and repeats ``S`` every
  ``stop_period`` while stopped, so a firmware that missed one still hears it;
* e-stop (:class:`~agents.runtime.session.AgentLatches`): ``S`` at once, commands ignored until a
  Resume,
  then stopped until the next command (no automatic restart);
* malformed lines (bad syntax, bad checksum, out of range, overlong) are counted by reason in the
  status ``rejected`` counts and dropped, never half-used;
* it serves the robot's spec on ``robot/<id>/spec``, holds the liveliness token
  ``@alive/robot/<driver id>`` and publishes Status (role ``robot``) on
  ``robot/<driver id>/status``; the driver id defaults to ``driver-<id>`` so that it never shadows
  the agent's own token and status (``@alive/leader/<id>``, ``robot/<id>/status``).

States (Status.state): ``idle`` (no live command, wheels stopped), ``tracking`` (a command is
live), ``stopped`` (e-stop latched), ``fault`` (no valid encoder line for ``silence`` s, or a port
that has taken no bytes for ``write_stall`` s: the firmware stopped reading).

Threads: one reader thread turns bytes from the port into lines and hands them over (bounded
deque + ``bus.wakeup``); the driver's own loop does everything else, including every write, and
no write waits (see :class:`SerialDriver`).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import math
import os
import re
import select
import threading
import time
from collections import Counter
from dataclasses import dataclass
from typing import Any, Protocol

from convoy.agents.runtime.command_gate import DEFAULT_MAX_TTL, CommandGate
from convoy.agents.runtime.session import (
    AgentContext,
    AgentLatches,
    BusOptions,
    StatusPublisher,
    agent_session,
)
from convoy.protocol import keys
from convoy.protocol.angles import wrap_angle
from convoy.protocol.bus import Subscription
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EncoderFeedback, SpecMessage, WheelCommand
from convoy.protocol.robot import DEFAULT_COMPASS_STD, PROFILES, RobotSpec, saturate_wheels

__all__ = [
    "MAX_LINE",
    "EncoderLine",
    "FdPort",
    "LineError",
    "Port",
    "SerialDriver",
    "SerialOptions",
    "checksum",
    "format_command",
    "format_stop",
    "open_pyserial",
    "parse_line",
    "run_serial",
]

log = logging.getLogger("convoy.serial")
NS = 1_000_000_000
#: Longest accepted line in bytes, without the newline; longer ones are dropped as ``overlong``.
MAX_LINE = 128
#: Seconds a closing port waits for its last bytes to leave before dropping them.
CLOSE_DRAIN = 0.3
#: Seconds the driver's exit waits for its final ``S`` to be taken by the port.
EXIT_DRAIN = 0.3
#: Seconds between tries of a port that took less than it was given.
RETRY_DT = 0.01
_U32 = 2**32
_E_LINE = re.compile(r"E (\d{1,10}) (-?\d{1,19}) (-?\d{1,19}) (\d{1,10})(?: (-?\d{1,7}))?")
_CHECKED = re.compile(r"(.*)\*([0-9A-Fa-f]{2})")


class Port(Protocol):
    """The byte transport under the driver: a serial device, or a pty in tests.

    No method may block for long: a link that stops draining (firmware that no longer reads, a
    wedged USB adapter) must never stop the driver's loop, its status or its e-stop relay.
    """

    def read(self, timeout: float) -> bytes:
        """Bytes available within ``timeout`` s (possibly none)."""
        ...

    def write(self, data: bytes) -> int:
        """Write what the link takes now, without waiting; return how many bytes it took (0 when
        it is full). Raises OSError when the link is gone."""
        ...

    def discard(self) -> None:
        """Drop bytes written but not yet sent, where the device allows it (a UART's queue)."""
        ...

    def close(self) -> None:
        """Close; within about :data:`CLOSE_DRAIN` s even when the link does not drain."""
        ...


class FdPort:
    """A :class:`Port` over a POSIX file descriptor (a tty or a pty); needs no pyserial.

    ``raw=True`` puts a terminal into raw mode (no echo, no line editing, 8-bit clean).
    """

    def __init__(self, fd: int, *, raw: bool = True, baud: int | None = None) -> None:
        self.fd = fd
        os.set_blocking(fd, False)  # a full link must cost a write nothing but a short count
        if raw and os.isatty(fd):
            import termios
            import tty

            tty.setraw(fd)
            if baud is not None:
                speed = getattr(termios, f"B{baud}", None)
                if speed is None:
                    raise ConfigError(f"--baud {baud}: not a standard terminal speed")
                attrs = termios.tcgetattr(fd)
                attrs[4] = attrs[5] = speed
                termios.tcsetattr(fd, termios.TCSANOW, attrs)

    @classmethod
    def open(cls, path: str, baud: int | None = None) -> FdPort:
        try:
            fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        except OSError as exc:
            raise ConfigError(f"--port {path}: cannot open: {exc.strerror}") from exc
        return cls(fd, baud=baud)

    def read(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return b""
        try:
            return os.read(self.fd, 4096)
        except OSError:  # the other end closed (a pty's master, an unplugged adapter)
            return b""

    def write(self, data: bytes) -> int:
        try:
            return os.write(self.fd, data)
        except BlockingIOError:
            return 0

    def discard(self) -> None:
        _discard(self.fd)

    def close(self) -> None:
        _close_drained(self.fd)


def _out_queue(fd: int) -> int:
    """Bytes a tty has yet to send (0 when it cannot say)."""
    import fcntl
    import struct
    import termios

    try:
        raw = fcntl.ioctl(fd, termios.TIOCOUTQ, b"\0\0\0\0")
    except OSError:
        return 0
    n: int = struct.unpack("i", raw)[0]
    return n


def _discard(fd: int) -> None:
    import termios

    with contextlib.suppress(OSError, termios.error):
        termios.tcflush(fd, termios.TCOFLUSH)


def _close_drained(fd: int) -> None:
    """Give the tty :data:`CLOSE_DRAIN` s to send its last bytes (the final ``S``), then drop the
    rest: closing a serial tty with output queued waits up to its closing_wait (30 s)."""
    give_up = time.monotonic() + CLOSE_DRAIN
    while os.isatty(fd) and _out_queue(fd) > 0 and time.monotonic() < give_up:
        time.sleep(0.01)  # polling the kernel's queue; there is no bounded wait for it
    _discard(fd)
    with contextlib.suppress(OSError):
        os.close(fd)


class _PySerialPort:
    """pyserial's port, written through its descriptor: pyserial's own write blocks on a full
    link (and with a zero write timeout spins on EAGAIN); its descriptor is non-blocking."""

    def __init__(self, ser: Any) -> None:
        self._ser = ser
        self._fd: int = ser.fileno()
        os.set_blocking(self._fd, False)

    def read(self, timeout: float) -> bytes:
        self._ser.timeout = timeout
        data: bytes = self._ser.read(max(1, self._ser.in_waiting))
        return data

    def write(self, data: bytes) -> int:
        try:
            return os.write(self._fd, data)
        except BlockingIOError:
            return 0

    def discard(self) -> None:
        _discard(self._fd)

    def close(self) -> None:
        give_up = time.monotonic() + CLOSE_DRAIN
        while _out_queue(self._fd) > 0 and time.monotonic() < give_up:
            time.sleep(0.01)  # polling the kernel's queue; there is no bounded wait for it
        _discard(self._fd)
        self._ser.close()


def open_pyserial(path: str, baud: int) -> Port:
    """Open ``path`` at ``baud`` 8N1 with pyserial (the optional ``serial`` extra)."""
    try:
        import serial  # pyserial
    except ImportError:
        raise ConfigError(
            "convoy serial needs pyserial: pip install 'zenoh-convoy[serial]' "
            "(or pass --tty-raw to drive a POSIX tty without it)"
        ) from None
    try:
        ser = serial.Serial(path, baudrate=baud, timeout=0.05)
    except (serial.SerialException, ValueError) as exc:
        raise ConfigError(f"--port {path}: cannot open at {baud} baud: {exc}") from exc
    return _PySerialPort(ser)


# --- the line protocol ---------------------------------------------------------------------------


class LineError(ValueError):
    """A line that breaks docs/serial.md; ``reason`` is the count key (``serial_<reason>``)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class EncoderLine:
    """One firmware ``E`` line, in the firmware's units."""

    seq: int
    left_ticks: int
    right_ticks: int
    t_ms: int
    heading_mdeg: int | None


def checksum(body: str) -> str:
    """XOR of the body's bytes as two upper-case hex digits (the NMEA checksum)."""
    x = 0
    for b in body.encode("ascii"):
        x ^= b
    return f"{x:02X}"


def _frame(body: str, with_checksum: bool) -> bytes:
    return (f"{body}*{checksum(body)}\n" if with_checksum else f"{body}\n").encode("ascii")


def format_command(left: float, right: float, ttl: float, *, with_checksum: bool = False) -> bytes:
    """``C <left_mrad_s> <right_mrad_s> <ttl_ms>``: wheel speeds in mrad/s, ttl in ms."""
    ttl_ms = max(0, min(60_000, round(ttl * 1000)))
    return _frame(f"C {round(left * 1000)} {round(right * 1000)} {ttl_ms}", with_checksum)


def format_stop(*, with_checksum: bool = False) -> bytes:
    """``S``: stop both wheels now."""
    return _frame("S", with_checksum)


def parse_line(raw: bytes, *, require_checksum: bool = False) -> EncoderLine | None:
    """Parse one firmware line (without its newline).

    Returns the :class:`EncoderLine` of an ``E`` line, None for a blank line or a ``#`` comment
    (firmware log output); raises :class:`LineError` for anything else. A ``*HH`` checksum is
    verified when present and required when ``require_checksum``.
    """
    if len(raw) > MAX_LINE:
        raise LineError("overlong", f"{len(raw)} bytes")
    try:
        text = raw.decode("ascii").rstrip("\r")
    except UnicodeDecodeError:
        raise LineError("malformed", "not ASCII") from None
    if not text.strip() or text.startswith("#"):
        return None
    m = _CHECKED.fullmatch(text)
    if m is not None:
        text, given = m.group(1), m.group(2).upper()
        if checksum(text) != given:
            raise LineError("checksum", f"{raw!r}: expected *{checksum(text)}")
    elif require_checksum:
        raise LineError("checksum", f"{raw!r}: no *HH checksum")
    e = _E_LINE.fullmatch(text)
    if e is None:
        raise LineError("malformed", repr(raw))
    seq, t_ms = int(e.group(1)), int(e.group(4))
    left, right = int(e.group(2)), int(e.group(3))
    heading = None if e.group(5) is None else int(e.group(5))
    if seq >= _U32 or t_ms >= _U32:
        raise LineError("range", f"{raw!r}: seq and t_ms are 32-bit unsigned")
    if not (-(2**63) <= left < 2**63 and -(2**63) <= right < 2**63):
        raise LineError("range", f"{raw!r}: ticks beyond 64 bits")
    if heading is not None and abs(heading) > 360_000:
        raise LineError("range", f"{raw!r}: heading beyond +-360000 mdeg")
    return EncoderLine(seq, left, right, t_ms, heading)


# --- the driver ----------------------------------------------------------------------------------


class _LineReader(threading.Thread):
    """Reads the port, splits lines, hands them to the loop; never parses or writes."""

    def __init__(self, port: Port, wakeup: threading.Event, stop: threading.Event) -> None:
        super().__init__(name="serial-reader", daemon=True)
        self.port = port
        self.wakeup = wakeup
        self.stop = stop
        self.lines: collections.deque[bytes] = collections.deque()
        self.lock = threading.Lock()
        self.overflow = 0
        self.overlong = 0

    def run(self) -> None:
        buf = b""
        while not self.stop.is_set():
            data = self.port.read(0.05)
            if not data:
                continue
            buf += data
            *done, buf = buf.split(b"\n")
            if len(buf) > MAX_LINE:  # no newline in sight: drop the garbage, count it once
                buf = b""
                self.overlong += 1
            if not done:
                continue
            with self.lock:
                for line in done:
                    if len(self.lines) >= 1024:
                        self.lines.popleft()
                        self.overflow += 1
                    self.lines.append(line)
            self.wakeup.set()

    def take(self) -> list[bytes]:
        with self.lock:
            out = list(self.lines)
            self.lines.clear()
            return out


class SerialDriver:
    """Bridge one robot's firmware (on ``port``) to the convoy keys of robot ``robot_id``.

    Args:
        ctx: the process context; ``ctx.robot_id`` is the driver id (status and token key).
        robot_id: the robot whose ``encoder``/``cmd``/``spec`` keys this driver owns.
        port: the byte transport to the firmware.
        spec: geometry and limits; commands are saturated to ``spec.max_wheel_speed`` and
            feedback carries ``spec.ticks_per_rev``.
        compass_std: the compass accuracy the robot states (rad), served with the spec.
        stop_period: while stopped, repeat ``S`` every this many s.
        silence: no valid encoder line for this long is a ``fault``.
        with_checksum: append ``*HH`` to every line sent and require it on every line received.
        max_ttl: obey no command for longer than this, s, whatever its ttl (the firmware's ``C``
            line carries the capped ttl too).
        check_stamps: drop commands older than their ttl (clocks synchronised).
        write_stall: bytes waiting this long for a port that takes none is a ``fault``.

    Writes never wait. What the port cannot take at once waits in the driver: the rest of a line
    begun (always finished, never cut), then only the newest line, which replaces an older one
    not yet begun; a ``C`` line's ttl is what is left of the command's when the port takes it,
    and one whose ttl lapsed while waiting is never sent. When the link stalls the loop goes on
    (status ``fault``, feedback, e-stop latch, signals); the first stop of a stall drops what
    the device still queues (stale commands) where it can, and goes after a newline, so that a
    line cut short in the device's queue is refused by the firmware and the ``S`` is read whole.
    """

    def __init__(
        self,
        ctx: AgentContext,
        robot_id: str,
        port: Port,
        spec: RobotSpec,
        *,
        compass_std: float = DEFAULT_COMPASS_STD,
        stop_period: float = 0.5,
        silence: float = 1.0,
        with_checksum: bool = False,
        max_ttl: float = DEFAULT_MAX_TTL,
        check_stamps: bool = True,
        write_stall: float = 0.5,
    ) -> None:
        self.ctx = ctx
        self.gate = CommandGate(max_ttl, check_stamps, ctx.app_rejected)
        self.robot_id = keys.validate_id(robot_id)
        self.port = port
        self.spec = spec
        self.stop_period = stop_period
        self.silence = silence
        self.with_checksum = with_checksum
        bus, fleet = ctx.bus, ctx.fleet
        self.cmd_sub: Subscription[WheelCommand] = bus.subscribe(
            keys.cmd_key(fleet, robot_id), WheelCommand, mode="queue", maxlen=64
        )
        self.enc_pub = bus.publisher(keys.encoder_key(fleet, robot_id))
        served = SpecMessage(spec=spec, compass_std=compass_std)
        self.spec_served = bus.serve(keys.spec_key(fleet, robot_id), lambda: served)
        self.token = bus.declare_token(keys.alive_key(fleet, "robot", ctx.robot_id))
        self.estop = AgentLatches(bus, fleet)
        self.status = StatusPublisher(ctx, "robot", None, latches=self.estop)
        self.reader = _LineReader(port, bus.wakeup, ctx.stop)
        self.counts: Counter[str] = Counter()  # lines and commands, for status and tests
        self.step = 0
        self.expires_ns = 0  # the live command's deadline (0: none)
        self.stopped_sent_ns = 0  # when S was last sent (0: the wheels may be moving)
        self.last_enc: EncoderLine | None = None
        self.last_enc_ns = time.monotonic_ns()
        self.t_offset_ms = 0
        self.last_t_ms = 0  # firmware clock of the last feedback, unwrapped
        self.write_stall = write_stall
        self._partial = b""  # the rest of a line the port took in part: it goes first, whole
        self._next: bytes | tuple[float, float] | None = None  # a stop line, or (left, right)
        self._waiting_since_ns = 0  # since when bytes have waited for the port (0: none wait)
        self._discarded = False  # this stall's stale bytes were dropped already

    # -- writes ---------------------------------------------------------------------------------
    def _queue(self, line: bytes | tuple[float, float], now_ns: int) -> None:
        if self._next is not None:
            self.counts["line_superseded"] += 1
        self._next = line
        self._flush(now_ns)

    def _flush(self, now_ns: int) -> None:
        """Hand the port what it takes now; never waits."""
        while True:
            if not self._partial:
                nxt, self._next = self._next, None
                if nxt is None:
                    if self._waiting_since_ns:
                        waited = (now_ns - self._waiting_since_ns) / NS
                        if waited > self.write_stall:
                            log.warning("serial link draining again after %.1f s", waited)
                    self._waiting_since_ns = 0
                    self._discarded = False
                    return
                if isinstance(nxt, tuple):
                    ttl = (self.expires_ns - now_ns) / NS
                    if ttl <= 0:
                        continue  # lapsed while waiting: a late command is never sent
                    nxt = format_command(nxt[0], nxt[1], ttl, with_checksum=self.with_checksum)
                self._partial = nxt
            try:
                n = self.port.write(self._partial)
            except OSError as exc:
                n = 0
                self.counts["write_error"] += 1
                if (
                    self.counts["write_error"] in (1, 10, 100)
                    or self.counts["write_error"] % 1000 == 0
                ):
                    log.warning(
                        "serial write failed (%d so far): %s", self.counts["write_error"], exc
                    )
            if n <= 0:
                if not self._waiting_since_ns:
                    self._waiting_since_ns = now_ns
                return
            self._partial = self._partial[n:]
            self.counts["bytes_written"] += n

    def _stalled(self, now_ns: int) -> bool:
        return bool(self._waiting_since_ns) and (
            now_ns - self._waiting_since_ns > self.write_stall * NS
        )

    def _send_stop(self, now_ns: int) -> None:
        line = format_stop(with_checksum=self.with_checksum)
        if self._stalled(now_ns) and not self._discarded:
            self.port.discard()  # the stale commands the device still queues, where it can
            self._partial = b""
            self._discarded = True
            line = b"\n" + line
        self._queue(line, now_ns)
        self.counts["stop_sent"] += 1
        self.stopped_sent_ns = now_ns
        self.expires_ns = 0

    # -- inputs ---------------------------------------------------------------------------------
    def _handle_commands(self, now_ns: int) -> None:
        for rec in self.cmd_sub.drain():
            cmd = rec.message
            ttl = self.gate.accept(rec, now_ns)
            if ttl is None:
                continue
            if self.estop.stopped:
                self.counts["cmd_during_estop"] += 1
                continue
            left, right = saturate_wheels(self.spec, cmd.left, cmd.right)
            self.expires_ns = now_ns + int(ttl * NS)
            self.stopped_sent_ns = 0
            self._queue((left, right), now_ns)
            self.counts["cmd_sent"] += 1

    def _reject(self, reason: str) -> None:
        self.ctx.app_rejected[f"serial_{reason}"] += 1

    def _handle_lines(self, now_ns: int) -> None:
        for raw in self.reader.take():
            try:
                line = parse_line(raw, require_checksum=self.with_checksum)
            except LineError as exc:
                self._reject(exc.reason)
                log.debug("dropped firmware line: %s", exc)
                continue
            if line is None:
                continue
            self._publish(line)
            self.last_enc_ns = time.monotonic_ns()
        for name in ("overlong", "overflow"):
            n = getattr(self.reader, name)
            seen = self.counts[f"reader_{name}"]
            if n > seen:
                self.ctx.app_rejected[f"serial_{name}"] += n - seen
                self.counts[f"reader_{name}"] = n

    def _publish(self, e: EncoderLine) -> None:
        prev = self.last_enc
        if prev is not None:
            if e.t_ms < prev.t_ms and prev.t_ms - e.t_ms > _U32 // 2:
                self.t_offset_ms += _U32  # the 32-bit millisecond clock wrapped (every 49 days)
            gap = (e.seq - prev.seq) % _U32
            if gap != 1:
                self._reject("seq_gap")
        t_ms = e.t_ms + self.t_offset_ms
        left_speed = right_speed = 0.0
        if prev is not None:
            dt = (t_ms - self.last_t_ms) / 1000.0
            if dt > 0:
                k = 2.0 * math.pi / self.spec.ticks_per_rev / dt
                left_speed = max(-1e4, min(1e4, (e.left_ticks - prev.left_ticks) * k))
                right_speed = max(-1e4, min(1e4, (e.right_ticks - prev.right_ticks) * k))
        heading = None if e.heading_mdeg is None else wrap_angle(math.radians(e.heading_mdeg / 1e3))
        self.enc_pub.put(
            EncoderFeedback(
                left_ticks=e.left_ticks,
                right_ticks=e.right_ticks,
                ticks_per_rev=self.spec.ticks_per_rev,
                robot_time=min(t_ms / 1000.0, 1e9),
                step=self.step,
                heading=heading,
                left_speed=left_speed,
                right_speed=right_speed,
            )
        )
        self.step += 1
        self.last_enc = e
        self.last_t_ms = t_ms

    # -- the loop -------------------------------------------------------------------------------
    def poll(self) -> None:
        """One pass: e-stop, commands, firmware lines, the ttl, status."""
        now = time.monotonic_ns()
        self._flush(now)
        if self.estop.poll() == "estop":
            log.warning("e-stop (%s): wheels stopped", self.estop.reason)
            self._send_stop(now)
        self._handle_commands(now)
        self._handle_lines(now)
        if self.expires_ns and now >= self.expires_ns:
            self._send_stop(now)  # the command's ttl lapsed with nothing newer
        elif not self.expires_ns and now - self.stopped_sent_ns >= self.stop_period * NS:
            self._send_stop(now)  # keep telling a stopped robot to stay stopped
        if self._stalled(now):
            waited = (now - self._waiting_since_ns) / NS
            state = "fault"
            detail = f"serial link not draining: a line has waited {waited:.1f} s for the port"
            if self.estop.stopped:
                detail += f"; e-stop latched ({self.estop.reason}), its S waiting"
            if self.counts["stall_reported"] == 0:
                log.warning("%s", detail)
            self.counts["stall_reported"] += 1
        elif self.estop.stopped:
            state, detail = "stopped", f"e-stop: {self.estop.reason}"
        elif now - self.last_enc_ns > self.silence * NS:
            state, detail = "fault", f"no encoder line for {self.silence:.1f} s"
        elif self.expires_ns:
            state, detail = "tracking", f"feedback {self.step}"
        else:
            state, detail = "idle", f"feedback {self.step}"
        self.status.update(state, detail=detail, robot_time=self._robot_time())

    def _robot_time(self) -> float:
        return min(self.last_t_ms / 1000.0, 1e9)

    def next_timeout(self) -> float:
        """Seconds until the loop must act without being woken (ttl, stop repeat, status)."""
        now = time.monotonic_ns()
        due = self.expires_ns or (self.stopped_sent_ns + int(self.stop_period * NS))
        wait = min(self.status.period, (due - now) / NS)
        if self._partial or self._next is not None:
            wait = min(wait, RETRY_DT)  # a port tells nobody when it has room again
        return max(0.0, wait)

    def run(self, duration: float | None = None) -> None:
        """Run until ``ctx.stop`` (or ``duration`` s); always leaves the firmware told to stop."""
        self.reader.start()
        end = None if duration is None else time.monotonic() + duration
        wakeup = self.ctx.bus.wakeup
        try:
            self._send_stop(time.monotonic_ns())
            while not self.ctx.stop.is_set() and (end is None or time.monotonic() < end):
                self.poll()
                wakeup.wait(self.next_timeout())
                wakeup.clear()
        finally:
            self._send_stop(time.monotonic_ns())
            give_up = time.monotonic() + EXIT_DRAIN
            while (self._partial or self._next is not None) and time.monotonic() < give_up:
                time.sleep(RETRY_DT)  # polling a port that has no bounded wait for room
                self._flush(time.monotonic_ns())
            self.ctx.stop.set()
            self.reader.join(timeout=1.0)


@dataclass(frozen=True, kw_only=True)
class SerialOptions:
    """``convoy serial``: one robot's firmware over a serial line (times in s).

    Attributes:
        bus: the fleet's bus.
        robot: the robot id this port drives.
        port, baud: the serial device and its speed.
        id: the driver's id for status and token (None: ``driver-<robot>``).
        robot_profile: the geometry and limits; ticks_per_rev overrides its encoder's.
        compass_accuracy: the compass's heading accuracy, degrees, served with the spec.
        checksum: send and require ``*HH`` checksums; tty_raw: a POSIX tty without pyserial.
        stop_period: repeat the stop line this often when stopped.
        silence: fault after this long without feedback; write_stall: after a port that takes
            no bytes this long.
        max_ttl, clocks_unsynced: the robot's own rules for commands (``CommandGate``).
        duration: exit after this long (None: until stopped).
    """

    bus: BusOptions
    robot: str
    port: str
    baud: int = 115200
    id: str | None = None
    robot_profile: str = "default"
    ticks_per_rev: int | None = None
    compass_accuracy: float = 2.0
    checksum: bool = False
    tty_raw: bool = False
    stop_period: float = 0.5
    silence: float = 1.0
    write_stall: float = 0.5
    max_ttl: float = DEFAULT_MAX_TTL
    clocks_unsynced: bool = False
    duration: float | None = None


def run_serial(opts: SerialOptions) -> int:
    robot = keys.validate_id(opts.robot)
    driver_id = keys.validate_id(opts.id or f"driver-{robot}", "--id")
    spec = PROFILES[opts.robot_profile]
    if opts.ticks_per_rev is not None:
        try:
            spec = RobotSpec(
                wheel_radius=spec.wheel_radius,
                half_track=spec.half_track,
                ticks_per_rev=opts.ticks_per_rev,
                max_wheel_speed=spec.max_wheel_speed,
            )
        except ValueError as exc:
            raise ConfigError(f"--ticks-per-rev: {exc}") from exc
    port: Port = (
        FdPort.open(opts.port, opts.baud) if opts.tty_raw else open_pyserial(opts.port, opts.baud)
    )
    try:
        with agent_session(opts.bus, "robot", driver_id) as ctx:
            driver = SerialDriver(
                ctx,
                robot,
                port,
                spec,
                compass_std=math.radians(opts.compass_accuracy),
                stop_period=opts.stop_period,
                silence=opts.silence,
                with_checksum=opts.checksum,
                max_ttl=opts.max_ttl,
                check_stamps=not opts.clocks_unsynced,
                write_stall=opts.write_stall,
            )
            print(f"convoy serial: robot {robot} on {opts.port} as {driver_id}", flush=True)
            driver.run(opts.duration)
    finally:
        port.close()
    return 0
