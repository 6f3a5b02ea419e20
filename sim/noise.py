"""How far the simulated plant departs from the nominal :class:`~convoy.protocol.robot.RobotSpec`.

A :class:`NoiseProfile` is the one object that says how imperfect a simulated robot is: geometry
errors drawn once per robot, deterministic wheel gain errors, per-step wheel slip, motor lag, a
smooth bounded disturbance, and the compass. The controllers and the estimator only ever see the
nominal spec; the world (:mod:`convoy.sim.world`) applies the profile to the truth and the sensors.

Named profiles are in :data:`PROFILES`; :func:`load_profile` starts from one, applies a TOML file
and then explicit overrides (CLI ``KEY=VALUE`` flags arrive here as strings), and validates the
result. Every problem is a :class:`~protocol.errors.ConfigError` naming the field (and the file).
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any, Final

from convoy.protocol.errors import ConfigError

__all__ = ["DEFAULT_PROFILE", "PROFILES", "NoiseProfile", "load_profile"]

DEFAULT_PROFILE: Final = "realistic"

# Fields that may legitimately be negative (a slower wheel, a backwards speed offset, a bias either
# way). All other numeric fields are magnitudes, standard deviations or time constants.
_SIGNED: Final = frozenset({"right_gain_error", "left_gain_error", "speed_offset", "compass_bias"})

# Upper bounds: beyond them the value is a typo, not a robot (a 50 % radius error turns the
# drawn radius negative at 2 sigma). The world relies on them to keep drawn factors positive.
_MAX: Final[dict[str, float]] = {
    "radius_error_std": 0.1,
    "half_track_error_std": 0.1,
    "right_gain_error": 1.0,
    "left_gain_error": 1.0,
    "slip_std": 0.2,
    "motor_tau": 10.0,
    "disturbance_v": 10.0,
    "disturbance_w": 100.0,
    "speed_offset": 10.0,
    "compass_bias": math.pi,
    "compass_noise_std": math.pi,
    "compass_distortion": math.pi,
}


def _where(source: str) -> str:
    return f" (in {source})" if source else ""


def _check(name: str, value: object, source: str) -> None:
    where = _where(source)
    if name == "compass":
        if not isinstance(value, bool):
            raise ConfigError(f"noise.compass must be true or false, got {value!r}{where}")
        return
    if name == "ticks_per_rev":
        if value is None:
            return
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(
                f"noise.ticks_per_rev must be an integer or none, got {value!r}{where}"
            )
        if not 1 <= value <= 1_000_000:
            raise ConfigError(f"noise.ticks_per_rev must be in 1..1000000, got {value}{where}")
        return
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"noise.{name} must be a number, got {value!r}{where}")
    if not math.isfinite(value):
        raise ConfigError(f"noise.{name} must be finite, got {value!r}{where}")
    if name in _SIGNED:
        lo = -_MAX[name]
        if name.endswith("_gain_error") and value <= -1.0:
            raise ConfigError(f"noise.{name} must be > -1 (a wheel that turns), got {value}{where}")
    else:
        lo = 0.0
        if value < 0:
            raise ConfigError(f"noise.{name} must be >= 0, got {value}{where}")
    if not lo <= value <= _MAX[name]:
        raise ConfigError(
            f"noise.{name} must be within [{lo:g}, {_MAX[name]:g}], got {value}{where}"
        )


@dataclass(frozen=True, kw_only=True)
class NoiseProfile:
    """Departures of a simulated robot from its nominal spec. All SI.

    Attributes:
        radius_error_std: relative standard deviation of each wheel's true radius from the nominal,
            drawn once per robot and wheel (0.01 = 1 %). Encoders count wheel rotation, so a radius
            error is an odometry scale error the robot cannot see.
        half_track_error_std: relative standard deviation of the true half track, drawn once per
            robot. Biases the turn rate the robot infers from its wheels.
        right_gain_error: deterministic relative gain error of the right motor: the wheel turns at
            (1 + e) times the commanded speed (0.10 = 10 % fast). The encoder sees it.
        left_gain_error: the same for the left motor.
        slip_std: relative standard deviation of per-step random slip: each wheel's ground travel
            over a step is its rotation times its radius times (1 + slip), slip zero-mean uniform
            with this std (bounded by sqrt(3) std; why uniform: :mod:`sim.world`), independent per
            wheel and step. Encoders count rotation, so slip is invisible to them.
        motor_tau: first-order motor lag time constant, s (0 = the wheel reaches the command within
            the step).
        disturbance_v: amplitude of a smooth exogenous disturbance added to the body speed, m/s: a
            sum of three sinusoids with seeded random phases and periods (tens of seconds), never
            exceeding the amplitude.
        disturbance_w: the same for the body turn rate, rad/s.
        speed_offset: constant offset added to the body speed, m/s (signed).
        compass: whether the robot has a compass at all (False: the heading reads NaN / None).
        compass_bias: constant compass bias, rad (signed).
        compass_noise_std: std of white compass noise, rad (zero-mean uniform, one sample per
            simulation step).
        compass_distortion: amplitude of a heading-dependent distortion ``d * sin(theta + phase)``,
            rad, the phase drawn once per robot (hard/soft iron, steel in the floor).
        ticks_per_rev: encoder counts per wheel revolution; ``None`` keeps the robot spec's.
    """

    radius_error_std: float = 0.0
    half_track_error_std: float = 0.0
    right_gain_error: float = 0.0
    left_gain_error: float = 0.0
    slip_std: float = 0.0
    motor_tau: float = 0.0
    disturbance_v: float = 0.0
    disturbance_w: float = 0.0
    speed_offset: float = 0.0
    compass: bool = True
    compass_bias: float = 0.0
    compass_noise_std: float = 0.0
    compass_distortion: float = 0.0
    ticks_per_rev: int | None = None

    @property
    def compass_accuracy(self) -> float:
        """The compass accuracy (rad) a robot with this plant states, as from a datasheet: bias,
        noise and distortion combined (0: an exact compass)."""
        return math.hypot(self.compass_bias, self.compass_noise_std, self.compass_distortion)

    def __post_init__(self) -> None:
        for f in fields(self):
            _check(f.name, getattr(self, f.name), "")


_REALISTIC = NoiseProfile(
    radius_error_std=0.01,
    half_track_error_std=0.005,
    slip_std=0.02,
    motor_tau=0.05,
    compass=True,
    compass_bias=math.radians(1.0),
    compass_noise_std=math.radians(1.5),
    # 1 deg: on a closed path a heading-dependent distortion d sin(theta + phase) is not averaged
    # out but drives a secular position drift of about pi * radius * d per lap, so a small one
    # already shows in a minute's run. Real indoor distortion is often worse; override
    # compass_distortion to study it.
    compass_distortion=math.radians(1.0),
    ticks_per_rev=360,
)

#: Named profiles. ``ideal``: the plant is the nominal model and the compass exact (tests of
#: closed forms). ``realistic``: a small robot with a 360 count/rev magnetic encoder and a compass
#: indoors. ``paper``: the same with the paper's 2 pulses/rev encoder.
PROFILES: Final[dict[str, NoiseProfile]] = {
    "ideal": NoiseProfile(compass=True),
    "realistic": _REALISTIC,
    "paper": replace(_REALISTIC, ticks_per_rev=2),
}

_FIELD_NAMES: Final = tuple(f.name for f in fields(NoiseProfile))


def _coerce(name: str, value: object, source: str) -> object:
    """A CLI string becomes the field's type; anything else is passed on to :func:`_check`."""
    if not isinstance(value, str):
        return value
    text = value.strip().lower()
    where = _where(source)
    if name == "compass":
        if text in ("true", "yes", "on", "1"):
            return True
        if text in ("false", "no", "off", "0"):
            return False
        raise ConfigError(f"noise.compass must be true or false, got {value!r}{where}")
    if name == "ticks_per_rev":
        if text in ("none", "spec", ""):
            return None
        try:
            return int(text)
        except ValueError:
            raise ConfigError(
                f"noise.ticks_per_rev must be an integer or none, got {value!r}{where}"
            ) from None
    try:
        return float(text)
    except ValueError:
        raise ConfigError(f"noise.{name} must be a number, got {value!r}{where}") from None


def _apply(base: NoiseProfile, items: Mapping[str, object], source: str) -> NoiseProfile:
    changes: dict[str, Any] = {}
    for key, raw in items.items():
        if key not in _FIELD_NAMES:
            raise ConfigError(
                f"noise.{key}: unknown field{_where(source)}; known: {', '.join(_FIELD_NAMES)}"
            )
        value = _coerce(key, raw, source)
        _check(key, value, source)
        changes[key] = (
            float(value)
            if isinstance(value, int)
            and key
            not in (
                "ticks_per_rev",
                "compass",
            )
            else value
        )
    return replace(base, **changes)


def load_profile(
    name: str = DEFAULT_PROFILE,
    *,
    toml_path: str | None = None,
    overrides: Mapping[str, str | float | int | bool] | None = None,
) -> NoiseProfile:
    """The named profile, then the TOML file's values, then ``overrides``, validated.

    The TOML file holds ``field = value`` pairs, in a ``[noise]`` table if it has one, else at its
    top level (``ticks_per_rev = "spec"`` or ``"none"`` keeps the robot spec's encoder). Override
    values may be strings (from ``--noise KEY=VALUE`` flags) and are converted to the field's type.

    Raises:
        ConfigError: unknown profile name, unknown field, unreadable file, wrong type, negative or
            out-of-range value; the message names the field and the file.
    """
    try:
        profile = PROFILES[name]
    except KeyError:
        raise ConfigError(
            f"--noise: profile {name!r} is unknown; known: {', '.join(PROFILES)}"
        ) from None
    if toml_path is not None:
        try:
            with open(toml_path, "rb") as fh:
                raw = fh.read((1 << 20) + 1)
            if len(raw) > 1 << 20:  # a profile is a few lines: a huge file is not one
                raise ConfigError(f"noise: {toml_path} is larger than 1 MiB")
            doc = tomllib.loads(raw.decode("utf-8-sig"))  # an editor's byte-order mark is fine
        except OSError as exc:
            raise ConfigError(f"noise: cannot read {toml_path}: {exc.strerror}") from exc
        except UnicodeDecodeError as exc:
            raise ConfigError(f"noise: {toml_path} is not UTF-8 text ({exc.reason})") from exc
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"noise: {toml_path} is not valid TOML: {exc}") from exc
        table = doc.get("noise", doc)
        if not isinstance(table, dict):
            raise ConfigError(f"noise: [noise] must be a table (in {toml_path})")
        profile = _apply(profile, table, toml_path)
    if overrides:
        profile = _apply(profile, overrides, "overrides")
    return profile
