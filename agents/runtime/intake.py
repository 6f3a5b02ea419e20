"""What a follower accepts on its predecessor's pose key, judged by the header alone.

Headers are not authenticated (only the router's ACL binds keys to certificates), but a
well-formed Pose from the wrong place can still be told apart from the predecessor's own stream
and refused, which is the difference between holding and chasing an impostor:

* ``wrong_source``: the header's ``source`` is not the predecessor's. Agents publish with their
  robot's id; agents hosted together in one ``convoy agents`` process share the host's id, so
  until a pose with the predecessor's own id arrives the first source heard is the one kept.
* ``replay``: a ``seq`` not above the last accepted one of the same ``epoch`` (a replayed or
  duplicated pose; a publisher's ``seq`` only grows within one process run).
* ``epoch_conflict``: two epochs (two process runs) heard on the key within ``window``: either an
  impostor using the predecessor's name or a second copy of it. A restart is one epoch replacing
  another after a silence longer than ``window``, which is accepted. While a conflict lasts, and
  until the other epoch has been silent for two windows, every pose is refused, so the follower
  holds and says why rather than chasing either stream.

No clock and no bus: receive times come in as arguments.
"""

from __future__ import annotations

from convoy.protocol.messages import Header

__all__ = ["FeedbackIntake", "PoseIntake"]

_MAX_EPOCHS = 16  # epochs remembered: a flood of made-up epochs cannot grow memory


class PoseIntake:
    """Judges each predecessor pose's header; :meth:`refuse` returns the reason or None."""

    def __init__(self, predecessor: str, window_ns: int) -> None:
        self.predecessor = predecessor
        self.window_ns = window_ns
        self.source: str | None = None
        self._epochs: dict[int, tuple[int, int]] = {}  # epoch -> (last seq, last receive time)
        self._conflict_until = -1
        self._conflict = ""

    def refuse(self, header: Header, recv_ns: int) -> str | None:
        if header.source == self.predecessor:
            if self.source != self.predecessor:
                self._epochs.clear()  # a shared host's stream no longer counts
            self.source = self.predecessor
        elif self.source is None:
            self.source = header.source
        elif header.source != self.source:
            return "wrong_source"
        epochs = self._epochs
        last = epochs.get(header.epoch)
        if last is not None and header.seq <= last[0]:
            return "replay"
        epochs[header.epoch] = (header.seq, recv_ns)
        if last is not None and len(epochs) == 1:
            # The one epoch heard, again (every pose of a steady stream): nothing to forget and
            # no second sender; only a conflict still running refuses it.
            return "epoch_conflict" if recv_ns <= self._conflict_until else None
        self._forget(recv_ns)
        live = sorted(e for e, (_, t) in self._epochs.items() if recv_ns - t <= self.window_ns)
        if len(live) >= 2:
            self._conflict_until = recv_ns + self.window_ns
            shown = ", ".join(f"{e:x}" for e in live[:2])
            self._conflict = (
                f"two senders on {self.predecessor}'s pose key (epochs {shown}): holding"
            )
        if recv_ns <= self._conflict_until:
            return "epoch_conflict"
        return None

    def conflict(self, now_ns: int) -> str:
        """Why the predecessor's stream cannot be trusted now ("" when it can)."""
        return self._conflict if now_ns <= self._conflict_until else ""

    def _forget(self, now_ns: int) -> None:
        stale = [e for e, (_, t) in self._epochs.items() if now_ns - t > 20 * self.window_ns]
        for e in stale:
            del self._epochs[e]
        while len(self._epochs) > _MAX_EPOCHS:
            oldest = min(self._epochs, key=lambda e: self._epochs[e][1])
            del self._epochs[oldest]


class FeedbackIntake:
    """Judges each encoder feedback's header for one robot's agent: only its own driver's.

    The agent has no name for its driver (a simulator host, ``convoy serial``, a ROS 2 bridge all
    publish under their own id), so the first ``(source, epoch)`` accepted is the driver's, and
    it stays the driver's while it speaks:

    * ``feedback_other_sender``: another source or epoch while the driver's own stream is live
      (heard within ``window``), or one the stream has already moved on from: a stranger's
      flood, a second driver, a replay of a previous run. Dropped before the loop
      acts on it, so it neither supersedes the driver's feedback nor latches a restart.
    * ``feedback_replay``: a ``seq`` not above the last accepted one of the driver's epoch (a
      replayed or duplicated payload), however long after.

    A driver restart (a new epoch once the old one has been silent for ``window``) is accepted,
    and the agent's restart detection then latches its ``fault`` as before. :meth:`refuse` only
    judges; :meth:`accept` records a feedback the agent went on to use, so a payload refused
    later (stale, a clock jump) cannot raise the ``seq`` the driver's next one is judged by.
    """

    def __init__(self, window_ns: int) -> None:
        self.window_ns = window_ns
        self.sender: tuple[str, int] | None = None
        self.last_seq = -1
        self.last_ns = 0
        #: senders the driver's stream has moved on from: a replay of an old run never returns
        self._retired: dict[tuple[str, int], None] = {}

    def refuse(self, header: Header, recv_ns: int) -> str | None:
        sender = (header.source, header.epoch)
        if self.sender is None:
            return None
        if sender == self.sender:
            return "feedback_replay" if header.seq <= self.last_seq else None
        if sender in self._retired or recv_ns - self.last_ns <= self.window_ns:
            return "feedback_other_sender"
        return None  # the driver's stream has lapsed: a restarted driver takes over

    def accept(self, header: Header, recv_ns: int) -> None:
        sender = (header.source, header.epoch)
        if sender != self.sender:
            if self.sender is not None:
                self._retired[self.sender] = None
                while len(self._retired) > _MAX_EPOCHS:
                    del self._retired[next(iter(self._retired))]
            self.sender, self.last_seq = sender, -1
        self.last_seq = max(self.last_seq, header.seq)
        self.last_ns = recv_ns
