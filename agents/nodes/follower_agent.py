"""A follower robot's agent: the base agent plus its predecessor's data.

* predecessor pose: buffered by step; which one a step uses is the pacing's (its step k-1 in
  lockstep, waited for up to the lockstep timeout; the newest in real time). The follower holds
  when that pose is older than the deadline (default 0.5 s) or the predecessor's liveliness
  token is gone, and rejoins on fresh data.
* predecessor poses from another source, replayed within an epoch, or from two interleaved epochs
  (an impostor using the predecessor's name) are refused and counted by reason
  (:mod:`convoy.agents.runtime.intake`); during such a conflict the follower holds and its status
  says why.
* the wheel envelope the chain passed down, in the predecessor's status: adopted from the source
  whose poses are followed only (``wrong_source`` otherwise) and passed on in ours.
* its own relative sensor on the predecessor (``track`` mode; docs/relative.md): measurements read
  at its feedback and fused by the logic.
* mimic (``--follower-mode mimic``, the paper's replay): the leader's encoder feedback instead of
  its pose, replayed in order (in lockstep only up to step k-1).
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict

from convoy.agents.core.build import RobotConfig, build_follower
from convoy.agents.core.logic import Decision, FollowerLogic
from convoy.agents.core.safety import Watchdog
from convoy.agents.nodes.agent_base import RobotAgent
from convoy.agents.runtime.intake import PoseIntake
from convoy.agents.runtime.pacing import Pacing
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.bus import Received, Subscription
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EncoderFeedback, Pose, RelativeMeasurement, Status

__all__ = ["NO_STEP", "FollowerAgent"]

log = logging.getLogger("convoy.agent")

#: Above every step: "no step wanted".
NO_STEP = 2**63


class FollowerAgent(RobotAgent[FollowerLogic]):
    """A follower's agent: follows ``config.follows``."""

    ROLE = "follower"

    def __init__(
        self,
        ctx: AgentContext,
        config: RobotConfig,
        *,
        pacing: Pacing | None = None,
        ttl: float = 0.3,
        deadline: float = 0.5,
        rearm_after: float = 2.0,
    ) -> None:
        if config.follows is None:
            raise ConfigError("a follower's agent needs the robot it follows")
        super().__init__(
            ctx, config, pacing=pacing, ttl=ttl, deadline=deadline, rearm_after=rearm_after
        )
        bus, fleet = ctx.bus, ctx.fleet
        follows: str = config.follows
        #: The wheel envelope the chain passed down (rad/s), or None before one is heard.
        self.envelope: float | None = None
        self.intake = PoseIntake(follows, self.deadline_ns)
        #: Lockstep: the predecessor step the loop is waiting for (none: its data need not wake
        #: the loop).
        self._pred_wanted = NO_STEP

        # Predecessor data is used at our own feedback, which wakes the loop anyway (and the
        # loop passes at least every 0.1 s for supervision): only a lockstep loop waiting for
        # step k-1 needs waking by it, which halves a follower's wake-ups.
        def wanted(rec: Received[Pose] | Received[EncoderFeedback]) -> bool:
            return rec.message.step >= self._pred_wanted

        self.pred_sub = bus.subscribe(keys.pose_key(fleet, follows), Pose, mode="queue")
        self.pred_sub.wake_when(wanted)
        self.pred_alive = bus.watch_alive(keys.alive_key(fleet, keys.ANY, follows))
        self.pred_status_sub = bus.subscribe(keys.status_key(fleet, follows), Status)
        # Its wheel envelope is read at our next feedback: no wake-up of its own.
        self.pred_status_sub.wake_when(lambda _rec: False)
        self.relative_sub: Subscription[RelativeMeasurement] | None = None
        if self.logic.mode == "track":
            # This robot's own sensor on its predecessor (docs/relative.md): read at our
            # feedback, each measurement fused once the predecessor's pose of its stamp is in.
            self.relative_sub = bus.subscribe(
                keys.relative_key(fleet, ctx.robot_id),
                RelativeMeasurement,
                mode="queue",
                maxlen=256,
            )
            self.relative_sub.wake_when(lambda _rec: False)
        self.lead_enc_sub: Subscription[EncoderFeedback] | None = None
        if self.logic.mode == "mimic":
            self.lead_enc_sub = bus.subscribe(
                keys.encoder_key(fleet, follows), EncoderFeedback, mode="queue", maxlen=1024
            )
            self.lead_enc_sub.wake_when(wanted)
        self.pred_buf: OrderedDict[int, Received[Pose]] = OrderedDict()
        self.pred_latest: Received[Pose] | None = None
        self.lead_fb_step = -1
        self.lead_fb_recv_ns = 0
        self.lead_pending: list[EncoderFeedback] = []
        self.pred_watch = Watchdog(deadline, rearm_after)

    def _new_logic(self, config: RobotConfig) -> FollowerLogic:
        return build_follower(config)

    # -- inputs ---------------------------------------------------------------------------------
    def _poll_inputs(self) -> None:
        accepted = 0
        for rec in self.pred_sub.drain():
            why = self.intake.refuse(rec.message.header, rec.recv_ns)
            if why is not None:
                self.ctx.app_rejected[why] += 1
                continue
            accepted += 1
            self.pred_buf[rec.message.step] = rec
            self.pred_latest = rec
            while len(self.pred_buf) > 256:
                self.pred_buf.popitem(last=False)
        if accepted:
            self._accept_predecessor()
        srec = self.pred_status_sub.take()
        if srec is not None:
            self._envelope_from(srec.message)
        if self.lead_enc_sub is not None:
            for erec in self.lead_enc_sub.drain():
                self.lead_pending.append(erec.message)
                self.lead_fb_step = max(self.lead_fb_step, erec.message.step)
                self.lead_fb_recv_ns = erec.recv_ns

    def _accept_predecessor(self) -> None:
        if not self._pred_alive():
            return
        outage = self.pred_watch.accept(time.monotonic())
        if outage is not None:
            log.warning("predecessor %s back after a %.1f s outage", self.follows, outage.length)
            self._outage_ended(
                outage.long, f"predecessor outage {outage.length:.1f} s: waiting for resume"
            )

    def _envelope_from(self, st: Status) -> None:
        """Adopt the predecessor's wheel envelope (0 in its status: none) and pass it on in ours.
        Only from the source whose poses are followed: another session must not be able to
        loosen (or choke) a follower's wheels by publishing on the predecessor's status key."""
        src = st.header.source
        if src != self.follows and src != self.intake.source:
            self.ctx.app_rejected["wrong_source"] += 1
            return
        self.envelope = st.wheel_envelope if st.wheel_envelope > 0 else None
        self.status.envelope(self.envelope)

    def _pred_alive(self) -> bool:
        return bool(self.pred_alive.alive())

    def _supervise_inputs(self, now: float) -> None:
        if self.pred_watch.check(now, self._pred_alive()):
            log.warning("predecessor %s stale or lost: holding", self.follows)

    # -- deciding -------------------------------------------------------------------------------
    def _before_decide(self, step: int) -> None:
        self.pacing.await_step(step, self._wait_for_predecessor)

    def _wait_for_predecessor(self, step: int, timeout: float) -> None:
        """Wait until the predecessor's step-1 data is here (or it is gone), at most ``timeout``."""
        if step == 0:
            return
        mimic = self.lead_enc_sub is not None
        give_up = time.monotonic() + timeout
        # Set before the first poll: a pose arriving after that poll wakes the wait below.
        self._pred_wanted = step - 1
        try:
            while not self.ctx.stop.is_set():
                self._poll_events()
                have = self.lead_fb_step >= step - 1 if mimic else (step - 1) in self.pred_buf
                if have or self.logic.stopped or not self._pred_alive():
                    return
                if time.monotonic() > give_up:
                    self.ctx.app_rejected["lockstep_timeout"] += 1
                    log.warning("step %d: no predecessor data after %.1f s", step, timeout)
                    return
                self.ctx.bus.wakeup.wait(0.05)
                self.ctx.bus.wakeup.clear()
        finally:
            self._pred_wanted = NO_STEP

    def _feed_leader(self, up_to: int | None) -> None:
        """Mimic: hand the leader's feedback to the replay, up to step ``up_to`` (None: all)."""
        keep: list[EncoderFeedback] = []
        for fb in self.lead_pending:
            if up_to is None or fb.step <= up_to:
                self.logic.on_leader_feedback(fb)
            else:
                keep.append(fb)
        self.lead_pending = keep

    def _decide(self, rec: Received[EncoderFeedback]) -> Decision:
        fb = rec.message
        if self.lead_enc_sub is not None:
            self._feed_leader(self.pacing.leader_feed_limit(fb.step))
            fresh = self.pacing.leader_fresh(
                fb.step, self.lead_fb_step, self.lead_fb_recv_ns, self.deadline_ns
            )
            fresh = fresh and self._pred_alive()
            return self.logic.on_feedback(fb, None, fresh)
        now = time.time_ns()
        if self.intake.conflict(now):
            pred, fresh = None, False
        else:
            pred, fresh = self.pacing.predecessor(
                rec, self.pred_buf, self.pred_latest, self.deadline_ns, self._pred_alive, now
            )
        if self.relative_sub is not None:
            for m in self.relative_sub.drain():
                self.logic.on_relative(m.message)
        self.logic.envelope = self.envelope
        return self.logic.on_feedback(fb, pred, fresh)

    def _own_detail(self, d: Decision) -> str:
        return self.intake.conflict(time.time_ns()) or d.detail
