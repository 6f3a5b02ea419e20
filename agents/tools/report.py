"""``convoy report RUN -o DIR``: the paper's figures and the metrics table from a run.

RUN is a report JSON written by ``convoy track --report`` or ``convoy demo --report`` (they carry
the robots' trails), a Rerun recording (``.rrd``) written by ``convoy demo --rrd`` or
``convoy ground record``, or an MCAP recording (``.mcap``, ``convoy demo --mcap``; read by
:mod:`convoy.agents.tools.mcap_report`). Output:

* ``map.png``: the reference path and every robot's true trail (leader red stars, followers blue
  squares, as in the paper's GUI);
* ``error_x.png``, ``error_y.png``, ``error_theta.png``: leader minus follower x, y and heading
  over time (the paper's figures 4-6);
* ``metrics.md``: the metrics table as Markdown, with each follower's spacing at the end of the
  run beside the desired one (:func:`spacing`).

Plotting uses matplotlib (the ``viz`` extra) with the non-interactive Agg backend, so it runs on a
headless machine.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
from convoy.agents.core.metrics import leader_minus_follower
from convoy.protocol.config import read_bounded
from convoy.protocol.errors import ConfigError
from numpy.typing import NDArray

#: Largest report JSON read (bytes): beyond any real run's report, far short of what a device
#: such as /dev/zero would feed the parser.
MAX_REPORT_BYTES = 1 << 30

__all__ = ["ReportOptions", "cmd_report", "load_run", "markdown_table", "spacing", "write_report"]

Trails = dict[str, NDArray[np.float64]]  # id -> columns t, x, y, theta


def _from_rrd(path: str) -> tuple[dict[str, Any], Trails]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    rows: dict[str, list[tuple[float, float, float]]] = {}
    report: dict[str, Any] = {"robots": {}}
    store = reader.store() if callable(getattr(reader, "store", None)) else reader.store
    for chunk in _chunks(store):
        ent = str(chunk.entity_path)
        if ent == "/run/layout":
            batch = chunk.to_record_batch()
            col = next((n for n in batch.schema.names if n.endswith(":text")), None)
            if col is not None:
                for text in batch.column(batch.schema.names.index(col)).to_pylist():
                    for r in json.loads(text[0] if isinstance(text, list) else text)["robots"]:
                        role = "follower" if r.get("follows") else "leader"
                        report["robots"][r["id"]] = {"role": role, "follows": r.get("follows")}
            continue
        if ent == "/run/report":
            batch = chunk.to_record_batch()
            col = next((n for n in batch.schema.names if n.endswith(":text")), None)
            if col is not None:
                for text in batch.column(batch.schema.names.index(col)).to_pylist():
                    saved = json.loads(text[0] if isinstance(text, list) else text)
                    report["robots"].update(saved.get("robots", {}))
            continue
        if ent.startswith("/world/reference/"):
            batch = chunk.to_record_batch()
            col = next((n for n in batch.schema.names if n.endswith(":strips")), None)
            if col is not None:
                strips = batch.column(batch.schema.names.index(col)).to_pylist()
                if strips and strips[0]:
                    report["reference"] = strips[0][0]
            continue
        if not (ent.startswith("/world/robots/") and ent.endswith("/trail")):
            continue
        rid = ent.split("/")[3]
        batch = chunk.to_record_batch()
        names = batch.schema.names
        tcol = next((n for n in names if "sim_time" in n), None)
        pcol = next((n for n in names if n.endswith(":positions")), None)
        if tcol is None or pcol is None:
            continue
        times = batch.column(names.index(tcol)).to_pylist()
        pos = batch.column(names.index(pcol)).to_pylist()
        for t, p in zip(times, pos, strict=False):
            if p:
                tt = t.total_seconds() if hasattr(t, "total_seconds") else float(t) / 1e9
                rows.setdefault(rid, []).append((tt, float(p[0][0]), float(p[0][1])))
    return report, _trails(rows)


def _trails(rows: dict[str, list[tuple[float, float, float]]]) -> Trails:
    """Trails from (t, x, y) points of a recording, with a heading from successive points (a
    recording keeps no heading of the truth)."""
    out: Trails = {}
    for rid, r in rows.items():
        arr = np.array(sorted(r), dtype=np.float64)
        theta = np.zeros(len(arr))
        if len(arr) > 1:
            d = np.diff(arr[:, 1:3], axis=0)
            theta[1:] = np.arctan2(d[:, 1], d[:, 0])
            theta[0] = theta[1]
        out[rid] = np.column_stack([arr, theta])
    return out


def _chunks(store: Any) -> Any:
    for attr in ("chunks", "stream"):
        fn = getattr(store, attr, None)
        if callable(fn):
            res = fn()
            return res.to_list() if hasattr(res, "to_list") else res
    return list(store)


def load_run(path: str) -> tuple[dict[str, Any], Trails]:
    """(report, trails) from a report JSON or a Rerun recording."""
    if not os.path.exists(path):
        raise ConfigError(f"convoy report: {path} does not exist")
    if os.path.isdir(path):
        raise ConfigError(f"convoy report: {path} is a directory, not a run")
    if path.endswith(".rrd"):
        try:
            import rerun  # noqa: F401
        except ImportError:
            raise ConfigError("reading .rrd files needs the viz extra (rerun-sdk)") from None
        try:
            from_rrd = _from_rrd(path)
        except Exception as exc:  # the reader's own errors (format, version) and what we parse
            raise ConfigError(
                f"{path}: not a readable convoy recording ({type(exc).__name__}: {exc})"
            ) from exc
        return _checked(path, *from_rrd)
    if path.endswith(".mcap"):
        try:
            from convoy.agents.tools.mcap_report import read_mcap

            report, rows = read_mcap(path)
        except ConfigError:
            raise
        except ImportError:
            raise ConfigError("reading .mcap files needs the ros2 extra (mcap, rosbags)") from None
        except Exception as exc:  # the reader's own errors (format, CRC, CDR) and what we parse
            raise ConfigError(
                f"{path}: not a readable convoy recording ({type(exc).__name__}: {exc})"
            ) from exc
        return _checked(path, report, _trails(rows))
    raw = read_bounded(path, MAX_REPORT_BYTES, "report")  # /dev/zero never ends
    try:
        report = json.loads(raw.decode("utf-8-sig"))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}:{exc.lineno}: not a JSON report ({exc.msg})") from exc
    except RecursionError:
        raise ConfigError(f"{path}: not a convoy report (JSON nested too deeply)") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot read the report: {exc}") from exc
    if not isinstance(report, dict) or "robots" not in report:
        raise ConfigError(f"{path}: not a convoy report (no 'robots')")
    raw = report.get("trails", {})
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: 'trails' must map robot ids to [t, x, y, theta] rows")
    trails: Trails = {}
    for rid, v in raw.items():
        try:
            trails[rid] = np.asarray(v, dtype=np.float64).reshape(-1, 4)
        except (TypeError, ValueError):
            raise ConfigError(
                f"{path}: trails[{rid!r}] must be a list of [t, x, y, theta] rows of numbers"
            ) from None
    return _checked(path, report, trails)


def _checked(path: str, report: Any, trails: Trails) -> tuple[dict[str, Any], Trails]:
    """The parts the figures read have the shapes they need, or a ConfigError naming them."""
    robots = report.get("robots")
    if not isinstance(robots, dict) or not all(isinstance(r, dict) for r in robots.values()):
        raise ConfigError(f"{path}: 'robots' must map robot ids to tables of metrics")
    for rid, arr in trails.items():
        if not np.isfinite(arr).all():
            raise ConfigError(f"{path}: trails[{rid!r}] holds non-finite numbers")
    ref = report.get("reference")
    if ref is not None:
        try:
            r = np.asarray(ref, dtype=np.float64)
        except (TypeError, ValueError):
            r = np.zeros(0)
        if r.ndim != 2 or r.shape[1] < 2 or not np.isfinite(r).all():
            raise ConfigError(f"{path}: 'reference' must be a list of [x, y] points")
    return report, trails


def _travelled(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """Cumulative distance along a trail's points, m."""
    d = np.hypot(np.diff(rows[:, 1]), np.diff(rows[:, 2]))
    return np.concatenate([[0.0], np.cumsum(d)])


def spacing(report: dict[str, Any], trails: Trails | None = None) -> dict[str, dict[str, float]]:
    """Each follower's true spacing from its predecessor, from the trails (the report's own
    ``trails`` when none are given): the distance the predecessor travelled minus its own, plus
    the distance they started apart, at every point of the follower's trail; the same arc-length
    gap the report's ``rms_gap_error_m`` is the error of. ``desired_m`` is the start spacing: a
    convoy run starts every follower at its desired gap behind the robot it follows (with
    ``--headway`` the desired spacing grows with speed, and this is the standstill one).

    ``{id: {"desired_m", "final_m", "mean_m", "min_m", "max_m"}}``; robots that are no followers,
    or whose trails are missing, are left out."""
    if trails is None:
        trails = {}
        for rid, v in (report.get("trails") or {}).items():
            try:
                trails[rid] = np.asarray(v, dtype=np.float64).reshape(-1, 4)
            except (TypeError, ValueError):
                continue
    out: dict[str, dict[str, float]] = {}
    for rid, r in (report.get("robots") or {}).items():
        pred = r.get("follows") if isinstance(r, dict) else None
        if r.get("role") != "follower" or pred not in trails or rid not in trails:
            continue
        a, b = trails[pred], trails[rid]
        if len(a) < 2 or len(b) < 2 or not (np.diff(a[:, 0]) > 0).all():
            continue
        start = math.hypot(a[0, 1] - b[0, 1], a[0, 2] - b[0, 2])
        gap = start + np.interp(b[:, 0], a[:, 0], _travelled(a)) - _travelled(b)
        out[rid] = {
            "desired_m": start,
            "final_m": float(gap[-1]),
            "mean_m": float(gap.mean()),
            "min_m": float(gap.min()),
            "max_m": float(gap.max()),
        }
    return out


def markdown_table(report: dict[str, Any], trails: Trails | None = None) -> str:
    """The metrics table; the last column is each follower's spacing at the end of the run
    beside the desired one (:func:`spacing`, from ``trails`` or the report's own)."""
    head = (
        "| robot | role | follows | rms pos (mm) | max pos (mm) | rms lat (mm) | max lat (mm) "
        "| rms heading (deg) | rms gap (mm) | spacing end / desired (mm) |"
    )
    lines = [head, "|" + "---|" * 10]
    spaced = spacing(report, trails)
    for rid, r in report.get("robots", {}).items():
        sp = spaced.get(rid)
        at_end = f"{1000 * sp['final_m']:.1f} / {1000 * sp['desired_m']:.0f}" if sp else "-"

        def mm(key: str, r: dict[str, Any] = r) -> str:
            v = r.get(key)
            return f"{1000 * v:.1f}" if isinstance(v, (int, float)) else "-"

        deg = r.get("rms_heading_rad")
        lines.append(
            f"| {rid} | {r.get('role', '?')} | {r.get('follows') or '-'} | {mm('rms_position_m')} "
            f"| {mm('max_position_m')} | {mm('rms_lateral_m')} | {mm('max_lateral_m')} "
            f"| {math.degrees(deg):.2f} | {mm('rms_gap_error_m')} | {at_end} |"
            if isinstance(deg, (int, float))
            else f"| {rid} | {r.get('role', '?')} | - | - | - | - | - | - | - | {at_end} |"
        )
    return "\n".join(lines) + "\n"


def write_report(report: dict[str, Any], trails: Trails, out_dir: str) -> list[str]:
    """Write the PNG figures and metrics.md; returns the files written."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ConfigError(
            "convoy report needs matplotlib: pip install 'zenoh-convoy[viz]'"
        ) from None
    if not trails:
        raise ConfigError("the run holds no trails to plot")
    if os.path.exists(out_dir) and not os.path.isdir(out_dir):
        raise ConfigError(f"-o {out_dir}: exists and is not a directory")
    try:
        os.makedirs(out_dir, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"-o {out_dir}: cannot create the directory: {exc.strerror}") from exc
    written: list[str] = []
    roles = {rid: r.get("role") for rid, r in report.get("robots", {}).items()}
    ids = list(trails)
    leader = next((r for r in ids if roles.get(r) == "leader"), ids[0])
    followers = [r for r in ids if r != leader]

    fig, ax = plt.subplots(figsize=(7, 7))
    ref = report.get("reference")
    if ref:
        r = np.asarray(ref)
        ax.plot(r[:, 0], r[:, 1], color="0.6", lw=1, label="reference")
    lt = trails[leader]
    step = max(1, len(lt) // 150)
    ax.plot(lt[:, 1], lt[:, 2], color="red", lw=0.8)
    ax.plot(lt[::step, 1], lt[::step, 2], "r*", ms=6, label=f"leader {leader}")
    for i, fid in enumerate(followers):
        ft = trails[fid]
        shade = 0.0 if len(followers) <= 1 else i / (len(followers) - 1)
        colour = (0.1 + 0.5 * shade, 0.3 + 0.5 * shade, 0.9)
        ax.plot(ft[:, 1], ft[:, 2], color=colour, lw=0.8)
        ax.plot(
            ft[::step, 1],
            ft[::step, 2],
            "s",
            color=colour,
            ms=3,
            mfc="none",
            label=f"follower {fid}",
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("leader (red stars) and followers (blue squares)")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    path = os.path.join(out_dir, "map.png")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    written.append(path)

    # trails are rows of t, x, y, theta at the same steps: the differences are core's definition
    diffs = {fid: leader_minus_follower(lt[:, 1:], trails[fid][:, 1:]) for fid in followers}
    columns: tuple[tuple[int, str, str], ...] = ((0, "x", "m"), (1, "y", "m"), (2, "theta", "rad"))
    for col, name, unit in columns:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for fid in followers:
            d = diffs[fid]
            ax.plot(lt[: len(d), 0], d[:, col], lw=1, label=f"{leader} - {fid}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel(f"{name} difference ({unit})")
        ax.set_title(f"leader minus follower {name}")
        ax.grid(alpha=0.3)
        if followers:
            ax.legend(fontsize=8)
        path = os.path.join(out_dir, f"error_{name}.png")
        fig.savefig(path, dpi=110, bbox_inches="tight")
        plt.close(fig)
        written.append(path)

    md = os.path.join(out_dir, "metrics.md")
    with open(md, "w") as fh:
        fh.write(markdown_table(report, trails))
    written.append(md)
    return written


@dataclass(frozen=True, kw_only=True)
class ReportOptions:
    """``convoy report``: a run's figures and metrics.

    Attributes:
        run: the run's report JSON (or its directory); output: the directory written to.
    """

    run: str
    output: str


def cmd_report(opts: ReportOptions) -> int:
    report, trails = load_run(opts.run)
    try:
        written = write_report(report, trails, opts.output)
    except OSError as exc:
        raise ConfigError(f"-o {opts.output}: cannot write: {exc}") from exc
    for f in written:
        print(f)
    return 0
