"""The plant of :mod:`sim.world` written as a plain per-robot Python loop (``math``, no arrays).

It exists for two reasons: the benchmark's baseline (how much the vectorised world buys), and an
independent cross-check in the tests (two implementations of one model agree). It consumes the same
per-robot parameters (numpy's Generator is used only to draw them at construction) and the same
counter-based per-step noise (:func:`sim.world.noise_word`, here in Python ints), so both models see
identical noise: wheel angles, ticks and the compass noise agree exactly, poses to rounding (this
loop integrates with :func:`protocol.angles.arc_step`, i.e. math.sin/cos of the heading, where the
world rotates a heading vector: an independent check of that too).
"""

from __future__ import annotations

import math

from convoy.protocol.angles import arc_step, wrap_angle
from convoy.protocol.robot import RobotSpec, saturate_wheels
from convoy.sim.noise import NoiseProfile
from convoy.sim.world import DIST_WEIGHTS, draw_params, lag_coefficients, noise_units, noise_word

__all__ = ["PlainRobot", "PlainWorld"]


class PlainRobot:
    """One robot of the plain model. Fields are plain floats; see :class:`sim.world.World`."""

    def __init__(
        self,
        spec: RobotSpec,
        noise: NoiseProfile,
        dt: float,
        seed: int,
        index: int,
        pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.spec, self.noise, self.dt = spec, noise, dt
        self.params = draw_params(spec, noise, seed, index)
        self.x, self.y, self.theta = pose[0], pose[1], wrap_angle(pose[2])
        self.v = self.w = 0.0
        self.cmd_left = self.cmd_right = 0.0
        self.speed_left = self.speed_right = 0.0
        self.phi_left = self.phi_right = 0.0
        self.compass_z = self.params.compass_z0
        self.steps = 0
        self.ticks_per_rev = (
            noise.ticks_per_rev if noise.ticks_per_rev is not None else spec.ticks_per_rev
        )
        self._c_mean, self._c_end = lag_coefficients(noise.motor_tau, dt)

    def set_command(self, left: float, right: float) -> None:
        self.cmd_left, self.cmd_right = saturate_wheels(self.spec, left, right)

    @property
    def left_ticks(self) -> int:
        return math.floor(self.phi_left * (self.ticks_per_rev / (2.0 * math.pi)))

    @property
    def right_ticks(self) -> int:
        return math.floor(self.phi_right * (self.ticks_per_rev / (2.0 * math.pi)))

    def compass(self) -> float:
        nz, p = self.noise, self.params
        if not nz.compass:
            return math.nan
        h = self.theta + nz.compass_bias
        if nz.compass_distortion:
            h += nz.compass_distortion * math.sin(self.theta + p.compass_phase)
        if nz.compass_noise_std:
            h += nz.compass_noise_std * self.compass_z
        return wrap_angle(h)

    def step(self) -> None:
        nz, p, dt, top = self.noise, self.params, self.dt, self.spec.max_wheel_speed
        z_left, z_right, z_compass = noise_units(noise_word(p.key, self.steps))

        tl = self.cmd_left * (1.0 + nz.left_gain_error)
        tr = self.cmd_right * (1.0 + nz.right_gain_error)
        if self._c_end:
            ml = tl + (self.speed_left - tl) * self._c_mean
            mr = tr + (self.speed_right - tr) * self._c_mean
            self.speed_left = tl + (self.speed_left - tl) * self._c_end
            self.speed_right = tr + (self.speed_right - tr) * self._c_end
        else:
            ml, mr = tl, tr
            self.speed_left, self.speed_right = tl, tr
        ml, mr = min(max(ml, -top), top), min(max(mr, -top), top)
        self.speed_left = min(max(self.speed_left, -top), top)
        self.speed_right = min(max(self.speed_right, -top), top)

        dl, dr = ml * dt, mr * dt
        self.phi_left += dl
        self.phi_right += dr
        sl, sr = dl * p.radius_left, dr * p.radius_right
        if nz.slip_std:
            sl *= z_left * nz.slip_std + 1.0
            sr *= z_right * nz.slip_std + 1.0
        ds = (sl + sr) * 0.5
        dth = (sr - sl) * (0.5 / p.half_track)
        t_mid = (self.steps + 0.5) * dt
        if nz.speed_offset:
            ds += nz.speed_offset * dt
        if nz.disturbance_v:
            ds += nz.disturbance_v * dt * _wave(p.dist_v_freq, p.dist_v_phase, t_mid)
        if nz.disturbance_w:
            dth += nz.disturbance_w * dt * _wave(p.dist_w_freq, p.dist_w_phase, t_mid)

        self.x, self.y, self.theta = arc_step(self.x, self.y, self.theta, ds, dth)
        self.v, self.w = ds / dt, dth / dt
        if nz.compass and nz.compass_noise_std:
            self.compass_z = z_compass
        self.steps += 1


def _wave(freq: list[float], phase: list[float], t: float) -> float:
    return sum(
        wt * math.sin(f * t + ph) for wt, f, ph in zip(DIST_WEIGHTS, freq, phase, strict=True)
    )


class PlainWorld:
    """N :class:`PlainRobot` s with the :class:`sim.world.World` constructor, stepped in a loop."""

    def __init__(
        self,
        spec: RobotSpec,
        n: int,
        noise: NoiseProfile,
        *,
        dt: float = 0.01,
        seed: int = 0,
        poses: list[tuple[float, float, float]] | None = None,
        first_index: int = 0,
    ) -> None:
        self.dt = dt
        self.robots = [
            PlainRobot(spec, noise, dt, seed, first_index + j, poses[j] if poses else (0, 0, 0))
            for j in range(n)
        ]

    @property
    def t(self) -> float:
        return self.robots[0].steps * self.dt

    def step(self, k: int = 1) -> None:
        for _ in range(k):
            for robot in self.robots:
                robot.step()
