"""What every agent process shares: opening the bus, signals, status, e-stop.

An agent is one loop (see STYLE: one loop per process). Transport callbacks only hand data over and
set ``bus.wakeup``; the loop waits on it, handles stop signals, e-stop and data as events, and never
lets an exception from one message stop the process.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from convoy.protocol import keys
from convoy.protocol.bus import Bus, QoS, Subscription
from convoy.protocol.config import add_zenoh_args, zenoh_config_from_args
from convoy.protocol.messages import EStop, Resume, Status

__all__ = [
    "AgentContext",
    "EStopLatch",
    "StatusPublisher",
    "add_agent_args",
    "agent_session",
    "install_stop_signals",
    "open_bus_from_args",
]

log = logging.getLogger("convoy")


def add_agent_args(p: argparse.ArgumentParser) -> None:
    """Standard flags of every agent: fleet, zenoh endpoints and config, log level."""
    p.add_argument("--fleet", default="demo", help="fleet name: the key space convoy/v1/<fleet>")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    add_zenoh_args(p)


def open_bus_from_args(ns: argparse.Namespace, source: str) -> Bus:
    from convoy.protocol.zenoh_bus import open_bus

    logging.basicConfig(
        level=getattr(logging, ns.log_level, logging.WARNING),
        format="%(asctime)s %(name)s " + source + " %(levelname)s %(message)s",
    )
    keys.validate_id(ns.fleet, "fleet")
    return open_bus(zenoh_config_from_args(ns), source=source)


@contextlib.contextmanager
def agent_session(ns: argparse.Namespace, role: str, agent_id: str) -> Iterator[AgentContext]:
    """Open the bus from the standard flags and yield the agent's context, with SIGTERM/SIGINT
    wired to its stop event; the session closes on the way out."""
    with open_bus_from_args(ns, source=agent_id) as bus:
        ctx = AgentContext(bus, ns.fleet, role, agent_id)
        install_stop_signals(ctx.stop, bus)
        yield ctx


def install_stop_signals(stop: threading.Event, bus: Bus | None = None) -> None:
    """SIGTERM and SIGINT set ``stop`` (and wake the loop) instead of killing mid-publish."""

    def handler(signum: int, frame: Any) -> None:
        stop.set()
        if bus is not None:
            bus.wakeup.set()

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


@dataclass
class AgentContext:
    bus: Bus
    fleet: str
    role: str
    robot_id: str
    stop: threading.Event = field(default_factory=threading.Event)
    app_rejected: Counter[str] = field(default_factory=Counter)

    def rejected(self) -> dict[str, int]:
        out = dict(self.bus.rejected())
        for k, v in self.app_rejected.items():
            out[k] = out.get(k, 0) + v
        return out


class EStopLatch:
    """Fleet e-stop state from the estop key: latched until an explicit Resume newer than it.

    Messages are ordered by their sender's stamp so a delayed, older EStop cannot undo a Resume or
    the reverse; duplicates are harmless.
    """

    def __init__(self, bus: Bus, fleet: str) -> None:
        self.sub: Subscription[Any] = bus.subscribe(
            keys.estop_key(fleet), (EStop, Resume), mode="queue", maxlen=64
        )
        self.stopped = False
        self.reason = ""
        self._last_stamp = -1

    def poll(self) -> str | None:
        """Apply pending messages; return "estop" or "resume" when the state changed."""
        changed: str | None = None
        for rec in self.sub.drain():
            msg = rec.message
            if msg.header.stamp_ns < self._last_stamp:
                continue
            self._last_stamp = msg.header.stamp_ns
            if isinstance(msg, EStop) and not self.stopped:
                self.stopped, self.reason, changed = True, msg.reason or "e-stop", "estop"
            elif isinstance(msg, Resume) and self.stopped:
                self.stopped, self.reason, changed = False, "", "resume"
        return changed


class StatusPublisher:
    """Publishes :class:`Status` at ``period`` s and immediately on every state change."""

    def __init__(
        self, ctx: AgentContext, role: str, follows: str | None, period: float = 0.5
    ) -> None:
        self.ctx = ctx
        self.role = role
        self.follows = follows
        self.period = period
        self.pub = ctx.bus.publisher(keys.status_key(ctx.fleet, ctx.robot_id), QoS.STATE)
        self._last = 0.0
        self._state = ""
        self._detail = ""

    @property
    def state(self) -> str:
        """The last state published ("" before the first)."""
        return self._state

    def update(
        self,
        state: str,
        *,
        detail: str = "",
        error: float = 0.0,
        robot_time: float = 0.0,
        force: bool = False,
    ) -> None:
        now = time.monotonic()
        same = state == self._state and detail == self._detail
        if same and now - self._last < self.period and not force:
            return
        if state != self._state:
            log.info("state %s -> %s (%s)", self._state or "-", state, detail)
        self._publish(state, detail, error, robot_time)

    def refresh(self, *, error: float = 0.0, robot_time: float = 0.0) -> None:
        """Heartbeat: re-publish the current state and detail once ``period`` has passed. Never
        changes the state, so a stale decision cannot overwrite a newer event's status."""
        if self._state and time.monotonic() - self._last >= self.period:
            self._publish(self._state, self._detail, error, robot_time)

    def _publish(self, state: str, detail: str, error: float, robot_time: float) -> None:
        self._state, self._detail, self._last = state, detail, time.monotonic()
        rejected = tuple(sorted(self.ctx.rejected().items()))[:64]
        self.pub.put(
            Status(
                role=self.role,
                state=state,
                follows=self.follows,
                tracking_error=max(0.0, min(error, 1e9)),
                robot_time=max(0.0, robot_time),
                rejected=rejected,
                detail=detail[:256],
            )
        )
