"""The robot side's rules for WheelCommands (docs/wire.md section 6, rules 1 and 4), shared by every
driver (the simulator, the serial driver) so none can skip them.

The receiver sets the limits, never the sender:

* **ttl** is capped at the driver's own ``--max-ttl`` (default 0.3 s, the agent's own ttl): a
  command asking for 60 s is obeyed for 0.3 s and counted (``cmd_ttl_capped``);
* **order**: per ``(source, epoch)`` a command whose ``seq`` is not above the last applied one is
  dropped (``cmd_seq``);
* **freshness**: a command older than its capped ttl is dropped (``cmd_stale``). Its age is how
  much later than its sender's promptest command it arrived (:class:`AgeMeter`), so the agent's
  clock may be hours off this one's; ``check_stamps=False`` skips the check, and lockstep runs
  skip it too, as the world waits for its commands there;
* **one commander**: while the last applied command from one ``(source, epoch)`` is still live, a
  command from another is dropped (``cmd_other_source``), so a second publisher on the key (a
  forger, or a stale agent) cannot outvote the robot's agent step by step. A restarted agent takes
  over once the old one's last command has lapsed, when the robot has stopped anyway.

Each check is a few dict and integer operations per command.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from convoy.agents.core.safety import AgeMeter
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import WheelCommand

__all__ = ["DEFAULT_MAX_TTL", "CommandGate"]

NS = 1_000_000_000
DEFAULT_MAX_TTL = 0.3
_MAX_SENDERS = 64  # (source, epoch) pairs remembered: senders restart with new epochs


@dataclass
class CommandGate:
    """Decides whether a received command is applied, and for how long (see the module doc)."""

    max_ttl: float = DEFAULT_MAX_TTL
    check_stamps: bool = True
    #: refusals and caps by reason, merged into the driver's Status.rejected
    counts: Counter[str] = field(default_factory=Counter)
    _last_seq: dict[tuple[str, int], int] = field(default_factory=dict)
    _owner: tuple[str, int] | None = None
    _owner_until_ns: int = 0
    _ages: AgeMeter = field(default_factory=AgeMeter)

    def __post_init__(self) -> None:
        if not (0 < self.max_ttl <= 60):  # also refuses NaN
            raise ConfigError(f"--max-ttl must be in (0, 60] s, got {self.max_ttl!r}")

    def accept(self, rec: Received[WheelCommand], now_ns: int) -> float | None:
        """The ttl (s) to obey ``rec`` for, or None when it must be dropped (counted)."""
        cmd, h = rec.message, rec.message.header
        sender = (h.source, h.epoch)
        if sender != self._owner and self._owner is not None and now_ns < self._owner_until_ns:
            self.counts["cmd_other_source"] += 1
            return None
        last = self._last_seq.get(sender)
        if last is not None and h.seq <= last:
            self.counts["cmd_seq"] += 1
            return None
        ttl = cmd.ttl
        if ttl > self.max_ttl:
            ttl = self.max_ttl
            self.counts["cmd_ttl_capped"] += 1
        if self.check_stamps and self._ages.age_ns(h, rec.recv_ns) > ttl * NS:
            self.counts["cmd_stale"] += 1
            return None
        if last is None and len(self._last_seq) >= _MAX_SENDERS:
            del self._last_seq[next(iter(self._last_seq))]
        self._last_seq[sender] = h.seq
        self._owner = sender
        self._owner_until_ns = now_ns + int(ttl * NS)
        return ttl
