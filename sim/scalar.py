"""The plant of :class:`sim.world.World`, bit for bit, in plain floats per robot.

A simulator hosting a handful of robots pays numpy's per-call overhead (tens of array operations a
step, each on arrays of 2-10 elements) for nothing: the arithmetic itself is a few hundred flops.
:class:`ScalarWorld` performs every operation of ``World._step_once`` in the same order on Python
floats, which are the same IEEE doubles, so it reproduces ``World`` exactly (tests compare every
state variable with ``==``): element-wise numpy arithmetic rounds as Python's does, ``np.clip`` is
``min(max())``, ``wrap_angles`` matches ``wrap_angle`` and numpy's float64 sin and cos are the
platform's libm, as ``math``'s are (the tests check that too). The one vector operation with an
order of its own, the disturbance's dot product, is left to numpy itself.

:class:`sim.plain.PlainWorld` is a different thing: an independent re-derivation of the model
(``math.sin``/``cos`` of the heading) that agrees with ``World`` only to rounding.

Which is faster depends on the number of robots; :func:`make_world` picks (:data:`SCALAR_MAX`).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt
from convoy.protocol.angles import SERIES_BELOW, wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec, saturate_wheels
from convoy.sim.noise import NoiseProfile
from convoy.sim.world import (
    _C1,
    _C2,
    _M21,
    DIST_WEIGHTS,
    GOLDEN,
    M64,
    RESYNC_STEPS,
    U21,
    U22,
    UNIFORM_SCALE,
    Reading,
    World,
    draw_params,
    lag_coefficients,
    simulated_spec,
)

__all__ = ["SCALAR_MAX", "ScalarWorld", "make_world"]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]

#: Up to this many robots :func:`make_world` returns a :class:`ScalarWorld`: numpy's cost is
#: nearly all per call, so plain floats are faster for a few robots and numpy for many (the two
#: meet near 24; benchmarks/bench_sim.py measures both, docs/performance.md has the figures).
SCALAR_MAX: Final = 16

# sinc_cos's Taylor coefficients (protocol/angles.py), as literals in the same order.
_S1, _S2, _S3, _S4 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0
_K1, _K2, _K3, _K4 = -1.0 / 2.0, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0


class _Body:
    """One robot's state and fixed parameters (plain floats)."""

    __slots__ = (
        "c",
        "cmd_l",
        "cmd_r",
        "compass_phase",
        "compass_z",
        "dv_freq",
        "dv_phase",
        "dw_freq",
        "dw_phase",
        "inv_track",
        "key",
        "phi_l",
        "phi_r",
        "rad_l",
        "rad_r",
        "s",
        "sn",
        "spd_l",
        "spd_r",
        "theta",
        "v",
        "w",
        "x",
        "y",
    )

    def __init__(self, spec: RobotSpec, noise: NoiseProfile, seed: int, index: int) -> None:
        p = draw_params(spec, noise, seed, index)
        self.key: int = p.key
        self.rad_l: float = p.radius_left
        self.rad_r: float = p.radius_right
        self.inv_track: float = 0.5 / p.half_track
        self.compass_phase: float = p.compass_phase
        self.compass_z: float = p.compass_z0
        self.dv_freq, self.dv_phase = p.dist_v_freq, p.dist_v_phase
        self.dw_freq, self.dw_phase = p.dist_w_freq, p.dist_w_phase
        self.x = self.y = self.theta = self.c = self.sn = 0.0
        self.v = self.w = self.s = 0.0
        self.cmd_l = self.cmd_r = self.spd_l = self.spd_r = self.phi_l = self.phi_r = 0.0


class ScalarWorld:
    """:class:`sim.world.World`'s model and interface (same constructor, same read-only arrays,
    built on each access), stepped per robot in plain floats; results identical to ``World``'s.

    :meth:`readings` is the cheap way to read everything a simulator publishes."""

    def __init__(
        self,
        spec: RobotSpec,
        n: int,
        noise: NoiseProfile,
        *,
        dt: float = 0.01,
        seed: int = 0,
        poses: npt.ArrayLike | None = None,
        first_index: int = 0,
    ) -> None:
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"World: n must be an int >= 1, got {n!r}")
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0.0 < dt <= 1.0):
            raise ConfigError(f"World: dt must be in (0, 1] s, got {dt!r}")
        if first_index < 0:
            raise ConfigError("World: first_index must be >= 0")
        pose = np.zeros((n, 3)) if poses is None else np.array(poses, dtype=np.float64)
        if pose.shape != (n, 3) or not np.isfinite(pose).all():
            raise ConfigError(f"World: poses must be a finite array of shape ({n}, 3)")
        self.spec = spec
        self.n = n
        self.noise = noise
        self.dt = float(dt)
        self.seed = seed
        self.ticks_per_rev: int = simulated_spec(spec, noise).spec.ticks_per_rev
        self._steps = 0
        self._bodies = [_Body(spec, noise, seed, first_index + j) for j in range(n)]
        for b, (x, y, theta) in zip(self._bodies, pose.tolist(), strict=True):
            self._place(b, x, y, theta)
        self._gain_l = 1.0 + noise.left_gain_error
        self._gain_r = 1.0 + noise.right_gain_error
        self._c_mean, self._c_end = lag_coefficients(noise.motor_tau, self.dt)
        self._max = spec.max_wheel_speed
        self._ticks_scale = self.ticks_per_rev / (2.0 * math.pi)
        if noise.disturbance_v or noise.disturbance_w:
            # World's arrays, for the one operation evaluated by numpy (see the module docstring).
            self._dv_freq: F64 = np.array([b.dv_freq for b in self._bodies])
            self._dv_phase: F64 = np.array([b.dv_phase for b in self._bodies])
            self._dw_freq: F64 = np.array([b.dw_freq for b in self._bodies])
            self._dw_phase: F64 = np.array([b.dw_phase for b in self._bodies])
            self._dist_weights: F64 = np.array(DIST_WEIGHTS)

    @staticmethod
    def _place(b: _Body, x: float, y: float, theta: float) -> None:
        b.x, b.y, b.theta = x, y, wrap_angle(theta)
        b.c, b.sn = math.cos(b.theta), math.sin(b.theta)

    # -- state (World's read-only arrays, built on access) --------------------------------------

    def _col(self, name: str) -> F64:
        a = np.array([getattr(b, name) for b in self._bodies], dtype=np.float64)
        a.flags.writeable = False
        return a

    def _pairs(self, left: str, right: str) -> F64:
        a = np.array(
            [(getattr(b, left), getattr(b, right)) for b in self._bodies], dtype=np.float64
        )
        a.flags.writeable = False
        return a

    @property
    def x(self) -> F64:
        return self._col("x")

    @property
    def y(self) -> F64:
        return self._col("y")

    @property
    def theta(self) -> F64:
        return self._col("theta")

    @property
    def v(self) -> F64:
        return self._col("v")

    @property
    def w(self) -> F64:
        return self._col("w")

    @property
    def s(self) -> F64:
        """True signed arc length travelled by each robot since the start, m."""
        return self._col("s")

    @property
    def wheel_speed(self) -> F64:
        return self._pairs("spd_l", "spd_r")

    @property
    def wheel_angle(self) -> F64:
        return self._pairs("phi_l", "phi_r")

    @property
    def command(self) -> F64:
        return self._pairs("cmd_l", "cmd_r")

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def t(self) -> float:
        return self._steps * self.dt

    @property
    def left_ticks(self) -> I64:
        k = self._ticks_scale
        return np.array([math.floor(b.phi_l * k) for b in self._bodies], dtype=np.int64)

    @property
    def right_ticks(self) -> I64:
        k = self._ticks_scale
        return np.array([math.floor(b.phi_r * k) for b in self._bodies], dtype=np.int64)

    def _heading(self, b: _Body) -> float:
        nz = self.noise
        h = b.theta + nz.compass_bias
        if nz.compass_distortion:
            h = h + nz.compass_distortion * math.sin(b.theta + b.compass_phase)
        if nz.compass_noise_std:
            h = h + nz.compass_noise_std * b.compass_z
        return wrap_angle(h)

    def compass(self) -> F64:
        """As :meth:`World.compass`."""
        if not self.noise.compass:
            return np.full(self.n, np.nan)
        return np.array([self._heading(b) for b in self._bodies], dtype=np.float64)

    def readings(self) -> list[Reading]:
        """Every robot's :data:`Reading` now, as plain Python numbers."""
        k = self._ticks_scale
        has_compass = self.noise.compass
        floor, heading = math.floor, self._heading
        return [
            (
                floor(b.phi_l * k),
                floor(b.phi_r * k),
                heading(b) if has_compass else math.nan,
                b.spd_l,
                b.spd_r,
                b.x,
                b.y,
                b.theta,
                b.v,
                b.w,
                b.s,
            )
            for b in self._bodies
        ]

    # -- commands ------------------------------------------------------------------------------

    def set_commands(self, left: npt.ArrayLike, right: npt.ArrayLike) -> None:
        """As :meth:`World.set_commands` (the same vectorised saturation, per robot)."""
        n = self.n
        ls = np.broadcast_to(np.asarray(left, dtype=np.float64), (n,)).tolist()
        rs = np.broadcast_to(np.asarray(right, dtype=np.float64), (n,)).tolist()
        self.set_command_lists(ls, rs)

    def set_command_lists(self, left: list[float], right: list[float]) -> None:
        """:meth:`set_commands` from plain lists of floats."""
        top, isfinite = self._max, math.isfinite
        for b, lc, rc in zip(self._bodies, left, right, strict=True):
            if not (isfinite(lc) and isfinite(rc)):
                lc = rc = 0.0
            peak = max(abs(lc), abs(rc))
            if peak > top:
                f = top / peak
                lc, rc = lc * f, rc * f
            b.cmd_l, b.cmd_r = lc, rc

    def set_command(self, i: int, left: float, right: float) -> None:
        """Command robot ``i`` alone (through :func:`protocol.robot.saturate_wheels` itself)."""
        b = self._bodies[i]
        b.cmd_l, b.cmd_r = saturate_wheels(self.spec, float(left), float(right))

    def brake(self, i: int | None = None) -> None:
        """As :meth:`World.brake`."""
        for b in self._bodies if i is None else [self._bodies[i]]:
            b.cmd_l = b.cmd_r = b.spd_l = b.spd_r = b.v = b.w = 0.0

    def set_pose(self, i: int, x: float, y: float, theta: float) -> None:
        """Teleport robot ``i`` (test set-up; wheels and encoders are untouched)."""
        self._place(self._bodies[i], float(x), float(y), float(theta))

    # -- dynamics ------------------------------------------------------------------------------

    def step(self, k: int = 1) -> None:
        """Advance every robot by ``k`` steps of ``dt`` under the current commands."""
        for _ in range(k):
            self._step_once()

    def _step_once(self) -> None:
        nz = self.noise
        dt = self.dt
        top, lo = self._max, -self._max
        gain_l, gain_r = self._gain_l, self._gain_r
        c_mean, c_end = self._c_mean, self._c_end
        slip = nz.slip_std
        need_compass = nz.compass and nz.compass_noise_std > 0.0
        need_word = slip > 0.0 or need_compass
        steps = self._steps
        g = ((steps + 1) * GOLDEN) & M64
        resync = (steps + 1) % RESYNC_STEPS == 0
        has_extra = bool(nz.speed_offset or nz.disturbance_v or nz.disturbance_w)
        off = nz.speed_offset * dt
        amp_v, amp_w = nz.disturbance_v * dt, nz.disturbance_w * dt
        dist_v: list[float] | None = None
        dist_w: list[float] | None = None
        if has_extra:
            t_mid = (steps + 0.5) * dt
            dist_v = (
                self._disturbance(self._dv_freq, self._dv_phase, t_mid)
                if nz.disturbance_v
                else None
            )
            dist_w = (
                self._disturbance(self._dw_freq, self._dw_phase, t_mid)
                if nz.disturbance_w
                else None
            )
        sin, cos, wrap = math.sin, math.cos, wrap_angle
        pi = math.pi
        for i, b in enumerate(self._bodies):
            word = 0
            if need_word:
                z = (b.key + g) & M64
                z = ((z ^ (z >> 30)) * _C1) & M64
                z = ((z ^ (z >> 27)) * _C2) & M64
                word = z ^ (z >> 31)
            tl = b.cmd_l * gain_l
            tr = b.cmd_r * gain_r
            if c_end:
                ml = (b.spd_l - tl) * c_mean + tl
                mr = (b.spd_r - tr) * c_mean + tr
                sl = (b.spd_l - tl) * c_end + tl
                sr = (b.spd_r - tr) * c_end + tr
            else:
                ml = sl = tl
                mr = sr = tr
            ml = min(max(ml, lo), top)
            mr = min(max(mr, lo), top)
            b.spd_l = min(max(sl, lo), top)
            b.spd_r = min(max(sr, lo), top)

            ml *= dt
            mr *= dt
            b.phi_l += ml
            b.phi_r += mr
            tvl = ml * b.rad_l
            tvr = mr * b.rad_r
            if slip > 0.0:
                tvl *= ((((word & _M21) + 0.5) * U21 - 0.5) * UNIFORM_SCALE) * slip + 1.0
                tvr *= (((((word >> 21) & _M21) + 0.5) * U21 - 0.5) * UNIFORM_SCALE) * slip + 1.0
            ds = (tvl + tvr) * 0.5
            dth = (tvr - tvl) * b.inv_track
            if has_extra:
                if nz.speed_offset:
                    ds += off
                if dist_v is not None:
                    ds += amp_v * dist_v[i]
                if dist_w is not None:
                    dth += amp_w * dist_w[i]

            h = dth * 0.5
            q = h * h
            if -SERIES_BELOW < h < SERIES_BELOW:
                sinc_h = (((q * _S4 + _S3) * q + _S2) * q + _S1) * q + 1.0
                cos_h = (((q * _K4 + _K3) * q + _K2) * q + _K1) * q + 1.0
            else:
                sinc_h = sin(h) / h
                cos_h = cos(h)
            sin_h = h * sinc_h
            chord = sinc_h * ds
            c, s = b.c, b.sn
            cm = c * cos_h - s * sin_h
            sm = s * cos_h + c * sin_h
            b.x += chord * cm
            b.y += chord * sm
            th = b.theta + dth
            if not -pi < th <= pi:
                th = wrap(th)
            b.theta = th
            if resync:
                b.c, b.sn = cos(th), sin(th)
            else:
                b.c = cm * cos_h - sm * sin_h
                b.sn = sm * cos_h + cm * sin_h
            b.s += ds
            b.v = ds / dt
            b.w = dth / dt
            if need_compass:
                b.compass_z = (((word >> 42) + 0.5) * U22 - 0.5) * UNIFORM_SCALE
        self._steps = steps + 1

    def _disturbance(self, freq: F64, phase: F64, t: float) -> list[float]:
        """World's ``_disturbance`` (numpy's sin and dot product), as a list."""
        s: F64 = np.sin(freq * t + phase) @ self._dist_weights
        return s.tolist()  # type: ignore[no-any-return]


def make_world(
    spec: RobotSpec,
    n: int,
    noise: NoiseProfile,
    *,
    dt: float = 0.01,
    seed: int = 0,
    poses: npt.ArrayLike | None = None,
) -> World | ScalarWorld:
    """The faster of the two identical plants for ``n`` robots."""
    cls = ScalarWorld if n <= SCALAR_MAX else World
    return cls(spec, n, noise, dt=dt, seed=seed, poses=poses)
