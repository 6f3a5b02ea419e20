"""Pose estimation from wheel encoders and an optional compass: what a robot's agent believes.

The estimator is pure: counts, heading and the robot's own clock come in, an :class:`Estimate`
goes out; no I/O, no wall clock. It runs identically on simulated and real feedback.

Dead reckoning. Tick deltas are taken modulo ``2**counter_bits`` (small firmware counters wrap;
the difference is the shortest signed one), turned into wheel travel with the nominal spec, and the
pose moves along the exact arc (:func:`protocol.angles.arc_step`). The first update only sets the
reference counts. ``arc_length`` sums the signed travel (reversing decreases it).

Heading fusion: a first-order complementary filter. Odometry is trusted at high frequency (it is
smooth but its heading drifts without bound: a 1 % wheel mismatch on a 12 cm track is ~0.08 rad/m);
the compass at low frequency (it is absolute but noisy, biased and distorted). After the odometry
step, ``theta += alpha * wrap(heading - theta)`` with ``alpha = 1 - exp(-compass_gain * dt)``,
``dt`` the robot-time since the previous update: a crossover time constant of ``1 / compass_gain``
seconds, independent of the update rate. The default 2 /s (0.5 s) is from a sweep over 0.5-8 /s on
60 s circles (``realistic`` with 2 deg distortion, 6 seeds, 100 Hz): the worst heading error was
least at 1-2 /s (0.060 rad; 0.074 at 0.5, 0.067 at 8, where compass noise passes), position error
fell only slowly with gain (it is set by the compass's bias and distortion, which pass through any
such filter), and on the ``paper`` 2 pulses/rev encoder, whose 0.8 rad heading jump per tick wants
a fast filter, 2 /s was within 3 % of the best. These bound the accuracy to a few degrees.

Kalman fusion (``fusion="kalman"``, or ``"auto"``: chosen when one tick turns the robot by at most
0.02 rad and the compass is not declared exact). An extended Kalman filter over
``[x, y, theta, b, eps, c, d1, d2]``: the pose, the odometric heading drift per metre ``b`` (a
wheel-radius mismatch: 2.3 % on a 12 cm track is 0.19 rad/m), a turn-scale error ``eps`` (half
track), the compass bias ``c`` and its first-harmonic (hard-iron) distortion
``d1 sin(theta) + d2 cos(theta)``. Because the position is a state, a compass fix that revises the
heading or the drift also revises the position it was integrated into (the complementary filter
cannot undo a past heading error). On ``realistic`` (6 seeds, 60 s, 1 m, 0.2 m/s, SMC leader) the
leader's true rms lateral error fell from 23.5 mm mean on the circle and 30.9 mm on the figure
eight to 12.4 and 13.5 mm. ``heading_noise`` (rad/sqrt(m)) is the heading random walk of slip: the
sim's 2 % per-step slip is 0.01; the default 0.03 was best of 0.01-0.05 in that sweep (it also
covers what the model lacks). ``compass_std`` is the compass accuracy the robot's configuration
states; tick quantisation is added to it. What no filter here can see: a common wheel-radius
error scales every distance (a 0.3 % error is 3 mm on a 1 m circle), and the slip's heading walk
(~2 deg per 60 s) is told apart from the compass bias only through the known start heading. With
a 2 pulses/rev encoder ``auto`` keeps the complementary filter: the EKF takes odometry increments
as exact but for slip, and a 0.8 rad tick is not. An agent never runs either on such an encoder:
``build_logic`` gives a robot whose tick is too coarse to turn by
:class:`~convoy.agents.core.coarse_estimator.CoarseEstimator` (docs/estimation.md).

Speed. Per wheel, speed is ticks over the time between tick *changes* (the newest change and the
latest one at least ``speed_window`` s before it), never ticks per update: a 360 count/rev encoder
then resolves ~2.6 mm/s at the default 0.2 s window, and a 2 pulses/rev encoder, which ticks every
0.5 s at 0.2 m/s, reads a steady speed instead of 0, 0, 0, big. While no tick arrives the speed
magnitude is capped at one tick over the time since the last one, so a stopped wheel decays to 0.

Quality in [0, 1] is exp(-u / 0.1 rad), u a heading-doubt proxy (rad) that grows by
``drift_per_metre`` per metre travelled (default: a 1 % differential wheel error, 0.01 / (2 L)) and
shrinks by the filter's ``alpha`` at each compass fix: 1 at a known start or with steady fixes,
falling with distance driven on odometry alone.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Final

import numpy as np
from convoy.protocol.angles import arc_step, wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec
from msgspec import Struct

__all__ = ["DEFAULT_COMPASS_GAIN", "FUSIONS", "Estimate", "Estimator"]

DEFAULT_COMPASS_GAIN: Final = 2.0
_QUALITY_SCALE: Final = 0.1  # rad of heading doubt at which quality is 1/e
_MAX_EVENTS: Final = 4096  # bound on the per-wheel tick-change history (a runaway-time guard)
FUSIONS: Final = ("complementary", "kalman", "auto")
#: ``auto`` uses the Kalman filter when one tick turns the robot by at most this (rad): its model
#: takes odometry increments as exact but for slip, which a coarse encoder's quantisation is not.
AUTO_MAX_TICK_TURN: Final = 0.02


class Estimate(Struct, frozen=True):
    """The estimated state after one update.

    Attributes:
        x, y: position, m (the frame of the initial pose).
        theta: heading, rad in (-pi, pi].
        v: body speed, m/s; w: turn rate, rad/s (both from tick-change timing, see module doc).
        arc_length: signed distance travelled since construction or :meth:`Estimator.reset`, m.
        quality: 1 = fresh compass fix / known pose, falling toward 0 on odometry alone.
        robot_time: the robot clock of the feedback this estimate came from, s.
    """

    x: float
    y: float
    theta: float
    v: float
    w: float
    arc_length: float
    quality: float
    robot_time: float


class _WheelSpeed:
    """Ticks per second of one wheel from the times at which its count changed."""

    def __init__(self, window: float) -> None:
        self.window = window
        self.events: deque[tuple[float, int]] = deque(maxlen=_MAX_EVENTS)

    def clear(self) -> None:
        self.events.clear()

    def update(self, t: float, count: int) -> float:
        ev = self.events
        if not ev or ev[-1][1] != count:
            ev.append((t, count))
        t_last, c_last = ev[-1]
        # Keep as ev[0] the newest change at least `window` before the newest one (else the oldest).
        while len(ev) > 2 and ev[1][0] <= t_last - self.window:
            ev.popleft()
        t_ref, c_ref = ev[0]
        if len(ev) < 2 or t_last <= t_ref:
            return 0.0
        rate = (c_last - c_ref) / (t_last - t_ref)
        since = t - t_last
        if since > 0.0 and abs(rate) * since > 1.0:
            rate = math.copysign(1.0 / since, rate)
        return rate


class _PoseKF:
    """Pose and odometry/compass calibration: an extended Kalman filter (see the module doc).

    State ``[x, y, theta, b, eps, c, d1, d2]``. Prediction per odometry step (travel ``ds``,
    encoder turn ``dth``): ``theta += (1 + eps) dth + b ds`` and the pose moves along that arc, with
    a heading random walk of ``q_theta`` rad^2 per metre (slip) and an along-track one of
    ``q_along`` m^2 per metre. Measurement: the compass reads
    ``theta + c + d1 sin(theta) + d2 cos(theta)``.
    """

    # Prior standard deviations of b, eps, c, d1, d2: a 2.5 % wheel mismatch on a 12 cm track,
    # a 2 % track error, 2 deg of bias and 2 deg of distortion.
    PRIOR_STD: tuple[float, ...] = (
        0.2,
        0.02,
        math.radians(2.0),
        math.radians(2.0),
        math.radians(2.0),
    )

    def __init__(self, q_theta: float, compass_std: float, tick_turn: float) -> None:
        self.q_theta = q_theta
        self.q_along = 1e-6
        # The odometric heading is quantised to a tick's turn (two wheels, each off by [0, 1) tick):
        # seen against the compass, that is measurement noise of std tick_turn / sqrt(6).
        self.r = compass_std * compass_std + tick_turn * tick_turn / 6.0
        # The state is plain floats: it is read and written one element at a time, where a numpy
        # element access costs more than the arithmetic. The covariance stays numpy, in whole-
        # matrix operations (``.dot``: on 8x8 its call costs half of ``@``'s; same BLAS, same bits).
        self.s = [0.0] * 8
        self.p = np.diag(np.array([0.0, 0.0, 0.0, *(v * v for v in self.PRIOR_STD)]))
        self._f = np.eye(8)
        self._ft = self._f.T  # a view: it follows every write to _f
        self._q = np.zeros((8, 8))  # the process noise, written in place at every step
        self._h = np.zeros(8)  # the compass Jacobian: entry 5 is always 1; 2, 6 and 7 vary
        self._h[5] = 1.0

    def reset(self, x: float, y: float, theta: float) -> None:
        """A known pose: its variance and correlations go; calibration and its covariance stay."""
        self.s[:3] = (x, y, theta)
        self.p[:3, :] = 0.0
        self.p[:, :3] = 0.0

    @property
    def pose(self) -> tuple[float, float, float]:
        s = self.s
        return s[0], s[1], s[2]

    def predict(self, ds: float, dth_odo: float) -> None:
        s = self.s
        th0 = s[2]
        dth = (1.0 + s[4]) * dth_odo + s[3] * ds
        x, y, th = arc_step(s[0], s[1], th0, ds, dth)
        mid = th0 + 0.5 * dth
        cm, sm = math.cos(mid), math.sin(mid)
        f = self._f
        # d(x, y)/d(theta, b, eps) through the mid-step heading; d(theta)/d(b, eps).
        f[0, 2], f[0, 3], f[0, 4] = -ds * sm, -0.5 * ds * ds * sm, -0.5 * ds * dth_odo * sm
        f[1, 2], f[1, 3], f[1, 4] = ds * cm, 0.5 * ds * ds * cm, 0.5 * ds * dth_odo * cm
        f[2, 3], f[2, 4] = ds, dth_odo
        a = abs(ds)
        qa = self.q_along * a
        q = self._q
        q[0, 0], q[0, 1], q[1, 0] = qa * cm * cm, qa * cm * sm, qa * cm * sm
        q[1, 1], q[2, 2] = qa * sm * sm, self.q_theta * a
        p = f.dot(self.p).dot(self._ft)
        p += q  # every other entry of q is 0: adding it changes nothing
        self.p = p
        s[0], s[1], s[2] = x, y, th

    def fix(self, heading: float) -> float:
        """Fold in one compass reading (rad); returns the gain it had on the heading."""
        s = self.s
        th, c, d1, d2 = s[2], s[5], s[6], s[7]
        st, ct = math.sin(th), math.cos(th)
        h = self._h
        h2 = 1.0 + d1 * ct - d2 * st
        h[2], h[6], h[7] = h2, st, ct
        ph = self.p.dot(h)
        phs: list[float] = ph.tolist()
        hph = h2 * phs[2] + phs[5] + st * phs[6] + ct * phs[7]  # over H's non-zeros
        innov = wrap_angle(heading - (th + c + d1 * st + d2 * ct))
        var = hph + self.r
        gains = [v / var for v in phs]
        s[:] = [u + g * innov for u, g in zip(s, gains, strict=True)]
        s[2] = wrap_angle(s[2])
        # K (P H^T)^T = m m^T with m = P H^T / sqrt(var): one product, and exactly symmetric, so
        # P stays as symmetric as the prediction left it (to rounding) without a pass to force it.
        ph *= 1.0 / math.sqrt(var)
        self.p -= ph[:, None] * ph
        return gains[2]


class Estimator:
    """Encoder (and compass) dead reckoning for one robot.

    Args:
        spec: the robot's nominal spec (wheel radius, half track, ticks per revolution). Give it the
            encoder resolution the feedback really has (``EncoderFeedback.ticks_per_rev``).
        x, y, theta: the initial pose (m, m, rad), assumed known (quality 1).
        compass_gain: complementary-filter crossover rate, 1/s (time constant 1 / gain); 0 ignores
            the compass.
        counter_bits: width of the robot's tick counters; deltas are taken modulo 2**bits.
        speed_window: minimum time span of the speed estimate, s.
        drift_per_metre: odometry heading doubt per metre for ``quality``, rad/m (default
            0.01 / (2 L)).

    Raises:
        ValueError: a parameter out of range (at construction), a non-finite robot_time.
    """

    def __init__(
        self,
        spec: RobotSpec,
        x: float,
        y: float,
        theta: float,
        *,
        compass_gain: float = DEFAULT_COMPASS_GAIN,
        counter_bits: int = 32,
        speed_window: float = 0.2,
        drift_per_metre: float | None = None,
        fusion: str = "complementary",
        heading_noise: float = 0.03,
        compass_std: float = math.radians(2.0),
    ) -> None:
        if fusion not in FUSIONS:
            raise ConfigError(f"Estimator: fusion must be one of {FUSIONS}, got {fusion!r}")
        for name, value in (("heading_noise", heading_noise), ("compass_std", compass_std)):
            if not (math.isfinite(value) and 0.0 <= value < 1.0):
                raise ConfigError(f"Estimator: {name} must be in (0, 1) rad, got {value}")
        if not (math.isfinite(compass_gain) and 0.0 <= compass_gain <= 1000.0):
            raise ConfigError(
                f"Estimator: compass_gain must be in [0, 1000] 1/s, got {compass_gain}"
            )
        if isinstance(counter_bits, bool) or not 8 <= counter_bits <= 64:
            raise ConfigError(f"Estimator: counter_bits must be in 8..64, got {counter_bits}")
        if not (math.isfinite(speed_window) and 0.0 < speed_window <= 10.0):
            raise ConfigError(f"Estimator: speed_window must be in (0, 10] s, got {speed_window}")
        drift = 0.01 / (2.0 * spec.half_track) if drift_per_metre is None else drift_per_metre
        if not (math.isfinite(drift) and drift >= 0.0):
            raise ConfigError(f"Estimator: drift_per_metre must be >= 0, got {drift}")
        self.spec = spec
        self.compass_gain = compass_gain
        self.counter_bits = counter_bits
        self._modulus = 1 << counter_bits
        self._half = 1 << (counter_bits - 1)
        self._m_per_tick = spec.metres_per_tick
        self._drift = drift
        self._left = _WheelSpeed(speed_window)
        self._right = _WheelSpeed(speed_window)
        tick_turn = spec.metres_per_tick / (2.0 * spec.half_track)
        if fusion == "auto":
            fine = tick_turn <= AUTO_MAX_TICK_TURN and compass_std > 0.0
            fusion = "kalman" if fine else "complementary"
        self.fusion = fusion
        self._kf = _PoseKF(heading_noise**2, compass_std, tick_turn) if fusion == "kalman" else None
        self.reset(x, y, theta)

    def reset(self, x: float, y: float, theta: float) -> None:
        """Start again from a known pose: the next update only sets the reference counts."""
        for value in (x, y, theta):
            if not math.isfinite(value):
                raise ConfigError(f"Estimator: non-finite pose {(x, y, theta)!r}")
        self._x, self._y, self._theta = float(x), float(y), wrap_angle(float(theta))
        self._arc = 0.0
        self._doubt = 0.0
        self._v = self._w = 0.0
        self._raw: tuple[int, int] | None = None
        self._total_left = self._total_right = 0
        self._time = 0.0
        self._left.clear()
        self._right.clear()
        if self._kf is not None:
            self._kf.reset(self._x, self._y, self._theta)

    def rebase(self) -> None:
        """The robot restarted (its counters and clock start again): keep the pose, take the next
        sample's counts as the new reference, so the jump is never read as a movement."""
        self._raw = None
        self._v = self._w = 0.0
        self._left.clear()
        self._right.clear()

    def update(
        self,
        left_ticks: int,
        right_ticks: int,
        heading: float | None,
        robot_time: float,
        wheel_speeds: tuple[float, float] | None = None,
    ) -> Estimate:
        """Fold in one feedback sample and return the new estimate.

        ``heading`` (rad) is the compass reading, or None / NaN without one. ``robot_time`` should
        not decrease; if it does (the robot restarted its clock) the speed history is dropped and
        no time is taken to have passed. ``wheel_speeds`` (left, right, rad/s), when the robot
        measures them, give ``v`` and ``w`` directly (no tick-timing lag); the pose still comes from
        the ticks.
        """
        if not math.isfinite(robot_time):
            raise ConfigError(f"Estimator: non-finite robot_time {robot_time!r}")
        if self._raw is None:
            self._raw = (left_ticks, right_ticks)
            self._time = robot_time
            self._left.update(robot_time, 0)
            self._right.update(robot_time, 0)
            return self._estimate()
        half, modulus = self._half, self._modulus
        dl = (left_ticks - self._raw[0] + half) % modulus - half
        dr = (right_ticks - self._raw[1] + half) % modulus - half
        self._raw = (left_ticks, right_ticks)
        dt = robot_time - self._time
        if dt < 0.0:
            self._left.clear()
            self._right.clear()
            dt = 0.0
        self._time = robot_time
        self._total_left += dl
        self._total_right += dr

        mpt, two_l = self._m_per_tick, 2.0 * self.spec.half_track
        sl, sr = dl * mpt, dr * mpt
        ds = 0.5 * (sl + sr)
        dth = (sr - sl) / two_l
        kf = self._kf
        if kf is not None:
            kf.predict(ds, dth)
            self._x, self._y, self._theta = kf.s[:3]
        else:
            self._x, self._y, self._theta = arc_step(self._x, self._y, self._theta, ds, dth)
        self._arc += ds
        self._doubt += self._drift * abs(ds)

        if heading is not None and math.isfinite(heading) and self.compass_gain > 0.0 and dt > 0:
            if kf is not None:
                alpha = kf.fix(heading)
                self._x, self._y, self._theta = kf.s[:3]
            else:
                alpha = 1.0 - math.exp(-self.compass_gain * dt)
                self._theta = wrap_angle(self._theta + alpha * wrap_angle(heading - self._theta))
            self._doubt *= 1.0 - alpha

        vl = self._left.update(robot_time, self._total_left) * mpt
        vr = self._right.update(robot_time, self._total_right) * mpt
        if wheel_speeds is not None:
            wl, wr = wheel_speeds
            if math.isfinite(wl) and math.isfinite(wr):
                radius = self.spec.wheel_radius
                vl, vr = wl * radius, wr * radius
        self._v, self._w = 0.5 * (vl + vr), (vr - vl) / two_l
        return self._estimate()

    def current(self) -> Estimate:
        """The estimate as of the last update (or the start pose), without a new sample."""
        return self._estimate()

    def _estimate(self) -> Estimate:
        return Estimate(
            x=self._x,
            y=self._y,
            theta=self._theta,
            v=self._v,
            w=self._w,
            arc_length=self._arc,
            quality=math.exp(-self._doubt / _QUALITY_SCALE),
            robot_time=self._time,
        )
