"""Fusion of a relative sensor: the predecessor's trail in the follower's own frame.

A follower follows its predecessor's published poses (the predecessor's *estimate*, in the frame
its odometry and compass built) with its own estimate (another frame, drifting on its own). Left
alone the two frames part by the sum of both robots' drift, and so does the follower from the
predecessor's real path. A relative measurement (range, bearing and, for a tag, relative heading
of the predecessor's body, seen from the follower's) ties the two frames together.

What is estimated is the **frame offset** ``T``: the rigid transform that takes a point of the
predecessor's estimate frame into the follower's, ``T(p) = R(phi) (p - c) + c + t``. It drifts
slowly (the two estimates' drift), so it is a three-state EKF with a random-walk model (``q_xy``
m/sqrt(s), ``q_theta`` rad/sqrt(s)). The rotation is taken about ``c``, the predecessor's estimated
position at the latest update, so ``t`` is the predecessor's own offset and ``phi`` the frames'
relative rotation; the rotation is re-centred at every update (with its Jacobian), which is how a
sensor without heading (lidar, UWB) still learns ``phi``: through the predecessor's motion along a
curve.

Measurement model, for a measurement stamped ``tm`` (the follower's robot time):
``d = R(-theta_f) (T(p_xy(tm)) - f_xy(tm))``, ``range = |d|``, ``bearing = atan2(d)``,
``heading = theta_p(tm) + phi - theta_f(tm)``, where ``f`` is the follower's own estimate and ``p``
the predecessor's published pose at ``tm`` (interpolated between two poses; exact when the stamps
agree, as in lockstep). A measurement is fused once a predecessor pose newer than its stamp has
arrived (two steps later in lockstep), never extrapolated. Innovations beyond a chi-square gate
(``gate``) are rejected and counted: a reflection, the wrong robot, a frame that moved.

Every predecessor pose the follower uses then passes through ``T``: the trail, the gap along it
and the lateral offset from it are in the follower's frame, measured, not inferred.

Degradation. Before the first fused measurement ``T`` is the identity and :meth:`transform` is not
called (the follower is exactly what it is without a sensor). When the sensor falls silent ``T``
is held (both estimates then dead-reckon from the last fix, which is never further from the truth
than from the start, where the identity was) and :meth:`detail` says how long it has been silent.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections import deque
from typing import Final, Protocol

import numpy as np
import numpy.typing as npt
from convoy.protocol.angles import wrap_angle

__all__ = ["DeadReckoning", "RelativeFusion", "RelativeMeasurement"]

F64 = npt.NDArray[np.float64]

#: Own and predecessor history kept for matching measurement stamps, s.
HISTORY: Final = 1.0
#: Silence (s) after which the detail reports the sensor silent.
SILENT: Final = 0.5


class RelativeMeasurement(Protocol):
    """What the fusion reads from a measurement (the wire's ``RelativeMeasurement`` and the
    simulator's reading both have it). Lengths m, angles rad, ``robot_time`` the observer's s."""

    @property
    def range(self) -> float: ...
    @property
    def bearing(self) -> float: ...
    @property
    def heading(self) -> float | None: ...
    @property
    def robot_time(self) -> float: ...
    @property
    def sensor(self) -> str: ...
    @property
    def range_std(self) -> float: ...
    @property
    def bearing_std(self) -> float: ...
    @property
    def heading_std(self) -> float | None: ...


def _at(hist: deque[tuple[float, float, float, float]], t: float) -> tuple[float, float, float]:
    """The pose of a (time-ordered) history at ``t``: exact on a stamp, interpolated between two,
    NaN outside."""
    times = [h[0] for h in hist]
    i = bisect_left(times, t)
    if i < len(hist) and hist[i][0] == t:
        return hist[i][1], hist[i][2], hist[i][3]
    if i == 0 or i == len(hist):
        return math.nan, math.nan, math.nan
    t0, x0, y0, h0 = hist[i - 1]
    t1, x1, y1, h1 = hist[i]
    u = (t - t0) / (t1 - t0)
    return x0 + u * (x1 - x0), y0 + u * (y1 - y0), h0 + u * wrap_angle(h1 - h0)


class RelativeFusion:
    """The frame-offset EKF (see the module docstring).

    Args:
        q_xy: random walk of the offset's position, m/sqrt(s).
        q_theta: random walk of its rotation, rad/sqrt(s).
        gate: chi-square bound on a measurement's normalised innovation.
        initial_xy, initial_theta: the offset's sigma at the start (both robots start at known
            poses, so small), m and rad.
    """

    def __init__(
        self,
        *,
        q_xy: float = 0.004,
        q_theta: float = math.radians(0.3),
        gate: float = 16.0,
        initial_xy: float = 0.01,
        initial_theta: float = math.radians(1.0),
    ) -> None:
        self.q = np.array([q_xy**2, q_xy**2, q_theta**2])
        self.gate = gate
        self._p0 = np.diag([initial_xy**2, initial_xy**2, initial_theta**2])
        self._own: deque[tuple[float, float, float, float]] = deque()
        self._pred: deque[tuple[float, float, float, float]] = deque()
        self._pending: deque[RelativeMeasurement] = deque()
        self.sensor = ""
        self.received = 0
        self.fused = 0
        self.rejected = 0
        self.unmatched = 0
        self.reset()

    def reset(self) -> None:
        """Forget the offset (the predecessor restarted: its frame is a new one)."""
        self.x: F64 = np.zeros(3)  # t_x, t_y, phi
        self.c = (0.0, 0.0)
        self.P: F64 = self._p0.copy()
        self.t_last: float | None = None
        self.active = False
        self._pred.clear()
        self._pending.clear()

    # -- inputs ------------------------------------------------------------------------------

    def own(self, t: float, x: float, y: float, theta: float) -> None:
        """The follower's own estimate at its robot time ``t``."""
        _push(self._own, t, x, y, theta)

    def add(self, m: RelativeMeasurement) -> None:
        """A measurement; fused once the predecessor's pose of its stamp is in."""
        self.received += 1
        self.sensor = m.sensor
        if not _finite(m):
            self.rejected += 1
            return
        self._pending.append(m)
        while len(self._pending) > 64:  # no predecessor poses: nothing to match against
            self._pending.popleft()
            self.unmatched += 1

    def pred(self, t: float, x: float, y: float, theta: float) -> None:
        """The predecessor's published pose at its robot time ``t``; fuses what it completes."""
        _push(self._pred, t, x, y, theta)
        # Strictly newer: a measurement waits for the pose after its stamp, which in lockstep is
        # two steps after its own: it was sent a whole round of the lockstep before, so it is
        # here whatever route the transport gave it (one step was not always enough).
        while self._pending and self._pending[0].robot_time < t:
            self._update(self._pending.popleft())

    # -- the filter --------------------------------------------------------------------------

    def _update(self, m: RelativeMeasurement) -> None:
        tm = m.robot_time
        fx, fy, fth = _at(self._own, tm)
        px, py, pth = _at(self._pred, tm)
        if not (math.isfinite(fx) and math.isfinite(px)):
            self.unmatched += 1
            return
        x, P = self.x, self.P
        if self.t_last is not None and tm > self.t_last:
            P = P + np.diag(self.q * (tm - self.t_last))
        # Re-centre the rotation on the predecessor's position now.
        phi = float(x[2])
        cphi, sphi = math.cos(phi), math.sin(phi)
        dcx, dcy = px - self.c[0], py - self.c[1]
        J = np.eye(3)
        J[0, 2] = -sphi * dcx - cphi * dcy
        J[1, 2] = cphi * dcx - sphi * dcy
        x = x.copy()
        x[0] += (cphi - 1.0) * dcx - sphi * dcy
        x[1] += sphi * dcx + (cphi - 1.0) * dcy
        P = J @ P @ J.T
        # Predicted measurement: the predecessor at p + t in the follower's frame.
        c, s = math.cos(fth), math.sin(fth)
        gx, gy = px + x[0] - fx, py + x[1] - fy
        dx, dy = c * gx + s * gy, -s * gx + c * gy
        r = math.hypot(dx, dy)
        if r < 1e-3:
            self.rejected += 1
            return
        rows = [
            [(dx * c - dy * s) / r, (dx * s + dy * c) / r, 0.0],
            [(-dy * c - dx * s) / (r * r), (-dy * s + dx * c) / (r * r), 0.0],
        ]
        innov = [m.range - r, wrap_angle(m.bearing - math.atan2(dy, dx))]
        var = [m.range_std**2, m.bearing_std**2]
        if m.heading is not None and m.heading_std is not None:
            rows.append([0.0, 0.0, 1.0])
            innov.append(wrap_angle(m.heading - (pth + x[2] - fth)))
            var.append(m.heading_std**2)
        H = np.array(rows)
        yv = np.array(innov)
        S = H @ P @ H.T + np.diag(var)
        sy = np.linalg.solve(S, yv)
        if float(yv @ sy) > self.gate:
            self.rejected += 1
            return
        K = P @ H.T @ np.linalg.inv(S)
        x = x + K @ yv
        x[2] = wrap_angle(float(x[2]))
        ikh = np.eye(3) - K @ H
        self.P = ikh @ P @ ikh.T + K @ np.diag(var) @ K.T
        self.x = x
        self.c = (px, py)
        self.t_last = tm
        self.active = True
        self.fused += 1

    # -- outputs -----------------------------------------------------------------------------

    def transform(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """A pose of the predecessor's frame in the follower's."""
        phi = float(self.x[2])
        c, s = math.cos(phi), math.sin(phi)
        dx, dy = x - self.c[0], y - self.c[1]
        return (
            c * dx - s * dy + self.c[0] + float(self.x[0]),
            s * dx + c * dy + self.c[1] + float(self.x[1]),
            wrap_angle(theta + phi),
        )

    def inverse(self, x: float, y: float, theta: float) -> tuple[float, float, float]:
        """A pose of the follower's frame in the predecessor's (:meth:`transform` undone)."""
        phi = float(self.x[2])
        c, s = math.cos(phi), math.sin(phi)
        dx, dy = x - self.c[0] - float(self.x[0]), y - self.c[1] - float(self.x[1])
        return c * dx + s * dy + self.c[0], -s * dx + c * dy + self.c[1], wrap_angle(theta - phi)

    def silent_for(self, now: float) -> float:
        """Seconds since the last fused measurement (inf: never)."""
        return math.inf if self.t_last is None else max(0.0, now - self.t_last)

    def state(self, now: float) -> str:
        """``fused``, ``silent`` (offset held) or ``no fix`` (none fused yet)."""
        if not self.active:
            return "no fix"
        return "silent" if self.silent_for(now) > SILENT else "fused"

    def detail(self, now: float) -> str:
        """The status detail: the sensor's state and counts."""
        counts = f"fused {self.fused}/{self.received}, rejected {self.rejected}"
        quiet = self.silent_for(now)
        if quiet > SILENT:
            held = "offset held" if self.active else "no fix yet"
            age = "never" if math.isinf(quiet) else f"{quiet:.1f} s"
            return f"relative {self.sensor} silent ({age}): {held}; {counts}"
        return f"relative {self.sensor}: fused; {counts}"


class DeadReckoning:
    """A robot's path rebuilt from its estimate's arc length and heading alone.

    An estimator that fuses a compass in one filter with the position (the Kalman estimator)
    revises the position at a fix: the estimate jumps by millimetres to centimetres, sideways or
    along, at rest too. The frame offset is a slow random walk and cannot follow a jump in
    either robot's estimate (the gate rejects the measurements until its covariance has grown);
    and a trail recorded before the jump no longer lies where the robot's estimate now is, so a
    follower tied to that estimate by a measurement sees itself off a trail it is on. Rebuilt
    from ``arc_length`` and ``theta`` (each step's travel along the mean of the two headings),
    the path is smooth: it drifts as odometry does, slowly, which is what the frame offset
    models and absorbs. It starts at the estimate it is first given."""

    def __init__(self) -> None:
        self._last: tuple[float, float, float, float] | None = None  # x, y, theta, s

    def reset(self) -> None:
        self._last = None

    def update(self, x: float, y: float, theta: float, s: float) -> tuple[float, float, float]:
        """The rebuilt pose for an estimate (x m, y m, theta rad, arc length s m)."""
        last = self._last
        if last is None or not all(math.isfinite(v) for v in last):
            self._last = (x, y, theta, s)
            return x, y, theta
        lx, ly, lth, ls = last
        ds = s - ls
        mid = lth + 0.5 * wrap_angle(theta - lth)
        nx, ny = lx + ds * math.cos(mid), ly + ds * math.sin(mid)
        self._last = (nx, ny, theta, s)
        return nx, ny, theta


def _push(hist: deque[tuple[float, float, float, float]], t: float, *pose: float) -> None:
    if hist and t <= hist[-1][0]:
        if t == hist[-1][0]:
            return
        hist.clear()  # a clock that went back: a restart; the old stamps mean nothing now
    hist.append((t, pose[0], pose[1], pose[2]))
    while hist[-1][0] - hist[0][0] > HISTORY:
        hist.popleft()


def _finite(m: RelativeMeasurement) -> bool:
    vals = [m.range, m.bearing, m.robot_time, m.range_std, m.bearing_std]
    if m.heading is not None:
        vals += [m.heading, m.heading_std if m.heading_std is not None else math.nan]
    return all(math.isfinite(v) for v in vals) and m.range_std > 0 and m.bearing_std > 0
