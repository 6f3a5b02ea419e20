r"""Trajectory-tracking controllers for a unicycle: the paper's sliding-mode law and two baselines.

One interface, :class:`Controller`: ``compute(x, y, theta, ref, dt) -> (v, w)`` turns the robot's
pose and a reference sample into an *unsaturated* body command; :func:`to_wheels` is the one path
from a body command to wheel speeds (:func:`protocol.robot.unicycle_to_wheels` then the shared
:func:`protocol.robot.saturate_wheels`). Controllers are pure: no I/O, no clock, no globals; the
only state is what the law integrates (the SMC's speed), cleared by ``reset``. Gains are validated
at construction; a bad one raises :class:`ConfigError` naming it.

Tracking errors (Kanayama 1990, robot frame; REP 103, angles wrapped to (-pi, pi])::

    xe =  cos(theta) (xr - x) + sin(theta) (yr - y)      along the robot's heading
    ye = -sin(theta) (xr - x) + cos(theta) (yr - y)      to its left
    the = wrap(theta_r - theta)

    xe' =  w ye - v + vr cos(the)
    ye' = -w xe + vr sin(the)
    the' = wr - w

Sliding-mode law (Yang & Kim, IEEE T-RA 15(3), 1999; the paper's section 2)
--------------------------------------------------------------------------
Surfaces ``s1 = xe' + k1 xe`` and ``s2 = ye' + k2 ye + k0 sgn(ye) the``; reaching law
``si' = -Qi sat(si) - Pi si`` with the boundary-layer ``sat(s) = s / (|s| + delta_i)`` (a smooth
sign: it is what suppresses chattering). On s1 = 0, xe decays at rate k1. On s2 = 0 with
xe -> 0, ``ye' ~ vr the`` gives ``the = -k2 ye / (vr + k0 sgn ye)`` and
``ye' = -k2 vr / (vr + k0 sgn ye) ye``: ye converges, and the with it, iff ``0 < k0 < vr``.

Differentiating, with ``the' = wr - w``::

    s1' = w' ye + w ye' - v' + vr' cos(the) - vr sin(the) the' + k1 xe'
    s2' = -w' xe - w xe' + vr' sin(the) + k2 ye' + (vr cos(the) + k0 sgn ye)(wr - w)

Setting them equal to the reaching law and solving (v' from s1, w from s2)::

    v' = Q1 sat(s1) + P1 s1 + k1 xe' + w' ye + w ye' + vr' cos(the) - vr sin(the) (wr - w)
    w  = wr + [Q2 sat(s2) + P2 s2 + k2 ye' + vr' sin(the) - w' xe - w xe'] / D
    D  = vr cos(the) + k0 sgn(ye)

v' is integrated (explicit Euler over ``dt``) to the speed command. Approximations, each a choice:

1. **Cross terms use the reference** ``w -> wr`` and ``w' -> wr'`` inside xe', ye', s1, s2 and
   the products above (w is what we are solving for; the measured w lags it). This is the variant
   that converged from 10-15 cm / 0.3 rad offsets; near the surface w - wr is small anyway.
   ``the'`` in v' uses the previous step's command ``wr - w_prev``.
2. **sgn(ye) is smoothed** to ``ye / (|ye| + sign_eps)`` and its derivative dropped: the hard sign
   switches s2 by ``2 k0 the`` whenever ye crosses zero, i.e. continuously in steady state, and that
   is chattering at its source. Outside ``|ye| >> sign_eps`` (5 mm) it is the paper's law.
3. **k0 is limited at run time** to ``k0_frac * |vr|`` (half the current reference speed): the law
   needs ``k0 < vr`` and vr varies (ramps to rest, the figure-eight's flanks), so no fixed k0
   satisfies it everywhere. With the cap, D stays in ``[0.5, 1.5] vr cos(the)``.
4. **The singularity D -> 0** (vr -> 0 at the start and end, or a heading error near 90 degrees) is
   handled twice: D's magnitude is clamped to ``>= d_min`` keeping its sign, and where
   ``|D| < d_min`` the output blends linearly (weight ``|D| / d_min``) to the Kanayama law
   ``w = wr + vr (ky ye + kth sin(the))``, which is well-defined at any vr and vanishes at rest.
5. **Anti-windup**: the integrated v is clamped to the robot's top speed ``R * max_wheel_speed``
   (the wheels' saturation would otherwise let it run away while the robot cannot follow); w is
   clamped to the spin limit ``R * max_wheel_speed / L``. ``reset(v0)`` re-initialises v (e.g. to
   the measured speed when a new path starts).

Baselines
---------
* Kanayama (1990): ``v = vr cos(the) + kx xe``, ``w = wr + vr (ky ye + kth sin(the))``. Linearised
  about the reference, ye obeys ``ye'' + vr kth ye' + vr^2 ky ye = 0``: natural frequency
  ``vr sqrt(ky)``, critically damped at ``kth = 2 sqrt(ky)``.
* Pure pursuit for a unicycle: the look-ahead point is ``lookahead`` m of arc ahead of the
  reference point along its osculating circle (curvature ``ref.kappa``: exact on arcs, and it keeps
  the controller pure: no path object needed); with ``alpha`` its bearing in the robot frame and
  ``d`` its distance, ``w = 2 v sin(alpha) / d`` (the arc through the robot tangent to its heading
  and through the point), and ``v = vr cos(the) + kx xe`` closes the along-track error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from typing import Protocol, runtime_checkable

from convoy.agents.core.trajectories import RefSample
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS as WIRE_CONTROLLERS
from convoy.protocol.robot import RobotSpec, saturate_wheels, unicycle_to_wheels

__all__ = [
    "CONTROLLERS",
    "TRACKING_CONTROLLERS",
    "Controller",
    "GoToGains",
    "KanayamaController",
    "KanayamaGains",
    "PointToPointController",
    "PurePursuitController",
    "PursuitGains",
    "SMCGains",
    "SlidingModeController",
    "govern",
    "make_controller",
    "to_wheels",
    "tracking_errors",
]

#: Laws that track a time-parameterised reference; ``goto`` drives to points instead.
TRACKING_CONTROLLERS = ("smc", "kanayama", "pursuit")
#: Every law by name; the wire's vocabulary (:data:`protocol.messages.CONTROLLERS`) is the same.
CONTROLLERS = WIRE_CONTROLLERS


@runtime_checkable
class Controller(Protocol):
    """A tracking controller. ``compute`` returns the unsaturated body command (v m/s, w rad/s)
    for the robot at (x m, y m, theta rad) and the reference sample; ``dt`` (s, > 0) is the time
    since the previous call, used only by laws that integrate. ``reset(v0)`` forgets internal state
    and, for laws that integrate the speed, restarts it at ``v0`` m/s."""

    name: str

    def reset(self, v0: float = 0.0) -> None: ...

    def compute(
        self, x: float, y: float, theta: float, ref: RefSample, dt: float
    ) -> tuple[float, float]: ...


def to_wheels(spec: RobotSpec, v: float, w: float) -> tuple[float, float]:
    """Body command -> (left, right) wheel speeds in rad/s, saturated: the one path every command
    takes to a robot (saturation scales both wheels, so the commanded curvature is kept)."""
    left, right = unicycle_to_wheels(spec, v, w)
    return saturate_wheels(spec, left, right)


def govern(spec: RobotSpec, v: float, w: float, cap: float) -> tuple[float, float]:
    """(v, w) with no wheel above ``cap`` rad/s: slower, at the turn rate the law asked for (a
    tracking law's w settles the curvature through its lateral feedback; scaling both would dilute
    the turn by the share the speed is cut). A turn alone beyond the cap is a spin at the cap."""
    r, half = spec.wheel_radius, spec.half_track
    if (abs(v) + half * abs(w)) / r <= cap:
        return v, w
    v_room = cap * r - half * abs(w)
    if v_room >= 0.0:
        return math.copysign(min(abs(v), v_room), v), w
    return 0.0, math.copysign(cap * r / half, w)


def tracking_errors(x: float, y: float, theta: float, ref: RefSample) -> tuple[float, float, float]:
    """(xe, ye, the): the reference's offset in the robot frame and the heading error (rad)."""
    dx, dy = ref.x - x, ref.y - y
    c, s = math.cos(theta), math.sin(theta)
    return c * dx + s * dy, -s * dx + c * dy, wrap_angle(ref.theta - theta)


# ----------------------------------------------------------------------------------------------
# Gains: one frozen dataclass per law; every field positive and finite unless noted.


def _check(gains: object, allow_zero: tuple[str, ...] = ()) -> None:
    for f in fields(gains):  # type: ignore[arg-type]
        value = getattr(gains, f.name)
        bad = isinstance(value, bool) or not isinstance(value, (int, float))
        if (
            bad
            or not math.isfinite(value)
            or value < 0
            or (value == 0 and f.name not in allow_zero)
        ):
            need = ">= 0" if f.name in allow_zero else "> 0"
            raise ConfigError(f"gain {f.name} must be a finite number {need}, got {value!r}")


@dataclass(frozen=True, kw_only=True)
class SMCGains:
    """Sliding-mode gains (see the module docstring). Units: k1, k2, P1, P2 1/s; k0, delta1,
    delta2, d_min m/s; Q1, Q2 m/s^2; sign_eps m; k0_frac dimensionless in (0, 1); ky 1/m^2 and
    kth 1/m are the Kanayama fallback's.

    Defaults, tuned on the ideal unicycle at 100 Hz for 0.1-0.25 m/s references: k1 = k2 = 2 give
    a 0.5 s error time constant on the surfaces (fast against a 0.2 m/s path, slow against the
    10-50 Hz control rate); P = 2 matches them; Q = 0.05 m/s^2 is the robustness term (what
    pushes s to the boundary layer against bounded disturbances) kept small enough not to saturate
    the wheels; delta = 0.02 m/s is the boundary-layer width on s (chattering vs. accuracy);
    k0 = 0.1 m/s with k0_frac = 0.5 caps the heading coupling to half the reference speed.
    """

    k0: float = 0.1
    k1: float = 2.0
    k2: float = 2.0
    Q1: float = 0.05
    Q2: float = 0.05
    P1: float = 2.0
    P2: float = 2.0
    delta1: float = 0.02
    delta2: float = 0.02
    sign_eps: float = 0.005
    k0_frac: float = 0.5
    d_min: float = 0.03
    ky: float = 64.0
    kth: float = 16.0

    def __post_init__(self) -> None:
        _check(self, allow_zero=("k0", "Q1", "Q2"))
        if self.k0_frac >= 1.0:
            raise ConfigError(
                f"gain k0_frac must be < 1 (the law needs k0 < vr), got {self.k0_frac!r}"
            )


@dataclass(frozen=True, kw_only=True)
class KanayamaGains:
    """Kanayama gains: kx 1/s, ky 1/m^2, kth 1/m. ky = 64 puts the lateral mode at
    ``vr sqrt(ky)`` = 1.6 rad/s at 0.2 m/s; kth = 2 sqrt(ky) = 16 makes it critically damped; kx =
    2 1/s closes along-track errors in about 0.5 s."""

    kx: float = 2.0
    ky: float = 64.0
    kth: float = 16.0

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True, kw_only=True)
class PursuitGains:
    """Pure-pursuit gains: lookahead m (0.2 m: about one second of path at 0.2 m/s, long enough to
    damp a 15 cm offset without overshoot, short enough not to cut a 0.3 m-radius curve); kx 1/s
    on the along-track error; min_distance m floors the distance to the look-ahead point."""

    lookahead: float = 0.2
    kx: float = 2.0
    min_distance: float = 0.05

    def __post_init__(self) -> None:
        _check(self)


@dataclass(frozen=True, kw_only=True)
class GoToGains:
    """Point-to-point gains: k_phi 1/s turns the deviation angle into w (3: a 90-degree error
    turns at the spin limit of a small robot); k_e 1/s sets the approach speed to the last point
    (1: 0.2 m/s from 20 cm out); reach m, the paper's "distance" (5 cm, a quarter of a robot);
    turn_angle rad beyond which the robot turns in place (60 degrees); accel m/s^2 bounds the
    speed change (the trajectories' 0.5)."""

    k_phi: float = 3.0
    k_e: float = 1.0
    reach: float = 0.05
    turn_angle: float = math.radians(60.0)
    accel: float = 0.5

    def __post_init__(self) -> None:
        _check(self)
        if self.turn_angle > math.pi:
            raise ConfigError(f"gain turn_angle must be <= pi rad, got {self.turn_angle!r}")


def _clamp(value: float, limit: float) -> float:
    return max(-limit, min(limit, value))


class SlidingModeController:
    """The paper's sliding-mode tracking law (Yang & Kim 1999); see the module docstring for the
    derivation and every approximation. State: the integrated speed v and the previous w."""

    name = "smc"

    def __init__(self, spec: RobotSpec, gains: SMCGains | None = None) -> None:
        self.spec = spec
        self.gains = gains or SMCGains()
        self._v_lim = spec.max_linear_speed
        self._w_lim = spec.max_linear_speed / spec.half_track
        self._v = 0.0
        self._w = 0.0

    def reset(self, v0: float = 0.0) -> None:
        self._v = _clamp(v0, self._v_lim) if math.isfinite(v0) else 0.0
        self._w = 0.0

    @property
    def v(self) -> float:
        """The integrated speed command, m/s."""
        return self._v

    def compute(
        self, x: float, y: float, theta: float, ref: RefSample, dt: float
    ) -> tuple[float, float]:
        g = self.gains
        xe, ye, the = tracking_errors(x, y, theta, ref)
        vr, wr, dvr, dwr = ref.v, ref.w, ref.dv, ref.dw
        v = self._v
        cos_e, sin_e = math.cos(the), math.sin(the)
        # Approximation 1: the reference wr stands in for w in the cross terms.
        xe_d = wr * ye - v + vr * cos_e
        ye_d = -wr * xe + vr * sin_e
        sgn = ye / (abs(ye) + g.sign_eps)  # approximation 2: smooth sign
        k0 = min(g.k0, g.k0_frac * abs(vr))  # approximation 3: k0 < vr at all times
        s1 = xe_d + g.k1 * xe
        s2 = ye_d + g.k2 * ye + k0 * sgn * the
        sat1 = s1 / (abs(s1) + g.delta1)
        sat2 = s2 / (abs(s2) + g.delta2)

        d_raw = vr * cos_e + k0 * sgn
        d = math.copysign(max(abs(d_raw), g.d_min), d_raw if d_raw != 0 else 1.0)
        num = g.Q2 * sat2 + g.P2 * s2 + g.k2 * ye_d + dvr * sin_e - dwr * xe - wr * xe_d
        w_smc = wr + num / d
        lam = min(1.0, abs(d_raw) / g.d_min)  # approximation 4: blend to Kanayama near D = 0
        w_kan = wr + vr * (g.ky * ye + g.kth * sin_e)
        w = _clamp(lam * w_smc + (1.0 - lam) * w_kan, self._w_lim)

        the_d = wr - self._w
        dv = (
            g.Q1 * sat1
            + g.P1 * s1
            + g.k1 * xe_d
            + dwr * ye
            + wr * ye_d
            + dvr * cos_e
            - vr * sin_e * the_d
        )
        if math.isfinite(dv) and math.isfinite(w) and dt > 0 and math.isfinite(dt):
            self._v = _clamp(v + dv * dt, self._v_lim)  # approximation 5: anti-windup
        else:
            w = 0.0 if not math.isfinite(w) else w
        self._w = w
        return self._v, w


class KanayamaController:
    """Kanayama et al. (1990) stable tracking law; stateless."""

    name = "kanayama"

    def __init__(self, spec: RobotSpec, gains: KanayamaGains | None = None) -> None:
        self.spec = spec
        self.gains = gains or KanayamaGains()

    def reset(self, v0: float = 0.0) -> None:
        del v0  # stateless

    def compute(
        self, x: float, y: float, theta: float, ref: RefSample, dt: float
    ) -> tuple[float, float]:
        g = self.gains
        xe, ye, the = tracking_errors(x, y, theta, ref)
        v = ref.v * math.cos(the) + g.kx * xe
        w = ref.w + ref.v * (g.ky * ye + g.kth * math.sin(the))
        return v, w


class PurePursuitController:
    """Pure pursuit on the reference's osculating arc, with an along-track speed term; stateless."""

    name = "pursuit"

    def __init__(self, spec: RobotSpec, gains: PursuitGains | None = None) -> None:
        self.spec = spec
        self.gains = gains or PursuitGains()

    def reset(self, v0: float = 0.0) -> None:
        del v0  # stateless

    def lookahead_point(self, ref: RefSample) -> tuple[float, float]:
        """The point ``lookahead`` m of arc ahead of the reference along its osculating circle."""
        ld, k = self.gains.lookahead, ref.kappa
        half = 0.5 * k * ld
        chord = ld * (math.sin(half) / half if abs(half) > 1e-9 else 1.0)
        heading = ref.theta + half
        return ref.x + chord * math.cos(heading), ref.y + chord * math.sin(heading)

    def compute(
        self, x: float, y: float, theta: float, ref: RefSample, dt: float
    ) -> tuple[float, float]:
        g = self.gains
        xe, _ye, the = tracking_errors(x, y, theta, ref)
        v = ref.v * math.cos(the) + g.kx * xe
        px, py = self.lookahead_point(ref)
        dx, dy = px - x, py - y
        dist = max(math.hypot(dx, dy), g.min_distance)
        alpha = wrap_angle(math.atan2(dy, dx) - theta)
        return v, 2.0 * v * math.sin(alpha) / dist


class PointToPointController:
    """The paper's point-to-point law: to each target in turn by e and phi (module docstring).
    State: the targets, the index of the current one, the speed command and whether it is done."""

    name = "goto"

    def __init__(self, spec: RobotSpec, gains: GoToGains | None = None) -> None:
        self.spec = spec
        self.gains = gains or GoToGains()
        self._v_lim = spec.max_linear_speed
        self._w_lim = spec.max_linear_speed / spec.half_track
        self._targets: list[tuple[float, float]] = []
        self._cruise = 0.0
        self._index = 0
        self._from: tuple[float, float] | None = None
        self._v = 0.0

    def set_targets(self, points: list[tuple[float, float]], speed: float) -> None:
        """Drive to ``points`` (m, world frame) in order at up to ``speed`` m/s."""
        if not (math.isfinite(speed) and speed > 0):
            raise ConfigError(f"goto: speed must be a finite number > 0 m/s, got {speed!r}")
        for p in points:
            if not all(math.isfinite(c) for c in p):
                raise ConfigError(f"goto: target {p!r} is not finite")
        self._targets = [(float(x), float(y)) for x, y in points]
        self._cruise = min(speed, self._v_lim)
        self._index = 0
        self._from = None

    def reset(self, v0: float = 0.0) -> None:
        self._v = _clamp(v0, self._v_lim) if math.isfinite(v0) else 0.0
        self._index = 0
        self._from = None

    @property
    def done(self) -> bool:
        """True once the last target is reached (and with no targets at all)."""
        return self._index >= len(self._targets)

    @property
    def target(self) -> tuple[float, float] | None:
        """The point being driven to, or None when done."""
        return None if self.done else self._targets[self._index]

    @property
    def index(self) -> int:
        return self._index

    def leg_error(self, x: float, y: float) -> float:
        """Distance (m) from (x, y) to the current leg: the segment from the previous target (or
        where the robot was when it started) to the current one; 0 when done."""
        tgt = self.target
        if tgt is None:
            return 0.0
        ax, ay = self._from if self._from is not None else tgt
        dx, dy = tgt[0] - ax, tgt[1] - ay
        l2 = dx * dx + dy * dy
        u = 0.0 if l2 == 0 else max(0.0, min(1.0, ((x - ax) * dx + (y - ay) * dy) / l2))
        return math.hypot(ax + u * dx - x, ay + u * dy - y)

    def errors(self, x: float, y: float, theta: float) -> tuple[float, float]:
        """The paper's (e m, phi rad) to the current target; (0, 0) when done."""
        tgt = self.target
        if tgt is None:
            return 0.0, 0.0
        dx, dy = tgt[0] - x, tgt[1] - y
        return math.hypot(dx, dy) - self.gains.reach, wrap_angle(math.atan2(dy, dx) - theta)

    def compute(
        self, x: float, y: float, theta: float, ref: RefSample, dt: float
    ) -> tuple[float, float]:
        del ref  # no schedule: the targets are the path
        g = self.gains
        if self._from is None and not self.done:
            self._from = (x, y)
        e, phi = self.errors(x, y, theta)
        while not self.done and e <= 0.0:
            self._from = self._targets[self._index]
            self._index += 1
            e, phi = self.errors(x, y, theta)
        if self.done:
            self._v = 0.0
            return 0.0, 0.0
        last = self._index == len(self._targets) - 1
        # Aiming at the point itself (e + reach), not the edge of reach, so the approach speed does
        # not decay to zero before the point counts as reached.
        goal = min(self._cruise, g.k_e * (e + g.reach)) if last else self._cruise
        goal = 0.0 if abs(phi) > g.turn_angle else goal * max(0.0, math.cos(phi))
        step = g.accel * (dt if math.isfinite(dt) and dt > 0 else 0.0)
        self._v = _clamp(self._v + _clamp(goal - self._v, step), self._v_lim)
        return self._v, _clamp(g.k_phi * phi, self._w_lim)


_LAWS: dict[str, tuple[type, type]] = {
    "smc": (SlidingModeController, SMCGains),
    "kanayama": (KanayamaController, KanayamaGains),
    "pursuit": (PurePursuitController, PursuitGains),
    "goto": (PointToPointController, GoToGains),
}
assert tuple(_LAWS) == CONTROLLERS, "every wire controller name has a law"


def make_controller(name: str, spec: RobotSpec, **gains: float) -> Controller:
    """A controller by name (``smc``, ``kanayama``, ``pursuit``, ``goto``) with gains overriding the
    defaults.

    Raises:
        ConfigError: unknown controller, unknown gain name (lists the valid ones) or a bad value.
    """
    if name not in _LAWS:
        raise ConfigError(f"controller must be one of {', '.join(CONTROLLERS)}, got {name!r}")
    cls, gains_cls = _LAWS[name]
    valid = [f.name for f in fields(gains_cls)]
    for key in gains:
        if key not in valid:
            raise ConfigError(
                f"unknown gain {key!r} for controller {name}; valid gains: {', '.join(valid)}"
            )
    ctrl: Controller = cls(spec, gains_cls(**gains))
    return ctrl
