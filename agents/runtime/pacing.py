"""How a robot agent's time advances: with the wall clock (:class:`RealTime`) or with the
simulated world's steps (:class:`Lockstep`). An agent is given one at construction and asks it,
never a flag, wherever the two differ.

* Real time: the robot runs whether or not the agent keeps up. Feedback older than the deadline
  on receipt is refused (``stale_feedback``), and so is feedback whose ``robot_time`` runs ahead of
  the previous one by more than the receiver's clock allows (``feedback_time_jump``: more than
  :data:`MAX_CLOCK_RATE` x the wall time between their arrivals, plus :data:`TIME_JUMP_SLACK`),
  so copies of real feedback with a forged clock cannot throw a leader's reference forward.
  Feedback a newer one superseded before the loop reached it is counted
  (``superseded_feedback``) and skipped: the counts are cumulative, the newest answers for both.
  Silence on the wall clock is an outage that holds the robot, and a long one latches a hold. A
  follower uses its predecessor's newest pose, re-timed on its own clock, fresh while younger
  than the deadline. A costly path is built aside while the loop carries on.
* Lockstep: the simulated world waits for the agents, so every feedback is answered in step
  order, none is stale and a wall-clock gap is reported, never held or latched. A follower
  uses its predecessor's pose of step k-1 for its own step k, waiting for it up to
  :attr:`Lockstep.timeout` (``lockstep_timeout``), so runs are reproducible. Paths are built in
  the loop, so a path is adopted at the step it arrived.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping

import msgspec
from convoy.agents.core.trajectories import build_cost
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Received
from convoy.protocol.messages import EncoderFeedback, Path, Pose

__all__ = [
    "MAX_CLOCK_RATE",
    "SYNC_BUILD_SAMPLES",
    "TIME_JUMP_SLACK",
    "Lockstep",
    "Pacing",
    "RealTime",
]

NS = 1_000_000_000
#: How much faster than the receiver's clock a robot's clock may run (a simulator paced at --speed
#: up to 10), and the slack on top, s: a few control periods of arrival jitter.
MAX_CLOCK_RATE = 10.0
TIME_JUMP_SLACK = 0.25
#: Paths cheaper than this (build_cost samples, a few tenths of a second) are built in the loop.
SYNC_BUILD_SAMPLES = 20_000

Feedback = Received[EncoderFeedback]


class Pacing(ABC):
    """What differs between an agent driven by the wall clock and one driven by world steps."""

    #: The ``--lockstep`` flag's value for this pacing.
    lockstep: bool
    #: Whether silence on the wall clock holds the robot (and a long one latches a hold).
    holds_on_silence: bool

    def qos(self, key: str) -> QoS:
        """The delivery class of what the agent publishes on ``key``."""
        return keys.qos_of(key, lockstep=self.lockstep)

    @abstractmethod
    def too_old(self, age_ns: int, deadline_ns: int) -> bool:
        """Whether feedback of this age on receipt is refused as stale."""

    @abstractmethod
    def time_jumps(self, prev: EncoderFeedback | None, prev_recv_ns: int, rec: Feedback) -> bool:
        """Whether this feedback's robot clock ran ahead of the receiver's by more than a real
        robot's may."""

    @abstractmethod
    def backlog(self, pending: list[Feedback]) -> tuple[list[Feedback], int]:
        """The feedback to answer of what is pending, and how many were superseded."""

    @abstractmethod
    def builds_inline(self, path: Path) -> bool:
        """Whether a leader builds this path's reference in its loop (else aside)."""

    @abstractmethod
    def await_step(self, step: int, wait: Callable[[int, float], None]) -> None:
        """Before a follower decides its ``step``: ``wait(step, timeout)`` for its predecessor's
        data of the step before, or nothing if it does not wait."""

    @abstractmethod
    def predecessor(
        self,
        fb: Feedback,
        by_step: Mapping[int, Received[Pose]],
        latest: Received[Pose] | None,
        deadline_ns: int,
        alive: Callable[[], bool],
        now_ns: int,
    ) -> tuple[Pose | None, bool]:
        """The predecessor pose a follower uses for its step ``fb``, and whether it is fresh."""

    @abstractmethod
    def leader_feed_limit(self, step: int) -> int | None:
        """Mimic: the last step of the leader's feedback to replay before step ``step`` (None:
        all that arrived)."""

    @abstractmethod
    def leader_fresh(self, step: int, last_step: int, last_recv_ns: int, deadline_ns: int) -> bool:
        """Mimic: whether the leader's feedback is fresh enough to replay for step ``step``."""


class RealTime(Pacing):
    """The wall clock drives the robot; the agent answers the newest feedback."""

    lockstep = False
    holds_on_silence = True

    def too_old(self, age_ns: int, deadline_ns: int) -> bool:
        return age_ns > deadline_ns

    def time_jumps(self, prev: EncoderFeedback | None, prev_recv_ns: int, rec: Feedback) -> bool:
        if prev is None or prev.header.epoch != rec.message.header.epoch:
            return False
        wall = max(0, rec.recv_ns - prev_recv_ns) / 1e9
        return rec.message.robot_time - prev.robot_time > MAX_CLOCK_RATE * wall + TIME_JUMP_SLACK

    def backlog(self, pending: list[Feedback]) -> tuple[list[Feedback], int]:
        if len(pending) > 1:
            return pending[-1:], len(pending) - 1  # cumulative ticks: the newest supersedes
        return pending, 0

    def builds_inline(self, path: Path) -> bool:
        return build_cost(path) <= SYNC_BUILD_SAMPLES

    def await_step(self, step: int, wait: Callable[[int, float], None]) -> None:
        return None

    def predecessor(
        self,
        fb: Feedback,
        by_step: Mapping[int, Received[Pose]],
        latest: Received[Pose] | None,
        deadline_ns: int,
        alive: Callable[[], bool],
        now_ns: int,
    ) -> tuple[Pose | None, bool]:
        rec = latest
        if rec is None:
            return None, False
        fresh = (now_ns - rec.recv_ns) <= deadline_ns and alive()
        # Each robot's clock is its own (its firmware's or its simulator's), so the logic must not
        # subtract the predecessor's robot_time from ours: re-time its pose on our clock by its
        # age on our receive clock (unsynchronised clocks made followers surge on every change
        # of speed).
        age = max(0.0, (fb.recv_ns - rec.recv_ns) / NS)
        retimed = msgspec.structs.replace(
            rec.message, robot_time=max(0.0, fb.message.robot_time - age)
        )
        return retimed, fresh

    def leader_feed_limit(self, step: int) -> int | None:
        return None

    def leader_fresh(self, step: int, last_step: int, last_recv_ns: int, deadline_ns: int) -> bool:
        return time.time_ns() - last_recv_ns <= deadline_ns


class Lockstep(Pacing):
    """The world's steps drive the robot: every feedback is answered, in step order, and a
    follower's step k uses its predecessor's step k-1 (waited for up to ``timeout`` s)."""

    lockstep = True
    holds_on_silence = False

    def __init__(self, timeout: float = 5.0) -> None:
        self.timeout = timeout

    def too_old(self, age_ns: int, deadline_ns: int) -> bool:
        return False

    def time_jumps(self, prev: EncoderFeedback | None, prev_recv_ns: int, rec: Feedback) -> bool:
        return False  # lockstep worlds run unpaced: not judged

    def backlog(self, pending: list[Feedback]) -> tuple[list[Feedback], int]:
        return pending, 0

    def builds_inline(self, path: Path) -> bool:
        return True

    def await_step(self, step: int, wait: Callable[[int, float], None]) -> None:
        wait(step, self.timeout)

    def predecessor(
        self,
        fb: Feedback,
        by_step: Mapping[int, Received[Pose]],
        latest: Received[Pose] | None,
        deadline_ns: int,
        alive: Callable[[], bool],
        now_ns: int,
    ) -> tuple[Pose | None, bool]:
        step = fb.message.step
        if step == 0:
            return None, False
        rec = by_step.get(step - 1)
        if rec is None:
            return None, False
        return rec.message, alive()

    def leader_feed_limit(self, step: int) -> int | None:
        return step - 1

    def leader_fresh(self, step: int, last_step: int, last_recv_ns: int, deadline_ns: int) -> bool:
        return last_step >= step - 1 and step > 0
