"""Followers that see their predecessor: issue 26's targets, measured with ``convoy track``'s own
code (``run_track``) against ground truth. A script that prints numbers, not a test.

Two runs per sensor (``none``, ``uwb``, ``lidar``, ``camera``), shape and seed: 60 s, 0.2 m/s,
size 1 m, ``realistic`` noise, the SMC leader,

* two followers: F1's and F2's rms gap error and rms lateral error from the predecessor's true
  path, mm (targets: camera <= 5, lidar <= 10, uwb no worse than none);
* a 10-chain (predecessor topology): the tail's rms lateral over the first follower's (target
  <= 1.1) and the worst link's spacing-error amplification, peak ratio and ||Gamma||_inf
  estimate (target <= 1 at every link).

Prints a Markdown table per shape: the mean over the seeds, and the worst seed in brackets.

``--headways 0,0.2,0.6`` prints instead the 10-chains (``camera`` and ``lidar`` unless
``--sensors`` says) under each constant time headway, the spacing error taken against the policy's
spacing (0.30 m + headway * the predecessor's speed).

``--phases`` prints instead what the two followers' gap error is made of: its rms over the start
(the first 3 s), the driving, the stop (3 s from the leader's coming to rest at the end of the
path) and the rest of the run at a standstill, and the mean gap error at the standstill.

    .venv/bin/python benchmarks/relative_sensor.py [--seeds 0-4] [--shapes circle,figure8]
        [--sensors none,uwb,lidar,camera] [--duration 60] [--workers 2] [--no-chain] [--phases]
        [--headways 0,0.6]
"""

from __future__ import annotations

import argparse
from itertools import pairwise
from multiprocessing import Pool

import numpy as np
from convoy.agents.core.metrics import MetricsRecorder, gap_errors
from convoy.agents.tools.track import RunSetup, run_track

SENSORS = ("none", "uwb", "lidar", "camera")
Job = tuple[str, str, int, float, int]
#: (sensor, shape, seed, duration, headway)
HeadwayJob = tuple[str, str, int, float, float]


def one(job: Job) -> tuple[Job, list[float]]:
    sensor, shape, seed, duration, followers = job
    run = RunSetup(shape=shape, seed=seed, duration=duration, relative=sensor, followers=followers)
    result = run_track(run)
    robots = result.report["robots"]
    mm = 1000.0
    if followers == 2:
        figs = [
            robots[f][k] * mm for f in ("F1", "F2") for k in ("rms_gap_error_m", "rms_lateral_m")
        ]
        return job, figs
    tail = robots[f"F{followers}"]["rms_lateral_m"] / robots["F1"]["rms_lateral_m"]
    worst = result.string_stability()["worst"]
    return job, [tail, worst["peak_ratio"], worst["hinf"], worst["rms_ratio"]]


def leader_stop(rec: MetricsRecorder) -> float:
    """When the leader comes to rest at the end of its path, s (the run's end if it does not)."""
    t = np.asarray(rec.series["L"].t)
    s = rec.series["L"].arrays("truth")[:, 3]
    moving = np.nonzero(np.abs(np.diff(s)) > 1e-5)[0]
    return float(t[moving[-1] + 1]) if len(moving) else float(t[-1])


def chain(job: HeadwayJob) -> tuple[HeadwayJob, list[float]]:
    """A 10-chain under a time headway (0: constant spacing): the tail's rms lateral over the
    first's, the worst link's peak ratio, ||Gamma||_inf and rms ratio over the run, the worst peak
    ratio while driving (from 3 s to the leader's stop, so without the stop wave: each follower
    halts when its predecessor does, an event and not a linear response), F1's and F10's rms gap
    error against the policy's spacing, mm, and the largest desired spacing, m."""
    sensor, shape, seed, duration, headway = job
    run = RunSetup(
        shape=shape, seed=seed, duration=duration, relative=sensor, followers=10, headway=headway
    )
    result = run_track(run)
    rec, robots = result.recorder, result.report["robots"]
    worst = result.string_stability()["worst"]
    t = np.asarray(rec.series["L"].t)
    driving = (t >= 3.0) & (t < leader_stop(rec))
    peaks = [float(np.abs(gap_errors(rec, f"F{i}")[driving]).max()) for i in range(1, 11)]
    drive_ratio = max(b / a for a, b in pairwise(peaks))
    return job, [
        robots["F10"]["rms_lateral_m"] / robots["F1"]["rms_lateral_m"],
        worst["peak_ratio"],
        drive_ratio,
        worst["hinf"],
        worst["rms_ratio"],
        robots["F1"]["rms_gap_error_m"] * 1000.0,
        robots["F10"]["rms_gap_error_m"] * 1000.0,
        max(max(rec.series[f"F{i}"].desired) for i in range(1, 11)),
    ]


def print_headways(ns: argparse.Namespace, seeds: list[int], shapes: list[str]) -> None:
    sensors = ns.sensors.split(",")
    headways = [float(h) for h in ns.headways.split(",")]
    jobs: list[HeadwayJob] = [
        (s, sh, sd, ns.duration, h)
        for sh in shapes
        for s in sensors
        for h in headways
        for sd in seeds
    ]
    with Pool(ns.workers) as pool:
        results: dict[HeadwayJob, list[float]] = dict(pool.map(chain, jobs))
    print(
        f"convoy track, 10-chain, {ns.duration:g} s, 0.2 m/s, size 1 m, realistic, seeds "
        f"{ns.seeds}: mean (worst seed)\n"
    )
    cols = (
        "tail/first lat",
        "peak ratio",
        "peak ratio driving",
        "‖Γ‖∞",
        "rms ratio",
        "F1 rms gap mm",
        "F10 rms gap mm",
        "largest desired m",
    )
    for sh in shapes:
        print(f"### {sh}\n")
        print("| sensor | headway s | " + " | ".join(cols) + " |")
        print("| --- " * (len(cols) + 2) + "|")
        for s in sensors:
            for h in headways:
                rows = [results[(s, sh, sd, ns.duration, h)] for sd in seeds]
                cells = [cell([r[i] for r in rows], 1 if i in (5, 6) else 2) for i in range(8)]
                print(f"| `{s}` | {h:g} | " + " | ".join(cells) + " |")
        print()


PHASES = ("start", "driving", "stop", "standstill")


def phases(job: Job) -> tuple[Job, list[float]]:
    """F1's and F2's rms gap error per phase, mm, then each one's mean at the standstill."""
    sensor, shape, seed, duration, followers = job
    run = RunSetup(shape=shape, seed=seed, duration=duration, relative=sensor, followers=followers)
    rec = run_track(run).recorder
    t = np.asarray(rec.series["L"].t)
    s = rec.series["L"].arrays("truth")[:, 3]
    moving = np.nonzero(np.abs(np.diff(s)) > 1e-5)[0]
    t_stop = float(t[moving[-1] + 1]) if len(moving) else float(t[-1])
    masks = [t < 3.0, (t >= 3.0) & (t < t_stop), (t >= t_stop) & (t < t_stop + 3.0)]
    masks.append(t >= t_stop + 3.0)
    out, rest = [], []
    for rid in ("F1", "F2"):
        e = 1000.0 * gap_errors(rec, rid)
        out += [float(np.sqrt(np.mean(e[m] ** 2))) if m.any() else float("nan") for m in masks]
        rest.append(float(e[masks[3]].mean()) if masks[3].any() else float("nan"))
    return job, out + rest


def print_phases(ns: argparse.Namespace, seeds: list[int], shapes: list[str]) -> None:
    sensors = ns.sensors.split(",")
    jobs: list[Job] = [
        (s, sh, sd, ns.duration, 2) for sh in shapes for s in sensors for sd in seeds
    ]
    with Pool(ns.workers) as pool:
        results: dict[Job, list[float]] = dict(pool.map(phases, jobs))
    print(
        f"convoy track, {ns.duration:g} s, 0.2 m/s, size 1 m, realistic, seeds {ns.seeds}: "
        "rms gap error by phase, mm, mean (worst seed)\n"
    )
    cols = [f"{f} {p}" for f in ("F1", "F2") for p in PHASES]
    for sh in shapes:
        print(f"### {sh}\n")
        print("| sensor | " + " | ".join(cols) + " | F1 mean at rest | F2 mean at rest |")
        print("| --- " * (len(cols) + 3) + "|")
        for s in sensors:
            rows = [results[(s, sh, sd, ns.duration, 2)] for sd in seeds]
            cells = [cell([r[i] for r in rows], 1) for i in range(len(cols))]
            cells += [cell([r[i] for r in rows], 1).split(" ")[0] for i in (8, 9)]
            print(f"| `{s}` | " + " | ".join(cells) + " |")
        print()


def seeds_of(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",")]


def cell(values: list[float], digits: int) -> str:
    a = np.asarray(values)
    if np.isnan(a).all():
        return "-"  # no such phase (the leader still drives at the end of the run)
    return f"{a.mean():.{digits}f} ({a.max():.{digits}f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--shapes", default="circle,figure8")
    ap.add_argument("--sensors", default=",".join(SENSORS))
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--no-chain", action="store_true", help="skip the 10-chain runs")
    ap.add_argument("--phases", action="store_true", help="the gap error by phase instead")
    ap.add_argument(
        "--headways", default="", help="10-chains only, under these time headways, s (0,0.6)"
    )
    ns = ap.parse_args()
    seeds = seeds_of(ns.seeds)
    shapes = ns.shapes.split(",")
    if ns.headways:
        if ns.sensors == ",".join(SENSORS):
            ns.sensors = "camera,lidar"
        print_headways(ns, seeds, shapes)
        return
    if ns.phases:
        print_phases(ns, seeds, shapes)
        return
    sensors = ns.sensors.split(",")
    jobs: list[Job] = [
        (s, sh, sd, ns.duration, 2) for sh in shapes for s in sensors for sd in seeds
    ]
    if not ns.no_chain:
        jobs += [(s, sh, sd, ns.duration, 10) for sh in shapes for s in sensors for sd in seeds]
    with Pool(ns.workers) as pool:
        results: dict[Job, list[float]] = dict(pool.map(one, jobs))
    print(
        f"convoy track, {ns.duration:g} s, 0.2 m/s, size 1 m, realistic, seeds {ns.seeds}: "
        "mean (worst seed)\n"
    )
    for sh in shapes:
        print(f"### {sh}\n")
        print(
            "| sensor | F1 rms gap mm | F1 rms lateral mm | F2 rms gap mm | F2 rms lateral mm |"
            + ("" if ns.no_chain else " 10-chain tail/first lat | peak ratio | ‖Γ‖∞ | rms ratio |")
        )
        print("| --- " * (5 if ns.no_chain else 9) + "|")
        for s in sensors:
            pair = [results[(s, sh, sd, ns.duration, 2)] for sd in seeds]
            row = [cell([p[i] for p in pair], 1) for i in range(4)]
            if not ns.no_chain:
                chain = [results[(s, sh, sd, ns.duration, 10)] for sd in seeds]
                row += [cell([c[i] for c in chain], 2) for i in range(4)]
            print(f"| `{s}` | " + " | ".join(row) + " |")
        print()


if __name__ == "__main__":
    main()
