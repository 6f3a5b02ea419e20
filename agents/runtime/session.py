"""What every agent process shares: opening the bus, signals, status, e-stop.

An agent is one loop, one per process. Transport callbacks only hand data over and
set ``bus.wakeup``; the loop waits on it, handles stop signals, e-stop and data as events, and never
lets an exception from one message stop the process.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from convoy.agents.core.safety import REPORTED_LATCHES, Latches, new_latch_id
from convoy.protocol import keys
from convoy.protocol.bus import Bus, Subscription
from convoy.protocol.config import ZenohConfig
from convoy.protocol.messages import EStop, Resume, Status

__all__ = [
    "AgentContext",
    "AgentLatches",
    "BusOptions",
    "StatusPublisher",
    "agent_session",
    "install_stop_signals",
    "open_bus",
]

log = logging.getLogger("convoy")


@dataclass(frozen=True, kw_only=True)
class BusOptions:
    """What a process needs to join its fleet's bus.

    Attributes:
        zenoh: the session's settings.
        fleet: the fleet's name, the key space ``convoy/v1/<fleet>`` (a valid key chunk).
    """

    zenoh: ZenohConfig
    fleet: str = "demo"

    def __post_init__(self) -> None:
        keys.validate_id(self.fleet, "fleet")


def open_bus(opts: BusOptions, source: str) -> Bus:
    """The process's session on the bus, its messages stamped with ``source``."""
    from convoy.protocol.zenoh_bus import open_bus as open_zenoh_bus

    return open_zenoh_bus(opts.zenoh, source=source)


@contextlib.contextmanager
def agent_session(opts: BusOptions, role: str, agent_id: str) -> Iterator[AgentContext]:
    """Open the bus and yield the agent's context, with SIGTERM/SIGINT wired to its stop event;
    the session closes on the way out."""
    with open_bus(opts, source=agent_id) as bus:
        ctx = AgentContext(bus, opts.fleet, role, agent_id)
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


class AgentLatches:
    """Fleet e-stop state from the estop key, and this process's own holds, as :class:`Latches`.

    Every EStop latches its ``estop_id`` on receipt, whatever its stamp or sender (a retransmission
    is the same latch). A Resume clears exactly the ids it names, of e-stops and of holds (an
    agent's wait for an operator after a long outage or a robot restart), so no sender's clock
    orders anything here. :meth:`ids` is what the process reports in ``Status.latches``.
    """

    def __init__(self, bus: Bus, fleet: str) -> None:
        self.sub: Subscription[Any] = bus.subscribe(
            keys.estop_key(fleet), (EStop, Resume), mode="queue", maxlen=64
        )
        self.estops = Latches()
        self.holds = Latches()
        #: Hold ids released by the last :meth:`poll`.
        self.released: list[int] = []

    @property
    def stopped(self) -> bool:
        return self.estops.active

    @property
    def reason(self) -> str:
        return self.estops.reason

    def hold(self, reason: str) -> int:
        """Latch a hold of this process's own until a Resume names the returned id."""
        hold_id = new_latch_id()
        self.holds.add(hold_id, reason)
        return hold_id

    def ids(self) -> tuple[int, ...]:
        return (self.estops.ids() + self.holds.ids())[:REPORTED_LATCHES]

    def poll(self) -> str | None:
        """Apply pending messages; return "estop" or "resume" when the e-stop state changed
        (holds released are in :attr:`released`)."""
        was = self.estops.active
        self.released = []
        for rec in self.sub.drain():
            msg = rec.message
            if isinstance(msg, EStop):
                if self.estops.add(msg.estop_id, msg.reason or "e-stop"):
                    log.info("e-stop %d from %s: %s", msg.estop_id, msg.header.source, msg.reason)
            else:
                cleared = self.estops.clear(msg.clears)
                self.released += self.holds.clear(msg.clears)
                if cleared or self.released:
                    log.info(
                        "resume from %s clears %d latch(es)",
                        msg.header.source,
                        len(cleared) + len(self.released),
                    )
        if self.estops.active != was:
            return "estop" if self.estops.active else "resume"
        return None


#: How the detail of a hold for want of feedback begins (the first words of a robot whose world
#: has stopped, which a demo reads as the end of the run).
NO_FEEDBACK = "no feedback"


class StatusPublisher:
    """Publishes :class:`Status` at ``period`` s and immediately on every state change.

    ``robot_time`` says which world step a state belongs to: an update decided on a feedback
    passes that feedback's robot time, one decided on the wall clock (an outage hold, an e-stop,
    exiting) passes none and is published with 0, and so are its heartbeats. So the last status
    with a robot time is the robot's state at the last step it saw, whatever came after.
    """

    def __init__(
        self,
        ctx: AgentContext,
        role: str,
        follows: str | None,
        period: float = 0.5,
        latches: AgentLatches | None = None,
    ) -> None:
        self.ctx = ctx
        self.latches = latches
        self.role = role
        self.follows = follows
        self.period = period
        self.pub = ctx.bus.publisher(keys.status_key(ctx.fleet, ctx.robot_id))
        self._last = 0.0
        self._state = ""
        self._detail = ""
        self._latch_ids: tuple[int, ...] = ()
        self._path_id = -1
        self._path_refused = False
        self._envelope = 0.0
        self._envelope_sent = 0.0
        #: the published state was decided on a feedback (its heartbeats carry a robot time)
        self._stepped = False

    def path(self, path_id: int, *, refused: bool = False) -> None:
        """The last path received and whether it was refused: carried by every later status."""
        self._path_id, self._path_refused = path_id, refused

    def envelope(self, rad_s: float | None) -> None:
        """The wheel envelope in force (None: none), carried by every later status; a change is
        published at the next update, so a chain passes a new path's envelope down at once."""
        self._envelope = 0.0 if rad_s is None else max(0.0, min(rad_s, 1e4))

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
        same = (
            state == self._state
            and detail == self._detail
            and self._ids() == self._latch_ids
            and self._envelope == self._envelope_sent
        )
        # The first feedback to confirm a state decided on the clock (a path adopted, a resume)
        # publishes it with its robot time; a clock decision never un-confirms an unchanged state.
        confirms = robot_time > 0.0 and not self._stepped
        if same and not confirms and now - self._last < self.period and not force:
            return
        if state != self._state:
            log.info("state %s -> %s (%s)", self._state or "-", state, detail)
        self._publish(state, detail, error, robot_time)

    def refresh(self, *, error: float = 0.0, robot_time: float = 0.0) -> None:
        """Heartbeat: re-publish the current state and detail once ``period`` has passed. Never
        changes the state, so a stale decision cannot overwrite a newer event's status."""
        if self._state and time.monotonic() - self._last >= self.period:
            self._publish(self._state, self._detail, error, robot_time if self._stepped else 0.0)

    def _ids(self) -> tuple[int, ...]:
        return () if self.latches is None else self.latches.ids()

    def _publish(self, state: str, detail: str, error: float, robot_time: float) -> None:
        self._state, self._detail, self._last = state, detail, time.monotonic()
        self._stepped = robot_time > 0.0
        self._latch_ids = self._ids()
        self._envelope_sent = self._envelope
        rejected = dict(sorted(self.ctx.rejected().items())[:64])
        self.pub.put(
            Status(
                role=self.role,
                state=state,
                follows=self.follows,
                tracking_error=max(0.0, min(error, 1e9)),
                robot_time=max(0.0, robot_time),
                rejected=rejected,
                detail=detail[:256],
                latches=self._latch_ids,
                path_id=self._path_id,
                path_refused=self._path_refused,
                wheel_envelope=self._envelope,
            )
        )
