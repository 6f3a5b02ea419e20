"""Pose estimation for coarse wheel encoders (the paper's 2 pulses/rev): heading from the compass,
ticks for distance only.

Why a second estimator. On the paper's robot one tick is 94 mm of wheel travel and, read as a
turn, 0.8 rad of heading. :class:`~convoy.agents.core.estimator.Estimator` integrates the ticks as
they come, so its odometric heading jumps by that much at every tick and the compass pulls it back
over the next half second: the controller sees a saw-tooth heading and its wheel commands reverse
several times a second. Here a tick is never a turn. Each count change is what it is, a
measurement that the wheel crossed a known angle at a known time, and everything else follows from
that.

Wheels. Counts are floor(angle * CPR / 2 pi), so when a count changes the wheel has just crossed
the boundary between two counts: its travel is known exactly at that instant, which is taken as the
midpoint of the feedback interval in which the change appeared. Between crossings the travel is
extrapolated at the wheel's speed from the last two crossings (the interval's own speed, capped at
one tick over the time since the last crossing, so a wheel that stopped is not driven on) and kept
inside the interval its count allows. The count is thus used for distance at sub-tick resolution,
and the small correction at each crossing moves the position by millimetres, never the heading.
The wheels are taken to start at the boundary of their count (the simulator's start; on a real
robot the first crossing can be off by up to a tick of travel, once).

Heading. The compass, corrected by its calibration (below), goes through a two-state
alpha-beta tracker (heading and turn rate, ``heading_gain`` alpha, beta = alpha^2 / (2 - alpha)):
the turn-rate state follows a circle without lag, and the gain averages the compass's white noise
down before the controller sees it. Without a compass (or when none has come for
:data:`COMPASS_TIMEOUT` s) the heading is the calibrated odometric one.

Calibration. A Kalman filter over ``[c, d1, d2, b, e, walk]``: the compass reads
``theta + c + d1 sin(theta) + d2 cos(theta)`` (bias, first-harmonic distortion) and the
odometric heading ``theta_0 + (s_R - s_L) / 2L`` departs from the truth by ``b`` per metre travelled
(wheel-radius mismatch), ``e`` per radian turned (half-track error) and a random walk (slip). At
each crossing the wheel that crossed is exact; once the other wheel has crossed again, its travel
at that instant is interpolated between its two crossings (an error bounded by the change of its
speed, which sets the measurement's variance), and compass minus odometric heading at that instant
is one measurement. Distortion shows as a sinusoid in heading, the drift as a ramp in distance and
the bias against the known start heading, so driving a lap separates them. It is what makes a
distortion of a degree or two, which on a closed path drifts the position by about pi * r * d a
lap, cost millimetres. The bias is pinned only by the known start heading (and the slip walk
blurs it): an open path keeps that part of the compass error.

Speed. ``v`` and ``w`` are the robot's measured wheel speeds when it reports them, else those of
the tick intervals. The position never uses measured wheel speeds: on a 2-count encoder a
robot's own speed figure is itself ticks over a sample period.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Final

import numpy as np
import numpy.typing as npt
from convoy.agents.core.estimator import Estimate, Estimator
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec

__all__ = ["COARSE_MIN_TICK_TURN", "CoarseEstimator", "is_coarse"]

#: An encoder is coarse when one tick of one wheel, read as a turn, is at least this (rad): with
#: the default body that is fewer than 16 counts a revolution.
COARSE_MIN_TICK_TURN: Final = 0.1
#: After this long without a compass reading (s) the heading is the calibrated odometric one.
COMPASS_TIMEOUT: Final = 0.5
DEFAULT_HEADING_GAIN: Final = 0.2
_QUALITY_SCALE: Final = 0.1
_CROSSINGS: Final = 8  # crossings kept per wheel (interpolation needs three either side at most)
_PENDING: Final = 32  # crossings waiting for the other wheel's next one
_MAX_BRACKET: Final = 1.0  # s: a wheel slower than a tick a second is not interpolated across
_TIMING_STD: Final = math.radians(2.0)  # crossing time and interpolation, on top of the compass
_INTERP_SHARE: Final = 0.5  # of the bound on the interpolation error taken as its std
_WALK: Final = 0.01  # rad per sqrt(m): the heading random walk of 2 % wheel slip
# Prior stds of the drift per metre (a 2.5 % wheel mismatch on a 12 cm track) and per radian.
_PRIOR_DRIFT: Final = 0.2
_PRIOR_TURN: Final = 0.03
_REBASE_STD: Final = math.radians(2.0)  # heading doubt when the odometry is re-anchored


def is_coarse(spec: RobotSpec) -> bool:
    """Whether ``spec``'s encoder is too coarse to turn by (see :data:`COARSE_MIN_TICK_TURN`)."""
    return spec.metres_per_tick / (2.0 * spec.half_track) >= COARSE_MIN_TICK_TURN


class _Wheel:
    """One wheel's travel (m of nominal wheel, from the count-0 boundary) from its crossings."""

    def __init__(self, m_per_tick: float) -> None:
        self.m = m_per_tick
        self.count = 0
        self.p = 0.0
        self.p0 = 0.0
        self.u = 0.0
        # (time, boundary travel, direction +1 / -1, or 0 for the start)
        self.cross: deque[tuple[float, float, int]] = deque(maxlen=_CROSSINGS)
        self.event = False

    def start(self, t: float, count: int) -> None:
        self.count = count
        self.p = self.p0 = count * self.m
        self.u = 0.0
        self.cross.clear()
        self.cross.append((t, self.p, 0))
        self.event = False

    def step(self, t: float, dt: float, count: int) -> float:
        """Fold in the count at time ``t`` (``dt`` after the last); returns the travel since."""
        m = self.m
        before = self.p
        self.event = count != self.count
        if self.event:
            fwd = count > self.count
            direction = 1 if fwd else -1
            b = (count if fwd else count + 1) * m
            t_cross = t - 0.5 * dt
            t_prev, b_prev, d_prev = self.cross[-1]
            if t_cross > t_prev and d_prev in (0, direction):
                self.u = (b - b_prev) / (t_cross - t_prev)
            else:
                self.u = 0.0  # a reversal: the wheel crossed back, its speed went through 0
            self.cross.append((t_cross, b, direction))
            self.count = count
            self.p = b + self.u * (t - t_cross)
        else:
            self.p += self.u * dt
            since = t - self.cross[-1][0]
            if since > 0.0 and abs(self.u) * since > m:
                self.u = math.copysign(m / since, self.u)
        lo = self.count * m
        self.p = min(max(self.p, lo), lo + m)
        return self.p - before

    def at(self, t: float) -> tuple[float, float] | None:
        """Travel at the past time ``t`` and a bound on its error, interpolated between the two
        crossings around it; None unless both and the one before are of one motion."""
        cr = self.cross
        for i in range(len(cr) - 1, 1, -1):
            t1, b1, d1 = cr[i]
            t0, b0, d0 = cr[i - 1]
            if not t0 <= t <= t1:
                continue
            tb, bb, db = cr[i - 2]
            span = t1 - t0
            if d1 == 0 or d0 != d1 or db != d1 or not 0.0 < span <= _MAX_BRACKET or t0 <= tb:
                return None
            u = (b1 - b0) / span
            du = abs(u - (b0 - bb) / (t0 - tb))
            if i + 1 < len(cr) and cr[i + 1][2] == d1 and cr[i + 1][0] > t1:
                tn, bn, _ = cr[i + 1]
                du = max(du, abs((bn - b1) / (tn - t1) - u))
            f = (t - t0) / span
            return b0 + (b1 - b0) * f, 2.0 * du * span * f * (1.0 - f)
        return None


class _Calibration:
    """The compass and odometry calibration (module doc): state ``[c, d1, d2, b, e, walk]``."""

    def __init__(self, compass_std: float) -> None:
        self.beta = np.zeros(6)
        self.p = np.diag(
            [compass_std**2, compass_std**2, compass_std**2, _PRIOR_DRIFT**2, _PRIOR_TURN**2, 0.0]
        )
        self.r = compass_std**2 + _TIMING_STD**2

    def anchor(self, walk_std: float) -> None:
        """The odometric heading starts again from a heading known to ``walk_std`` rad."""
        self.beta[5] = 0.0
        self.p[5, :] = 0.0
        self.p[:, 5] = 0.0
        self.p[5, 5] = walk_std * walk_std

    def travel(self, ds: float) -> None:
        self.p[5, 5] += _WALK * _WALK * abs(ds)

    def compass_error(self, theta: float) -> float:
        b = self.beta
        return float(b[0] + b[1] * math.sin(theta) + b[2] * math.cos(theta))

    def odometric_error(self, dist: float, turn: float) -> float:
        """The odometric heading's error after ``dist`` m and ``turn`` rad since the anchor."""
        b = self.beta
        return float(b[3] * dist + b[4] * turn + b[5])

    def measure(self, y: float, h: npt.NDArray[np.float64], extra_var: float = 0.0) -> None:
        """``y`` = compass minus odometric heading, regressors ``h``."""
        ph = self.p @ h
        var = float(h @ ph) + self.r + extra_var
        innov = wrap_angle(y - float(h @ self.beta))
        k = ph / var
        self.beta = self.beta + k * innov
        self.p = self.p - np.outer(k, ph)


class CoarseEstimator(Estimator):
    """Dead reckoning for coarse encoders with a compass; the :class:`Estimator` interface.

    Args:
        spec: the robot's nominal spec, with the encoder resolution its feedback really has.
        x, y, theta: the initial pose (m, m, rad), assumed known.
        compass_std: the compass accuracy the robot states, rad (priors of its calibration).
        heading_gain: the heading tracker's alpha in (0, 1] per compass reading.
        counter_bits: width of the robot's tick counters; deltas are taken modulo 2**bits.

    Raises:
        ConfigError: a parameter out of range, a non-finite pose or robot_time.
    """

    def __init__(
        self,
        spec: RobotSpec,
        x: float,
        y: float,
        theta: float,
        *,
        compass_std: float = DEFAULT_COMPASS_STD,
        heading_gain: float = DEFAULT_HEADING_GAIN,
        counter_bits: int = 32,
    ) -> None:
        if not (math.isfinite(heading_gain) and 0.0 < heading_gain <= 1.0):
            raise ConfigError(
                f"CoarseEstimator: heading_gain must be in (0, 1], got {heading_gain}"
            )
        if not (math.isfinite(compass_std) and 0.0 <= compass_std < 1.0):
            raise ConfigError(
                f"CoarseEstimator: compass_std must be in [0, 1) rad, got {compass_std}"
            )
        self._alpha = heading_gain
        self._beta = heading_gain * heading_gain / (2.0 - heading_gain)
        self._two_l = 2.0 * spec.half_track
        self._wl = _Wheel(spec.metres_per_tick)
        self._wr = _Wheel(spec.metres_per_tick)
        self._cal = _Calibration(compass_std)
        self._pending: deque[tuple[float, int, float, float, float, float]] = deque(maxlen=_PENDING)
        super().__init__(spec, x, y, theta, compass_gain=0.0, counter_bits=counter_bits)
        self.fusion = "coarse"

    def reset(self, x: float, y: float, theta: float) -> None:
        """Start again from a known pose; the compass calibration is kept."""
        super().reset(x, y, theta)
        self._om = 0.0
        self._dist = 0.0  # distance travelled since the odometric anchor, m
        self._anchor = self._theta
        self._last_fix = -math.inf
        self._start_fix = True  # the first compass reading is taken against the known heading
        self._fresh = True  # the next wheel start is this pose's, not a re-anchoring
        self._pending.clear()
        self._cal.anchor(0.0)

    def rebase(self) -> None:
        """The robot restarted: keep the pose, re-anchor the odometry at the next sample."""
        super().rebase()
        self._om = 0.0
        self._pending.clear()

    def _odometric_turn(self) -> float:
        return ((self._wr.p - self._wr.p0) - (self._wl.p - self._wl.p0)) / self._two_l

    def update(
        self,
        left_ticks: int,
        right_ticks: int,
        heading: float | None,
        robot_time: float,
        wheel_speeds: tuple[float, float] | None = None,
    ) -> Estimate:
        """Fold in one feedback sample (see :meth:`Estimator.update` for the arguments)."""
        if not math.isfinite(robot_time):
            raise ConfigError(f"CoarseEstimator: non-finite robot_time {robot_time!r}")
        if self._raw is None:
            self._raw = (left_ticks, right_ticks)
            self._time = robot_time
            self._restart_wheels(robot_time)
            return self._estimate()
        half, modulus = self._half, self._modulus
        dl = (left_ticks - self._raw[0] + half) % modulus - half
        dr = (right_ticks - self._raw[1] + half) % modulus - half
        self._raw = (left_ticks, right_ticks)
        dt = robot_time - self._time
        self._time = robot_time
        self._total_left += dl
        self._total_right += dr
        if dt < 0.0:
            # The robot's clock went back: crossing times before it mean nothing now.
            self._restart_wheels(robot_time)
            dt = 0.0
        wl, wr = self._wl, self._wr
        ds = 0.5 * (
            wl.step(robot_time, dt, self._total_left) + wr.step(robot_time, dt, self._total_right)
        )
        self._dist += abs(ds)
        self._cal.travel(ds)

        th_old = self._theta
        if dt > COMPASS_TIMEOUT:
            self._om = 0.0  # a turn rate is not carried across a gap in the feedback
        th = th_old + self._om * dt
        fix = heading is not None and math.isfinite(heading)
        if fix:
            assert heading is not None
            self._calibrate(heading, th, robot_time, dt)
            if dt > 0.0 or self._start_fix:
                innov = wrap_angle(heading - self._cal.compass_error(th) - th)
                th += self._alpha * innov
                if dt > 0.0:
                    self._om += self._beta * innov / dt
                self._doubt *= 1.0 - self._alpha
            self._start_fix = False
            self._last_fix = robot_time
        elif robot_time - self._last_fix > COMPASS_TIMEOUT:
            turn = self._odometric_turn()
            th = self._anchor + turn + self._cal.odometric_error(self._dist, turn)
            self._om = (wr.u - wl.u) / self._two_l
        self._theta = wrap_angle(th)
        mid = th_old + 0.5 * wrap_angle(self._theta - th_old)
        self._x += ds * math.cos(mid)
        self._y += ds * math.sin(mid)
        self._arc += ds
        self._doubt += self._drift * abs(ds)

        vl, vr = wl.u, wr.u
        if wheel_speeds is not None:
            sl, sr = wheel_speeds
            if math.isfinite(sl) and math.isfinite(sr):
                radius = self.spec.wheel_radius
                vl, vr = sl * radius, sr * radius
        self._v, self._w = 0.5 * (vl + vr), (vr - vl) / self._two_l
        return self._estimate()

    def _restart_wheels(self, t: float) -> None:
        self._wl.start(t, self._total_left)
        self._wr.start(t, self._total_right)
        self._pending.clear()
        if not self._fresh:
            # Re-anchored odometry (a rebase or a clock going back): from the heading as it is.
            self._anchor = self._theta
            self._dist = 0.0
            self._cal.anchor(_REBASE_STD)
        self._fresh = False

    def _calibrate(self, heading: float, theta: float, t: float, dt: float) -> None:
        cal = self._cal
        if self._start_fix and self._dist == 0.0:
            th0 = self._anchor
            cal.measure(
                wrap_angle(heading - th0), np.array([1.0, math.sin(th0), math.cos(th0), 0, 0, 0])
            )
        wheels = (self._wl, self._wr)
        for i, wheel in enumerate(wheels):
            if wheel.event and len(wheel.cross) >= 3:
                self._pending.append(
                    (t - 0.5 * dt, i, wheel.cross[-1][1], heading, theta, self._dist)
                )
        while self._pending:
            t_ev, i, b, h, th, dist = self._pending[0]
            other = wheels[1 - i]
            if other.cross[-1][0] < t_ev:
                break  # it waits for the other wheel's next crossing (later ones wait behind it)
            self._pending.popleft()
            got = other.at(t_ev)
            if got is None:
                continue
            p_other, err = got
            pl, pr = (b, p_other) if i == 0 else (p_other, b)
            turn = ((pr - self._wr.p0) - (pl - self._wl.p0)) / self._two_l
            y = wrap_angle(h - (self._anchor + turn))
            regressors = np.array([1.0, math.sin(th), math.cos(th), dist, turn, 1.0])
            cal.measure(y, regressors, (_INTERP_SHARE * err / self._two_l) ** 2)
