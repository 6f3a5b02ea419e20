"""A relative sensor on each follower: range and bearing to its predecessor's body, and for a tag
its relative heading.

A follower's own estimate and its predecessor's drift apart (a wheel-radius error is invisible to
encoders and a compass); a real platoon measures the spacing directly. This module is that
measurement in the simulator, the ground truth seen through a sensor:

* ``range`` (m): distance from the observer's body centre to the target's, ``bearing`` (rad):
  the target's direction in the observer's body frame (REP 103: x forward, y left, counter-
  clockwise positive), ``heading`` (rad): the target's heading minus the observer's, wrapped to
  (-pi, pi], for a sensor that sees a tag (``None`` otherwise). What a real node reports after it
  has turned its points or tag corners into the target's body centre.
* Noise: Gaussian, range sigma ``range_std`` up to ``near`` m and ``range_share`` of the range
  beyond (a lidar's "+-10 mm, 3 % beyond"), or ``range_std * (r / near) ** 2`` for a camera
  (depth error of a stereo pair grows with the square of the distance); bearing and heading sigma
  constant. The sigmas travel with each measurement, as a real node states its covariance.
* Visibility: the target within ``fov`` (full angle, centred forward) and ``[min_range,
  max_range]``, no other robot's body (a disc of ``body_radius``) across the line of sight, and
  not one of the sensor's own dropouts (a Bernoulli draw per sample, ``dropout`` the share lost).
* A rate of its own: sample times ``first + n / rate``; a control step samples when one falls due
  (at most one per step; the stamp is that step's time, the world as it is then).

Determinism: observer ``i`` (its index in the world) draws from its own stream,
``SeedSequence(seed, spawn_key=(STREAM, i))``, apart from the world's ``spawn_key=(i,)`` streams,
so a sensor never changes the plant's noise and a run with ``none`` is the run without a sensor.
The draws per sample are fixed (dropout, range, bearing, heading), so the noise of sample ``n``
does not depend on whether an earlier one was occluded.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Final

import numpy as np
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError

__all__ = [
    "SENSORS",
    "SENSOR_NAMES",
    "RelativeReading",
    "RelativeSensors",
    "SensorModel",
    "load_sensor",
    "relative_pose",
]

#: The first spawn-key element of every sensor stream (the world's streams are ``(i,)``).
STREAM: Final = 0x52454C  # "REL"
#: Why a sample was not delivered, in the order they are judged.
REASONS: Final = ("range", "fov", "occluded", "dropout")


@dataclass(frozen=True, kw_only=True)
class SensorModel:
    """One kind of relative sensor. Lengths in m, angles in rad, rate in Hz."""

    name: str
    range_std: float
    near: float
    range_share: float = 0.0
    quadratic: bool = False
    bearing_std: float
    heading_std: float | None = None
    fov: float = 2.0 * math.pi
    min_range: float = 0.0
    max_range: float
    rate: float
    dropout: float = 0.0
    body_radius: float = 0.07

    def __post_init__(self) -> None:
        for name in ("range_std", "near", "bearing_std", "max_range", "rate", "body_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ConfigError(f"relative sensor {self.name}: {name} must be > 0, got {v!r}")
        if not (math.isfinite(self.range_share) and self.range_share >= 0):
            raise ConfigError(f"relative sensor {self.name}: range_share must be >= 0")
        if self.heading_std is not None and not (
            math.isfinite(self.heading_std) and self.heading_std > 0
        ):
            raise ConfigError(f"relative sensor {self.name}: heading_std must be > 0 or none")
        if not 0 < self.fov <= 2.0 * math.pi:
            raise ConfigError(f"relative sensor {self.name}: fov must be in (0, 2 pi] rad")
        if not 0 <= self.min_range < self.max_range:
            raise ConfigError(f"relative sensor {self.name}: need 0 <= min_range < max_range")
        if not 1.0 <= self.rate <= 100.0:
            raise ConfigError(f"relative sensor {self.name}: rate must be in 1..100 Hz")
        if not 0.0 <= self.dropout < 1.0:
            raise ConfigError(f"relative sensor {self.name}: dropout must be in [0, 1)")

    def sigma_range(self, r: float) -> float:
        if self.quadratic:
            return self.range_std * max(1.0, (r / self.near) ** 2)
        return max(self.range_std, self.range_share * r) if r > self.near else self.range_std


#: The named sensors, from published figures (docs/relative.md gives the sources and choices).
SENSORS: Final[dict[str, SensorModel]] = {
    # TurtleBot3 LDS-02: +-10 mm at 160-300 mm, +-3 % beyond, 1 deg resolution; taken as 2 sigma.
    # The body centre comes from a fit to a dozen beams on the robot's back, so its bearing is
    # finer than one beam. No heading: a cluster's orientation is not a tag.
    "lidar": SensorModel(
        name="lidar",
        range_std=0.005,
        near=0.30,
        range_share=0.015,
        bearing_std=math.radians(0.5),
        min_range=0.16,
        max_range=3.5,
        rate=10.0,
        dropout=0.02,
    ),
    # UWB two-way ranging, sigma about 4.5 cm (Pozyx, a 1/10-scale platoon testbed); the bearing
    # from a two-antenna angle of arrival, a few degrees, within +-60 deg.
    "uwb": SensorModel(
        name="uwb",
        range_std=0.045,
        near=0.30,
        bearing_std=math.radians(5.0),
        fov=math.radians(120.0),
        max_range=10.0,
        rate=20.0,
        dropout=0.05,
    ),
    # An AprilTag on the predecessor's back seen by a stereo camera: about a millimetre at 0.3 m,
    # growing with the square of the distance; the tag's yaw a degree; a 70 deg field of view.
    "camera": SensorModel(
        name="camera",
        range_std=0.001,
        near=0.30,
        quadratic=True,
        bearing_std=0.001 / 0.30,
        heading_std=math.radians(1.0),
        fov=math.radians(70.0),
        min_range=0.10,
        max_range=2.0,
        rate=30.0,
        dropout=0.03,
    ),
}
SENSOR_NAMES: Final = ("none", *SENSORS)


def load_sensor(name: str, **overrides: float) -> SensorModel | None:
    """The named model (``None`` for ``none``), with fields overridden (a ConfigError names a bad
    name or field)."""
    if name == "none":
        return None
    model = SENSORS.get(name)
    if model is None:
        raise ConfigError(f"--relative must be one of {', '.join(SENSOR_NAMES)}, got {name!r}")
    if overrides:
        known = set(SensorModel.__dataclass_fields__)
        bad = sorted(set(overrides) - known)
        if bad:
            raise ConfigError(f"relative sensor has no field {', '.join(bad)}")
        model = replace(model, **overrides)  # type: ignore[arg-type]
    return model


@dataclass(frozen=True)
class RelativeReading:
    """One measurement of the target's body from the observer's (field names as on the wire).

    ``robot_time`` (s) and ``step`` are the observer's clock and control step when it was taken;
    the sigmas are the sensor's stated accuracy for this measurement.
    """

    range: float
    bearing: float
    heading: float | None
    robot_time: float
    step: int
    sensor: str
    range_std: float
    bearing_std: float
    heading_std: float | None


def relative_pose(
    ox: float, oy: float, oth: float, tx: float, ty: float, tth: float
) -> tuple[float, float, float]:
    """(range m, bearing rad, heading rad) of a target pose seen from an observer pose, exact."""
    dx, dy = tx - ox, ty - oy
    c, s = math.cos(oth), math.sin(oth)
    bx, by = c * dx + s * dy, -s * dx + c * dy
    return math.hypot(bx, by), math.atan2(by, bx), wrap_angle(tth - oth)


def _blocks(ax: float, ay: float, bx: float, by: float, cx: float, cy: float, r: float) -> bool:
    """Whether a disc (centre c, radius r) crosses the segment a-b."""
    dx, dy = bx - ax, by - ay
    dd = dx * dx + dy * dy
    u = 0.0 if dd == 0.0 else max(0.0, min(1.0, ((cx - ax) * dx + (cy - ay) * dy) / dd))
    px, py = ax + u * dx - cx, ay + u * dy - cy
    return px * px + py * py < r * r


@dataclass
class _Channel:
    observer: int
    target: int
    rng: np.random.Generator
    next_t: float
    samples: int = 0
    delivered: int = 0
    lost: dict[str, int] = field(default_factory=lambda: dict.fromkeys(REASONS, 0))


class RelativeSensors:
    """The sensors of a world: observer ``i`` measures target ``j`` for each pair given.

    Args:
        model: the sensor every observer carries.
        pairs: (observer index, target index) in the world's robot order.
        seed: the run's seed.
        start: robot time (s) of the first sample.
    """

    def __init__(
        self,
        model: SensorModel,
        pairs: Sequence[tuple[int, int]],
        *,
        seed: int = 0,
        start: float = 0.0,
    ) -> None:
        self.model = model
        self.channels = [
            _Channel(
                o,
                t,
                np.random.Generator(
                    np.random.PCG64(np.random.SeedSequence(seed, spawn_key=(STREAM, o)))
                ),
                start,
            )
            for o, t in pairs
        ]

    def measure(
        self,
        x: Sequence[float],
        y: Sequence[float],
        theta: Sequence[float],
        robot_time: float,
        step: int,
    ) -> list[RelativeReading | None]:
        """Every channel's reading for this control step (``None``: none due or not delivered),
        from the robots' true poses now. Call once per control step, in step order."""
        m = self.model
        out: list[RelativeReading | None] = []
        period = 1.0 / m.rate
        # A sample falls due within half a microsecond of its time: steps are k * dt, exact
        # multiples only up to rounding.
        for ch in self.channels:
            if robot_time + 5e-7 < ch.next_t:
                out.append(None)
                continue
            while ch.next_t <= robot_time + 5e-7:
                ch.next_t += period
            ch.samples += 1
            u, zr, zb, zh = ch.rng.random(), *ch.rng.standard_normal(3)
            o, t = ch.observer, ch.target
            r, b, h = relative_pose(x[o], y[o], theta[o], x[t], y[t], theta[t])
            reason = self._lost(ch, x, y, r, b, u)
            if reason is not None:
                ch.lost[reason] += 1
                out.append(None)
                continue
            ch.delivered += 1
            sr = m.sigma_range(r)
            hs = m.heading_std
            out.append(
                RelativeReading(
                    range=max(0.0, r + sr * float(zr)),
                    bearing=wrap_angle(b + m.bearing_std * float(zb)),
                    heading=None if hs is None else wrap_angle(h + hs * float(zh)),
                    robot_time=robot_time,
                    step=step,
                    sensor=m.name,
                    range_std=sr,
                    bearing_std=m.bearing_std,
                    heading_std=hs,
                )
            )
        return out

    def _lost(
        self,
        ch: _Channel,
        x: Sequence[float],
        y: Sequence[float],
        r: float,
        bearing: float,
        u: float,
    ) -> str | None:
        m = self.model
        if not m.min_range <= r <= m.max_range:
            return "range"
        if abs(bearing) > 0.5 * m.fov:
            return "fov"
        o, t = ch.observer, ch.target
        ax, ay, bx, by = x[o], y[o], x[t], y[t]
        for j in range(len(x)):
            if j != o and j != t and _blocks(ax, ay, bx, by, x[j], y[j], m.body_radius):
                return "occluded"
        if u < m.dropout:
            return "dropout"
        return None

    def counts(self) -> list[dict[str, int]]:
        """Per channel: samples due, delivered, and lost by reason."""
        return [
            {"samples": ch.samples, "delivered": ch.delivered, **ch.lost} for ch in self.channels
        ]
