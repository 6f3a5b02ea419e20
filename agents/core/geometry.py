"""Plane geometry shared by the metrics and the trajectories: one point-to-polyline distance."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["polyline_distance"]


#: Elements of each point-by-segment array :func:`polyline_distance` builds at once (2 MiB of
#: float64): its half-dozen temporaries are what a long report's peak memory is made of, and
#: larger chunks buy no speed.
CHUNK_ELEMENTS = 262_144


def polyline_distance(
    px: NDArray[np.float64], py: NDArray[np.float64], line: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Distance from each point (px[i], py[i]) to the polyline ``line`` (shape (m, 2)), vectorised.

    Works in chunks (:data:`CHUNK_ELEMENTS`) so a long run does not build an n x m matrix at
    once; each point's distance is the same whatever the chunk.
    """
    out = np.empty(len(px), dtype=np.float64)
    if len(line) == 1:
        return np.asarray(np.hypot(px - line[0, 0], py - line[0, 1]), dtype=np.float64)
    a = line[:-1]
    d = line[1:] - a
    dd = np.maximum(np.einsum("ij,ij->i", d, d), 1e-18)
    chunk = max(1, CHUNK_ELEMENTS // max(len(a), 1))
    for lo in range(0, len(px), chunk):
        hi = min(len(px), lo + chunk)
        qx = px[lo:hi, None] - a[None, :, 0]
        qy = py[lo:hi, None] - a[None, :, 1]
        t = np.clip((qx * d[None, :, 0] + qy * d[None, :, 1]) / dd[None, :], 0.0, 1.0)
        ex = qx - t * d[None, :, 0]
        ey = qy - t * d[None, :, 1]
        out[lo:hi] = np.sqrt(np.min(ex * ex + ey * ey, axis=1))
    return out
