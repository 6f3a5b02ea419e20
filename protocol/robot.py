"""Robot geometry, limits and the differential-drive kinematics, in one place.

Every backend (the simulator, a serial robot, the controllers' feasibility checks) converts between
unicycle commands (v, w) and wheel speeds through these functions, so no driver can skip the limits.
The model is the paper's eq. (1)-(2):

    V_R = R * phi_r',  V_L = R * phi_l'
    v = (V_R + V_L) / 2,  w = (V_R - V_L) / (2 L)

with R the wheel radius and L the half track (half the distance between the wheels). Units are SI:
metres, radians, seconds; wheel speeds are wheel angular speeds in rad/s.
"""

from __future__ import annotations

import math
from typing import Annotated

from convoy.protocol.errors import ConfigError
from msgspec import Meta, Struct

__all__ = [
    "DEFAULT_COMPASS_STD",
    "PROFILES",
    "RobotSpec",
    "saturate_wheels",
    "unicycle_to_wheels",
    "wheels_to_unicycle",
]


class RobotSpec(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Nominal geometry and limits of one differential-drive robot (a msgspec Struct: it travels
    in :class:`~convoy.protocol.messages.SpecMessage`, and its annotations are its wire bounds).

    Attributes:
        wheel_radius: R, metres.
        half_track: L, metres (half the distance between the two wheel contact points).
        ticks_per_rev: encoder counts per wheel revolution (after any gearbox), >= 1.
        max_wheel_speed: the largest wheel angular speed either wheel may be commanded, rad/s.

    The default is the paper's robot: 6 cm wheels on an 18 x 13.5 cm, 0.615 kg body. The paper does
    not give the track; with a 13.5 cm wide body the wheels sit about 12 cm apart, so L = 0.06 m.
    Its gear motors reach about 0.5-0.6 m/s unloaded; we cap the wheel at 0.5 m/s (16.7 rad/s) to
    keep headroom. The default encoder is a few-hundred-count magnetic encoder (360 ticks/rev); the
    paper's own 2 pulses/rev encoder is the ``paper`` profile.
    """

    wheel_radius: Annotated[float, Meta(gt=0.0, le=1.0)] = 0.03
    half_track: Annotated[float, Meta(gt=0.0, le=2.0)] = 0.06
    ticks_per_rev: Annotated[int, Meta(ge=1, le=1_000_000)] = 360
    max_wheel_speed: Annotated[float, Meta(gt=0.0, le=1000.0)] = 0.5 / 0.03

    def __post_init__(self) -> None:
        for name in ("wheel_radius", "half_track", "max_wheel_speed"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ConfigError(
                    f"RobotSpec.{name} must be a positive finite number, got {value!r}"
                )
        if self.wheel_radius > 1.0 or self.half_track > 2.0:
            raise ConfigError("RobotSpec: wheel_radius must be <= 1 m and half_track <= 2 m")
        if self.max_wheel_speed > 1000.0:
            raise ConfigError("RobotSpec.max_wheel_speed must be <= 1000 rad/s")
        if isinstance(self.ticks_per_rev, bool) or not isinstance(self.ticks_per_rev, int):
            raise ConfigError(f"RobotSpec.ticks_per_rev must be an int, got {self.ticks_per_rev!r}")
        if not 1 <= self.ticks_per_rev <= 1_000_000:
            raise ConfigError("RobotSpec.ticks_per_rev must be in 1..1000000")

    @property
    def max_linear_speed(self) -> float:
        """Top speed of the robot driving straight, m/s."""
        return self.max_wheel_speed * self.wheel_radius

    @property
    def metres_per_tick(self) -> float:
        return 2.0 * math.pi * self.wheel_radius / self.ticks_per_rev

    def feasible(self, v: float, w: float) -> bool:
        """True when (v, w) needs no wheel beyond the limit: |v| + L |w| <= R * max_wheel_speed."""
        return abs(v) + self.half_track * abs(w) <= self.max_linear_speed + 1e-12


#: The compass accuracy a robot states when its configuration names none (rad).
DEFAULT_COMPASS_STD = math.radians(2.0)

#: Named robot profiles. ``paper`` is the paper's 2 pulses/rev encoder on the same body.
PROFILES: dict[str, RobotSpec] = {
    "default": RobotSpec(),
    "paper": RobotSpec(ticks_per_rev=2),
}


def unicycle_to_wheels(spec: RobotSpec, v: float, w: float) -> tuple[float, float]:
    """(v m/s, w rad/s) -> (left, right) wheel angular speeds, rad/s. No saturation."""
    right = (v + spec.half_track * w) / spec.wheel_radius
    left = (v - spec.half_track * w) / spec.wheel_radius
    return left, right


def wheels_to_unicycle(spec: RobotSpec, left: float, right: float) -> tuple[float, float]:
    """(left, right) wheel angular speeds, rad/s -> (v m/s, w rad/s): the paper's eq. (1)-(2)."""
    vr = spec.wheel_radius * right
    vl = spec.wheel_radius * left
    return (vr + vl) / 2.0, (vr - vl) / (2.0 * spec.half_track)


def saturate_wheels(spec: RobotSpec, left: float, right: float) -> tuple[float, float]:
    """Scale both wheel speeds by one factor so neither exceeds the limit.

    Scaling both wheels (never clipping one) keeps the ratio w / v, i.e. the path's curvature: a
    saturated robot drives the same arc, only slower. Non-finite input is a programming error
    upstream and becomes a stop, never a command.
    """
    if not (math.isfinite(left) and math.isfinite(right)):
        return 0.0, 0.0
    peak = max(abs(left), abs(right))
    if peak <= spec.max_wheel_speed:
        return left, right
    k = spec.max_wheel_speed / peak
    return left * k, right * k
