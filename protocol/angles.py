"""Angle wrapping and the exact unicycle arc step, shared by the agents and the simulator.

Every heading convoy stores or compares is wrapped to the half-open interval (-pi, pi] (REP 103,
counter-clockwise from +x), and every heading *difference* is wrapped before use, so no code ever
compares 3.14 with -3.14 as two far-apart angles. The scalar and the vectorised wrap use the same
formula so the plain-Python simulator and the numpy one agree bit for bit on it.

:func:`arc_step` integrates the unicycle exactly over a step in which the robot travels ``ds``
metres along its path while turning by ``dtheta``: the robot moves along a circular arc, whose chord
has length ``ds * sin(dtheta/2) / (dtheta/2)`` and points along the mid-step heading. Written with
that sinc factor there is no division by ``dtheta`` and straight motion (dtheta = 0) needs no branch
beyond the series limit of sinc.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = ["SERIES_BELOW", "TWO_PI", "arc_step", "sinc", "sinc_cos", "wrap_angle", "wrap_angles"]

TWO_PI: Final = 2.0 * math.pi


def wrap_angle(a: float) -> float:
    """``a`` (rad) wrapped to (-pi, pi]; an angle already in range is returned unchanged."""
    if -math.pi < a <= math.pi:
        return a
    r = math.pi - (math.pi - a) % TWO_PI
    # Float modulo may round a tiny negative remainder up to exactly 2 pi, which would give -pi.
    return r + TWO_PI if r <= -math.pi else r


def wrap_angles(a: npt.NDArray[np.float64], *, inplace: bool = False) -> npt.NDArray[np.float64]:
    """Element-wise :func:`wrap_angle` (bit-identical to it), into ``a`` itself if ``inplace``."""
    r = a if inplace else np.array(a, dtype=np.float64)
    out = (r > math.pi) | (r <= -math.pi)
    if out.any():
        q = math.pi - np.mod(math.pi - r[out], TWO_PI)
        q[q <= -math.pi] += TWO_PI
        r[out] = q
    return r


# Taylor coefficients of sin(u)/u and cos(u) in u**2. Below |u| = 0.1 the first omitted terms are
# under 3e-17, so the polynomials are exact to double precision and, unlike sin and cos, cost no
# transcendental call (the vectorised world evaluates them for every robot every step).
SERIES_BELOW: Final = 0.1
_S1, _S2, _S3, _S4 = -1.0 / 6.0, 1.0 / 120.0, -1.0 / 5040.0, 1.0 / 362880.0
_C1, _C2, _C3, _C4 = -1.0 / 2.0, 1.0 / 24.0, -1.0 / 720.0, 1.0 / 40320.0


def sinc(u: float) -> float:
    """sin(u) / u (1 at u = 0), by its series below |u| = 0.1 (as :func:`sinc_cos`)."""
    if abs(u) < SERIES_BELOW:
        s = u * u
        return 1.0 + s * (_S1 + s * (_S2 + s * (_S3 + s * _S4)))
    return math.sin(u) / u


def sinc_cos(
    u: npt.NDArray[np.float64],
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Element-wise (sin(u) / u, cos(u)), new arrays; the sinc matches :func:`sinc` bit for bit."""
    s = u * u
    sn = s * _S4
    sn += _S3
    sn *= s
    sn += _S2
    sn *= s
    sn += _S1
    sn *= s
    sn += 1.0
    cs = s * _C4
    cs += _C3
    cs *= s
    cs += _C2
    cs *= s
    cs += _C1
    cs *= s
    cs += 1.0
    big = np.abs(u) >= SERIES_BELOW
    if big.any():
        ub = u[big]
        sn[big] = np.sin(ub) / ub
        cs[big] = np.cos(ub)
    return sn, cs


def arc_step(
    x: float, y: float, theta: float, ds: float, dtheta: float
) -> tuple[float, float, float]:
    """Pose after travelling ``ds`` m along an arc that turns by ``dtheta`` rad (exact).

    Returns (x, y, theta) with theta wrapped to (-pi, pi]. ``ds`` is signed (negative = reverse).
    """
    half = 0.5 * dtheta
    chord = ds * sinc(half)
    heading = theta + half
    return x + chord * math.cos(heading), y + chord * math.sin(heading), wrap_angle(theta + dtheta)
