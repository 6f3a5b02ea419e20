"""What every robot agent does, whatever its role: supervision, latches, status and restart
detection around one robot's logic. A role (:mod:`~convoy.agents.nodes.leader_agent`,
:mod:`~convoy.agents.nodes.follower_agent`) adds its own inputs and how it decides; a
:class:`~convoy.agents.runtime.pacing.Pacing` given at construction says how time advances; an
executor (:mod:`~convoy.agents.nodes.executor`) decides when :meth:`RobotAgent.spin_once` runs.

Every feedback is answered the same way: the agent updates its estimate, publishes its pose (and
the reference point it tracks), computes the wheel command and publishes it with a time-to-live.
Everything else arrives as an event the same loop handles:

* ``estop``/``resume``: stop at once (a zero command is published immediately, not at the next
  feedback) and stay ``stopped`` until an explicit resume.
* feedback the pacing refuses (stale on receipt, a robot clock running ahead of the receiver's:
  ``stale_feedback``, ``feedback_time_jump``) is counted and not acted on: no command goes out,
  so the robot's own time-to-live stops it. So is feedback a newer one superseded before the loop
  reached it (``superseded_feedback``), with a warning at most every :data:`SUPERSEDED_LOG_S`: a
  loop slower than its robot's feedback (an overloaded agents host) shows in every status it
  sends, not only as steps missing from a report.

Supervision (a wall-clock check every pass of the loop, whether or not feedback arrives): with no
accepted feedback for ``--deadline`` s the agent is ``holding`` (``no feedback for X s``), its
reference paused, with one log line on loss and one on recovery giving the outage's length. An
outage longer than ``--rearm-after`` s (and a predecessor's, for a follower) latches a hold of its
own: ``holding`` (``outage X s: waiting for resume``) until a Resume names it; shorter ones end by
themselves and the leader re-times its reference from where the robot is. A robot restart (new
encoder epoch, step or robot_time going backwards) is ``fault`` (``robot restarted``): the
estimator takes the new counts as a new zero and the agent waits for a resume. In lockstep the
simulated world waits for the agents, so a wall-clock gap is no outage: it is reported, never
latched.

Priority of what the status says: ``stopped`` (e-stop) > a latched hold (``fault`` / ``holding``) >
``holding`` (no feedback) > the logic's own state.

The robot's parameters come from the robot: on its first feedback (the robot is surely up then) the
agent asks it for its ``spec`` (geometry, limits, encoder resolution, compass accuracy) and rebuilds
its logic from that; a robot that serves none has the encoder resolution of that first feedback
adopted. From then on a feedback whose ``ticks_per_rev`` disagrees is refused: status ``fault``, a
zero command, never a silent misreading of the encoders.
"""

from __future__ import annotations

import logging
import math
import time
from abc import ABC, abstractmethod
from dataclasses import replace
from typing import ClassVar, Generic, TypeVar

import msgspec
from convoy.agents.core.build import RobotConfig
from convoy.agents.core.logic import Decision, FollowerLogic, LeaderLogic
from convoy.agents.core.safety import AgeMeter, Watchdog, restart_reason
from convoy.agents.runtime.intake import FeedbackIntake
from convoy.agents.runtime.pacing import Pacing, RealTime
from convoy.agents.runtime.session import NO_FEEDBACK, AgentContext, AgentLatches, StatusPublisher
from convoy.protocol import keys
from convoy.protocol.bus import Publisher, Received
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import EncoderFeedback, Pose, SpecMessage, WheelCommand

__all__ = ["SUPERSEDED_LOG_S", "RobotAgent"]

log = logging.getLogger("convoy.agent")

NS = 1_000_000_000
#: At most one warning this often (s) about feedback superseded before the loop reached it.
SUPERSEDED_LOG_S = 30.0

L = TypeVar("L", LeaderLogic, FollowerLogic)


class RobotAgent(ABC, Generic[L]):
    """One robot's agent around its role's logic ``L``; a subclass is a role."""

    #: The role this agent reports in its status.
    ROLE: ClassVar[str]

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
        if rearm_after < deadline:
            raise ConfigError(
                f"--rearm-after ({rearm_after} s) must be at least --deadline ({deadline} s)"
            )
        self.ctx = ctx
        self.config = config
        self.logic: L = self._new_logic(config)
        self.pacing = RealTime() if pacing is None else pacing
        #: Whether the robot has said what it is (its spec, or its first feedback's resolution).
        self.robot_known = False
        self.follows = config.follows
        self.ttl = ttl
        self.deadline_ns = int(deadline * NS)
        self._error_hold: int | None = None
        bus, fleet, rid = ctx.bus, ctx.fleet, ctx.robot_id
        self.token = bus.declare_token(keys.alive_key(fleet, ctx.role, rid))
        self.estop = AgentLatches(bus, fleet)
        self.enc_sub = bus.subscribe(
            keys.encoder_key(fleet, rid), EncoderFeedback, mode="queue", maxlen=256
        )
        self.pose_pub = self._publisher(keys.pose_key(fleet, rid))
        self.ref_pub = self._publisher(keys.ref_key(fleet, rid))
        self.cmd_pub = self._publisher(keys.cmd_key(fleet, rid))
        self.status = StatusPublisher(ctx, self.ROLE, self.follows, latches=self.estop)
        self.last: Decision | None = None
        self.last_step = 0
        self.fb_watch = Watchdog(deadline, rearm_after)
        self.ages = AgeMeter()
        self.prev_fb: EncoderFeedback | None = None
        self.prev_fb_recv_ns = 0
        #: only the robot's own driver's feedback, in order: a stranger's or a replay is dropped
        self.fb_intake = FeedbackIntake(self.deadline_ns)
        #: superseded_feedback when it was last logged, and when (monotonic s)
        self._superseded_logged = (0, -math.inf)
        #: hold id -> the state it shows (``holding`` after an outage, ``fault`` after a restart)
        self.hold_states: dict[int, str] = {}

    def _publisher(self, key: str) -> Publisher:
        return self.ctx.bus.publisher(key, self.pacing.qos(key))

    # -- what a role provides -------------------------------------------------------------------
    @abstractmethod
    def _new_logic(self, config: RobotConfig) -> L:
        """This role's logic for ``config``."""

    @abstractmethod
    def _decide(self, rec: Received[EncoderFeedback]) -> Decision:
        """The decision on one accepted feedback."""

    def _poll_inputs(self) -> None:
        """Take what arrived on the role's own inputs (after the e-stop's)."""

    def _poll_work(self) -> None:
        """Work of the role's own that finishes between passes (before supervision)."""

    def _supervise_inputs(self, now: float) -> None:
        """The wall-clock check of the role's own inputs (``now``: monotonic s)."""

    def _before_decide(self, step: int) -> None:
        """Called before each decision, once the logic's holds are in force."""

    def _rebuilt(self) -> None:
        """The logic was rebuilt from a new config: carry the role's state over."""

    def _resumed(self) -> None:
        """The logic was just released from a hold."""

    def _bootstrap_more(self) -> None:
        """Late start: what the role asks a ground station for beyond its last pose."""

    def _own_detail(self, d: Decision) -> str:
        """The detail of a status the logic decided."""
        return d.detail

    def _close(self) -> None:
        """Release what the role holds, on the way out."""

    # -- start-up -------------------------------------------------------------------------------
    def bootstrap(self, timeout: float = 2.0) -> None:
        """Late start: fetch our last published pose (and the role's own state) if served.

        Only a ground station serves them, so wait (up to ``timeout``) for one to be alive first:
        a query sent before this new session has learned the station's queryables finds nothing.
        """
        bus, fleet, rid = self.ctx.bus, self.ctx.fleet, self.ctx.robot_id
        stations = bus.watch_alive(keys.alive_key(fleet, "ground", keys.ANY))
        give_up = time.monotonic() + timeout
        while not stations.alive() and time.monotonic() < give_up and not self.ctx.stop.is_set():
            bus.wakeup.wait(0.05)
            bus.wakeup.clear()
        found = bool(stations.alive())
        stations.close()
        if not found:
            log.info("no ground station alive: starting from the configured pose, no path")
            return
        try:
            poses = bus.get(keys.pose_key(fleet, rid), Pose, timeout=1.0)
            if poses:
                p = poses[-1].message
                self._rebuild(replace(self.config, start=(p.x, p.y, p.theta)))
                log.info("resumed from last known pose %.3f %.3f", p.x, p.y)
            self._bootstrap_more()
        except ConvoyError as exc:
            log.warning("bootstrap query failed: %s", exc)

    def start(self) -> None:
        """Say the agent is up (a bootstrapped path has already said "tracking")."""
        if not self.status.state:
            self.status.update("idle", detail="started")

    # -- the robot's own parameters ---------------------------------------------------------------
    def _rebuild(self, config: RobotConfig) -> None:
        """New logic for ``config`` (before any feedback is used); an e-stop stays."""
        old = self.logic
        self.config = config
        self.logic = self._new_logic(config)
        if old.stopped:
            self.logic.estop(old.stop_reason)
        self._rebuilt()

    def _learn_robot(self, fb: EncoderFeedback) -> None:
        """First feedback: adopt what the robot says about itself (its served spec, else the
        feedback's encoder resolution) before any estimate is made."""
        self.robot_known = True
        served: SpecMessage | None = None
        try:
            replies = self.ctx.bus.get(
                keys.spec_key(self.ctx.fleet, self.ctx.robot_id), SpecMessage, timeout=1.0
            )
            served = replies[-1].message if replies else None
        except ConvoyError as exc:
            log.warning("spec query failed: %s", exc)
        if served is None:
            log.info("the robot serves no spec: adopting %d ticks/rev", fb.ticks_per_rev)
            spec = msgspec.structs.replace(self.config.spec, ticks_per_rev=fb.ticks_per_rev)
            served = SpecMessage(spec=spec, compass_std=self.config.compass_std)
        config = self.config.with_robot(served)
        if config != self.config:
            log.info("robot spec %s, compass accuracy %.4f rad", served.spec, served.compass_std)
            self._rebuild(config)

    def _refuse_feedback(self, fb: EncoderFeedback) -> str | None:
        """Why this feedback cannot be used with the robot's spec (None: it can)."""
        want = self.logic.spec.ticks_per_rev
        if fb.ticks_per_rev != want:
            return f"encoder reports {fb.ticks_per_rev} ticks/rev, the robot's spec {want}"
        return None

    def _stop_now(self) -> None:
        self.cmd_pub.put(WheelCommand(left=0.0, right=0.0, ttl=self.ttl, step=self.last_step))

    # -- failsafes ------------------------------------------------------------------------------
    def _hold(self, state: str, reason: str) -> None:
        self.hold_states[self.estop.hold(reason)] = state

    def _blocked(self) -> tuple[str, str] | None:
        """What keeps the robot still, as (state, detail), or None."""
        if self.estop.stopped:
            return "stopped", self.estop.reason
        if self.estop.holds.active:
            # A restart (fault) outranks the outage that usually comes with it.
            held = [(self.hold_states.get(i, "holding"), i) for i in self.estop.holds.ids()]
            state, hid = max(held, key=lambda h: (h[0] == "fault", h[1] == held[-1][1]))
            return state, self.estop.holds.reason_of(hid)
        if self.fb_watch.lost and self.pacing.holds_on_silence:
            return "holding", self._no_feedback()
        return None

    def _no_feedback(self) -> str:
        age = self.fb_watch.age(time.monotonic())
        return f"{NO_FEEDBACK} for {math.floor(age * 2) / 2:.1f} s"  # half-second steps

    def _sync_block(self) -> None:
        """Pause or release the logic to match :meth:`_blocked`; say so in the status."""
        b = self._blocked()
        if b is not None:
            if not self.logic.stopped:
                self.logic.estop(b[1])
                self._stop_now()
            self.logic.stop_reason = b[1]
            self.status.update(b[0], detail=b[1])
        elif self.logic.stopped:
            self.logic.resume()
            self._resumed()
            self.status.update("idle", detail="resumed")

    def _supervise(self) -> None:
        now = time.monotonic()
        if self.fb_watch.check(now):
            log.warning("no feedback for %.1f s: holding", self.fb_watch.deadline)
        if self.fb_watch.lost and not self.pacing.holds_on_silence:
            # Reported, never held: the world waits for the agents.
            self.status.update("holding", detail=self._no_feedback())
        self._supervise_inputs(now)

    def _outage_ended(self, outage_long: bool, reason: str) -> None:
        """An outage of an input ended: a long one latches a hold where silence holds."""
        if outage_long and self.pacing.holds_on_silence:
            self._hold("holding", reason)

    def _accept_feedback(self, fb: EncoderFeedback) -> None:
        """Restart detection and the outage this feedback ends."""
        prev, self.prev_fb = self.prev_fb, fb
        why = None if prev is None else restart_reason(prev, fb)
        if why is not None:
            log.warning("robot restarted (%s): fault until resume", why)
            self.logic.estimator.rebase()
            self._hold("fault", f"robot restarted: {why}")
        outage = self.fb_watch.accept(time.monotonic())
        if outage is not None:
            log.warning("feedback back after a %.1f s outage", outage.length)
            self._outage_ended(outage.long, f"outage {outage.length:.1f} s: waiting for resume")

    def _poll_events(self) -> None:
        change = self.estop.poll()
        for hid in self.estop.released:
            self.hold_states.pop(hid, None)
        if change == "estop":
            # At once, not at the next feedback.
            self.logic.estop(self.estop.reason)
            self._stop_now()
        self._poll_inputs()

    # -- feedback -------------------------------------------------------------------------------
    def _from_driver(self, rec: Received[EncoderFeedback]) -> bool:
        """Whether ``rec`` is the robot's own driver's next feedback (else counted, dropped)."""
        why = self.fb_intake.refuse(rec.message.header, rec.recv_ns)
        if why is not None:
            self.ctx.app_rejected[why] += 1
        return why is None

    def handle_feedback(self, rec: Received[EncoderFeedback]) -> None:
        fb = rec.message
        if not self._from_driver(rec):
            return
        age_ns = self.ages.age_ns(fb.header, rec.recv_ns)  # always: it learns the sender's clock
        if self.pacing.too_old(age_ns, self.deadline_ns):
            self.ctx.app_rejected["stale_feedback"] += 1
            return
        if self.pacing.time_jumps(self.prev_fb, self.prev_fb_recv_ns, rec):
            self.ctx.app_rejected["feedback_time_jump"] += 1
            return
        self.prev_fb_recv_ns = rec.recv_ns
        self.fb_intake.accept(fb.header, rec.recv_ns)
        if not self.robot_known:
            self._learn_robot(fb)
        self._accept_feedback(fb)
        refused = self._refuse_feedback(fb)
        if refused is not None:
            self.ctx.app_rejected["spec_mismatch"] += 1
            self.last_step = fb.step
            self._stop_now()
            self.status.update("fault", detail=refused, robot_time=fb.robot_time)
            return
        self._sync_block()
        self._before_decide(fb.step)
        d = self._decide(rec)
        self.last, self.last_step = d, fb.step
        self.pose_pub.put(d.pose)
        # A follower's reference is for plots: most stations take only the leaders' (what their
        # report reads), and unread references were a noticeable share of a large host's work.
        if d.ref is not None and self.ref_pub.wanted():
            self.ref_pub.put(
                Pose(x=d.ref[0], y=d.ref[1], theta=d.ref[2], robot_time=fb.robot_time, step=fb.step)
            )
        self.cmd_pub.put(WheelCommand(left=d.left, right=d.right, ttl=self.ttl, step=fb.step))
        b = self._blocked()
        own = (d.state, self._own_detail(d))
        state, detail = own if b is None else b
        self.status.update(state, detail=detail, error=d.tracking_error, robot_time=fb.robot_time)

    def _superseded(self, n: int) -> None:
        self.ctx.app_rejected["superseded_feedback"] += n
        count = self.ctx.app_rejected["superseded_feedback"]
        now = time.monotonic()
        last_count, last_at = self._superseded_logged
        if now - last_at >= SUPERSEDED_LOG_S:
            log.warning(
                "%d feedback samples superseded before this loop reached them (%d in all): "
                "the loop is slower than the robot's feedback",
                count - last_count,
                count,
            )
            self._superseded_logged = (count, now)

    # -- what an executor calls -----------------------------------------------------------------
    def spin_once(self) -> None:
        """One pass of the loop: events, then pending feedback (component tests call it)."""
        try:
            self._poll_events()
            self._poll_work()
            self._supervise()
            self._sync_block()
            # Judged before the backlog: a stranger's newer payload must not supersede the
            # driver's own.
            heard = [rec for rec in self.enc_sub.drain() if self._from_driver(rec)]
            pending, superseded = self.pacing.backlog(heard)
            if superseded:
                self._superseded(superseded)
            for rec in pending:
                self.handle_feedback(rec)
            if self.last is not None:
                self.status.refresh(
                    error=self.last.tracking_error, robot_time=self.last.pose.robot_time
                )
        except Exception as exc:  # one bad event must not stop the robot's agent loop
            self.ctx.app_rejected["internal_error"] += 1
            log.exception("agent loop error; stopping the robot and carrying on")
            self._stop_now()
            # A fault the operator must see and clear, never a frozen "tracking"; one hold for
            # a run of them, not one per step.
            if self._error_hold not in self.estop.holds.ids():
                self._error_hold = self.estop.hold(f"internal error: {type(exc).__name__}: {exc}")
                self.hold_states[self._error_hold] = "fault"
            self._sync_block()

    def shutdown(self) -> None:
        """Leave with the robot commanded to stop and a last status saying so."""
        self._stop_now()
        self.status.update("stopped", detail="agent exiting")
        self._close()
