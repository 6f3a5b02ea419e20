"""Followers: closed-loop path following a gap behind a predecessor, and the open-loop mimic.

**What "gap behind" means.** A follower's place is *arc length* along its predecessor's travelled
path: with the predecessor at arc length ``pred_s`` (its ``Pose.arc_length``), the follower's
reference point is the trail point at ``s* = pred_s - gap``. The straight-line distance is then
shorter on curves (0.26 m for a 0.30 m gap on a tight curve), by design: it is the path, not the
chord, that a follower must stay on.

:class:`Trail` keeps a bounded window of the predecessor's pose samples by arc length and
interpolates position, heading and curvature at any s in it. :class:`PathFollower` turns (own pose,
predecessor pose) into a bounded body command:

* reference: the trail point at ``s*``, heading from the trail, speed ``v_ref = pred_v +
  clamp(k_gap * gap_error, +-v_corr_max)`` and angular speed ``w_ref = kappa(s*) * v_ref``
  (curvature feed-forward: without it lateral errors grow down a predecessor-following chain);
* a tracking law from :mod:`convoy.agents.core.controllers` (Kanayama by default, see
  :class:`PathFollower`) closes the remaining error;
* with a measured spacing and lateral offset (a fused relative sensor,
  :meth:`PathFollower.measured`) two terms more: an integral on the lateral offset and a lead on
  the predecessor's braking;
* ``gap_error = (pred_s - s_own) - gap`` where ``s_own`` is the follower's projection on the trail
  (positive: it has fallen behind); ``lateral_error`` is its signed distance from the trail
  (positive: left of the trail's direction).

State machine of a :class:`PathFollower`::

    tracking --pred reverses (pred_v < 0 or pred_s decreasing)--> holding (v = w = 0)
    tracking --caller: hold() (stale or lost predecessor)--------> holding (v = w = 0)
    holding  --next compute() with the predecessor moving forward--> tracking

A stopped predecessor is not a hold: the reference stops at ``s*`` and the follower comes to rest
there, at the gap. A follower never drives backwards (v >= 0): backing up would drive it into its
own follower.

:class:`MimicFollower` is the paper's slave robot: it replays the leader's wheel motion open loop,
so its path error grows with every wheel imperfection (the paper's "the error may be large in the
follower path at the end").
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt
from convoy.agents.core.controllers import (
    TRACKING_CONTROLLERS,
    Controller,
    govern,
    make_controller,
)
from convoy.agents.core.trajectories import RefSample
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec, saturate_wheels

__all__ = ["FollowerCommand", "MimicFollower", "PathFollower", "Trail"]

Array = npt.NDArray[np.float64]

_KAPPA_HALF: Final = 0.02  # m: curvature = heading change over +-2 cm of trail (noise vs detail)
_REVERSE_TOL: Final = 0.002  # m / (m/s): pred_s drops or pred_v below -this => reversing
_DV_TAU: Final = 0.1  # s: low-pass on the predecessor's acceleration estimate
_SEARCH: Final = 0.5  # m: own-progress search half-width around s* (keeps off crossing branches)
_INT_MIN_V: Final = 0.02  # m/s: the lateral integral learns only above this predecessor speed
_INT_MAX: Final = 0.02  # m: bound on the lateral integral's shift of the reference


def _positive(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number, got {value!r}")
    if value <= 0:
        raise ConfigError(f"{name} must be > 0, got {value!r}")
    return float(value)


class Trail:
    """A bounded window of a predecessor's travelled path, indexed by its arc length.

    Samples are (x m, y m, theta rad, s m); headings are stored unwrapped so interpolation never
    crosses the +-pi seam. At construction the trail is seeded with a straight virtual segment of
    length ``window`` behind the start pose, so a follower starting up to ``window`` behind its
    predecessor, in line with it, already sits on the trail.

    Bounds: points older than ``latest_s - window`` are dropped, and moves shorter than ``min_ds``
    (chosen so the window fits in ``max_points``, at least 1 mm) are not recorded, so memory is
    O(max_points) however long the run.

    The samples are kept twice: as Python lists, for the scalar look-ups (``at``, ``turn_rate``,
    bisection), where a numpy call's fixed cost is most of the work, and in arrays with each
    segment's (dx, dy, ds, squared length) beside them, for :meth:`project`'s vectorised search;
    a segment's differences are taken once, when its end point arrives, not at every search.
    """

    def __init__(
        self,
        x: float,
        y: float,
        theta: float,
        s: float = 0.0,
        *,
        window: float = 1.5,
        max_points: int = 4096,
    ) -> None:
        self.window = _positive("window", window)
        if isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 16:
            raise ConfigError(f"max_points must be an int >= 16, got {max_points!r}")
        self.max_points = max_points
        self.min_ds = max(0.001, 2.0 * self.window / max_points)
        self._buf = np.empty((max_points, 4))  # columns x, y, theta (unwrapped), s
        # Row i: the segment from sample i to sample i + 1 (dx, dy, ds, max(dx^2 + dy^2, 1e-18)).
        self._seg = np.empty((max_points, 4))
        self._xs: list[float] = []
        self._ys: list[float] = []
        self._ths: list[float] = []
        self._ss: list[float] = []
        n_seed = max(2, min(max_points // 4, math.ceil(self.window / 0.05) + 1))
        c, si = math.cos(theta), math.sin(theta)
        for k in range(n_seed):
            back = self.window * (1.0 - k / (n_seed - 1))
            self._push(x - c * back, y - si * back, theta, s - back)

    def _push(self, x: float, y: float, th: float, s: float) -> None:
        if len(self._ss) == self.max_points:
            self._compact()
        n = len(self._ss)
        self._buf[n] = (x, y, th, s)
        if n:
            dx, dy = x - self._xs[-1], y - self._ys[-1]
            self._seg[n - 1] = (dx, dy, s - self._ss[-1], max(dx * dx + dy * dy, 1e-18))
        self._xs.append(x)
        self._ys.append(y)
        self._ths.append(th)
        self._ss.append(s)

    def _compact(self) -> None:
        data = self._buf[: len(self._ss)]
        keep = data[:, 3] >= data[-1, 3] - self.window
        keep[max(0, int(np.argmax(keep)) - 1)] = True  # one point before the window: interpolation
        kept = data[keep]
        if len(kept) > 0.75 * self.max_points:  # denser than min_ds promised: thin the oldest half
            half = len(kept) // 2
            kept = np.concatenate((kept[:half:2], kept[half:]))
        n = len(kept)
        self._buf[:n] = kept
        seg = self._seg[: n - 1]
        seg[:, :3] = kept[1:, (0, 1, 3)] - kept[:-1, (0, 1, 3)]
        seg[:, 3] = np.maximum(seg[:, 0] * seg[:, 0] + seg[:, 1] * seg[:, 1], 1e-18)
        self._xs, self._ys, self._ths, self._ss = (kept[:, c].tolist() for c in range(4))

    @property
    def latest_s(self) -> float:
        """Arc length of the newest sample, m."""
        return self._ss[-1]

    @property
    def oldest_s(self) -> float:
        return self._ss[0]

    def __len__(self) -> int:
        return len(self._ss)

    def add(self, x: float, y: float, theta: float, s: float) -> bool:
        """Record a predecessor sample; False (ignored) unless ``min_ds`` beyond the newest."""
        if not (
            math.isfinite(x) and math.isfinite(y) and math.isfinite(theta) and math.isfinite(s)
        ):
            return False
        if s < self._ss[-1] + self.min_ds:
            return False
        last_th = self._ths[-1]
        self._push(x, y, last_th + wrap_angle(theta - last_th), s)
        return True

    def _theta_at(self, s: float) -> float:
        """The unwrapped heading at ``s`` within the window, as ``np.interp`` computes it (the same
        branches and the same operations, so the same bits)."""
        ss, ths = self._ss, self._ths
        j = bisect_right(ss, s) - 1
        if j < 0:
            return ths[0]
        if j >= len(ss) - 1 or ss[j] == s:
            return ths[j]
        slope = (ths[j + 1] - ths[j]) / (ss[j + 1] - ss[j])
        return slope * (s - ss[j]) + ths[j]

    def turn_rate(self, s: float, half: float) -> float:
        """Mean |curvature| (1/m) over [s - half, s + half] of the trail (clamped to it): the
        heading change over that arc divided by its length."""
        ss = self._ss
        lo, hi = max(s - half, ss[0]), min(s + half, ss[-1])
        if hi - lo <= 1e-6:
            return 0.0
        return abs(self._theta_at(hi) - self._theta_at(lo)) / (hi - lo)

    def at(self, s: float) -> tuple[float, float, float, float]:
        """(x, y, theta, kappa) at arc length ``s`` (clamped to the window). theta is wrapped;
        kappa (1/m) is the heading change over +-2 cm of trail divided by that arc."""
        ss = self._ss
        n = len(ss)
        s = min(max(s, ss[0]), ss[-1])
        i = bisect_right(ss, s) - 1
        i = min(max(i, 0), n - 2)
        s0, s1 = ss[i], ss[i + 1]
        f = (s - s0) / (s1 - s0) if s1 > s0 else 0.0
        xs, ys, ths = self._xs, self._ys, self._ths
        x = xs[i] + f * (xs[i + 1] - xs[i])
        y = ys[i] + f * (ys[i + 1] - ys[i])
        th = ths[i] + f * (ths[i + 1] - ths[i])
        lo = max(s - _KAPPA_HALF, ss[0])
        hi = min(s + _KAPPA_HALF, ss[-1])
        kappa = 0.0
        if hi - lo > 1e-6:
            kappa = (self._theta_at(hi) - self._theta_at(lo)) / (hi - lo)
        return x, y, wrap_angle(th), kappa

    def project(
        self, x: float, y: float, s_lo: float | None = None, s_hi: float | None = None
    ) -> tuple[float, float]:
        """(s, lateral): the arc length of the trail point nearest (x, y), searching only the
        segments within [s_lo, s_hi] when given, and the signed distance to it (m, + = left)."""
        ss = self._ss
        n = len(ss)
        i0 = 0 if s_lo is None else max(0, bisect_left(ss, s_lo) - 1)
        i1 = n if s_hi is None else min(n, bisect_left(ss, s_hi) + 1)
        if i1 - i0 < 2:
            i0, i1 = max(0, min(i0, n - 2)), max(2, min(i1, n))
        j = i1 - 1  # segments i0 .. j - 1
        ax, ay = self._buf[i0:j, 0], self._buf[i0:j, 1]
        seg = self._seg
        dx, dy, l2 = seg[i0:j, 0], seg[i0:j, 1], seg[i0:j, 3]
        # The nearest point of each segment: u = clip(((x - ax) dx + (y - ay) dy) / l2, 0, 1),
        # then (ex, ey) = (x, y) - (a + u d); in place, each step the same operation as ever.
        u = np.subtract(x, ax)
        u *= dx
        qy = np.subtract(y, ay)
        qy *= dy
        u += qy
        u /= l2
        np.maximum(u, 0.0, out=u)
        np.minimum(u, 1.0, out=u)
        ex = u * dx
        ex += ax
        np.subtract(x, ex, out=ex)
        ey = u * dy
        ey += ay
        np.subtract(y, ey, out=ey)
        e2 = ex * ex
        ey *= ey
        e2 += ey
        k = int(e2.argmin())
        i = i0 + k
        uk = float(u[k])
        exk = x - (self._xs[i] + uk * float(dx[k]))
        eyk = y - (self._ys[i] + uk * float(dy[k]))
        cross = float(dx[k]) * eyk - float(dy[k]) * exk
        dist = math.hypot(exk, eyk)
        s_k = ss[i] + uk * float(seg[i, 2])
        return s_k, math.copysign(dist, cross) if dist > 0 else 0.0

    def distance_to(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the trail polyline (the whole window)."""
        return abs(self.project(x, y)[1])


@dataclass(frozen=True, slots=True)
class FollowerCommand:
    """A follower's decision: body command v (m/s, >= 0), w (rad/s), unsaturated but within the
    robot's limits; ``gap_error`` m (arc gap minus desired, + = too far behind); ``lateral_error``
    m (signed distance from the predecessor's trail, + = left); the ``reference`` it tracked; and
    ``state`` ``tracking`` or ``holding`` (v = w = 0)."""

    v: float
    w: float
    gap_error: float
    lateral_error: float
    reference: RefSample
    state: str


#: s over which a follower's gap correction comes back after a resume.
SOFT_START = 3.0
#: A follower's wheels stay within this share above its predecessor's wheel-speed need (and
#: within the path's wheel envelope once the chain has passed it down: logic.wheel_envelope).
SPEED_MARGIN = 0.05
_FF_TAU: Final = 0.5  # s: low-pass on the predecessor's speed (pose noise must not open the cap)
_GOV_HALF: Final = 0.1  # m: half the arc the governor's curvature is averaged over
_LEAD_MAX: Final = 0.05  # m: the reference point's largest lead on the follower's own progress
#: 1/s: the lateral integral's gain with a measured lateral offset (PathFollower.measured); its
#: time constant, a few seconds, is well below the lateral loop's own bandwidth.
MEASURED_KI_LATERAL: Final = 0.3
#: s: the reference speed's lead with a measured spacing (PathFollower.measured): about the
#: motor's time constant plus the control step the predecessor's pose is late.
MEASURED_LEAD: Final = 0.1
#: Share of max_wheel_speed every wheel cap allows at least: near rest (the start, a creep into
#: the gap) and on slow paths, a robot must still be able to steer.
FLOOR_SHARE: Final = 0.1


class PathFollower:
    """Follow a predecessor's trail ``gap`` m of arc behind it (see the module docstring).

    Args:
        spec: the follower's robot (limits).
        gap: desired arc-length gap, m. For the leader topology pass ``i * gap`` and the leader's
            pose: the trail window grows with the gap.
        controller: the inner tracking law, ``kanayama`` (default) or ``smc`` or ``pursuit``.
            Kanayama is the default because a follower's reference speed often passes through
            zero (the predecessor stops and starts, or it holds), where the stateless law has
            nothing to wind up and no singularity; in the ideal figure-eight test both keep the
            lateral error well under 1 mm.
        window: trail length kept, m (default ``gap + max(gap, 0.5) + 0.5``); must exceed gap.
        k_gap: 1/s, gain of the gap correction added to the predecessor's speed.
        v_corr_max: m/s, bound on that correction.
        **gains: gains of the inner controller.
    """

    def __init__(
        self,
        spec: RobotSpec,
        gap: float = 0.30,
        controller: str = "kanayama",
        *,
        window: float | None = None,
        k_gap: float = 0.5,
        v_corr_max: float = 0.1,
        speed_margin: float = SPEED_MARGIN,
        **gains: float,
    ) -> None:
        self.spec = spec
        self.gap = _positive("gap", gap)
        self.window = gap + max(gap, 0.5) + 0.5 if window is None else _positive("window", window)
        if self.window <= self.gap:
            raise ConfigError(f"window ({self.window} m) must be longer than gap ({self.gap} m)")
        self.k_gap = _positive("k_gap", k_gap)
        self.v_corr_max = _positive("v_corr_max", v_corr_max)
        self.speed_margin = _positive("speed_margin", speed_margin)
        if controller not in TRACKING_CONTROLLERS:
            raise ConfigError(
                f"a follower's inner law must be one of {', '.join(TRACKING_CONTROLLERS)} "
                f"(it tracks a reference), got {controller!r}"
            )
        self.controller: Controller = make_controller(controller, spec, **gains)
        self._v_lim = spec.max_linear_speed
        self._w_lim = spec.max_linear_speed / spec.half_track
        self.trail: Trail | None = None
        self._last = FollowerCommand(0.0, 0.0, 0.0, 0.0, RefSample(0.0, 0.0, 0.0), "holding")
        self._holding = True
        self._s_own: float | None = None
        self._pred_v: float | None = None
        self._dv = 0.0
        self._soft = 1.0  # share of v_corr_max allowed: ramps from 0 after a resume
        self._pred_v_lp = 0.0  # m/s: the predecessor's speed, low-passed (the governor)
        self._floor = FLOOR_SHARE * spec.max_wheel_speed
        #: The largest wheel speed (rad/s) the path allows this robot (see logic.wheel_envelope),
        #: or None while the chain has not passed one down.
        self.envelope: float | None = None
        #: 1/s, integral gain on the lateral error (0: off; :meth:`measured`).
        self.ki_lateral = 0.0
        #: s: how far the reference speed leads the predecessor's (its acceleration times this;
        #: 0: off; :meth:`measured`).
        self.lead_time = 0.0
        self._lat_i = 0.0  # m: the reference's lateral shift the integral has built

    def measured(self, on: bool) -> None:
        """Switch the terms that need a measured spacing and lateral offset (a fused relative
        sensor), off by default, so a follower without one is what it always was:

        * the lateral integral (:data:`MEASURED_KI_LATERAL`, see :meth:`_shift`): against the
          follower's own drifting estimate it would chase the estimate's drift;
        * the braking lead (:data:`MEASURED_LEAD`): while the predecessor slows, the reference
          speed leads its speed by its deceleration times the lead, for the follower's motor
          lag and the control step its predecessor's pose is late. Without it a follower
          brakes late when its predecessor stops and, never driving backwards, stays a
          centimetre too close for the rest of the run; on the estimates alone that
          centimetre was within their drift.
        """
        self.ki_lateral = MEASURED_KI_LATERAL if on else 0.0
        self.lead_time = MEASURED_LEAD if on else 0.0

    def soft_start(self) -> None:
        """After a resume: close the gap error built up while stopped over SOFT_START s, not at
        once, so a follower does not sprint to catch up after an outage."""
        self._soft = 0.0

    def _cap(self, pred_v: float, kappa: float, dt: float) -> float:
        """The largest wheel speed (rad/s) this step may use: (1 + speed_margin) times what the
        predecessor's own motion needs at the reference point, or the floor near rest. Its speed
        is the larger of now and a low-pass over _FF_TAU (so a dip does not close the cap on a
        follower still catching up with it); the curvature is the trail's mean over
        +-_GOV_HALF (spatial, so no lag into a curve). Without it a follower that had fallen
        behind (a partition, a lossy link) closed the gap at the wheel cap, 2.4x the path's
        profile."""
        if dt > 0:
            self._pred_v_lp += min(1.0, dt / _FF_TAU) * (pred_v - self._pred_v_lp)
        per_v = (1.0 + self.spec.half_track * kappa) / self.spec.wheel_radius
        cap = max(self._floor, (1.0 + self.speed_margin) * max(pred_v, self._pred_v_lp) * per_v)
        # A predecessor that is itself catching up is faster than the path: relative to it
        # alone, the margins would compound along a chain (1.05^n). The path's envelope, when
        # the chain has passed it down, bounds every robot alike.
        return cap if self.envelope is None else min(cap, self.envelope)

    def _progress(
        self, trail: Trail, x: float, y: float, s_star: float, pred_s: float
    ) -> tuple[float, float]:
        # Search near the last projection (cheap), and around s* when that fails or lands on the
        # search edge; never beyond +-0.5 m of s*, which keeps a figure-eight's crossing branch out.
        lo_lim, hi_lim = s_star - _SEARCH, min(pred_s, s_star + _SEARCH)
        prev = self._s_own
        if prev is not None:
            # A follower held back further than that (a partition) is still where it was.
            lo_lim = min(lo_lim, prev - 0.15)
        if prev is not None and lo_lim + 0.1 < prev < hi_lim - 0.1:
            lo, hi = prev - 0.05, prev + 0.1
            s_own, lateral = trail.project(x, y, lo, hi)
            if lo + 0.01 < s_own < hi - 0.01:
                self._s_own = s_own
                return s_own, lateral
        s_own, lateral = trail.project(x, y, lo_lim, hi_lim)
        self._s_own = s_own
        return s_own, lateral

    def _shift(
        self, xr: float, yr: float, thr: float, lateral: float, v: float, dt: float
    ) -> tuple[float, float]:
        """The reference point moved sideways by the lateral integral. The follower's own wheels
        (a radius or track error) turn it at a rate the inner law does not predict, and a
        proportional law settles at the lateral offset that makes up for it; running a few mm
        outside a curve makes a follower travel more than its predecessor, which shows as
        spacing error. The integral moves the reference until the measured offset is zero. It
        learns only while driving (the offset's cause scales with speed) and is bounded."""
        if dt > 0 and v > _INT_MIN_V:
            i = self._lat_i - self.ki_lateral * lateral * dt
            self._lat_i = max(-_INT_MAX, min(_INT_MAX, i))
        d = self._lat_i
        return xr - d * math.sin(thr), yr + d * math.cos(thr)

    def hold(self) -> FollowerCommand:
        """A zero command in state ``holding`` (the caller's verdict: stale or lost predecessor).
        The inner controller is reset so nothing winds up while holding."""
        self._holding = True
        self.controller.reset(0.0)
        last = self._last
        self._last = FollowerCommand(
            0.0, 0.0, last.gap_error, last.lateral_error, last.reference, "holding"
        )
        return self._last

    def compute(
        self,
        own_x: float,
        own_y: float,
        own_theta: float,
        pred_x: float,
        pred_y: float,
        pred_theta: float,
        pred_v: float,
        pred_s: float,
        dt: float,
        *,
        age: float = 0.0,
    ) -> FollowerCommand:
        """One decision. Poses in m/rad, ``pred_v`` m/s, ``pred_s`` the predecessor's arc length
        (m, signed: decreases when it reverses), ``dt`` s since the previous call. ``age`` (s,
        >= 0) is how old the predecessor's pose is: its arc length and speed are carried forward
        over it (speed plus the low-passed acceleration times the age) for the reference point,
        the gap error and the speed feed-forward; the trail records the pose as measured."""
        fin = math.isfinite
        if not (
            fin(own_x)
            and fin(own_y)
            and fin(own_theta)
            and fin(pred_x)
            and fin(pred_y)
            and fin(pred_theta)
            and fin(pred_v)
            and fin(pred_s)
        ):
            return self.hold()
        if self.trail is None:
            self.trail = Trail(pred_x, pred_y, pred_theta, pred_s, window=self.window)
        trail = self.trail
        if pred_v < -_REVERSE_TOL or pred_s < trail.latest_s - _REVERSE_TOL:
            return self.hold()
        trail.add(pred_x, pred_y, pred_theta, pred_s)
        age = max(0.0, age) if math.isfinite(age) else 0.0
        v_now = max(0.0, pred_v + self._dv * age)
        pred_s_now = pred_s + 0.5 * (max(0.0, pred_v) + v_now) * age
        s_star = min(pred_s, pred_s_now - self.gap)
        s_own, lateral = self._progress(trail, own_x, own_y, s_star, pred_s)
        # Far behind (after a hold), a reference at s* would sit round the next curve: the law
        # would steer across the chord and sprint. It stays at most _LEAD_MAX ahead instead, and
        # the gap closes at the governed speed.
        s_ref = min(s_star, s_own + _LEAD_MAX)
        xr, yr, thr, kappa = trail.at(s_ref)
        if self.ki_lateral > 0.0:
            xr, yr = self._shift(xr, yr, thr, lateral, v_now, dt)
        gap_error = (pred_s_now - s_own) - self.gap
        if self._soft < 1.0 and dt > 0:
            self._soft = min(1.0, self._soft + dt / SOFT_START)
        lim = self.v_corr_max * self._soft
        corr = max(-lim, min(lim, self.k_gap * gap_error))
        cap = self._cap(v_now, trail.turn_rate(s_ref, _GOV_HALF), dt)
        # The reference itself stays within the cap, so its feed-forward (w = kappa v) matches
        # the speed the robot will be allowed to drive.
        v_cap = cap * self.spec.wheel_radius / (1.0 + self.spec.half_track * abs(kappa))
        v_ref = max(0.0, min(self._v_lim, v_now + corr, v_cap))
        # The reference acceleration (the SMC feeds it forward): the predecessor's, low-passed.
        if self._pred_v is not None and dt > 0:
            raw = (max(0.0, pred_v) - self._pred_v) / dt
            self._dv += min(1.0, dt / _DV_TAU) * (raw - self._dv)
        self._pred_v = max(0.0, pred_v)
        dv = self._dv
        if self.lead_time > 0.0 and dv < 0.0:
            # Braking only: a lead on every speed change also leads the predecessor's own
            # overshoot, and down a chain that compounds (the speed-step test grows).
            v_ref = max(0.0, min(self._v_lim, v_ref + self.lead_time * dv, v_cap))
        ref = RefSample(xr, yr, thr, v_ref, kappa * v_ref, dv, kappa * dv, 0.0, s_ref, kappa)
        if self._holding:
            self.controller.reset(0.0)
            self._holding = False
        v, w = self.controller.compute(own_x, own_y, own_theta, ref, dt)
        if not (math.isfinite(v) and math.isfinite(w)):
            return self.hold()
        v = max(0.0, min(self._v_lim, v))  # never backwards (see the module docstring)
        w = max(-self._w_lim, min(self._w_lim, w))
        v, w = govern(self.spec, v, w, cap)
        self._last = FollowerCommand(v, w, gap_error, lateral, ref, "tracking")
        return self._last


class MimicFollower:
    """The paper's open-loop slave: replays the leader's wheel motion ``gap`` m of arc later.

    ``on_leader_feedback`` records the leader's cumulative encoder counts (converted to wheel angles
    with this robot's nominal ticks per revolution). The follower starts ``gap`` behind the leader,
    in line with its start heading, so its own motion is a straight ``gap`` to the leader's start
    pose followed by the leader's wheel-angle increments. At every ``command(robot_time)`` its
    target is that motion advanced to ``leader_travel - gap`` (travel: the wheels' mean |arc|),
    and the wheel speeds are the angle still to go divided by the time since the previous call,
    saturated (open loop: the follower's own wheel angles are its commands' integral, never
    measured).

    Deviation from "a replay delayed by the time the leader took to cover the gap": the delay is
    the gap in arc, not in seconds. At constant speed they are the same replay; at starts and stops
    this one starts and stops with the leader, where a fixed time delay would keep the follower
    standing at first and then drive it into the stopped leader. ``delay`` reports the time the
    leader took to cover the gap.
    """

    def __init__(self, spec: RobotSpec, gap: float = 0.30) -> None:
        self.spec = spec
        self.gap = _positive("gap", gap)
        self._rad_per_tick = 2.0 * math.pi / spec.ticks_per_rev
        self._origin: tuple[int, int] | None = None
        self._t0: float | None = None
        # Leader history: (travel m, left angle rad, right angle rad), travel increasing.
        self._hist: deque[tuple[float, float, float]] = deque()
        self._travel = 0.0
        self._last_pl = 0.0
        self._last_pr = 0.0
        self._cmd_l = 0.0  # the follower's commanded wheel angles so far, rad
        self._cmd_r = 0.0
        self._last_time: float | None = None
        self.delay: float | None = None

    def on_leader_feedback(self, left_ticks: int, right_ticks: int, robot_time: float) -> None:
        """Record one leader encoder sample (cumulative counts, leader robot time in s)."""
        if self._origin is None:
            self._origin = (left_ticks, right_ticks)
            self._t0 = robot_time
            self._hist.append((0.0, 0.0, 0.0))
            return
        pl = (left_ticks - self._origin[0]) * self._rad_per_tick
        pr = (right_ticks - self._origin[1]) * self._rad_per_tick
        # Travel = mean of the wheels' |arc|: the arc length when both roll forward, and still
        # increasing through a spin or a reversal, so the history stays ordered.
        step = 0.5 * self.spec.wheel_radius * (abs(pl - self._last_pl) + abs(pr - self._last_pr))
        self._last_pl, self._last_pr = pl, pr
        if step <= 0.0:
            return
        self._travel += step
        self._hist.append((self._travel, pl, pr))
        if self.delay is None and self._travel >= self.gap and self._t0 is not None:
            self.delay = robot_time - self._t0
        # Keep just enough history: the replay point trails the newest sample by the gap.
        keep_from = self._travel - self.gap - 0.05
        while len(self._hist) > 2 and self._hist[1][0] < keep_from:
            self._hist.popleft()

    def _target(self) -> tuple[float, float]:
        """The follower's wheel angles (rad) for a replay point ``gap`` behind the leader."""
        c = self._travel - self.gap
        lead_in = self.gap / self.spec.wheel_radius  # the straight gap, in wheel angle
        if c <= 0.0 or len(self._hist) < 2:
            phi = (c + self.gap) / self.spec.wheel_radius if c <= 0.0 else lead_in
            return phi, phi
        h = self._hist
        lo, hi = 0, len(h) - 1
        while hi - lo > 1:  # bisect on travel
            mid = (lo + hi) // 2
            if h[mid][0] <= c:
                lo = mid
            else:
                hi = mid
        c0, l0, r0 = h[lo]
        c1, l1, r1 = h[hi]
        f = min(1.0, max(0.0, (c - c0) / (c1 - c0))) if c1 > c0 else 1.0
        return lead_in + l0 + f * (l1 - l0), lead_in + r0 + f * (r1 - r0)

    def command(self, robot_time: float) -> tuple[float, float]:
        """(left, right) wheel speeds, rad/s, saturated, for this follower's robot time (s)."""
        if self._last_time is None or not math.isfinite(robot_time):
            self._last_time = robot_time if math.isfinite(robot_time) else None
            return 0.0, 0.0
        dt = robot_time - self._last_time
        if dt <= 0.0:
            return 0.0, 0.0
        self._last_time = robot_time
        tl, tr = self._target()
        left, right = saturate_wheels(self.spec, (tl - self._cmd_l) / dt, (tr - self._cmd_r) / dt)
        self._cmd_l += left * dt
        self._cmd_r += right * dt
        return left, right
