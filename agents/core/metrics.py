"""Run metrics: how well each robot tracked, against ground truth and against its own estimate.

One :class:`MetricsRecorder` per run collects per-control-step samples and produces the report
schema shared by ``convoy track`` and ``convoy demo``::

    {"robots": {"<id>": {"role": "leader"|"follower", "follows": "<id>"|null,
                         "rms_position_m", "max_position_m", "rms_lateral_m", "max_lateral_m",
                         "rms_heading_rad", "rms_gap_error_m" (followers only),
                         "est": {the same keys, against the robot's own estimate}}}, ...}

Definitions (what "30 cm behind" means is spelled out here, once):

* Leader: position error = distance to the reference point at the same time; lateral error =
  distance to the reference path; heading error = wrapped theta - theta_ref.
* Follower: lateral error = distance to its predecessor's travelled path (true path for the main
  figures, the predecessor's published estimate for ``est``); position error = distance to the point
  of that path ``gap`` metres of arc length behind the predecessor; heading error against the path's
  heading there; gap error = arc-length gap minus desired gap, where the arc-length gap is the
  predecessor's travelled arc length minus the follower's, plus the gap they started at.

Samples before the follower has any predecessor path behind it are still counted: the predecessor's
path is seeded with the straight segment the follower starts on.

The paper's figures 4-6 (leader minus follower x, y and heading) have one definition, here:
:func:`leader_minus_follower` for arrays of poses of the same steps, and :class:`StepDifferences`
for a live stream of them (the station's dashboard and the operator's page). Both compare poses of
the same control step, the robots' true poses where a simulator provides them and their estimates
otherwise, and wrap the heading difference to (-pi, pi].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from convoy.agents.core.geometry import polyline_distance
from convoy.protocol.angles import wrap_angle, wrap_angles
from numpy.typing import NDArray

__all__ = [
    "MetricsRecorder",
    "RobotSeries",
    "StepDifferences",
    "leader_minus",
    "leader_minus_follower",
    "polyline_distance",
    "string_stability",
    "tracking_error",
]


def leader_minus_follower(
    lead: NDArray[np.float64], follower: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Rows of (x_L - x_F, y_L - y_F, wrap(theta_L - theta_F)) from rows of (x, y, theta, ...)
    of the two robots at the same steps (the shorter array sets the length)."""
    n = min(len(lead), len(follower))
    a, b = lead[:n], follower[:n]
    return np.stack([a[:, 0] - b[:, 0], a[:, 1] - b[:, 1], wrap_angles(a[:, 2] - b[:, 2])], axis=1)


def leader_minus(
    lead: tuple[float, float, float], follower: tuple[float, float, float]
) -> tuple[float, float, float]:
    """One row of :func:`leader_minus_follower`: (x_L - x_F, y_L - y_F, wrap(theta_L - theta_F))
    from two (x, y, theta) poses."""
    return lead[0] - follower[0], lead[1] - follower[1], wrap_angle(lead[2] - follower[2])


def tracking_error(pose: tuple[float, float], ref: tuple[float, float]) -> float:
    """A robot's tracking error at one step: the distance from its pose to its reference of the
    same step (m), as the report's ``rms_to_ref_m`` takes it over a run."""
    return math.hypot(pose[0] - ref[0], pose[1] - ref[1])


class StepDifferences:
    """:func:`leader_minus_follower` for poses arriving one at a time, in any order.

    ``add`` takes a pose of the leader or of a follower by step and returns the differences it
    completes: (follower, robot time, dx, dy, dtheta) for each follower whose pose of that step
    and the leader's are both in. Only the latest ``window`` steps are kept, so memory is bounded
    whatever arrives (a step older than that is dropped unanswered).
    """

    def __init__(self, leader: str, followers: tuple[str, ...], window: int = 256) -> None:
        self.leader = leader
        self.followers = followers
        self.window = window
        self._steps: dict[int, dict[str, tuple[float, float, float, float]]] = {}

    def add(
        self, rid: str, step: int, t: float, x: float, y: float, theta: float
    ) -> list[tuple[str, float, float, float, float]]:
        if rid != self.leader and rid not in self.followers:
            return []
        row = self._steps.get(step)
        if row is None:
            row = self._steps[step] = {}
            if len(self._steps) > self.window:
                for old in sorted(self._steps)[: len(self._steps) - self.window]:
                    del self._steps[old]
                if step not in self._steps:
                    return []
        row[rid] = (t, x, y, theta)
        lead = row.get(self.leader)
        if lead is None:
            return []
        out = []
        for fid in (rid,) if rid != self.leader else self.followers:
            f = row.get(fid)
            if f is not None:
                out.append((fid, lead[0], *leader_minus(lead[1:], f[1:])))
        return out


@dataclass
class RobotSeries:
    """Per-step samples of one robot: truth (x, y, theta, s) and estimate (x, y, theta, s)."""

    robot_id: str
    role: str
    follows: str | None
    gap: float = 0.0
    start_gap: float = 0.0
    t: list[float] = field(default_factory=list)
    truth: list[tuple[float, float, float, float]] = field(default_factory=list)
    est: list[tuple[float, float, float, float]] = field(default_factory=list)
    ref: list[tuple[float, float, float]] = field(default_factory=list)
    wheels: list[tuple[float, float]] = field(default_factory=list)
    #: The spacing the follower's policy asked for at each step, m: ``gap`` under constant
    #: spacing, ``gap + headway * v`` under a constant time headway.
    desired: list[float] = field(default_factory=list)

    def add(
        self,
        t: float,
        truth: tuple[float, float, float, float],
        est: tuple[float, float, float, float],
        ref: tuple[float, float, float] | None = None,
        wheels: tuple[float, float] = (0.0, 0.0),
        desired: float | None = None,
    ) -> None:
        self.t.append(t)
        self.desired.append(self.gap if desired is None else desired)
        self.truth.append(truth)
        self.est.append(est)
        self.ref.append(ref if ref is not None else (math.nan, math.nan, math.nan))
        self.wheels.append(wheels)

    def arrays(self, which: str) -> NDArray[np.float64]:
        data = self.truth if which == "truth" else self.est
        return np.asarray(data, dtype=np.float64).reshape(-1, 4)

    def desired_gap(self, n: int) -> NDArray[np.float64]:
        """The policy's spacing over the first ``n`` steps."""
        return np.asarray(self.desired[:n], dtype=np.float64)


def _rms(a: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(a * a))) if len(a) else 0.0


def _max(a: NDArray[np.float64]) -> float:
    return float(np.max(np.abs(a))) if len(a) else 0.0


def _seeded_path(series: RobotSeries, which: str, behind: float) -> NDArray[np.float64]:
    """A robot's travelled path with the straight run-in of length ``behind`` in front of it."""
    arr = series.arrays(which)
    if len(arr) == 0:
        return np.zeros((1, 2))
    x0, y0, th0 = arr[0, 0], arr[0, 1], arr[0, 2]
    back = np.array([[x0 - behind * math.cos(th0), y0 - behind * math.sin(th0)]])
    return np.vstack([back, arr[:, :2]])


def _point_behind(
    path_s: NDArray[np.float64], path_xyh: NDArray[np.float64], s_query: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Interpolate (x, y, heading) on a path sampled by (non-decreasing) arc length."""
    s = np.maximum.accumulate(path_s)
    x = np.interp(s_query, s, path_xyh[:, 0])
    y = np.interp(s_query, s, path_xyh[:, 1])
    h = np.interp(s_query, s, np.unwrap(path_xyh[:, 2]))
    return np.stack([x, y, h], axis=1)


class MetricsRecorder:
    """Collects :class:`RobotSeries` for a run and computes the report."""

    def __init__(self) -> None:
        self.series: dict[str, RobotSeries] = {}
        self.lateral_ref: dict[str, Any] = {}

    def robot(
        self,
        robot_id: str,
        role: str,
        follows: str | None,
        *,
        gap: float = 0.0,
        start_gap: float = 0.0,
        reference: Any = None,
    ) -> RobotSeries:
        """Register a robot. ``reference`` (a Trajectory) is needed for a leader's metrics."""
        s = RobotSeries(robot_id, role, follows, gap=gap, start_gap=start_gap)
        self.series[robot_id] = s
        if reference is not None:
            self.lateral_ref[robot_id] = reference
        return s

    def _leader(self, s: RobotSeries, which: str) -> dict[str, float]:
        arr = s.arrays(which)
        ref = np.asarray(s.ref, dtype=np.float64).reshape(-1, 3)
        ok = np.isfinite(ref[:, 0])
        arr, ref = arr[ok], ref[ok]
        pos = np.hypot(arr[:, 0] - ref[:, 0], arr[:, 1] - ref[:, 1])
        head = wrap_angles(arr[:, 2] - ref[:, 2])
        traj = self.lateral_ref.get(s.robot_id)
        lat = traj.lateral_distances(arr[:, 0], arr[:, 1]) if traj is not None else pos
        return {
            "rms_position_m": _rms(pos),
            "max_position_m": _max(pos),
            "rms_lateral_m": _rms(lat),
            "max_lateral_m": _max(lat),
            "rms_heading_rad": _rms(head),
        }

    def _follower(self, s: RobotSeries, which: str) -> dict[str, float]:
        pred = self.series[s.follows] if s.follows else None
        arr = s.arrays(which)
        if pred is None or len(arr) == 0:
            return {}
        parr = pred.arrays(which)
        n = min(len(arr), len(parr))
        arr, parr = arr[:n], parr[:n]
        # The predecessor's travelled path, with the straight run-in the follower starts on.
        run_in = s.start_gap + 0.5
        line = _seeded_path(pred, which, run_in)[: n + 1]
        lat = polyline_distance(arr[:, 0], arr[:, 1], line)
        s_pred = parr[:, 3]
        s_own = arr[:, 3]
        gap_now = s_pred - s_own + s.start_gap
        gap_err = gap_now - s.desired_gap(n)
        # The place it should be: the point `gap` of arc behind the predecessor on its path.
        path_s = np.concatenate([[parr[0, 3] - run_in], parr[:, 3]])
        back = np.array([[line[0, 0], line[0, 1], parr[0, 2]]])
        path_xyh = np.vstack([back, parr[:, :3]])
        target = _point_behind(path_s, path_xyh, s_pred - s.gap)
        pos = np.hypot(arr[:, 0] - target[:, 0], arr[:, 1] - target[:, 1])
        head = wrap_angles(arr[:, 2] - target[:, 2])
        return {
            "rms_position_m": _rms(pos),
            "max_position_m": _max(pos),
            "rms_lateral_m": _rms(lat),
            "max_lateral_m": _max(lat),
            "rms_heading_rad": _rms(head),
            "rms_gap_error_m": _rms(gap_err),
        }

    def trails(self, max_points: int = 1500) -> dict[str, list[list[float]]]:
        """Every robot's true trail as [t, x, y, theta] rows, thinned to at most ``max_points``."""
        out: dict[str, list[list[float]]] = {}
        for rid, s in self.series.items():
            arr = s.arrays("truth")
            t = np.asarray(s.t, dtype=np.float64)
            step = max(1, -(-len(arr) // max_points))
            rows = np.column_stack([t, arr[:, :3]])[::step] if len(arr) else np.zeros((0, 4))
            out[rid] = np.round(rows, 5).tolist()
        return out

    def report(self, *, trails: bool = True) -> dict[str, Any]:
        robots: dict[str, Any] = {}
        for rid, s in self.series.items():
            fn = self._leader if s.role == "leader" else self._follower
            entry: dict[str, Any] = {"role": s.role, "follows": s.follows}
            entry.update(fn(s, "truth"))
            entry["est"] = fn(s, "est")
            entry["samples"] = len(s.t)
            robots[rid] = entry
        out: dict[str, Any] = {"robots": robots}
        if trails:
            out["trails"] = self.trails()
            for traj in self.lateral_ref.values():
                out["reference"] = np.round(np.asarray(traj.points(600))[:, :2], 5).tolist()
                break
        return out

    def comparison_series(self, leader: str, follower: str) -> NDArray[np.float64]:
        """The paper's figures 4-6 from the true poses: columns t and
        :func:`leader_minus_follower`."""
        d = leader_minus_follower(
            self.series[leader].arrays("truth"), self.series[follower].arrays("truth")
        )
        t = np.asarray(self.series[leader].t, dtype=np.float64)[: len(d)]
        return np.column_stack([t, d])


def gap_errors(rec: MetricsRecorder, robot_id: str, which: str = "truth") -> NDArray[np.float64]:
    """A follower's arc-length gap error per step (the report's ``rms_gap_error_m`` series),
    against the spacing its policy asked for at that step (constant, or with a time headway)."""
    s = rec.series[robot_id]
    pred = rec.series[s.follows] if s.follows else None
    if pred is None:
        return np.zeros(0)
    arr, parr = s.arrays(which), pred.arrays(which)
    n = min(len(arr), len(parr))
    return parr[:n, 3] - arr[:n, 3] + s.start_gap - s.desired_gap(n)


def _welch_gain(u: NDArray[np.float64], y: NDArray[np.float64], seg: int) -> tuple[float, float]:
    """max |S_uy / S_uu| over the frequencies carrying the input's power (at least 1 % of its
    peak: elsewhere the ratio divides noise by nothing), and that frequency in cycles/sample."""
    n = len(u)
    seg = min(seg, n)
    if seg < 16:
        return math.nan, math.nan
    step = seg // 2
    win = np.hanning(seg)
    suu = np.zeros(seg // 2 + 1)
    suy = np.zeros(seg // 2 + 1, dtype=np.complex128)
    for start in range(0, n - seg + 1, step):
        fu = np.fft.rfft(win * u[start : start + seg])
        fy = np.fft.rfft(win * y[start : start + seg])
        suu += (fu * fu.conj()).real
        suy += fu.conj() * fy
    if not suu.max() > 0:
        return math.nan, math.nan
    band = suu >= 0.01 * suu.max()
    gain = np.where(band, np.abs(suy) / np.maximum(suu, 1e-300), 0.0)
    k = int(np.argmax(gain))
    return float(gain[k]), k / seg


def string_stability(
    rec: MetricsRecorder, *, dt: float = 0.02, which: str = "truth", segment: float = 10.0
) -> dict[str, Any]:
    """How the spacing error spreads down a chain: for each follower whose predecessor is itself a
    follower, the link ``"<pred>-><id>"`` with

    * ``peak_ratio``: max |e_id| / max |e_pred| (the gap errors of the two, truth by default),
    * ``rms_ratio``: their rms ratio (the run's L2 gain),
    * ``hinf``: an estimate of ||Gamma||_inf, Gamma(jw) = E_id / E_pred: the largest Welch
      transfer-function gain (``segment`` s, Hann, half overlap) over the frequencies where the
      predecessor's error has power, with ``hinf_hz`` where it is reached.

    A chain is string stable when every ratio stays at most 1. ``worst`` gives the largest of
    each over the links.
    """
    links: dict[str, dict[str, float]] = {}
    seg = max(16, round(segment / dt))
    for rid, s in rec.series.items():
        pred = rec.series.get(s.follows) if s.follows else None
        if s.role != "follower" or pred is None or pred.role != "follower":
            continue
        e_in, e_out = gap_errors(rec, pred.robot_id, which), gap_errors(rec, rid, which)
        n = min(len(e_in), len(e_out))
        e_in, e_out = e_in[:n], e_out[:n]
        peak_in, rms_in = _max(e_in), _rms(e_in)
        hinf, f = _welch_gain(e_in, e_out, seg)
        links[f"{pred.robot_id}->{rid}"] = {
            "peak_ratio": _max(e_out) / peak_in if peak_in > 0 else math.nan,
            "rms_ratio": _rms(e_out) / rms_in if rms_in > 0 else math.nan,
            "hinf": hinf,
            "hinf_hz": f / dt if math.isfinite(f) else math.nan,
        }
    worst = {
        key: max((v[key] for v in links.values()), default=math.nan)
        for key in ("peak_ratio", "rms_ratio", "hinf")
    }
    return {"links": links, "worst": worst}


def format_string_table(stability: dict[str, Any]) -> str:
    """The links of :func:`string_stability`, one a line."""
    head = f"{'link':<12} {'peak ratio':>10} {'rms ratio':>10} {'||G||inf':>10} {'at':>9}"
    lines = [head, "-" * len(head)]
    for link, v in stability["links"].items():
        lines.append(
            f"{link:<12} {v['peak_ratio']:10.3f} {v['rms_ratio']:10.3f} {v['hinf']:10.3f}"
            f" {v['hinf_hz']:7.3f}Hz"
        )
    return "\n".join(lines)


def format_table(report: dict[str, Any]) -> str:
    """A fixed-width table of the report's main figures (truth), millimetres and degrees."""
    head = (
        f"{'robot':<8} {'role':<9} {'follows':<8} {'rms pos':>9} {'max pos':>9} "
        f"{'rms lat':>9} {'max lat':>9} {'rms head':>9} {'rms gap':>9}"
    )
    lines = [head, "-" * len(head)]

    def mm(v: Any) -> str:
        return f"{1000.0 * float(v):8.1f}mm" if isinstance(v, (int, float)) else f"{'-':>10}"

    for rid, r in report["robots"].items():
        deg = r.get("rms_heading_rad")
        lines.append(
            f"{rid:<8} {r['role']:<9} {r['follows'] or '-':<8} {mm(r.get('rms_position_m'))}"
            f"{mm(r.get('max_position_m'))}{mm(r.get('rms_lateral_m'))}"
            f"{mm(r.get('max_lateral_m'))}"
            + (f"{math.degrees(deg):8.2f}deg" if deg is not None else f"{'-':>11}")
            + mm(r.get("rms_gap_error_m"))
        )
    return "\n".join(lines)
