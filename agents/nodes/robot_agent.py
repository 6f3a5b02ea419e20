"""``convoy leader`` and ``convoy follower``: the robot agents, one OS process each.

The loop is driven by the robot's encoder feedback: on each feedback the agent updates its estimate,
publishes its pose (and the reference point it tracks), computes the wheel command and publishes it
with a time-to-live. Everything else arrives as an event the same loop handles:

* ``path`` (leader): a new reference; an infeasible one is refused (status ``fault``) and the old
  one kept.
* ``estop``/``resume``: stop at once (a zero command is published immediately, not at the next
  feedback) and stay ``stopped`` until an explicit resume.
* predecessor pose (follower): buffered by step. In lockstep the follower uses its predecessor's
  pose of step k-1 for its own step k (waiting for it up to a reported timeout), so runs are
  reproducible; in real time it uses the newest. It holds when that pose is older than the deadline
  (default 0.5 s) or the predecessor's liveliness token is gone, and rejoins on fresh data.
* stale feedback (older than the deadline on receipt) is counted and not acted on: no command goes
  out, so the robot's own time-to-live stops it. So is feedback whose ``robot_time`` runs ahead of
  the previous one by more than the receiver's clock allows (``feedback_time_jump``: more than
  10 x the wall time between their arrivals, plus 0.25 s; in real time only): copies of real
  feedback with a forged clock cannot throw a leader's reference forward.
* in real time, feedback that a newer one superseded before the loop reached it (the counts are
  cumulative: the newest answers for both) is counted (``superseded_feedback``), with a warning
  at most every :data:`SUPERSEDED_LOG_S`: a loop slower than its robot's feedback (an overloaded
  agents host) shows in every status it sends, not only as steps missing from a report.
* predecessor poses from another source, replayed within an epoch, or from two interleaved epochs
  (an impostor using the predecessor's name) are refused and counted by reason
  (:mod:`convoy.agents.runtime.intake`); during such a conflict the follower holds and its status
  says why.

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

import argparse
import logging
import math
import time
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import msgspec
from convoy.agents.core.build import RobotConfig, build_logic
from convoy.agents.core.logic import Decision, FollowerLogic, LeaderLogic
from convoy.agents.core.safety import AgeMeter, Supervisor, restart_reason
from convoy.agents.core.trajectories import Trajectory, build_cost, trajectory_from_path
from convoy.agents.runtime.agent import (
    NO_FEEDBACK,
    AgentContext,
    EStopLatch,
    StatusPublisher,
    add_agent_args,
    agent_session,
)
from convoy.agents.runtime.flags import parse_pose, positive
from convoy.agents.runtime.intake import PoseIntake
from convoy.protocol import keys
from convoy.protocol.bus import Publisher, Received
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import (
    CONTROLLERS,
    EncoderFeedback,
    Path,
    Pose,
    RelativeMeasurement,
    SpecMessage,
    Status,
    WheelCommand,
)
from convoy.protocol.robot import PROFILES

__all__ = [
    "RobotAgent",
    "add_robot_args",
    "add_supervision_args",
    "parse_pose",
    "run_robot_agent",
]

log = logging.getLogger("convoy.agent")

#: A live path may start at most this far from the robot, m (``--max-start-distance``).
DEFAULT_MAX_START_DISTANCE = 1.0
#: A path whose building takes longer is refused, s (``--path-build-timeout``).
DEFAULT_PATH_BUILD_TIMEOUT = 3.0
#: Paths cheaper than this (build_cost samples, a few tenths of a second) are built in the loop.
SYNC_BUILD_SAMPLES = 20_000

#: How much faster than the receiver's clock a robot's clock may run (a simulator paced at --speed
#: up to 10), and the slack on top, s: a few control periods of arrival jitter.
MAX_CLOCK_RATE = 10.0
TIME_JUMP_SLACK = 0.25
NS = 1_000_000_000
#: Above every step: "no step wanted".
NO_STEP = 2**63
#: At most one warning this often (s) about feedback superseded before the loop reached it.
SUPERSEDED_LOG_S = 30.0


def add_robot_args(p: argparse.ArgumentParser) -> None:
    add_agent_args(p)
    p.add_argument("--id", required=True, help="this robot's id")
    p.add_argument("--start", default=None, help="initial pose x,y,heading_deg")
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    p.add_argument(
        "--ttl", type=positive("--ttl"), default=0.3, help="command time-to-live, s (default 0.3)"
    )
    add_supervision_args(p)
    p.add_argument("--lockstep", action="store_true", help="answer every feedback in step order")
    p.add_argument(
        "--lockstep-timeout",
        type=positive("--lockstep-timeout"),
        default=5.0,
        help="s to wait for a step",
    )
    p.add_argument(
        "--max-start-distance",
        type=positive("--max-start-distance"),
        default=DEFAULT_MAX_START_DISTANCE,
        help="m: refuse a path that starts farther than this from the robot (default 1)",
    )
    p.add_argument(
        "--path-build-timeout",
        type=positive("--path-build-timeout"),
        default=DEFAULT_PATH_BUILD_TIMEOUT,
        help="s: refuse a path whose reference takes longer to build (default 3)",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default=None,
        help="a leader's law (default smc) or a follower's inner law (default kanayama; not goto)",
    )


def add_supervision_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--deadline",
        type=positive("--deadline"),
        default=0.5,
        help="s without fresh feedback (or predecessor data) before holding (default 0.5)",
    )
    p.add_argument(
        "--rearm-after",
        type=positive("--rearm-after"),
        default=2.0,
        help="an outage longer than this (s) holds until `convoy ground resume` (default 2)",
    )


class RobotAgent:
    """One robot's agent loop around a :class:`LeaderLogic` or :class:`FollowerLogic`."""

    def __init__(
        self,
        ctx: AgentContext,
        config: RobotConfig,
        *,
        ttl: float = 0.3,
        deadline: float = 0.5,
        rearm_after: float = 2.0,
        lockstep: bool = False,
        lockstep_timeout: float = 5.0,
        max_start_distance: float = DEFAULT_MAX_START_DISTANCE,
        path_build_timeout: float = DEFAULT_PATH_BUILD_TIMEOUT,
    ) -> None:
        if rearm_after < deadline:
            raise ConfigError(
                f"--rearm-after ({rearm_after} s) must be at least --deadline ({deadline} s)"
            )
        self.ctx = ctx
        self.config = config
        self.logic = build_logic(config)
        self.path: Path | None = None
        #: Whether the robot has said what it is (its spec, or its first feedback's resolution).
        self.robot_known = False
        follows = self.follows = config.follows
        logic = self.logic
        self.ttl = ttl
        self.deadline_ns = int(deadline * NS)
        self.lockstep = lockstep
        self.lockstep_timeout = lockstep_timeout
        self.max_start_distance = max_start_distance
        self.path_build_timeout = path_build_timeout
        #: a path being built aside: (path, future, give-up time on the monotonic clock)
        self._build: tuple[Path, Future[Trajectory], float] | None = None
        self._next_path: Path | None = None  # the newest path that arrived during a build
        self._builder: ThreadPoolExecutor | None = None
        self._error_hold: int | None = None
        bus, fleet, rid = ctx.bus, ctx.fleet, ctx.robot_id
        self.is_leader = isinstance(logic, LeaderLogic)
        self.token = bus.declare_token(keys.alive_key(fleet, ctx.role, rid))
        self.estop = EStopLatch(bus, fleet)
        self.enc_sub = bus.subscribe(
            keys.encoder_key(fleet, rid), EncoderFeedback, mode="queue", maxlen=256
        )
        self.path_sub = (
            bus.subscribe(keys.path_key(fleet, rid), Path, mode="queue", maxlen=16)
            if self.is_leader
            else None
        )
        self.pred_sub = None
        self.pred_alive = None
        self.pred_status_sub = None
        self.lead_enc_sub = None
        self.relative_sub = None
        #: The wheel envelope the chain passed down (rad/s), or None before one is heard.
        self.envelope: float | None = None
        self.intake = PoseIntake(follows or "", self.deadline_ns)
        #: Lockstep: the predecessor step the loop is waiting for (none: its data need not wake
        #: the loop).
        self._pred_wanted = NO_STEP
        if follows is not None:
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
            if isinstance(logic, FollowerLogic) and logic.mode == "track":
                # This robot's own sensor on its predecessor (docs/relative.md): read at our
                # feedback, each measurement fused once the predecessor's pose of its stamp is in.
                self.relative_sub = bus.subscribe(
                    keys.relative_key(fleet, rid), RelativeMeasurement, mode="queue", maxlen=256
                )
                self.relative_sub.wake_when(lambda _rec: False)
            if isinstance(logic, FollowerLogic) and logic.mode == "mimic":
                self.lead_enc_sub = bus.subscribe(
                    keys.encoder_key(fleet, follows), EncoderFeedback, mode="queue", maxlen=1024
                )
                self.lead_enc_sub.wake_when(wanted)

        def pub(key: str) -> Publisher:
            return bus.publisher(key, keys.qos_of(key, lockstep=lockstep))

        self.pose_pub = pub(keys.pose_key(fleet, rid))
        self.ref_pub = pub(keys.ref_key(fleet, rid))
        self.cmd_pub = pub(keys.cmd_key(fleet, rid))
        self.status = StatusPublisher(
            ctx, "leader" if self.is_leader else "follower", follows, latches=self.estop
        )
        self.pred_buf: OrderedDict[int, Received[Pose]] = OrderedDict()
        self.pred_latest: Received[Pose] | None = None
        self.lead_fb_step = -1
        self.lead_fb_recv_ns = 0
        self.lead_pending: list[EncoderFeedback] = []
        self.last: Decision | None = None
        self.last_step = 0
        self.fb_watch = Supervisor(deadline, rearm_after)
        self.pred_watch = Supervisor(deadline, rearm_after)
        self.ages = AgeMeter()
        self.prev_fb: EncoderFeedback | None = None
        self.prev_fb_recv_ns = 0
        #: superseded_feedback when it was last logged, and when (monotonic s)
        self._superseded_logged = (0, -math.inf)
        #: hold id -> the state it shows (``holding`` after an outage, ``fault`` after a restart)
        self.hold_states: dict[int, str] = {}

    # -- start-up -------------------------------------------------------------------------------
    def bootstrap(self, timeout: float = 2.0) -> None:
        """Late start: fetch our last published pose and (leader) the current path if served.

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
            if self.is_leader:
                paths = bus.get(keys.path_key(fleet, rid), Path, timeout=1.0)
                if paths:
                    self._set_path(paths[-1].message)
        except ConvoyError as exc:
            log.warning("bootstrap query failed: %s", exc)

    # -- the robot's own parameters ---------------------------------------------------------------
    def _rebuild(self, config: RobotConfig) -> None:
        """New logic for ``config`` (before any feedback is used); an e-stop and the path stay."""
        old = self.logic
        self.config = config
        self.logic = build_logic(config)
        if old.stopped:
            self.logic.estop(old.stop_reason)
        if isinstance(self.logic, LeaderLogic) and self.path is not None:
            try:
                self.logic.set_path(self.path)
                self.status.envelope(self.logic.envelope)
            except (ConvoyError, ValueError) as exc:
                self.ctx.app_rejected["infeasible_path"] += 1
                self.status.path(self.path.path_id, refused=True)
                self.status.update("fault", detail=f"path {self.path.path_id} refused: {exc}")
                self.path = None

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

    # -- events ---------------------------------------------------------------------------------
    def _set_path(self, path: Path) -> None:
        """Take a path: refused at once if it starts too far from the robot, whoever sent it (a
        station's served path at a restart is checked as a live one is: a path refused once must
        not drive the robot after a restart); built here when cheap, else aside (see
        :meth:`_poll_build`) while the loop carries on with the old path."""
        assert isinstance(self.logic, LeaderLogic)
        if self.logic.path_id == path.path_id:
            # A resend: the sender did not see our acknowledgement, so say it again.
            state = "stopped" if self.logic.stopped else "tracking"
            self.status.update(state, detail=f"path {path.path_id}", force=True)
            return
        if self._build is not None:
            if self._build[0].path_id != path.path_id:
                self._next_path = path  # latest wins once the running build is done
            return
        est = self.logic.estimator.current()
        far = math.hypot(path.start_x - est.x, path.start_y - est.y)
        if far > self.max_start_distance:
            self._refuse_path(
                path,
                "far_start_path",
                f"starts {far:.2f} m from the robot (at most {self.max_start_distance:g} m)",
            )
            return
        if self.lockstep or build_cost(path) <= SYNC_BUILD_SAMPLES:
            try:
                self._adopt(path, trajectory_from_path(path, self.logic.spec))
            except (ConvoyError, ValueError) as exc:
                self._refuse_path(path, "infeasible_path", str(exc))
            return
        if self._builder is None:
            self._builder = ThreadPoolExecutor(1, thread_name_prefix="path-build")
        fut = self._builder.submit(trajectory_from_path, path, self.logic.spec)
        self._build = (path, fut, time.monotonic() + self.path_build_timeout)

    def _adopt(self, path: Path, traj: Trajectory) -> None:
        assert isinstance(self.logic, LeaderLogic)
        self.logic.adopt(path, traj)
        self.path = path
        self.status.path(path.path_id)
        self.status.envelope(self.logic.envelope)
        self.status.update(
            "idle" if self.logic.stopped else "tracking", detail=f"path {path.path_id}"
        )

    def _refuse_path(self, path: Path, reason: str, why: str) -> None:
        self.ctx.app_rejected[reason] += 1
        self.status.path(path.path_id, refused=True)
        self.status.update("fault", detail=f"path {path.path_id} refused: {why}")

    def _poll_build(self) -> None:
        """Adopt or refuse the path being built aside, then start the one that waited."""
        if self._build is not None:
            path, fut, give_up = self._build
            if fut.done():
                self._build = None
                try:
                    self._adopt(path, fut.result())
                except (ConvoyError, ValueError) as exc:
                    self._refuse_path(path, "infeasible_path", str(exc))
            elif time.monotonic() > give_up:
                # The thread cannot be stopped; its result is dropped (its cost is capped).
                self._build = None
                self._refuse_path(
                    path,
                    "path_build_timeout",
                    f"building it took over {self.path_build_timeout:g} s",
                )
        if self._build is None and self._next_path is not None:
            path, self._next_path = self._next_path, None
            self._set_path(path)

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
        if self.fb_watch.lost and not self.lockstep:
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
            if isinstance(self.logic, LeaderLogic):
                self.logic.retime()
            self.status.update("idle", detail="resumed")

    def _supervise(self) -> None:
        now = time.monotonic()
        if self.fb_watch.check(now):
            log.warning("no feedback for %.1f s: holding", self.fb_watch.deadline)
            if self.lockstep:
                self.status.update("holding", detail=self._no_feedback())
        elif self.fb_watch.lost and self.lockstep:
            self.status.update("holding", detail=self._no_feedback())
        if self.follows is not None and self.pred_watch.check(now, self._pred_alive()):
            log.warning("predecessor %s stale or lost: holding", self.follows)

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
            if outage.long and not self.lockstep:
                self._hold("holding", f"outage {outage.length:.1f} s: waiting for resume")

    def _accept_predecessor(self) -> None:
        if not self._pred_alive():
            return
        outage = self.pred_watch.accept(time.monotonic())
        if outage is not None:
            log.warning("predecessor %s back after a %.1f s outage", self.follows, outage.length)
            if outage.long and not self.lockstep:
                self._hold(
                    "holding", f"predecessor outage {outage.length:.1f} s: waiting for resume"
                )

    def _poll_events(self) -> None:
        change = self.estop.poll()
        for hid in self.estop.released:
            self.hold_states.pop(hid, None)
        if change == "estop":
            # At once, not at the next feedback.
            self.logic.estop(self.estop.reason)
            self._stop_now()
        if self.path_sub is not None:
            for prec in self.path_sub.drain():
                self._set_path(prec.message)
        if self.pred_sub is not None:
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
        if self.pred_status_sub is not None:
            srec = self.pred_status_sub.take()
            if srec is not None:
                self._envelope_from(srec.message)
        if self.lead_enc_sub is not None and isinstance(self.logic, FollowerLogic):
            for erec in self.lead_enc_sub.drain():
                self.lead_pending.append(erec.message)
                self.lead_fb_step = max(self.lead_fb_step, erec.message.step)
                self.lead_fb_recv_ns = erec.recv_ns

    def _feed_leader(self, up_to: int | None) -> None:
        """Mimic: hand the leader's feedback to the replay, in lockstep only up to step k-1."""
        assert isinstance(self.logic, FollowerLogic)
        keep: list[EncoderFeedback] = []
        for fb in self.lead_pending:
            if up_to is None or fb.step <= up_to:
                self.logic.on_leader_feedback(fb)
            else:
                keep.append(fb)
        self.lead_pending = keep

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
        return self.pred_alive is not None and bool(self.pred_alive.alive())

    def _predecessor_for(self, fb: Received[EncoderFeedback]) -> tuple[Pose | None, bool]:
        """The predecessor pose to use for our step, and whether it is fresh."""
        now, step = time.time_ns(), fb.message.step
        if self.intake.conflict(now):
            return None, False
        if self.lockstep:
            if step == 0:
                return None, False
            rec = self.pred_buf.get(step - 1)
            if rec is None:
                return None, False
            return rec.message, self._pred_alive()
        rec = self.pred_latest
        if rec is None:
            return None, False
        fresh = (now - rec.recv_ns) <= self.deadline_ns and self._pred_alive()
        # Each robot's clock is its own (its firmware's or its simulator's), so the logic must not
        # subtract the predecessor's robot_time from ours: re-time its pose on our clock by its
        # age on our receive clock (unsynchronised clocks made followers surge on every change
        # of speed, 8.2 rad/s against a 7.1 rad/s profile).
        age = max(0.0, (fb.recv_ns - rec.recv_ns) / NS)
        retimed = msgspec.structs.replace(
            rec.message, robot_time=max(0.0, fb.message.robot_time - age)
        )
        return retimed, fresh

    def _wait_for_predecessor(self, step: int) -> None:
        """Lockstep: wait until the predecessor's step-1 data is here (or it is gone)."""
        if step == 0 or self.follows is None:
            return
        mimic = self.lead_enc_sub is not None
        give_up = time.monotonic() + self.lockstep_timeout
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
                    log.warning(
                        "step %d: no predecessor data after %.1f s", step, self.lockstep_timeout
                    )
                    return
                self.ctx.bus.wakeup.wait(0.05)
                self.ctx.bus.wakeup.clear()
        finally:
            self._pred_wanted = NO_STEP

    def _decide(self, rec: Received[EncoderFeedback]) -> Decision:
        fb = rec.message
        if isinstance(self.logic, LeaderLogic):
            return self.logic.on_feedback(fb)
        if self.lead_enc_sub is not None:
            self._feed_leader(fb.step - 1 if self.lockstep else None)
            if self.lockstep:
                fresh = self.lead_fb_step >= fb.step - 1 and fb.step > 0
            else:
                fresh = time.time_ns() - self.lead_fb_recv_ns <= self.deadline_ns
            fresh = fresh and self._pred_alive()
            return self.logic.on_feedback(fb, None, fresh)
        pred, fresh = self._predecessor_for(rec)
        if self.relative_sub is not None:
            for m in self.relative_sub.drain():
                self.logic.on_relative(m.message)
        self.logic.envelope = self.envelope
        return self.logic.on_feedback(fb, pred, fresh)

    def _time_jumps(self, rec: Received[EncoderFeedback]) -> bool:
        """Whether this feedback's robot clock ran ahead of the receiver's by more than a real
        robot's (a simulator paced up to 10x included). Lockstep worlds run unpaced: not judged."""
        prev = self.prev_fb
        if prev is None or self.lockstep or prev.header.epoch != rec.message.header.epoch:
            return False
        wall = max(0, rec.recv_ns - self.prev_fb_recv_ns) / 1e9
        return rec.message.robot_time - prev.robot_time > MAX_CLOCK_RATE * wall + TIME_JUMP_SLACK

    def handle_feedback(self, rec: Received[EncoderFeedback]) -> None:
        fb = rec.message
        if self.ages.age_ns(fb.header, rec.recv_ns) > self.deadline_ns and not self.lockstep:
            self.ctx.app_rejected["stale_feedback"] += 1
            return
        if self._time_jumps(rec):
            self.ctx.app_rejected["feedback_time_jump"] += 1
            return
        self.prev_fb_recv_ns = rec.recv_ns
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
        if self.lockstep:
            self._wait_for_predecessor(fb.step)
        d = self._decide(rec)
        self.last, self.last_step = d, fb.step
        self.pose_pub.put(d.pose)
        # A follower's reference is for plots: most stations take only the leaders' (what their
        # report reads), and 49 unread references a step were 6 % of a 50-robot host's work.
        if d.ref is not None and self.ref_pub.wanted():
            self.ref_pub.put(
                Pose(x=d.ref[0], y=d.ref[1], theta=d.ref[2], robot_time=fb.robot_time, step=fb.step)
            )
        self.cmd_pub.put(WheelCommand(left=d.left, right=d.right, ttl=self.ttl, step=fb.step))
        b = self._blocked()
        own = (d.state, self.intake.conflict(time.time_ns()) or d.detail)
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

    def spin_once(self) -> None:
        """One pass of the loop: events, then pending feedback (component tests call it)."""
        try:
            self._poll_events()
            self._poll_build()
            self._supervise()
            self._sync_block()
            pending = self.enc_sub.drain()
            if not self.lockstep and len(pending) > 1:
                self._superseded(len(pending) - 1)
                pending = pending[-1:]  # cumulative ticks: the newest feedback supersedes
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

    def run(self, duration: float | None = None) -> None:
        end = None if duration is None else time.monotonic() + duration
        if not self.status.state:  # a bootstrapped path has already said "tracking"
            self.status.update("idle", detail="started")
        while not self.ctx.stop.is_set():
            if end is not None and time.monotonic() > end:
                break
            self.ctx.bus.wakeup.wait(0.1)
            self.ctx.bus.wakeup.clear()
            self.spin_once()
        self.shutdown()

    def shutdown(self) -> None:
        """Leave with the robot commanded to stop and a last status saying so."""
        self._stop_now()
        self.status.update("stopped", detail="agent exiting")
        if self._builder is not None:
            self._builder.shutdown(wait=False, cancel_futures=True)


#: s a starting agent listens for another live agent of its id before it says anything itself.
SECOND_AGENT_WAIT = 0.3


def refuse_a_second_agent(ctx: AgentContext, rid: str, wait: float = SECOND_AGENT_WAIT) -> None:
    """ConfigError when a leader or follower agent for ``rid`` is alive in the fleet already: two
    would drive one robot and its followers would hold on their two epochs. Looked for before
    this process declares its token or publishes: tokens of one key cannot be told apart, and a
    second epoch on the pose key is what makes followers hold. A killed agent's token is gone
    within milliseconds, so a restart is not refused; a frozen one's lasts the link lease."""
    watch = ctx.bus.watch_alive(keys.alive_key(ctx.fleet, keys.ANY, rid))
    try:
        give_up = time.monotonic() + wait
        while True:
            held = sorted(
                k for k in watch.alive() if keys.parse_key(k).role in ("leader", "follower")
            )
            if held or time.monotonic() >= give_up or ctx.stop.is_set():
                break
            ctx.bus.wakeup.wait(0.02)
            ctx.bus.wakeup.clear()
    finally:
        watch.close()
    if held:
        raise ConfigError(
            f"--id {rid}: another agent for {rid} is alive in fleet {ctx.fleet!r} ({held[0]}); "
            "stop it first"
        )


def run_robot_agent(ns: argparse.Namespace, role: str) -> int:
    rid = keys.validate_id(ns.id, "--id")
    start = parse_pose(ns.start) if ns.start else None
    if role == "leader":
        config = RobotConfig(
            spec=PROFILES[ns.robot_profile], start=start, controller=ns.controller or "smc"
        )
    else:
        if ns.follow == rid:
            raise ConfigError(f"--follow {ns.follow}: a robot cannot follow itself (--id {rid})")
        config = RobotConfig(
            follows=keys.validate_id(ns.follow, "--follow"),
            spec=PROFILES[ns.robot_profile],
            start=start,
            follower_controller=ns.controller,
            gap=ns.gap,
            mode=ns.follower_mode,
            window=ns.window,
        )
    with agent_session(ns, role, rid) as ctx:
        refuse_a_second_agent(ctx, rid)
        agent = RobotAgent(
            ctx,
            config,
            ttl=ns.ttl,
            deadline=ns.deadline,
            rearm_after=ns.rearm_after,
            lockstep=ns.lockstep,
            lockstep_timeout=ns.lockstep_timeout,
            max_start_distance=ns.max_start_distance,
            path_build_timeout=ns.path_build_timeout,
        )
        if not ns.no_bootstrap:
            agent.bootstrap()
        agent.run(ns.duration)
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("leader", help="run a leader robot's agent")
    add_robot_args(p)
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="exit after this many s"
    )
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose/path")
    p.set_defaults(func=lambda ns: run_robot_agent(ns, "leader"))

    p = sub.add_parser("follower", help="run a follower robot's agent")
    add_robot_args(p)
    p.add_argument("--follow", required=True, help="id of the robot to follow")
    p.add_argument(
        "--gap", type=positive("--gap"), default=0.30, help="m of arc behind it (default 0.30)"
    )
    p.add_argument("--follower-mode", choices=["track", "mimic"], default="track")
    p.add_argument(
        "--window", type=positive("--window"), default=None, help="m of predecessor trail to keep"
    )
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="exit after this many s"
    )
    p.add_argument("--no-bootstrap", action="store_true", help="do not query last pose")
    p.set_defaults(func=lambda ns: run_robot_agent(ns, "follower"))
