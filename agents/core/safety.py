"""The pure parts of every agent's failsafes: stop latches, feedback supervision, restart detection.

No bus and no clock: times come in as arguments, so each rule is tested on its own.

* :class:`Latches`: the stop latches outstanding at one process, by id. An e-stop adds its
  ``estop_id`` on receipt, whatever its stamp or sender; an agent adds a random id of its own when
  it must wait for an operator (a long outage, a robot restart). A Resume removes exactly the ids
  it names. Ordering therefore never depends on any sender's clock: a Resume can only answer latches
  its sender has seen (reported in ``Status.latches``), so an e-stop sent after it stays in force.
* :class:`Watchdog`: the age of the last accepted input (the robot's feedback, a predecessor's
  pose) on the receiver's wall clock, checked on a timer whether or not input arrives::

      waiting --first input--> ok --age > deadline--> lost --input--> ok   (outage reported)

* :class:`AgeMeter`: a message's age on receipt, measured against the offset of its sender's
  stream (its promptest message), never against the sender's clock itself.
* :func:`restart_reason`: a robot restarted when its feedback's header epoch changes, or its
  ``step`` or ``robot_time`` goes backwards; its ticks then start from a new zero and must not be
  read as a movement.
* :class:`AgainstReference`: a tracking robot whose motion runs against its reference (backwards
  while the reference goes forwards, or farther from it than a bound): the agent latches a hold.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from convoy.protocol.messages import EncoderFeedback, Header, random_bits63

__all__ = [
    "DRIFT_ALLOWANCE",
    "AgainstReference",
    "AgeMeter",
    "Latches",
    "Outage",
    "Watchdog",
    "new_latch_id",
    "restart_reason",
]

#: Ids reported per Status (the wire bound); more stay latched and are reported once these clear.
REPORTED_LATCHES = 64
#: Latches kept per process: a flood of distinct e-stop ids cannot grow memory without bound, and
#: past this the oldest is kept (the process stays stopped) while new ids are still applied.
MAX_LATCHES = 1024


def new_latch_id() -> int:
    """A random non-zero 63-bit latch id (e-stop requests and agents' own holds)."""
    return random_bits63() or 1


class Latches:
    """Outstanding stop latches by id, in arrival order, each with its reason."""

    def __init__(self) -> None:
        self._by_id: dict[int, str] = {}

    def add(self, latch_id: int, reason: str) -> bool:
        """Latch ``latch_id`` (idempotent: a retransmission changes nothing); True when new."""
        if latch_id in self._by_id:
            return False
        if len(self._by_id) >= MAX_LATCHES:
            # Full: stay stopped under the oldest latches and fold the new one into the newest.
            newest = next(reversed(self._by_id))
            del self._by_id[newest]
        self._by_id[latch_id] = reason
        return True

    def clear(self, ids: Iterable[int]) -> list[int]:
        """Remove the named ids that are latched; return them."""
        removed = [i for i in dict.fromkeys(ids) if i in self._by_id]
        for i in removed:
            del self._by_id[i]
        return removed

    @property
    def active(self) -> bool:
        return bool(self._by_id)

    @property
    def reason(self) -> str:
        """The reason of the newest latch ("" when none)."""
        return next(reversed(self._by_id.values()), "")

    def reason_of(self, latch_id: int) -> str:
        return self._by_id.get(latch_id, "")

    def ids(self) -> tuple[int, ...]:
        """The ids to report (the oldest :data:`REPORTED_LATCHES`)."""
        return tuple(list(self._by_id)[:REPORTED_LATCHES])

    def __contains__(self, latch_id: object) -> bool:
        return latch_id in self._by_id

    def __len__(self) -> int:
        return len(self._by_id)


@dataclass(frozen=True)
class Outage:
    """An input that came back after being lost: how long it was gone, from its last arrival."""

    length: float
    long: bool


class Watchdog:
    """Age of the last accepted input against a deadline, on the receiver's wall clock (s).

    ``rearm_after`` splits outages into short ones (the agent carries on by itself) and long ones
    (it waits for an explicit resume).
    """

    def __init__(self, deadline: float, rearm_after: float) -> None:
        if not deadline > 0 or not rearm_after >= deadline:
            raise ValueError(
                f"Watchdog: need 0 < deadline <= rearm_after, got {deadline}, {rearm_after}"
            )
        self.deadline = deadline
        self.rearm_after = rearm_after
        self.last: float | None = None
        self.lost = False

    def age(self, now: float) -> float:
        return 0.0 if self.last is None else max(0.0, now - self.last)

    def check(self, now: float, reachable: bool = True) -> bool:
        """Call on a timer; True exactly when the input has just been declared lost (too old, or
        its sender unreachable). Nothing is lost before the first input."""
        if self.last is None or self.lost:
            return False
        if not reachable or now - self.last > self.deadline:
            self.lost = True
            return True
        return False

    def accept(self, now: float) -> Outage | None:
        """An input arrived; the outage it ends, if the input had been lost, or is older than
        the deadline here though no :meth:`check` has run since (a process stopped between its
        timer and its intake thaws with an input already received: the outage is still one)."""
        outage = None
        if self.last is not None and (self.lost or now - self.last > self.deadline):
            length = max(0.0, now - self.last)
            outage = Outage(length, length > self.rearm_after)
        self.lost = False
        self.last = now
        return outage


def restart_reason(prev: EncoderFeedback, fb: EncoderFeedback) -> str | None:
    """Why ``fb`` cannot follow ``prev`` from the same running robot, or None if it can."""
    if fb.header.epoch != prev.header.epoch:
        return "new encoder epoch"
    if fb.step < prev.step:
        return f"step went backwards ({prev.step} -> {fb.step})"
    if fb.robot_time < prev.robot_time:
        return f"robot_time went backwards ({prev.robot_time:.3f} -> {fb.robot_time:.3f} s)"
    return None


#: How fast a sender's measured clock offset may grow (ns per ns of the receiver's clock): five
#: times the 200 ppm a cheap crystal drifts. A stream's delay that lasts is under-read by at most
#: this much per second since its promptest message.
DRIFT_ALLOWANCE = 1e-3
#: Sender runs whose offset one meter keeps: runs come and go, and a flood of made-up epochs must
#: not grow memory.
MAX_RUNS = 256


class AgeMeter:
    """Ages of received messages (ns) per sender run, whatever the sender's clock says.

    ``recv_ns - stamp_ns`` mixes two clocks: it is the offset between them plus the time in
    transit. The smallest difference seen from one ``(source, epoch)`` is that run's offset plus
    its promptest transit, so a message's age is how much later than that one it arrived. A
    sender an hour ahead or behind, or one that booted without a real-time clock, is aged on the
    receiver's clock like any other: no absolute comparison of two machines' stamps is made.

    The reference may rise by :data:`DRIFT_ALLOWANCE` per ns of the receiver's clock since it was
    set, so a sender whose clock runs slow (its offset grows) is never aged by its drift; a
    sender whose clock runs fast only sets a new minimum. A delay every message of a run has had
    since its first is not seen (no clock can tell it from an offset): receipt-time supervision
    (:class:`Watchdog`) and the robot's own command ttl bound what such a stream can do. A
    sender's clock stepped back by more than a deadline while it runs reads as stale (the safe
    side) until that process restarts.
    """

    def __init__(self, allowance: float = DRIFT_ALLOWANCE) -> None:
        if not 0.0 <= allowance < 0.1:
            raise ValueError(f"AgeMeter: allowance must be in [0, 0.1), got {allowance}")
        self.allowance = allowance
        #: (source, epoch) -> (smallest recv - stamp, the receive time it was seen at)
        self._low: dict[tuple[str, int], tuple[int, int]] = {}

    def age_ns(self, header: Header, recv_ns: int) -> int:
        d = recv_ns - header.stamp_ns
        key = (header.source, header.epoch)
        low = self._low.get(key)
        if low is not None:
            ref = low[0] + int(self.allowance * max(0, recv_ns - low[1]))
            if d > ref:
                return d - ref
        elif len(self._low) >= MAX_RUNS:
            self._low.clear()
        self._low[key] = (d, recv_ns)
        return 0

    def offset_ns(self, source: str, epoch: int) -> int | None:
        """The run's measured offset (receiver minus sender, transit included), if heard."""
        low = self._low.get((source, epoch))
        return None if low is None else low[0]


#: Backward travel (m) in one run, while the reference goes forwards, that a tracking robot is
#: held for: a leader that backs a few centimetres onto its reference is correcting; one that keeps
#: backing is tracking the reference the wrong way round (heading error near pi).
MAX_BACKWARDS = 0.2
#: A speed (m/s) below which the robot counts as at rest, not reversing: encoder noise.
REST_SPEED = 0.01


class AgainstReference:
    """Whether a tracking robot's motion runs against its reference.

    Fed each tracking step's estimated speed, reference speed, robot time and tracking error. It
    trips when the robot has backed more than ``max_backwards`` m in one run while the reference
    moved forwards, or when the tracking error passes ``max_error`` m; :meth:`check` then names
    why. :meth:`reset` starts afresh (a new path, a resume)."""

    def __init__(self, max_error: float, max_backwards: float = MAX_BACKWARDS) -> None:
        if not max_error > 0 or not max_backwards > 0:
            raise ValueError(
                f"bounds must be positive (max_error {max_error}, max_backwards {max_backwards})"
            )
        self.max_error = max_error
        self.max_backwards = max_backwards
        self.backed = 0.0
        self._last_time: float | None = None

    def reset(self) -> None:
        self.backed = 0.0
        self._last_time = None

    def check(self, v: float, v_ref: float, robot_time: float, error: float) -> str | None:
        """Why the robot runs against its reference (None: it does not)."""
        dt = 0.0 if self._last_time is None else max(0.0, robot_time - self._last_time)
        self._last_time = robot_time
        if error > self.max_error:
            return f"tracking error {error:.2f} m past the {self.max_error:g} m bound"
        if v < -REST_SPEED and v_ref > 0.0:
            self.backed += -v * dt
        else:
            self.backed = 0.0
        if self.backed > self.max_backwards:
            return (
                f"driving backwards against its reference ({self.backed:.2f} m while the "
                "reference goes forwards)"
            )
        return None
