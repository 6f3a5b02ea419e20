"""The per-robot decision logic that every runner shares.

``convoy track`` (in-process, no middleware) and the leader/follower processes (over the bus) both
drive these classes, so a distributed run executes exactly the code of the deterministic in-process
run. The logic is pure: feedback and predecessor poses in, a pose and a wheel command out; the
caller owns the clock, the transport and the failsafes' inputs (staleness, liveliness, e-stop).

State machine of a robot's logic::

    idle --path--> tracking --e-stop--> stopped --resume--> tracking (or idle if no path)
                     |  ^                                 (never automatic: only an explicit resume)
     pred stale/lost |  | fresh predecessor data (followers)
                     v  |
                   holding

A leader whose reference has ended returns to ``idle`` with zero wheel speeds.

After a gap (the robot clock advanced more than ``retime_gap`` between two feedbacks: the robot
coasted to a stop on its command time-to-live while the network was down) or when the caller asks
(:meth:`LeaderLogic.retime`, after a resume), the leader does not chase the reference it would have
reached: it re-times it from the point nearest the robot and ramps the reference speed up from the
robot's own speed at the path's acceleration, so no wheel exceeds the path's own speed profile
because of the gap.

Every robot of a convoy keeps its wheels within the path's **wheel envelope**
(:func:`wheel_envelope`: the reference's peak wheel speed + 8 %). A leader scales both wheels
down to it and its reference clock gives way by the same share; a follower's governor is bounded
by it once the chain has passed it down (each agent's status carries it to the next robot), so a
follower catching up behind another that is catching up does not compound the two margins.
"""

from __future__ import annotations

import math
from dataclasses import replace

from convoy.agents.core.controllers import PointToPointController, make_controller, to_wheels
from convoy.agents.core.estimator import Estimate, Estimator
from convoy.agents.core.follower import FLOOR_SHARE, MimicFollower, PathFollower
from convoy.agents.core.relative_fusion import (
    DeadReckoning,
    RelativeFusion,
    RelativeMeasurement,
)
from convoy.agents.core.trajectories import (
    DEFAULT_ACCEL,
    RefSample,
    Trajectory,
    trajectory_from_path,
)
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EncoderFeedback, Path, Pose
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec
from msgspec import Struct

__all__ = [
    "Decision",
    "FollowerLogic",
    "LeaderLogic",
    "goto_targets",
    "pose_from_estimate",
    "wheel_envelope",
]

#: How every robot fuses its encoders and compass (see :mod:`convoy.agents.core.estimator`).
ESTIMATOR_FUSION = "auto"
#: Largest predecessor-pose age (s) a follower extrapolates over.
MAX_PRED_AGE = 0.1
PRED_STALE = "predecessor stale or lost"
#: Largest constant-time headway a follower accepts, s.
MAX_HEADWAY = 5.0
#: Robot-clock gap (s) between two feedbacks after which a leader re-times its reference.
RETIME_GAP = 0.5
#: Reference time searched either side of the paused reference for the point nearest the robot, s.
RETIME_WINDOW = 2.0
#: Spacing (m) of the points a named shape becomes for the point-to-point law.
GOTO_SPACING = 0.1
#: Share above the path's peak wheel speed that no robot's wheel command exceeds (the fleet's
#: promise is the profile + 10 %; 2 % is left for a motor that overshoots its command).
ENVELOPE_MARGIN = 0.08


def wheel_envelope(traj: Trajectory, spec: RobotSpec) -> float:
    """The wheel speed (rad/s) no robot of a convoy on ``traj`` is commanded beyond: the path's own
    peak wheel speed plus :data:`ENVELOPE_MARGIN`, and never below the floor every robot needs to
    steer near rest. Tracking noise (the leader correcting its position, a follower its gap)
    otherwise drove wheels 14-29 % above the profile, and catching up after an outage 136 %."""
    return max(
        FLOOR_SHARE * spec.max_wheel_speed, (1.0 + ENVELOPE_MARGIN) * traj.peak_wheel_speed(spec)
    )


def goto_targets(path: Path, traj: Trajectory) -> list[tuple[float, float]]:
    """The point series the ``goto`` law drives through: a waypoint path's own points (once per
    repetition: an open path drives back to its first point), or a named shape's reference
    geometry every :data:`GOTO_SPACING` m."""
    if path.shape == "waypoints":
        return [(float(x), float(y)) for x, y in path.points] * path.repetitions
    n = max(2, math.ceil(traj.length / GOTO_SPACING) + 1)
    return [(float(x), float(y)) for x, y in traj.points(n)[1:]]


class Decision(Struct, frozen=True):
    """What a robot's logic decided for one feedback: the pose to publish and the wheel command."""

    pose: Pose
    left: float
    right: float
    state: str
    tracking_error: float
    step: int
    ref: tuple[float, float, float] | None = None
    detail: str = ""
    gap_error: float = 0.0


def pose_from_estimate(est: Estimate, step: int) -> Pose:
    return Pose(
        x=est.x,
        y=est.y,
        theta=est.theta,
        v=est.v,
        w=est.w,
        quality=min(1.0, max(0.0, est.quality)),
        arc_length=est.arc_length,
        robot_time=est.robot_time,
        step=step,
    )


class _RobotLogic:
    def __init__(
        self,
        spec: RobotSpec,
        start: tuple[float, float, float],
        compass_std: float = DEFAULT_COMPASS_STD,
    ) -> None:
        self.spec = spec
        self.estimator = Estimator(spec, *start, fusion=ESTIMATOR_FUSION, compass_std=compass_std)
        self.last_v = 0.0
        self.stopped = False
        self.stop_reason = ""
        self._last_time: float | None = None
        self._measures_speed = False

    def estop(self, reason: str = "") -> None:
        """Enter ``stopped``: every later decision is a zero command until :meth:`resume`."""
        self.stopped = True
        self.stop_reason = reason

    def resume(self) -> None:
        self.stopped = False
        self.stop_reason = ""

    def _estimate(self, fb: EncoderFeedback) -> tuple[Estimate, float]:
        # Firmware that does not measure wheel speeds reports 0: trust them once one was nonzero.
        self._measures_speed = self._measures_speed or fb.left_speed != 0.0 or fb.right_speed != 0.0
        speeds = (fb.left_speed, fb.right_speed) if self._measures_speed else None
        est = self.estimator.update(
            fb.left_ticks, fb.right_ticks, fb.heading, fb.robot_time, speeds
        )
        self.last_v = est.v
        dt = 0.0 if self._last_time is None else max(0.0, fb.robot_time - self._last_time)
        self._last_time = fb.robot_time
        return est, dt

    @staticmethod
    def _zero(pose: Pose, state: str, step: int, detail: str, err: float = 0.0) -> Decision:
        return Decision(pose, 0.0, 0.0, state, err, step, detail=detail)


class LeaderLogic(_RobotLogic):
    """The leader: tracks a time-parameterised reference under the chosen controller.

    The reference clock advances only while tracking, so an e-stop pauses the reference instead of
    letting it run away from the stopped robot.
    """

    def __init__(
        self,
        spec: RobotSpec,
        *,
        controller: str = "smc",
        start: tuple[float, float, float] = (0.0, 0.0, math.pi / 2),
        gains: dict[str, float] | None = None,
        compass_std: float = DEFAULT_COMPASS_STD,
        retime_gap: float = RETIME_GAP,
    ) -> None:
        super().__init__(spec, start, compass_std)
        self.default_controller = controller
        self.gains = dict(gains or {})
        self.controller_name = controller
        self.controller = make_controller(controller, spec, **self.gains)
        self.trajectory: Trajectory | None = None
        self.path_id: int | None = None
        self.t_ref = 0.0
        self.finished = False
        self.retime_gap = retime_gap
        #: Reference clock rate in [0, 1]: below 1 while ramping up after a re-time.
        self.rate = 1.0
        self._speed = 0.0
        self._retime = False
        self.retimes = 0
        #: The path's wheel envelope (rad/s), or None: no path, or the point-to-point law, whose
        #: own speed law stops at every point.
        self.envelope: float | None = None
        #: The reference speed of the last tracking step, m/s.
        self.ref_v = 0.0

    def set_path(self, path: Path) -> Trajectory:
        """Adopt a new path (raises InfeasibleError/ConfigError before changing anything)."""
        return self.adopt(path, trajectory_from_path(path, self.spec))

    def adopt(self, path: Path, traj: Trajectory) -> Trajectory:
        """Adopt ``path`` with its already built reference ``traj`` (built off the loop)."""
        name = path.controller or self.default_controller
        if name != self.controller_name:
            # The configured gains belong to the configured law; another one runs on its defaults.
            gains = self.gains if name == self.default_controller else {}
            self.controller = make_controller(name, self.spec, **gains)
            self.controller_name = name
        if isinstance(self.controller, PointToPointController):
            self.controller.set_targets(goto_targets(path, traj), path.speed)
        self.trajectory = traj
        self.envelope = (
            None
            if isinstance(self.controller, PointToPointController)
            else wheel_envelope(traj, self.spec)
        )
        self.path_id = path.path_id
        self.t_ref = 0.0
        self.finished = False
        self.rate = 1.0
        self._speed = path.speed
        self._retime = False
        # The SMC integrates v: start that integral from the speed the robot has now.
        self.controller.reset(self.last_v)
        # The reference starts at the next feedback: the robot time that passed while the path
        # was being built (0.2-0.4 s for a long one) must not put the reference ahead of a robot
        # at rest (it did: 12.9 rad/s against a 7.1 rad/s profile at the start of a circle).
        self._last_time = None
        return traj

    def join(self, t: float) -> None:
        """Start the adopted reference at trajectory time ``t``, from rest, instead of at the
        path's start: a leader restarted part-way along its path resumes from where it is (``t``
        from :meth:`Trajectory.nearest_time`). From the start, the reference would be behind the
        robot or on the path's far side, and the law tracks a reference behind it backwards, its
        heading error settling at pi."""
        self.t_ref = t
        self.rate = 0.0  # ramped up from rest, as after a re-time

    def drop_path(self) -> None:
        """Stop tracking: no path, the wheels at zero until another is adopted."""
        self.trajectory = None
        self.path_id = None
        self.envelope = None
        self.finished = False
        self.ref_v = 0.0

    def retime(self) -> None:
        """Re-time the reference from where the robot is at the next feedback (after a resume)."""
        self._retime = True

    def _nearest_t(self, traj: Trajectory, x: float, y: float) -> float:
        lo = max(0.0, self.t_ref - RETIME_WINDOW)
        hi = min(traj.duration, self.t_ref + RETIME_WINDOW)
        n = max(1, round((hi - lo) / 0.01))
        best, best_d = self.t_ref, math.inf
        for i in range(n + 1):
            t = lo + (hi - lo) * i / n
            r = traj.sample(t)
            d = (r.x - x) ** 2 + (r.y - y) ** 2
            if d < best_d:
                best, best_d = t, d
        return best

    def _advance(
        self, traj: Trajectory, est_x: float, est_y: float, dt: float
    ) -> tuple[RefSample, float]:
        """The reference for this feedback and the time step the controller integrates over
        (none across a gap: the SMC integrates its speed)."""
        if self._retime or dt > self.retime_gap:
            self._retime = False
            self.retimes += 1
            self.t_ref = self._nearest_t(traj, est_x, est_y)
            nominal = max(traj.sample(self.t_ref).v, 1e-3)
            self.rate = min(1.0, max(0.0, abs(self.last_v) / nominal))
            self.controller.reset(self.last_v)
            dt = 0.0
        ramp = 0.0
        if self.rate < 1.0:
            # The reference speed rate * v_ref grows by at most the path's acceleration.
            ramp = DEFAULT_ACCEL / max(self._speed, 0.05)
            self.rate = min(1.0, self.rate + ramp * dt)
        self.t_ref += dt * self.rate
        ref = traj.sample(self.t_ref)
        k = self.rate
        if k >= 1.0:
            return ref, dt
        scaled = replace(
            ref,
            v=ref.v * k,
            w=ref.w * k,
            dv=ref.dv * k * k + ramp * ref.v,
            dw=ref.dw * k * k + ramp * ref.w,
        )
        return scaled, dt

    def on_feedback(self, fb: EncoderFeedback) -> Decision:
        est, dt = self._estimate(fb)
        pose = pose_from_estimate(est, fb.step)
        if self.stopped:
            return self._zero(pose, "stopped", fb.step, self.stop_reason or "e-stop")
        traj = self.trajectory
        if traj is None:
            return self._zero(pose, "idle", fb.step, "no path")
        if self.finished:
            return self._zero(pose, "idle", fb.step, "path complete")
        if isinstance(self.controller, PointToPointController):
            # No schedule to re-time; a gap must not license a jump in speed, though.
            return self._goto(est, pose, fb.step, min(dt, 0.1))
        ref, dt = self._advance(traj, est.x, est.y, dt)
        self.ref_v = ref.v
        err = math.hypot(est.x - ref.x, est.y - ref.y)
        if self.t_ref > traj.duration and err < 0.05 and abs(est.v) < 0.01:
            self.finished = True
            return self._zero(pose, "idle", fb.step, "path complete", err)
        v, w = self.controller.compute(est.x, est.y, est.theta, ref, dt if dt > 0 else 1e-3)
        left, right = to_wheels(self.spec, v, w)
        peak = max(abs(left), abs(right))
        if self.envelope is not None and peak > self.envelope:
            # Both wheels scaled: the leader keeps the curvature its law asked for (cutting the
            # speed alone turned noisy heading corrections into spins on the spot).
            k = self.envelope / peak
            left, right = left * k, right * k
            # The schedule gives way: a reference that kept its pace would run away from a robot
            # its envelope holds back (2-pulse encoders: 0.8 m behind after 10 s). It slows by the
            # share cut and ramps back at the path's acceleration, as after a re-time.
            self.rate = min(self.rate, k)
        return Decision(pose, left, right, "tracking", err, fb.step, (ref.x, ref.y, ref.theta))

    def _goto(self, est: Estimate, pose: Pose, step: int, dt: float) -> Decision:
        ctrl = self.controller
        assert isinstance(ctrl, PointToPointController)
        v, w = ctrl.compute(est.x, est.y, est.theta, _NO_REF, dt if dt > 0 else 1e-3)
        target = ctrl.target
        if target is None:
            self.finished = True
            return self._zero(pose, "idle", step, "path complete")
        left, right = to_wheels(self.spec, v, w)
        # The "reference" of a point-to-point run is the point driven to, facing it.
        heading = math.atan2(target[1] - est.y, target[0] - est.x)
        return Decision(
            pose,
            left,
            right,
            "tracking",
            ctrl.leg_error(est.x, est.y),
            step,
            (target[0], target[1], heading),
        )


_NO_REF = RefSample(0.0, 0.0, 0.0)


class FollowerLogic(_RobotLogic):
    """A follower: closed-loop path following a gap behind its predecessor (``track``, default), or
    the paper's open-loop replay of the leader's wheel motion (``mimic``).

    The caller passes the predecessor pose to use (the one of the previous step in lockstep, the
    newest in real time) and whether it is fresh; a stale or lost predecessor makes it hold.

    Relative measurements of the predecessor (:meth:`on_relative`, or ``relative=`` of
    :meth:`on_feedback`, from the follower's own sensor) feed a
    :class:`~convoy.agents.core.relative_fusion.RelativeFusion`: from its first fused measurement
    on, the follower steers in the fused frame, and the decision's detail carries the measured
    spacing beside the desired one, the sensor's state and its counts (refreshed once a second of
    robot time, or when the sensor's state changes, so a status is not sent for every count). A
    follower that never gets one is exactly the follower without a sensor.

    Spacing policy: constant spacing, ``gap`` m of arc (the paper's 30 cm), or with ``headway``
    (s) > 0 constant time headway, ``gap + headway * v_pred``, ``gap`` then the standstill spacing.
    """

    def __init__(
        self,
        spec: RobotSpec,
        *,
        gap: float = 0.30,
        mode: str = "track",
        start: tuple[float, float, float] = (0.0, -0.30, math.pi / 2),
        controller: str | None = None,
        window: float | None = None,
        gains: dict[str, float] | None = None,
        compass_std: float = DEFAULT_COMPASS_STD,
        headway: float = 0.0,
    ) -> None:
        super().__init__(spec, start, compass_std)
        if not (math.isfinite(headway) and 0.0 <= headway <= MAX_HEADWAY):
            raise ConfigError(f"headway must be in 0..{MAX_HEADWAY} s, got {headway}")
        if mode not in ("track", "mimic"):
            raise ConfigError(f"follower mode must be 'track' or 'mimic', got {mode!r}")
        self.mode = mode
        self.gap = gap
        kwargs: dict[str, object] = {}
        if controller is not None:
            kwargs["controller"] = controller
        if window is not None:
            kwargs["window"] = window
        self.follower = PathFollower(spec, gap=gap, **kwargs, **(gains or {}))  # type: ignore[arg-type]
        self.mimic = MimicFollower(spec, gap=gap)
        #: The predecessor's pose stream by its epoch, and the offset that continues its arc
        #: length across a restart: a restarted agent counts from 0 again, from where its last
        #: run stopped, and without the offset its trail would look reversing for good.
        self._pred_epoch: int | None = None
        self._pred_offset = 0.0
        self.headway = headway
        if headway > 0.0:
            # The trail must reach past the largest spacing the policy can ask for.
            need = gap + headway * spec.max_linear_speed + 0.5
            self.follower.window = max(self.follower.window, need)
        #: The relative sensor's fusion (track mode); inactive until a measurement is fused.
        self.fusion: RelativeFusion | None = RelativeFusion() if mode == "track" else None
        self._detail = ("", -math.inf, "")  # (sensor state, robot time made, detail)
        self._smooth = False
        self._own_dr = DeadReckoning()
        self._pred_dr = DeadReckoning()

    def on_relative(self, m: RelativeMeasurement) -> None:
        """A measurement of the predecessor by this robot's relative sensor (any order: each
        waits for the predecessor pose of its stamp)."""
        if self.fusion is not None:
            self.fusion.add(m)

    def _relative_detail(self, fusion: RelativeFusion, now: float, gap_error: float) -> str:
        state = fusion.state(now)
        kept_state, made, text = self._detail
        if state == kept_state and now - made < 1.0:
            return text
        spacing = self.follower.gap + gap_error
        text = f"spacing {spacing:.3f} m (desired {self.follower.gap:.3f}); " + fusion.detail(now)
        self._detail = (state, now, text)
        return text

    @property
    def envelope(self) -> float | None:
        """The path's wheel envelope (rad/s) as passed down the chain, or None: until one is
        known only the predecessor-relative governor bounds the wheels."""
        return self.follower.envelope

    @envelope.setter
    def envelope(self, rad_s: float | None) -> None:
        ok = rad_s is not None and math.isfinite(rad_s) and rad_s > 0
        self.follower.envelope = rad_s if ok else None

    def resume(self) -> None:
        super().resume()
        self.follower.soft_start()

    def on_leader_feedback(self, fb: EncoderFeedback) -> None:
        """Mimic mode: the leader's encoder feedback, in order."""
        self.mimic.on_leader_feedback(fb.left_ticks, fb.right_ticks, fb.robot_time)

    def on_feedback(
        self,
        fb: EncoderFeedback,
        pred: Pose | None,
        fresh: bool,
        relative: RelativeMeasurement | None = None,
    ) -> Decision:
        est, dt = self._estimate(fb)
        pose = pose_from_estimate(est, fb.step)
        fusion = self.fusion
        # From the step after the first fused measurement on, both robots' poses are the ones
        # rebuilt from their arc length and heading (DeadReckoning: smooth, so the frame
        # offset can follow them); decided before this step's fusion, so the same in every run.
        smooth = fusion is not None and fusion.active
        if smooth != self._smooth:
            self._own_dr.reset()
            self._pred_dr.reset()
            self._smooth = smooth
            self.follower.measured(smooth)
        ox, oy, oth = est.x, est.y, est.theta
        if smooth:
            ox, oy, oth = self._own_dr.update(est.x, est.y, est.theta, est.arc_length)
        sx, sy = ox, oy
        if fusion is not None:
            fusion.own(fb.robot_time, ox, oy, oth)
            if relative is not None:
                fusion.add(relative)
        if self.stopped:
            return self._zero(pose, "stopped", fb.step, self.stop_reason or "e-stop")
        if self.mode == "mimic":
            if not fresh:
                return self._zero(pose, "holding", fb.step, "leader feedback stale")
            left, right = self.mimic.command(fb.robot_time)
            return Decision(pose, left, right, "tracking", 0.0, fb.step)
        if pred is None or not fresh:
            hold = self.follower.hold()  # resets the inner law: nothing winds up while holding
            left, right = to_wheels(self.spec, hold.v, hold.w)
            return Decision(pose, left, right, "holding", 0.0, fb.step, detail=PRED_STALE)
        # The predecessor's pose is older than this feedback (by one control period in lockstep):
        # carry its arc length forward by its speed over that age. The age assumes the two robots'
        # clocks agree (one sim clock; synchronised clocks on hardware); it is clamped to
        # [0, MAX_PRED_AGE], so an unsynchronised clock costs at most that much extrapolation.
        age = min(MAX_PRED_AGE, max(0.0, fb.robot_time - pred.robot_time))
        epoch = pred.header.epoch
        if epoch != self._pred_epoch:
            trail = self.follower.trail
            if self._pred_epoch is not None and trail is not None:
                self._pred_offset = trail.latest_s - pred.arc_length
                if fusion is not None:
                    fusion.reset()  # a restarted predecessor's estimate is a new frame
            self._pred_epoch = epoch
        px, py, pth = pred.x, pred.y, pred.theta
        if smooth:
            s_pred = pred.arc_length + self._pred_offset
            px, py, pth = self._pred_dr.update(px, py, pth, s_pred)
        if fusion is not None:
            fusion.pred(pred.robot_time, px, py, pth)
            if fusion.active:
                # The follower steers in its predecessor's frame: the trail stays the
                # predecessor's own consistent history, and only the follower's pose now moves
                # through the offset, fused against the latest measurement. (v, w) are the same
                # in any frame.
                ox, oy, oth = fusion.inverse(ox, oy, oth)
        if self.headway > 0.0:
            self.follower.gap = self.gap + self.headway * max(0.0, pred.v)
        out = self.follower.compute(
            ox,
            oy,
            oth,
            px,
            py,
            pth,
            pred.v,
            pred.arc_length + self._pred_offset,
            dt if dt > 0 else 1e-3,
            age=age,
        )
        if out.state != "tracking":
            return self._zero(pose, out.state, fb.step, "predecessor reversing or stopped")
        left, right = to_wheels(self.spec, out.v, out.w)
        ref = out.reference
        err = math.hypot(ox - ref.x, oy - ref.y)
        detail = ""
        if fusion is not None and fusion.received:
            detail = self._relative_detail(fusion, fb.robot_time, out.gap_error)
            if fusion.active:
                rx, ry, rth = fusion.transform(ref.x, ref.y, ref.theta)
                # Back from the rebuilt frame to the robot's own estimate's.
                rx, ry = rx + est.x - sx, ry + est.y - sy
                ref = replace(ref, x=rx, y=ry, theta=rth)
        return Decision(
            pose,
            left,
            right,
            "tracking",
            err,
            fb.step,
            (ref.x, ref.y, ref.theta),
            gap_error=out.gap_error,
            detail=detail,
        )
