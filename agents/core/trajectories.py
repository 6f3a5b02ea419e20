"""Time-parameterised reference trajectories that a differential-drive robot can actually drive.

Every shape is built the same way, in two stages:

1. **Geometry by arc length.** The shape is sampled on a uniform arc-length grid ``s`` (about 2 mm)
   as position, heading (unwrapped) and signed curvature ``kappa`` (1/m, positive = turning left).
   Shapes made of straights and arcs (line, circle, square, waypoints) are *defined* by their
   curvature profile and integrated exactly from the start pose (arc chords), so position, heading
   and curvature agree to rounding. The square's and the waypoints' curvature steps (straight to
   arc) are smoothed by a 5 cm moving average before integration, turning each step into a linear
   ramp (a clothoid transition): the reference angular speed is then continuous and its derivative
   bounded, which the sliding-mode law (it uses wr') needs. Figure-eight and sine are analytic.
2. **Speed profile.** A nominal speed per sample (constant ``speed``; the figure-eight's varies,
   see below) is capped by the wheel limit ``v (1 + L |kappa|) <= R * max_wheel_speed`` and by a
   bounded acceleration ``accel`` (0.5 m/s^2 by default) with forward/backward passes, starting and
   ending at rest: the leader starts at rest at the start pose, so the reference does too (a 0.2 m/s
   reference reaches speed in 0.4 s and 4 cm). Time follows from ``dt = 2 ds / (v_i + v_i+1)``
   (constant acceleration within a sample), so ``sample(t)`` is exact for that profile.

Feasibility: for the named shapes a nominal speed beyond the wheel limit anywhere is refused with
:class:`InfeasibleError` giving the limit and the largest feasible speed; the waypoint path instead
slows where its corners demand (to 90 % of the limit, leaving headroom for corrections), and is
refused only when ``speed`` itself exceeds the robot's top speed.

Shapes (``size`` in m; all start at the start pose, tangent to its heading; the paper starts at the
origin heading +y):

- ``line``: straight, ``size`` long; repetitions extend it.
- ``circle``: radius ``size``, centre on the robot's left (turns left), one lap per repetition.
- ``square``: side ``size``, turning left, starting in the middle of a side. The corner radius is
  ``max(size / 10, 1.25 * r_lim)`` where ``r_lim = L v / (R w_max - v)`` is the tightest radius the
  requested speed can drive at the wheel limit, so a corner takes at most 80 % of the outer wheel's
  headroom above ``v`` and the controller keeps the rest; refused when that exceeds ``size / 2``.
- ``figure8``: the lemniscate of Gerono with lobe length ``a = 2 size`` (each lobe fits a 2 size
  square, i.e. a lobe of "radius" ``size``), crossing point at the start pose, left lobe first. Its
  nominal speed is the classical uniform-parameter one: ``speed`` at the crossing, falling to about
  half at the lobes' flanks, so ``vr`` varies (the case that tests the SMC's singularity handling).
- ``sine``: lateral offset ``size * (1 - cos(x / size))`` along the start heading: amplitude
  ``size`` about a centre line ``size`` to the left, wavelength ``2 pi size``, slope at most 45
  degrees, tightest radius ``size``; one wavelength per repetition. The cosine form starts tangent
  to the heading (a sine would start at 45 degrees).
- ``waypoints``: a polyline (world coordinates; the start position is prepended when the first
  point is more than 1 cm away) whose corners are rounded by circular fillets of radius ``size``
  (0 = from the speed, as the square's corners) shrunk where the legs are short, then smoothed as
  above (the smoothing moves the path by a few mm at a corner). If the first leg does not point
  along the start heading, the reference starts with a turn in place (v = 0, trapezoidal w).
  A near reversal (> 175 degrees at one point) is refused: add a point.

Repetitions of closed shapes repeat the lap; an open waypoint path repeats by driving back to its
first point.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Final, TextIO

import numpy as np
import numpy.typing as npt
from convoy.agents.core.geometry import polyline_distance
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError, InfeasibleError
from convoy.protocol.messages import MAX_WAYPOINTS, SHAPES, Path
from convoy.protocol.robot import RobotSpec

__all__ = [
    "DEFAULT_ACCEL",
    "MAX_COORD",
    "MAX_JSON_BYTES",
    "MAX_PATH_LENGTH",
    "MAX_WAYPOINT_TOTAL",
    "SAME_PLACE",
    "RefSample",
    "Trajectory",
    "build_cost",
    "make_trajectory",
    "read_waypoints",
    "trajectory_from_path",
]

Array = npt.NDArray[np.float64]

DEFAULT_ACCEL: Final = (
    0.5  # m/s^2: reaches 0.2 m/s in 0.4 s; well inside a small gear motor's range
)
_DS: Final = 0.002  # target arc-length grid, m
_MAX_SAMPLES: Final = 200_000  # memory bound (~16 MB of arrays) on very long paths
_MIN_PATH: Final = 0.02  # m: shorter waypoint paths are refused (nothing to track)
_SMOOTH: Final = 0.05  # m, curvature moving-average length (straight-to-arc transitions)
_CORNER_USE: Final = 0.8  # square / waypoint corners use at most this share of the wheel range
_WAYPOINT_MARGIN: Final = 0.9  # waypoint speed cap: share of the wheel limit (headroom)
_LATERAL_POINTS: Final = 20_000  # polyline size for lateral_distance
#: m: points of a path this much farther than its nearest are the same place passed again (a lap)
SAME_PLACE: Final = 0.01
#: Bounds on the work one Path may ask for, checked before anything is built: a path message is
#: small, but its repetitions multiply the cost of building it.
MAX_PATH_LENGTH: Final = 20_000.0  # m: over a day of driving at 0.2 m/s
MAX_WAYPOINT_TOTAL: Final = 100_000  # waypoints x repetitions
_MAX_CURVE_SAMPLES: Final = 400_000  # parameter samples of a figure-eight or sine, all laps
# Lap length per metre of size (figure-eight lobe radius, sine amplitude), for the length bound.
_LAP_PER_SIZE: Final = {"line": 1.0, "circle": 2 * math.pi, "square": 4.0, "figure8": 12.2}
_SINE_LAP_PER_AMP: Final = 7.65


@dataclass(frozen=True, slots=True)
class RefSample:
    """One reference state. x, y m; theta rad (wrapped); v m/s; w rad/s; dv m/s^2; dw rad/s^2;
    t s (trajectory time); s m (arc length of the reference point); kappa 1/m (path curvature,
    defined even at rest, where w / v is not)."""

    x: float
    y: float
    theta: float
    v: float = 0.0
    w: float = 0.0
    dv: float = 0.0
    dw: float = 0.0
    t: float = 0.0
    s: float = 0.0
    kappa: float = 0.0


def _bad_number(x: object) -> bool:
    return isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x)


class Trajectory:
    """A time-parameterised reference: sampled geometry plus a speed profile (see module doc).

    Attributes:
        shape: the shape name.
        duration: time from the start to coming to rest at the end, s (including a turn in place).
        length: path length, m.
        start: the reference's initial pose (x, y, theta).

    ``sample(t)`` before 0 gives the start at rest; after ``duration`` the final pose with
    v = w = 0. Instances are immutable after construction and safe to share.
    """

    def __init__(
        self,
        shape: str,
        ds: float,
        x: Array,
        y: Array,
        theta: Array,
        kappa: Array,
        v: Array,
        *,
        pivot: tuple[float, float, float] | None = None,
    ) -> None:
        n = len(x) - 1
        self.shape = shape
        self._ds = ds  # the uniform arc-length step of every array
        self._x, self._y, self._th, self._k, self._v = x, y, theta, kappa, v
        self._s: Array = np.arange(n + 1, dtype=np.float64) * ds
        self.length = float(self._s[-1])
        vs = v[:-1] + v[1:]
        dt = np.where(vs > 1e-12, 2.0 * self._ds / np.maximum(vs, 1e-12), 0.0)
        self._a = np.where(dt > 0, (v[1:] - v[:-1]) / np.where(dt > 0, dt, 1.0), 0.0)
        # Optional turn in place before driving: (theta0, dtheta, angular acceleration limit).
        self._pivot_t = 0.0
        self._pivot: tuple[float, float, float, float] | None = None
        if pivot is not None:
            th0, dth, alpha = pivot
            w_peak = min(math.sqrt(abs(dth) * alpha), _PIVOT_W)
            t_ramp = w_peak / alpha
            t_const = (abs(dth) - w_peak * t_ramp) / w_peak
            self._pivot = (th0, dth, alpha, w_peak)
            self._pivot_t = 2 * t_ramp + t_const
        self._t = np.concatenate(([0.0], np.cumsum(dt))) + self._pivot_t
        self.duration = float(self._t[-1])
        # One row per sample (t, x, y, theta, kappa, v, a): sample() takes the two rows around t
        # in one slice instead of a dozen numpy scalar reads, and bisects a list of the times
        # (for a few thousand samples, a fifth of searchsorted's cost). The per-column arrays are
        # views of the table, so the samples are stored once.
        self._rows: Array = np.column_stack(
            (self._t, x, y, theta, kappa, v, np.append(self._a, 0.0))
        )
        self._t, self._x, self._y, self._th, self._k, self._v = (self._rows[:, c] for c in range(6))
        self._times: list[float] = self._t.tolist()
        th_start = float(theta[0]) if pivot is None else pivot[0]
        self.start = (float(x[0]), float(y[0]), wrap_angle(th_start))
        step = max(1, n // _LATERAL_POINTS)
        idx = np.unique(np.concatenate((np.arange(0, n + 1, step), [n])))
        self._lateral_line = np.column_stack((x[idx], y[idx]))

    def __repr__(self) -> str:
        return (
            f"Trajectory({self.shape!r}, length={self.length:.3f} m, "
            f"duration={self.duration:.2f} s)"
        )

    def _pivot_sample(self, t: float) -> RefSample:
        assert self._pivot is not None
        th0, dth, alpha, w_peak = self._pivot
        sign = 1.0 if dth >= 0 else -1.0
        t_ramp = w_peak / alpha
        total = self._pivot_t
        if t < t_ramp:
            w, ang, dw = alpha * t, 0.5 * alpha * t * t, alpha
        elif t < total - t_ramp:
            w, ang, dw = w_peak, 0.5 * w_peak * t_ramp + w_peak * (t - t_ramp), 0.0
        else:
            rem = max(0.0, total - t)
            w, ang, dw = alpha * rem, abs(dth) - 0.5 * alpha * rem * rem, -alpha
        return RefSample(
            float(self._x[0]),
            float(self._y[0]),
            wrap_angle(th0 + sign * ang),
            0.0,
            sign * w,
            0.0,
            sign * dw,
            t,
            0.0,
            float(self._k[0]),
        )

    def _at(
        self, i: int, r0: list[float], r1: list[float], f: float, v: float, a: float, t: float
    ) -> RefSample:
        """The reference a share ``f`` of the way from sample ``i`` (row ``r0``) to the next."""
        g = 1.0 - f
        k0, k1 = r0[4], r1[4]
        k = g * k0 + f * k1
        dk = (k1 - k0) / self._ds if self._ds > 0 else 0.0
        return RefSample(
            g * r0[1] + f * r1[1],
            g * r0[2] + f * r1[2],
            wrap_angle(g * r0[3] + f * r1[3]),
            v,
            k * v,
            a,
            dk * v * v + k * a,
            t,
            (i + f) * self._ds,
            k,
        )

    def sample(self, t: float) -> RefSample:
        """The reference at trajectory time ``t`` s (clamped: rest at the start / at the end)."""
        if not math.isfinite(t) or t <= 0.0:
            if self._pivot is not None:
                return self._pivot_sample(0.0)
            return RefSample(*self.start, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(self._k[0]))
        if t < self._pivot_t:
            return self._pivot_sample(t)
        n = len(self._x) - 1
        if t >= self.duration or n == 0:
            return RefSample(
                float(self._x[-1]),
                float(self._y[-1]),
                wrap_angle(float(self._th[-1])),
                t=t,
                s=self.length,
                kappa=float(self._k[-1]),
            )
        i = min(max(bisect_right(self._times, t) - 1, 0), n - 1)  # = searchsorted(side="right")
        r0, r1 = self._rows[i : i + 2].tolist()
        tau = t - r0[0]
        a = r0[6]
        v0 = r0[5]
        v = max(0.0, v0 + a * tau)
        f = min(1.0, max(0.0, (v0 * tau + 0.5 * a * tau * tau) / self._ds))
        return self._at(i, r0, r1, f, v, a, t)

    def peak_wheel_speed(self, spec: RobotSpec) -> float:
        """The largest wheel speed (rad/s) the reference itself asks of ``spec``'s wheels: the
        path's wheel-speed profile at its peak (the turn in place included), which every robot's
        wheel envelope is measured against (see :mod:`convoy.agents.core.logic`)."""
        drive = self._v * (1.0 + spec.half_track * np.abs(self._k)) / spec.wheel_radius
        peak = float(np.max(drive)) if len(drive) else 0.0
        if self._pivot is not None:
            peak = max(peak, spec.half_track * self._pivot[3] / spec.wheel_radius)
        return peak

    def lateral_distance(self, x: float, y: float) -> float:
        """Distance (m) from the point (x, y) to the reference path (polyline, <= 20k points)."""
        return float(self.lateral_distances(np.array([x]), np.array([y]))[0])

    def lateral_distances(self, x: Array, y: Array) -> Array:
        """:meth:`lateral_distance` of each point (x[i], y[i]), vectorised."""
        return polyline_distance(
            np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64), self._lateral_line
        )

    def nearest_time(
        self, x: float, y: float, theta: float, within: float, near: float | None = None
    ) -> float | None:
        """The trajectory time of the point nearest (x, y) whose heading runs within 90 degrees of
        ``theta`` and that lies at most ``within`` m away (None: no such point). Where a robot
        facing ``theta`` joins the path without driving it backwards.

        A path that repeats passes the same place once a lap. Without ``near`` the earliest of
        equals is taken; with it, the pass (a run of points within :data:`SAME_PLACE` of the
        nearest) closest in time to ``near``, and its nearest point: a leader rejoining its path
        keeps its lap."""
        d2 = (self._x - x) ** 2 + (self._y - y) ** 2
        ok = (np.cos(self._th - theta) > 0.0) & (d2 <= within * within)
        if not bool(np.any(ok)):
            return None
        d2 = np.where(ok, d2, np.inf)
        if near is None:
            return float(self._t[int(np.argmin(d2))])
        same = np.sqrt(d2) <= math.sqrt(float(np.min(d2))) + SAME_PLACE
        i = int(np.argmin(np.where(same, np.abs(self._t - near), np.inf)))
        apart = np.flatnonzero(~same)
        lo = int(apart[apart < i].max()) + 1 if bool(np.any(apart < i)) else 0
        hi = int(apart[apart > i].min()) if bool(np.any(apart > i)) else len(d2)
        return float(self._t[lo + int(np.argmin(d2[lo:hi]))])

    def points(self, n: int = 500) -> Array:
        """``n`` points (x, y) evenly spaced in arc length, shape (n, 2), for plots."""
        n = max(2, int(n))
        s = np.linspace(0.0, self.length, n)
        return np.column_stack((np.interp(s, self._s, self._x), np.interp(s, self._s, self._y)))


_PIVOT_W: Final = 2.0  # rad/s: peak angular speed of a turn in place (0.12 m/s at each wheel)


# --------------------------------------------------------------------------------------------
# Geometry builders (each returns x, y, theta, kappa, nominal-speed factor on a uniform s grid)


def _grid(length: float) -> tuple[int, float]:
    n = int(min(_MAX_SAMPLES, max(200, math.ceil(length / _DS))))
    return n, length / n


def _integrate(turn: Array, ds: float, start: tuple[float, float, float]) -> tuple[Array, Array]:
    """Exact arc-chord integration of a heading profile ``turn`` (rad, from 0) on a uniform grid."""
    x0, y0, th0 = start
    dth = np.diff(turn)
    chord = ds * np.sinc(dth / (2.0 * math.pi))  # np.sinc(u) = sin(pi u) / (pi u)
    mid = th0 + turn[:-1] + 0.5 * dth
    x = x0 + np.concatenate(([0.0], np.cumsum(chord * np.cos(mid))))
    y = y0 + np.concatenate(([0.0], np.cumsum(chord * np.sin(mid))))
    return x, y


def _smooth(turn: Array, ds: float) -> Array:
    """Moving average of the heading over ``_SMOOTH`` m, i.e. of the curvature: each corner keeps
    its total turn and its curvature step becomes a linear ramp. The ends must be straight."""
    half = round(0.5 * _SMOOTH / ds)
    if half < 1 or len(turn) < 4 * half:
        return turn
    kern = np.ones(2 * half + 1) / (2 * half + 1)
    padded = np.concatenate((np.full(half, turn[0]), turn, np.full(half, turn[-1])))
    out: Array = np.convolve(padded, kern, mode="valid")
    return out


def _pieces_turn(pieces: list[tuple[float, float]], total: float) -> tuple[Array, float]:
    """Heading change from the start at each point of a uniform grid, from (length, kappa) pieces.

    The turning angle is piecewise linear in s with knots at the piece ends, so interpolating it
    is exact wherever the grid falls relative to the knots.
    """
    n, ds = _grid(total)
    s = np.arange(n + 1) * ds
    knots = np.concatenate(([0.0], np.cumsum([p[0] for p in pieces])))
    angles = np.concatenate(([0.0], np.cumsum([p[0] * p[1] for p in pieces])))
    return np.interp(s, knots, angles), ds


def _r_lim(spec: RobotSpec, speed: float) -> float:
    vmax = spec.max_linear_speed
    return spec.half_track * speed / (vmax - speed)


def _curve(
    fx: Array, fy: Array, dfx: Array, dfy: Array, ddfx: Array, ddfy: Array
) -> tuple[Array, Array, Array, Array, Array, float]:
    """Resample a parametric curve (dense in its parameter) to a uniform arc-length grid.

    Returns local x, y, heading, curvature and the speed factor |C'(u)| / max |C'| (the speed a
    uniform-parameter traversal would have, normalised), and the grid step.
    """
    speed = np.hypot(dfx, dfy)
    seg = np.hypot(np.diff(fx), np.diff(fy))
    cum = np.concatenate(([0.0], np.cumsum(seg)))
    total = float(cum[-1])
    n, ds = _grid(total)
    s = np.arange(n + 1) * ds
    s[-1] = total
    x = np.interp(s, cum, fx)
    y = np.interp(s, cum, fy)
    heading = np.unwrap(np.arctan2(dfy, dfx))
    th = np.interp(s, cum, heading)
    k_all = (dfx * ddfy - dfy * ddfx) / np.maximum(speed, 1e-12) ** 3
    k = np.interp(s, cum, k_all)
    fac = np.interp(s, cum, speed / float(np.max(speed)))
    return x, y, th, k, fac, ds


def _place(
    lx: Array, ly: Array, lth: Array, start: tuple[float, float, float]
) -> tuple[Array, Array, Array]:
    """Rotate/translate local geometry (from the origin, heading lth[0]) onto the start pose."""
    x0, y0, th0 = start
    rot = th0 - float(lth[0])
    c, s = math.cos(rot), math.sin(rot)
    return x0 + c * lx - s * ly, y0 + s * lx + c * ly, lth + rot


def _fillets(
    pts: list[tuple[float, float]], radius: float
) -> tuple[list[tuple[float, float]], float]:
    """Straight/arc pieces (length, kappa) of a polyline with corners rounded by fillets."""
    p = np.asarray(pts, dtype=float)
    d = np.diff(p, axis=0)
    seg_len = np.hypot(d[:, 0], d[:, 1])
    head = np.arctan2(d[:, 1], d[:, 0])
    turns = [wrap_angle(float(head[i + 1] - head[i])) for i in range(len(head) - 1)]
    # Tangent length r tan(|turn|/2) at each corner, limited to half of each adjacent leg.
    radii: list[float] = []
    tangents: list[float] = []
    for i, turn in enumerate(turns):
        if abs(turn) > math.radians(175.0):
            raise InfeasibleError(
                f"waypoint {i + 1} ({pts[i + 1][0]:g}, {pts[i + 1][1]:g}) turns back by "
                f"{math.degrees(abs(turn)):.0f} degrees; the reference cannot reverse there "
                "(at most 175 degrees at one point): add an intermediate waypoint"
            )
        t_half = math.tan(0.5 * abs(turn))
        avail = 0.5 * min(float(seg_len[i]), float(seg_len[i + 1]))
        r = radius if t_half * radius <= avail else avail / max(t_half, 1e-12)
        radii.append(r)
        tangents.append(r * t_half)
    pieces: list[tuple[float, float]] = []
    for i, length in enumerate(seg_len):
        cut = (tangents[i - 1] if i > 0 else 0.0) + (tangents[i] if i < len(turns) else 0.0)
        straight = float(length) - cut
        if straight > 1e-9:
            pieces.append((straight, 0.0))
        if i < len(turns) and abs(turns[i]) > 1e-9:
            r = radii[i]
            pieces.append((r * abs(turns[i]), math.copysign(1.0 / r, turns[i])))
    return pieces, float(head[0])


def _clean_points(
    points: Sequence[tuple[float, float]] | None, start: tuple[float, float, float]
) -> list[tuple[float, float]]:
    if points is None or len(points) < 2:
        raise ConfigError("waypoints: need at least 2 points")
    if len(points) > MAX_WAYPOINTS:
        raise ConfigError(f"waypoints: at most {MAX_WAYPOINTS} points, got {len(points)}")
    out: list[tuple[float, float]] = []
    for i, pt in enumerate(points):
        if len(pt) != 2 or _bad_number(pt[0]) or _bad_number(pt[1]):
            raise ConfigError(f"waypoints: point {i} must be two finite numbers, got {pt!r}")
        q = (float(pt[0]), float(pt[1]))
        if not out or math.hypot(q[0] - out[-1][0], q[1] - out[-1][1]) > 1e-3:
            out.append(q)  # drop repeats: a zero-length leg has no direction
    if math.hypot(out[0][0] - start[0], out[0][1] - start[1]) > 0.01:
        out.insert(0, (start[0], start[1]))
    else:
        out[0] = (start[0], start[1])
    if len(out) < 2:
        raise ConfigError("waypoints: all points coincide with the start; nothing to drive")
    return out


# --------------------------------------------------------------------------------------------


def _speed_profile(v_nom: Array, cap: Array, ds: float, accel: float) -> Array:
    """min(v_nom, cap) with |dv/dt| <= accel, at rest at both ends (forward/backward passes)."""
    v = np.minimum(v_nom, cap)
    v[0] = 0.0
    v[-1] = 0.0
    two_a_ds = 2.0 * accel * ds
    vl = v.tolist()
    for i in range(1, len(vl)):
        lim = math.sqrt(vl[i - 1] * vl[i - 1] + two_a_ds)
        if vl[i] > lim:
            vl[i] = lim
    for i in range(len(vl) - 2, -1, -1):
        lim = math.sqrt(vl[i + 1] * vl[i + 1] + two_a_ds)
        if vl[i] > lim:
            vl[i] = lim
    return np.asarray(vl)


def make_trajectory(
    shape: str,
    size: float,
    speed: float,
    *,
    spec: RobotSpec,
    start: tuple[float, float, float] = (0.0, 0.0, math.pi / 2),
    repetitions: int = 1,
    points: Sequence[tuple[float, float]] | None = None,
    accel: float = DEFAULT_ACCEL,
) -> Trajectory:
    """Build a feasible reference for a named shape (see the module docstring for each shape).

    Args:
        shape: one of ``line``, ``circle``, ``square``, ``figure8``, ``sine``, ``waypoints``.
        size: m (line length, circle radius, square side, figure-eight lobe radius, sine
            amplitude; for waypoints the preferred corner radius, 0 = chosen from the speed).
        speed: nominal (peak) speed, m/s.
        spec: the robot whose wheel limit the reference must respect.
        start: start pose (x m, y m, theta rad).
        repetitions: laps (>= 1).
        points: waypoints (x, y) in m, world frame, for ``waypoints``.
        accel: speed ramp acceleration at the start, end and in slow-downs, m/s^2.

    Raises:
        ConfigError: a bad shape, size, speed, repetitions, accel, start or point (names it).
        InfeasibleError: the request needs more than the robot's wheels can give (gives the limit).
    """
    if shape not in SHAPES:
        raise ConfigError(f"shape must be one of {', '.join(SHAPES)}, got {shape!r}")
    if _bad_number(speed) or speed <= 0:
        raise ConfigError(f"speed must be a positive finite number (m/s), got {speed!r}")
    if _bad_number(size) or size < 0 or (size == 0 and shape != "waypoints"):
        raise ConfigError(f"size must be a positive finite number (m), got {size!r}")
    if isinstance(repetitions, bool) or not isinstance(repetitions, int) or repetitions < 1:
        raise ConfigError(f"repetitions must be an int >= 1, got {repetitions!r}")
    if _bad_number(accel) or accel <= 0:
        raise ConfigError(f"accel must be a positive finite number (m/s^2), got {accel!r}")
    if len(start) != 3 or any(_bad_number(c) for c in start):
        raise ConfigError(f"start must be three finite numbers (x, y, theta), got {start!r}")
    start = (float(start[0]), float(start[1]), float(start[2]))
    _check_cost(shape, size, repetitions, points, start)
    vmax = spec.max_linear_speed
    if speed > vmax:
        raise InfeasibleError(
            f"speed {speed:g} m/s exceeds this robot's top speed {vmax:.3g} m/s "
            f"(wheel radius {spec.wheel_radius:g} m x {spec.max_wheel_speed:.3g} rad/s)"
        )
    reps = repetitions
    pivot: tuple[float, float, float] | None = None

    if shape in ("line", "circle", "square"):
        if shape == "line":
            pieces = [(size * reps, 0.0)]
        elif shape == "circle":
            pieces = [(2 * math.pi * size * reps, 1.0 / size)]
        else:
            r = max(0.1 * size, _r_lim(spec, speed) / _CORNER_USE)
            if r > 0.5 * size:
                best = 0.5 * size
                v_ok = vmax * best / (best + spec.half_track / _CORNER_USE)
                raise InfeasibleError(
                    f"square of side {size:g} m at {speed:g} m/s needs corners of radius >= "
                    f"{r:.3g} m (80 % of the wheel limit {vmax:.3g} m/s), more than half the side: "
                    f"use at most {v_ok:.3g} m/s or a side of at least {2 * r:.3g} m"
                )
            # Start and end mid-side, so both ends are straight (the smoothing needs that).
            half_side = (0.5 * size - r, 0.0)
            corner = (0.5 * math.pi * r, 1.0 / r)
            lap = [half_side, corner, *[(size - 2 * r, 0.0), corner] * 3, half_side]
            pieces = [p for p in lap * reps if p[0] > 1e-12]
        turn, ds = _pieces_turn(pieces, sum(p[0] for p in pieces))
        if shape == "square":
            turn = _smooth(turn, ds)
        x, y = _integrate(turn, ds, start)
        th = start[2] + turn
        kappa = np.gradient(turn, ds)
        v_nom = np.full(len(kappa), speed)
    elif shape == "figure8":
        a = 2.0 * size
        u = np.linspace(0.0, 2.0 * math.pi * reps, min(4000 * reps, _MAX_CURVE_SAMPLES) + 1)
        su, cu = np.sin(u), np.cos(u)
        # C(u) = (a sin u, -a sin u cos u): crossing at u = 0, first lobe on the left.
        fx, fy = a * su, -0.5 * a * np.sin(2 * u)
        dfx, dfy = a * cu, -a * np.cos(2 * u)
        ddfx, ddfy = -a * su, 2 * a * np.sin(2 * u)
        lx, ly, lth, kappa, fac, ds = _curve(fx, fy, dfx, dfy, ddfx, ddfy)
        x, y, th = _place(lx, ly, lth, start)
        v_nom = speed * fac
    elif shape == "sine":
        amp = size
        u = np.linspace(0.0, 2.0 * math.pi * amp * reps, min(4000 * reps, _MAX_CURVE_SAMPLES) + 1)
        fx, fy = u, amp * (1.0 - np.cos(u / amp))
        dfx, dfy = np.ones_like(u), np.sin(u / amp)
        ddfx, ddfy = np.zeros_like(u), np.cos(u / amp) / amp
        lx, ly, lth, kappa, _fac, ds = _curve(fx, fy, dfx, dfy, ddfx, ddfy)
        x, y, th = _place(lx, ly, lth, start)
        v_nom = np.full(len(kappa), speed)
    else:  # waypoints
        pts = _clean_points(points, start)
        if reps > 1:
            closed = math.hypot(pts[-1][0] - pts[0][0], pts[-1][1] - pts[0][1]) < 0.01
            lap = pts[1:] if closed else pts
            pts = pts + lap * (reps - 1)
            pts = [q for i, q in enumerate(pts) if i == 0 or q != pts[i - 1]]
        radius = size if size > 0 else max(0.05, _r_lim(spec, speed) / _CORNER_USE)
        pieces, head0 = _fillets(pts, radius)
        total = sum(p[0] for p in pieces)
        if total < _MIN_PATH:
            raise ConfigError(
                f"waypoints: the path is {1000 * total:.1f} mm long once its corners are "
                f"rounded; it needs at least {1000 * _MIN_PATH:.0f} mm"
            )
        turn, ds = _pieces_turn(pieces, total)
        turn = _smooth(turn, ds)
        x, y = _integrate(turn, ds, (start[0], start[1], head0))
        th = head0 + turn
        kappa = np.gradient(turn, ds)
        dth = wrap_angle(head0 - start[2])
        if abs(dth) > math.radians(1.0):
            # Wheel acceleration accel at each wheel <=> angular acceleration accel / L.
            pivot = (start[2], dth, accel / spec.half_track)
        v_nom = np.full(len(kappa), speed)

    cap = vmax / (1.0 + spec.half_track * np.abs(kappa))
    if shape == "waypoints":
        cap = cap * _WAYPOINT_MARGIN
    else:
        need = v_nom * (1.0 + spec.half_track * np.abs(kappa))
        worst = int(np.argmax(need))
        if need[worst] > vmax * (1.0 + 1e-9):
            r_w = 1.0 / max(abs(float(kappa[worst])), 1e-12)
            v_ok = speed * vmax / float(need[worst])
            raise InfeasibleError(
                f"speed {float(v_nom[worst]):.3g} m/s on a {shape} with a radius of {r_w:.3g} m "
                f"needs {float(need[worst]):.3g} m/s at the outer wheel; this robot's limit is "
                f"{vmax:.3g} m/s: at most {v_ok:.3g} m/s (or a larger size)"
            )
    v = _speed_profile(v_nom, cap, ds, accel)
    return Trajectory(shape, ds, x, y, th, kappa, v, pivot=pivot)


def _estimated_length(
    shape: str,
    size: float,
    reps: int,
    points: Sequence[tuple[float, float]] | None,
    start: tuple[float, float, float],
) -> float:
    if shape == "waypoints":
        lap, prev = 0.0, (start[0], start[1])
        for pt in points or ():
            if len(pt) != 2 or _bad_number(pt[0]) or _bad_number(pt[1]):
                break  # named precisely by _clean_points
            lap += math.hypot(pt[0] - prev[0], pt[1] - prev[1])
            prev = (pt[0], pt[1])
        return lap * reps
    if shape == "sine":
        return _SINE_LAP_PER_AMP * size * reps
    return _LAP_PER_SIZE.get(shape, 0.0) * size * reps


def _check_cost(
    shape: str,
    size: float,
    reps: int,
    points: Sequence[tuple[float, float]] | None,
    start: tuple[float, float, float],
) -> None:
    """Refuse, before building, a path longer than MAX_PATH_LENGTH or with more than
    MAX_WAYPOINT_TOTAL waypoints over all its repetitions (the cost of the rest is bounded by
    the sample caps)."""
    if shape == "waypoints":
        n = len(points or ())
        if n * reps > MAX_WAYPOINT_TOTAL:
            raise ConfigError(
                f"waypoints: {n} points x {reps} repetitions = {n * reps}; at most "
                f"{MAX_WAYPOINT_TOTAL} in all"
            )
    length = _estimated_length(shape, size, reps, points, start)
    if length > MAX_PATH_LENGTH:
        raise InfeasibleError(
            f"the path is about {length:.0f} m long ({shape}, size {size:g} m, {reps} "
            f"repetitions); at most {MAX_PATH_LENGTH:.0f} m"
        )


def build_cost(path: Path) -> int:
    """About how many samples building ``path`` computes: what decides whether an agent can build
    it inside its control loop or must build it aside."""
    reps = max(1, path.repetitions)
    start = (path.start_x, path.start_y, path.start_theta)
    length = _estimated_length(path.shape, path.size, reps, path.points, start)
    grid = int(min(_MAX_SAMPLES, max(200, length / _DS)))
    if path.shape in ("figure8", "sine"):
        return min(4000 * reps, _MAX_CURVE_SAMPLES) + grid
    if path.shape == "waypoints":
        return 10 * len(path.points) * reps + grid
    return grid


def trajectory_from_path(path: Path, spec: RobotSpec) -> Trajectory:
    """The reference for a :class:`~protocol.messages.Path` message (rules of make_trajectory)."""
    return make_trajectory(
        path.shape,
        path.size,
        path.speed,
        spec=spec,
        start=(path.start_x, path.start_y, path.start_theta),
        repetitions=path.repetitions,
        points=list(path.points) if path.points else None,
    )


# --------------------------------------------------------------------------------------------


#: Waypoint coordinates beyond this are refused on reading (the wire's bound on Path.points).
MAX_COORD: Final = 1e6
#: A CSV line longer than this is not a waypoint (``/dev/zero`` has no line ends at all).
_MAX_LINE: Final = 1024
#: A JSON waypoint file larger than this cannot hold MAX_WAYPOINTS reasonable pairs; refused
#: before parsing, so a huge file costs at most this much memory.
MAX_JSON_BYTES: Final = 4 << 20


def read_waypoints(file: str, fh: TextIO) -> list[tuple[float, float]]:
    """Waypoints (x, y in m, each within +-MAX_COORD) from the text of a CSV or JSON file, read
    from ``fh`` (opened by the caller: :func:`convoy.agents.runtime.files.load_waypoints`);
    ``file`` names it in errors.

    CSV: one ``x,y`` per line; blank lines and ``#`` comments (whole-line or trailing) are skipped;
    the first non-comment line may be a header (non-numeric). JSON (a ``.json`` file, or content
    starting with ``[`` or ``{``): a list of ``[x, y]`` pairs or ``{"points": [...]}``. Reading is
    bounded: a CSV is read line by line and stops at the first line past MAX_WAYPOINTS points or
    longer than 1024 characters; a JSON file is read up to MAX_JSON_BYTES.

    Raises:
        ConfigError: naming the file and the line (CSV, JSON syntax) or the point index (JSON
            content), and what is wrong.
    """
    lineno, first = 0, ""
    while not first.strip():  # the format is told by the first non-blank line
        first = fh.readline(_MAX_LINE + 1)
        lineno += 1
        if not first:
            break
    if file.lower().endswith(".json") or first.lstrip()[:1] in ("[", "{"):
        # Blank lines kept as such, so JSON errors give the file's own line numbers.
        text = "\n" * (lineno - 1) + first + fh.read(MAX_JSON_BYTES)
        if len(text) > MAX_JSON_BYTES:
            raise ConfigError(
                f"{file}: larger than {MAX_JSON_BYTES >> 20} MiB; a waypoint file holds "
                f"at most {MAX_WAYPOINTS} points"
            )
        pts = _waypoints_json(file, text)
    else:
        pts = _waypoints_csv(file, lineno, first, fh)
    if len(pts) < 2:
        raise ConfigError(f"{file}: need at least 2 waypoints, found {len(pts)}")
    return pts


def _coord_error(values: Sequence[float]) -> str | None:
    if not all(math.isfinite(v) for v in values):
        return "non-finite coordinate"
    if any(abs(v) > MAX_COORD for v in values):
        return f"coordinate beyond +-{MAX_COORD:g} m"
    return None


def _lines(lineno: int, raw: str, fh: Any) -> Iterator[tuple[int, str]]:
    while raw:
        yield lineno, raw
        raw = fh.readline(_MAX_LINE + 1)  # bounded: a file without line ends is not read whole
        lineno += 1


def _waypoints_csv(file: str, first_no: int, first: str, fh: Any) -> list[tuple[float, float]]:
    pts: list[tuple[float, float]] = []
    seen_data = False
    for lineno, raw in _lines(first_no, first, fh):
        if len(raw) > _MAX_LINE:
            raise ConfigError(f"{file}:{lineno}: line longer than {_MAX_LINE} characters")
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        cells = [c.strip() for c in line.split(",")]
        try:
            values = [float(c) for c in cells]
        except ValueError:
            if not seen_data and not pts:
                seen_data = True  # the header line
                continue
            raise ConfigError(
                f"{file}:{lineno}: expected two numbers 'x,y', got {raw.strip()!r}"
            ) from None
        seen_data = True
        if len(values) != 2:
            raise ConfigError(
                f"{file}:{lineno}: expected two values 'x,y', got {len(values)}: {raw.strip()!r}"
            )
        bad = _coord_error(values)
        if bad:
            raise ConfigError(f"{file}:{lineno}: {bad} in {raw.strip()!r}")
        if len(pts) == MAX_WAYPOINTS:
            raise ConfigError(
                f"{file}:{lineno}: more than {MAX_WAYPOINTS} waypoints (stopped reading here)"
            )
        pts.append((values[0], values[1]))
    return pts


def _no_constant(name: str) -> float:
    raise ValueError(f"{name} is not a coordinate")


def _as_float(digits: str) -> float:
    # Parsed as a float, never a bignum: a 400-digit integer is refused, not converted.
    if len(digits) > 20:
        raise ValueError(f"an integer of {len(digits)} digits is not a coordinate")
    return float(digits)


def _waypoints_json(file: str, text: str) -> list[tuple[float, float]]:
    try:
        doc = json.loads(text, parse_int=_as_float, parse_constant=_no_constant)
    except json.JSONDecodeError as exc:
        raise ConfigError(
            f"{file}:{exc.lineno}: invalid JSON ({exc.msg}, column {exc.colno})"
        ) from exc
    except ValueError as exc:
        raise ConfigError(f"{file}: invalid JSON ({exc})") from exc
    except RecursionError:
        raise ConfigError(f"{file}: JSON nested too deeply (expected [[x, y], ...])") from None
    if isinstance(doc, dict):
        if "points" not in doc:
            raise ConfigError(f'{file}: a JSON object must have a "points" list')
        doc = doc["points"]
    if not isinstance(doc, list):
        raise ConfigError(f"{file}: expected a list of [x, y] pairs, got {type(doc).__name__}")
    if len(doc) > MAX_WAYPOINTS:
        raise ConfigError(f"{file}: at most {MAX_WAYPOINTS} waypoints, found {len(doc)}")
    pts: list[tuple[float, float]] = []
    for i, item in enumerate(doc):
        ok = isinstance(item, list) and len(item) == 2 and not any(_bad_number(c) for c in item)
        if not ok:
            raise ConfigError(
                f"{file}: points[{i}] must be [x, y] with finite numbers, got {item!r:.80}"
            )
        bad = _coord_error(item)
        if bad:
            raise ConfigError(f"{file}: points[{i}]: {bad}, got {item!r:.80}")
        pts.append((float(item[0]), float(item[1])))
    return pts
