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
from dataclasses import dataclass
from typing import Final

from protocol.angles import arc_step, wrap_angle
from protocol.robot import RobotSpec

__all__ = ["DEFAULT_COMPASS_GAIN", "Estimate", "Estimator"]

DEFAULT_COMPASS_GAIN: Final = 2.0
_QUALITY_SCALE: Final = 0.1  # rad of heading doubt at which quality is 1/e
_MAX_EVENTS: Final = 4096  # bound on the per-wheel tick-change history (a runaway-time guard)


@dataclass(frozen=True)
class Estimate:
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
    ) -> None:
        if not (math.isfinite(compass_gain) and 0.0 <= compass_gain <= 1000.0):
            raise ValueError(
                f"Estimator: compass_gain must be in [0, 1000] 1/s, got {compass_gain}"
            )
        if isinstance(counter_bits, bool) or not 8 <= counter_bits <= 64:
            raise ValueError(f"Estimator: counter_bits must be in 8..64, got {counter_bits}")
        if not (math.isfinite(speed_window) and 0.0 < speed_window <= 10.0):
            raise ValueError(f"Estimator: speed_window must be in (0, 10] s, got {speed_window}")
        drift = 0.01 / (2.0 * spec.half_track) if drift_per_metre is None else drift_per_metre
        if not (math.isfinite(drift) and drift >= 0.0):
            raise ValueError(f"Estimator: drift_per_metre must be >= 0, got {drift}")
        self.spec = spec
        self.compass_gain = compass_gain
        self.counter_bits = counter_bits
        self._modulus = 1 << counter_bits
        self._half = 1 << (counter_bits - 1)
        self._m_per_tick = spec.metres_per_tick
        self._drift = drift
        self._left = _WheelSpeed(speed_window)
        self._right = _WheelSpeed(speed_window)
        self.reset(x, y, theta)

    def reset(self, x: float, y: float, theta: float) -> None:
        """Start again from a known pose: the next update only sets the reference counts."""
        for value in (x, y, theta):
            if not math.isfinite(value):
                raise ValueError(f"Estimator: non-finite pose {(x, y, theta)!r}")
        self._x, self._y, self._theta = float(x), float(y), wrap_angle(float(theta))
        self._arc = 0.0
        self._doubt = 0.0
        self._v = self._w = 0.0
        self._raw: tuple[int, int] | None = None
        self._total_left = self._total_right = 0
        self._time = 0.0
        self._left.clear()
        self._right.clear()

    def _delta(self, new: int, old: int) -> int:
        return (new - old + self._half) % self._modulus - self._half

    def update(
        self, left_ticks: int, right_ticks: int, heading: float | None, robot_time: float
    ) -> Estimate:
        """Fold in one feedback sample and return the new estimate.

        ``heading`` (rad) is the compass reading, or None / NaN without one. ``robot_time`` should
        not decrease; if it does (the robot restarted its clock) the speed history is dropped and
        no time is taken to have passed.
        """
        if not math.isfinite(robot_time):
            raise ValueError(f"Estimator: non-finite robot_time {robot_time!r}")
        if self._raw is None:
            self._raw = (left_ticks, right_ticks)
            self._time = robot_time
            self._left.update(robot_time, 0)
            self._right.update(robot_time, 0)
            return self._estimate()
        dl = self._delta(left_ticks, self._raw[0])
        dr = self._delta(right_ticks, self._raw[1])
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
        self._x, self._y, self._theta = arc_step(
            self._x, self._y, self._theta, ds, (sr - sl) / two_l
        )
        self._arc += ds
        self._doubt += self._drift * abs(ds)

        if heading is not None and math.isfinite(heading) and self.compass_gain > 0.0 and dt > 0:
            alpha = 1.0 - math.exp(-self.compass_gain * dt)
            self._theta = wrap_angle(self._theta + alpha * wrap_angle(heading - self._theta))
            self._doubt *= 1.0 - alpha

        vl = self._left.update(robot_time, self._total_left) * mpt
        vr = self._right.update(robot_time, self._total_right) * mpt
        self._v, self._w = 0.5 * (vl + vr), (vr - vl) / two_l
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
