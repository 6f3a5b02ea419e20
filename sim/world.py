"""A vectorised plant: N differential-drive robots stepped together with numpy.

This is the ground truth of every simulation. Each robot follows the paper's kinematics (eq. 1-2)
with the departures of a :class:`~sim.noise.NoiseProfile`, and is observed only through what a real
robot would report: cumulative wheel encoder ticks and a compass. Per step of ``dt`` seconds, for
each robot and wheel (column 0 = left, 1 = right):

1. target = commanded speed * (1 + gain error) (commands are saturated on entry, curvature kept);
2. first-order motor lag toward the target, integrated exactly over the step (its mean over the
   step drives the wheel, its end value is ``wheel_speed``), then the wheel speed limit;
3. the wheel angle advances by mean speed * dt; ticks = floor(angle * CPR / 2 pi);
4. the ground travel is angle increment * true radius * (1 + slip), so slip and radius error are
   what the encoders cannot see; the body travel ds and turn dtheta follow from the true half track,
   plus the speed offset and the bounded disturbance (evaluated at mid-step);
5. the pose moves along the exact arc: chord ds * sinc(dtheta/2) along the mid-step heading.

Determinism. All randomness derives from ``seed`` through :class:`numpy.random.SeedSequence`:
robot ``i`` owns the child ``SeedSequence(seed, spawn_key=(i,))`` (what ``spawn`` hands out) fed to
``Generator(PCG64(...))``, which draws the robot's fixed parameters and then one 64-bit key. The
per-step noise of robot ``i`` at step ``k`` is a pure function of (key_i, k): the SplitMix64 output
``mix64(key_i + (k + 1) * golden)`` (:func:`noise_word`). So a fixed seed reproduces a run bit for
bit, robot ``i`` of an N-robot world is bit-identical to a one-robot world built with
``first_index=i``, and nothing depends on how often anyone reads the sensors.

Why counter-based noise. Per-robot sequential streams and a vectorised step pull against each
other: a generator call per robot per step is a Python loop over robots, and drawing per-robot
blocks of steps (tried first) left the step dominated by the generator calls and by strided,
TLB-hostile reads of a 32 MB buffer at 10,000 robots. Hashing a counter is a handful of uint64 ops
on a contiguous (n,) array. SplitMix64 passes BigCrush; robots' sequences are one Weyl sequence at
random offsets ~2**63 apart, so they never overlap in practice. Each word yields three uniforms
(21, 21 and 22 bits): the two wheels' slip and the compass noise. Both are uniform with the
profile's std (bounded by sqrt(3) std: no wheel slips without bound in one step, no compass spikes);
after the estimator's low-pass filter the shape of white noise hardly matters, its std does.

Speed. The heading is also carried as a unit vector (cos, sin), rotated each step by the half-turn
through exact-to-double series (|dtheta/2| < 0.1 rad; sin/cos themselves beyond), so the step calls
no transcendental function for typical motion; it is re-derived from theta every
``RESYNC_STEPS`` steps so the two never drift apart beyond ~1e-14.
"""

from __future__ import annotations

import math
from typing import Final

import msgspec
import numpy as np
import numpy.typing as npt
from convoy.protocol.angles import TWO_PI, sinc_cos, wrap_angle, wrap_angles
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import SpecMessage
from convoy.protocol.robot import RobotSpec, saturate_wheels
from convoy.sim.noise import NoiseProfile

__all__ = [
    "DIST_PERIODS",
    "DIST_WEIGHTS",
    "RESYNC_STEPS",
    "Reading",
    "RobotParams",
    "World",
    "control_substeps",
    "draw_params",
    "lag_coefficients",
    "noise_units",
    "noise_word",
    "robot_stream",
    "simulated_spec",
]

F64 = npt.NDArray[np.float64]
I64 = npt.NDArray[np.int64]
U64 = npt.NDArray[np.uint64]

M64: Final = (1 << 64) - 1
GOLDEN: Final = 0x9E3779B97F4A7C15
_C1: Final = 0xBF58476D1CE4E5B9
_C2: Final = 0x94D049BB133111EB
_M21: Final = (1 << 21) - 1
U21: Final = 2.0**-21
U22: Final = 2.0**-22
#: A centred uniform times this has unit variance.
UNIFORM_SCALE: Final = 2.0 * math.sqrt(3.0)
#: Nominal periods (s) and weights of the three sinusoids of the disturbance. The weights sum to 1,
#: so the disturbance never exceeds its amplitude; each robot scales every period by a factor drawn
#: in [0.75, 1.25) and draws a phase, so robots are not disturbed in step.
DIST_PERIODS: Final = (37.0, 13.0, 5.3)
DIST_WEIGHTS: Final = (0.5, 0.3, 0.2)
_K = len(DIST_PERIODS)
RESYNC_STEPS: Final = 256

#: One robot's feedback as a simulator publishes it, in plain Python numbers: (left ticks, right
#: ticks, compass heading or NaN, left wheel speed, right wheel speed, x, y, theta, v, w, arc
#: length). :meth:`World.readings` gives every robot's at once.
Reading = tuple[int, int, float, float, float, float, float, float, float, float, float]


def control_substeps(control_dt: float, dt: float) -> int:
    """How many simulator steps of ``dt`` make one control period (ConfigError unless whole)."""
    if not (math.isfinite(dt) and 0.0 < dt <= 1.0):
        raise ConfigError(f"--dt must be in (0, 1] s, got {dt!r}")
    ratio = control_dt / dt
    if not math.isfinite(ratio) or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
        raise ConfigError(
            f"--control-dt ({control_dt} s) must be a whole number of --dt steps ({dt} s)"
        )
    return round(ratio)


def simulated_spec(spec: RobotSpec, noise: NoiseProfile) -> SpecMessage:
    """What a simulated robot states about itself (and the simulator serves on ``spec``): the
    nominal spec with the encoder resolution the plant really has (a profile may override it:
    ``paper`` has 2 pulses/rev) and the compass accuracy of the plant's compass."""
    ticks = noise.ticks_per_rev if noise.ticks_per_rev is not None else spec.ticks_per_rev
    spec = msgspec.structs.replace(spec, ticks_per_rev=ticks)
    return SpecMessage(spec=spec, compass_std=noise.compass_accuracy)


def robot_stream(seed: int, index: int) -> np.random.Generator:
    """Robot ``index``'s random stream: child ``index`` of ``SeedSequence(seed)``."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(index,))))


def noise_word(key: int, step: int) -> int:
    """SplitMix64 output number ``step`` of the sequence seeded with ``key`` (Python ints)."""
    z = (key + (step + 1) * GOLDEN) & M64
    z = ((z ^ (z >> 30)) * _C1) & M64
    z = ((z ^ (z >> 27)) * _C2) & M64
    return z ^ (z >> 31)


def noise_units(word: int) -> tuple[float, float, float]:
    """(left slip, right slip, compass) unit-variance uniforms from one noise word."""
    a = (((word & _M21) + 0.5) * U21 - 0.5) * UNIFORM_SCALE
    b = ((((word >> 21) & _M21) + 0.5) * U21 - 0.5) * UNIFORM_SCALE
    c = (((word >> 42) + 0.5) * U22 - 0.5) * UNIFORM_SCALE
    return a, b, c


class RobotParams:
    """One robot's fixed random draws (plain floats and its noise key), taken from its stream."""

    __slots__ = (
        "compass_phase",
        "compass_z0",
        "dist_v_freq",
        "dist_v_phase",
        "dist_w_freq",
        "dist_w_phase",
        "half_track",
        "key",
        "radius_left",
        "radius_right",
    )

    def __init__(self, spec: RobotSpec, noise: NoiseProfile, gen: np.random.Generator) -> None:
        z = gen.standard_normal(3).tolist()
        u = gen.random(2 + 4 * _K).tolist()
        self.radius_left: float = spec.wheel_radius * (1.0 + noise.radius_error_std * z[0])
        self.radius_right: float = spec.wheel_radius * (1.0 + noise.radius_error_std * z[1])
        self.half_track: float = spec.half_track * (1.0 + noise.half_track_error_std * z[2])
        self.compass_phase: float = TWO_PI * u[0]
        # Unit compass noise of the initial state (before any step), same law as per step.
        self.compass_z0: float = (u[1] - 0.5) * UNIFORM_SCALE
        # Angular frequencies (rad/s) and phases (rad) of the disturbance sinusoids.
        f = u[2:]
        self.dist_v_freq = [
            TWO_PI / (p * (0.75 + 0.5 * r)) for p, r in zip(DIST_PERIODS, f[0:3], strict=True)
        ]
        self.dist_v_phase = [TWO_PI * r for r in f[3:6]]
        self.dist_w_freq = [
            TWO_PI / (p * (0.75 + 0.5 * r)) for p, r in zip(DIST_PERIODS, f[6:9], strict=True)
        ]
        self.dist_w_phase = [TWO_PI * r for r in f[9:12]]
        self.key: int = int(gen.bit_generator.random_raw())


def draw_params(spec: RobotSpec, noise: NoiseProfile, seed: int, index: int) -> RobotParams:
    """Robot ``index``'s fixed parameters and noise key."""
    return RobotParams(spec, noise, robot_stream(seed, index))


def lag_coefficients(tau: float, dt: float) -> tuple[float, float]:
    """(c_mean, c_end) of the exact first-order lag over a step.

    With wheel speed s and target u held over the step, s(t) = u + (s0 - u) exp(-t / tau); the mean
    over the step is u + (s0 - u) * c_mean and the end value u + (s0 - u) * c_end.
    """
    if tau <= 0.0:
        return 0.0, 0.0
    c_end = math.exp(-dt / tau)
    return tau / dt * (1.0 - c_end), c_end


class World:
    """N robots in one vectorised numpy state. All arrays have shape (n,) unless noted.

    Args:
        spec: nominal robot spec (the controllers' model); the truth departs from it per ``noise``.
        n: number of robots, >= 1.
        noise: the plant's departures from ``spec``.
        dt: step, s.
        seed: the run's seed (see the module docstring for how streams are derived).
        poses: initial poses, shape (n, 3) of (x m, y m, theta rad); default all at the origin
            facing +x.
        first_index: index of this world's first robot in the seed's stream family; robot ``j``
            here uses stream ``first_index + j``. Lets a one-robot world reproduce robot ``i`` of a
            larger one.

    Read-only views: ``x``, ``y``, ``theta`` (true pose, theta in (-pi, pi]); ``v``, ``w`` (true
    body speed m/s and turn rate rad/s over the last step, slip and disturbance included);
    ``wheel_speed`` (n, 2) actual wheel speeds (left, right) rad/s after lag and limit;
    ``wheel_angle`` (n, 2) accumulated wheel angles rad; ``left_ticks``, ``right_ticks`` (int64
    cumulative encoder counts); ``command`` (n, 2) the saturated commanded wheel speeds. ``t`` is
    sim time (s) and ``steps`` the number of steps taken. ``ticks_per_rev`` is the effective
    encoder resolution (the profile's override or the spec's): give it to the estimator.
    """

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
        self.spec = spec
        self.n = n
        self.noise = noise
        self.dt = float(dt)
        self.seed = seed
        self.ticks_per_rev: int = simulated_spec(spec, noise).spec.ticks_per_rev
        self._steps = 0

        pose = np.zeros((n, 3)) if poses is None else np.array(poses, dtype=np.float64)
        if pose.shape != (n, 3) or not np.isfinite(pose).all():
            raise ConfigError(f"World: poses must be a finite array of shape ({n}, 3)")
        self._x: F64 = pose[:, 0].copy()
        self._y: F64 = pose[:, 1].copy()
        self._theta: F64 = wrap_angles(pose[:, 2].copy())
        self._v: F64 = np.zeros(n)
        self._s: F64 = np.zeros(n)
        self._w: F64 = np.zeros(n)

        params = [draw_params(spec, noise, seed, first_index + j) for j in range(n)]
        self._keys: U64 = np.array([p.key for p in params], dtype=np.uint64)
        self._radius: F64 = np.array([[p.radius_left, p.radius_right] for p in params])
        self._inv_track: F64 = np.array([0.5 / p.half_track for p in params])
        self._compass_phase: F64 = np.array([p.compass_phase for p in params])
        self._compass_z: F64 = np.array([p.compass_z0 for p in params])
        self._dv_freq: F64 = np.array([p.dist_v_freq for p in params])
        self._dv_phase: F64 = np.array([p.dist_v_phase for p in params])
        self._dw_freq: F64 = np.array([p.dist_w_freq for p in params])
        self._dw_phase: F64 = np.array([p.dist_w_phase for p in params])
        self._dist_weights: F64 = np.array(DIST_WEIGHTS)

        self._gain: F64 = np.array([1.0 + noise.left_gain_error, 1.0 + noise.right_gain_error])
        self._c_mean, self._c_end = lag_coefficients(noise.motor_tau, self.dt)
        self._max = spec.max_wheel_speed
        self._cmd: F64 = np.zeros((n, 2))
        self._speed: F64 = np.zeros((n, 2))
        self._phi: F64 = np.zeros((n, 2))
        self._ticks_scale = self.ticks_per_rev / TWO_PI

        self._cos: F64 = np.cos(self._theta)
        self._sin: F64 = np.sin(self._theta)
        # Scratch arrays reused every step.
        self._word: U64 = np.empty(n, dtype=np.uint64)
        self._wtmp: U64 = np.empty(n, dtype=np.uint64)
        self._bits: U64 = np.empty((n, 2), dtype=np.uint64)
        self._unit: F64 = np.empty((n, 2))
        self._tgt: F64 = np.empty((n, 2))
        self._mean: F64 = np.empty((n, 2))
        self._travel: F64 = np.empty((n, 2))
        self._ds: F64 = np.empty(n)
        self._dth: F64 = np.empty(n)
        self._tmp: F64 = np.empty(n)
        self._tmp2: F64 = np.empty(n)

    # -- state ---------------------------------------------------------------------------------

    @staticmethod
    def _ro(a: npt.NDArray[np.generic]) -> npt.NDArray[np.generic]:
        view = a.view()
        view.flags.writeable = False
        return view

    @property
    def x(self) -> F64:
        return self._ro(self._x)  # type: ignore[return-value]

    @property
    def y(self) -> F64:
        return self._ro(self._y)  # type: ignore[return-value]

    @property
    def theta(self) -> F64:
        return self._ro(self._theta)  # type: ignore[return-value]

    @property
    def v(self) -> F64:
        return self._ro(self._v)  # type: ignore[return-value]

    @property
    def w(self) -> F64:
        return self._ro(self._w)  # type: ignore[return-value]

    @property
    def s(self) -> F64:
        """True signed arc length travelled by each robot since the start, m."""
        return self._ro(self._s)  # type: ignore[return-value]

    @property
    def wheel_speed(self) -> F64:
        return self._ro(self._speed)  # type: ignore[return-value]

    @property
    def wheel_angle(self) -> F64:
        return self._ro(self._phi)  # type: ignore[return-value]

    @property
    def command(self) -> F64:
        return self._ro(self._cmd)  # type: ignore[return-value]

    @property
    def steps(self) -> int:
        return self._steps

    @property
    def t(self) -> float:
        # steps * dt, not a running sum, so sim time does not drift with the step count.
        return self._steps * self.dt

    def _ticks(self, col: int) -> I64:
        return np.floor(self._phi[:, col] * self._ticks_scale).astype(np.int64)

    @property
    def left_ticks(self) -> I64:
        """Cumulative left encoder counts, floor(angle * CPR / 2 pi)."""
        return self._ticks(0)

    @property
    def right_ticks(self) -> I64:
        return self._ticks(1)

    def compass(self) -> F64:
        """Compass headings now, rad in (-pi, pi]; NaN for every robot if the profile has none.

        theta + bias + distortion * sin(theta + phase) + noise, the noise sample belonging to the
        current step (reading twice without stepping gives the same value).
        """
        if not self.noise.compass:
            return np.full(self.n, np.nan)
        nz = self.noise
        h = self._theta + nz.compass_bias
        if nz.compass_distortion:
            h = h + nz.compass_distortion * np.sin(self._theta + self._compass_phase)
        if nz.compass_noise_std:
            h = h + nz.compass_noise_std * self._compass_z
        return wrap_angles(h)

    def readings(self) -> list[Reading]:
        """Every robot's :data:`Reading` now: one conversion per array, not one per element."""
        speed = self._speed
        cols = (
            self._ticks(0).tolist(),
            self._ticks(1).tolist(),
            self.compass().tolist(),
            speed[:, 0].tolist(),
            speed[:, 1].tolist(),
            self._x.tolist(),
            self._y.tolist(),
            self._theta.tolist(),
            self._v.tolist(),
            self._w.tolist(),
            self._s.tolist(),
        )
        return list(zip(*cols, strict=True))

    # -- commands ------------------------------------------------------------------------------

    def set_command_lists(self, left: list[float], right: list[float]) -> None:
        """:meth:`set_commands` from plain lists (the interface :class:`sim.scalar.ScalarWorld`
        shares)."""
        self.set_commands(left, right)

    def set_commands(self, left: npt.ArrayLike, right: npt.ArrayLike) -> None:
        """Commanded wheel angular speeds (rad/s) for all robots, shape (n,) each (or scalars).

        Saturated exactly as :func:`protocol.robot.saturate_wheels` (both wheels scaled by one
        factor, so the curvature is kept; non-finite pairs become a stop), vectorised.
        """
        cmd = np.empty((self.n, 2))
        cmd[:, 0] = left
        cmd[:, 1] = right
        bad = ~np.isfinite(cmd).all(axis=1)
        cmd[bad] = 0.0
        peak = np.abs(cmd).max(axis=1)
        over = peak > self._max
        cmd[over] *= (self._max / peak[over])[:, None]
        self._cmd = cmd

    def set_command(self, i: int, left: float, right: float) -> None:
        """Command robot ``i`` alone (through :func:`protocol.robot.saturate_wheels` itself)."""
        self._cmd[i] = saturate_wheels(self.spec, float(left), float(right))

    def brake(self, i: int | None = None) -> None:
        """Emergency brake of robot ``i`` (every robot if None): its wheels stop now (a shorted
        motor), its command is cleared. The motor lag models a driven wheel; a braked one does not
        coast through it."""
        sel = slice(None) if i is None else i
        self._cmd[sel] = 0.0
        self._speed[sel] = 0.0
        self._v[sel] = 0.0
        self._w[sel] = 0.0

    def set_pose(self, i: int, x: float, y: float, theta: float) -> None:
        """Teleport robot ``i`` (test set-up; wheels and encoders are untouched)."""
        self._x[i], self._y[i], self._theta[i] = x, y, wrap_angle(theta)
        self._cos[i], self._sin[i] = math.cos(self._theta[i]), math.sin(self._theta[i])

    # -- dynamics ------------------------------------------------------------------------------

    def step(self, k: int = 1) -> None:
        """Advance every robot by ``k`` steps of ``dt`` under the current commands."""
        for _ in range(k):
            self._step_once()

    def _noise_words(self) -> U64:
        """:func:`noise_word` of every robot for the current step, vectorised (uint64 wraps)."""
        z, t = self._word, self._wtmp
        np.add(self._keys, np.uint64(((self._steps + 1) * GOLDEN) & M64), out=z)
        np.right_shift(z, np.uint64(30), out=t)
        z ^= t
        z *= np.uint64(_C1)
        np.right_shift(z, np.uint64(27), out=t)
        z ^= t
        z *= np.uint64(_C2)
        np.right_shift(z, np.uint64(31), out=t)
        z ^= t
        return z

    def _step_once(self) -> None:
        nz = self.noise
        dt = self.dt
        tgt, mean, speed, travel = self._tgt, self._mean, self._speed, self._travel
        ds, dth, tmp, tmp2 = self._ds, self._dth, self._tmp, self._tmp2
        bits, unit = self._bits, self._unit
        need_slip = nz.slip_std > 0.0
        need_compass = nz.compass and nz.compass_noise_std > 0.0
        word = self._noise_words() if need_slip or need_compass else self._word

        np.multiply(self._cmd, self._gain, out=tgt)
        if self._c_end:
            # mean = tgt + (s0 - tgt) c_mean; s1 = tgt + (s0 - tgt) c_end
            np.subtract(speed, tgt, out=travel)
            np.multiply(travel, self._c_mean, out=mean)
            mean += tgt
            travel *= self._c_end
            np.add(travel, tgt, out=speed)
        else:
            mean[...] = tgt
            speed[...] = tgt
        np.clip(mean, -self._max, self._max, out=mean)
        np.clip(speed, -self._max, self._max, out=speed)

        mean *= dt  # now the wheel angle increment over the step
        self._phi += mean
        np.multiply(mean, self._radius, out=travel)
        if need_slip:
            # 1 + slip_std * unit, unit = ((k + 0.5) 2^-21 - 0.5) * 2 sqrt(3) for the word's low
            # 21 bits (left) and the next 21 (right): noise_units' op order, so sim.plain agrees.
            np.bitwise_and(word, np.uint64(_M21), out=bits[:, 0])
            np.right_shift(word, np.uint64(21), out=bits[:, 1])
            np.bitwise_and(bits[:, 1], np.uint64(_M21), out=bits[:, 1])
            np.add(bits, 0.5, out=unit, casting="unsafe")
            unit *= U21
            unit -= 0.5
            unit *= UNIFORM_SCALE
            unit *= nz.slip_std
            unit += 1.0
            travel *= unit
        np.add(travel[:, 0], travel[:, 1], out=ds)
        ds *= 0.5
        np.subtract(travel[:, 1], travel[:, 0], out=dth)
        dth *= self._inv_track
        if nz.speed_offset or nz.disturbance_v or nz.disturbance_w:
            t_mid = (self._steps + 0.5) * dt
            if nz.speed_offset:
                ds += nz.speed_offset * dt
            if nz.disturbance_v:
                ds += (nz.disturbance_v * dt) * self._disturbance(
                    self._dv_freq, self._dv_phase, t_mid
                )
            if nz.disturbance_w:
                dth += (nz.disturbance_w * dt) * self._disturbance(
                    self._dw_freq, self._dw_phase, t_mid
                )

        # Exact arc: chord = ds * sinc(h), h = dth / 2, along the mid-step heading; the heading
        # vector is rotated by h twice (to mid-step, then to the end) with sin h = h sinc h.
        np.multiply(dth, 0.5, out=tmp2)  # h
        sinc_h, cos_h = sinc_cos(tmp2)
        sin_h = tmp2 * sinc_h
        chord = sinc_h
        chord *= ds
        c, s = self._cos, self._sin
        cm = c * cos_h
        cm -= s * sin_h
        sm = s * cos_h
        sm += c * sin_h
        np.multiply(chord, cm, out=tmp)
        self._x += tmp
        np.multiply(chord, sm, out=tmp)
        self._y += tmp
        self._theta += dth
        wrap_angles(self._theta, inplace=True)
        self._steps += 1
        if self._steps % RESYNC_STEPS == 0:
            np.cos(self._theta, out=c)
            np.sin(self._theta, out=s)
        else:
            np.multiply(cm, cos_h, out=c)
            c -= sm * sin_h
            np.multiply(sm, cos_h, out=s)
            s += cm * sin_h
        self._s += ds
        np.divide(ds, dt, out=self._v)
        np.divide(dth, dt, out=self._w)
        if need_compass:
            np.right_shift(word, np.uint64(42), out=self._wtmp)
            cz = self._compass_z
            np.add(self._wtmp, 0.5, out=cz, casting="unsafe")
            cz *= U22
            cz -= 0.5
            cz *= UNIFORM_SCALE

    def _disturbance(self, freq: F64, phase: F64, t: float) -> F64:
        """Unit-amplitude smooth disturbance per robot: sum_k w_k sin(f_k t + p_k), |.| <= 1."""
        s: F64 = np.sin(freq * t + phase) @ self._dist_weights
        return s
