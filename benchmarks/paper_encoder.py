"""The paper's 2 pulses/rev encoder (``--noise paper``): the leader's tracking and chatter with the
estimator that turns by ticks ("before") and with the coarse-encoder estimator ("after").

Each run is ``convoy track``'s own code (``run_track``): 60 s, 0.2 m/s, size 1 m, the SMC leader,
two followers, against ground truth. "Before" is the same run with build_logic's choice of the
coarse estimator switched off, i.e. the logic's own :class:`Estimator`. Prints a Markdown table
per shape and seed, then the mean and worst over the seeds:

- ``lat``: the leader's rms lateral error, mm (the target is <= 40);
- ``rev/s``: wheel reversals a second (a sign change of either wheel's speed);
- ``w flips/s``: sign changes of the turn rate a second (the w of the wheel speeds);
- ``|dw|/s``: the turn rate's total variation a second, rad/s per s.

    .venv/bin/python benchmarks/paper_encoder.py [--seeds 0-4] [--shapes circle,square,figure8]
        [--duration 60] [--workers 2] [--noise paper]

``--noise realistic`` gives the fine encoder's figures for comparison (before and after are then
the same runs: its estimator is not the coarse one).
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from multiprocessing import Pool
from typing import Any
from unittest import mock

import numpy as np
from convoy.agents.core import build
from convoy.agents.tools.track import RunSetup, run_track
from convoy.sim.noise import PROFILES

SHAPES = ("circle", "square", "figure8")
Figures = tuple[float, float, float, float]


def chatter(
    wheels: list[tuple[float, float]], t: list[float], radius: float, half_track: float
) -> tuple[float, float, float]:
    """(wheel reversals, w sign changes, w total variation) a second from wheel speeds (rad/s)."""
    a = np.asarray(wheels, dtype=np.float64)
    seconds = max(t[-1] - t[0], 1e-9)
    reversals = 0
    for col in (0, 1):
        s = np.sign(a[:, col][np.abs(a[:, col]) > 1e-6])
        reversals += int(np.count_nonzero(s[1:] != s[:-1]))
    w = radius * (a[:, 1] - a[:, 0]) / (2.0 * half_track)
    sw = np.sign(w[np.abs(w) > 1e-6])
    flips = int(np.count_nonzero(sw[1:] != sw[:-1]))
    return reversals / seconds, flips / seconds, float(np.sum(np.abs(np.diff(w)))) / seconds


def one(job: tuple[str, int, bool, float, str]) -> tuple[str, int, bool, Figures]:
    shape, seed, coarse, duration, noise = job
    run = RunSetup(shape=shape, noise=noise, seed=seed, duration=duration)
    if coarse:
        result = run_track(run)
    else:
        with mock.patch.object(build, "is_coarse", lambda spec: False):
            result = run_track(run)
    series = result.recorder.series["L"]
    spec = run.robot_spec
    rev, flips, tv = chatter(series.wheels, series.t, spec.wheel_radius, spec.half_track)
    lat = 1000.0 * float(result.report["robots"]["L"]["rms_lateral_m"])
    return shape, seed, coarse, (lat, rev, flips, tv)


def _agg(fn: Callable[[list[float]], Any], rows: list[Figures]) -> Figures:
    a, b, c, d = (float(fn([r[i] for r in rows])) for i in range(4))
    return a, b, c, d


def _seeds(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-", 1)
        return list(range(int(lo), int(hi) + 1))
    return [int(s) for s in text.split(",") if s]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="0-4", help="a range (0-4) or a list (0,2,7)")
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noise", default="paper", choices=sorted(PROFILES))
    ns = ap.parse_args()
    try:
        seeds = _seeds(ns.seeds)
    except ValueError:
        ap.error(f"--seeds: expected a range like 0-4 or a list like 0,2,7, got {ns.seeds!r}")
    shapes = [s for s in ns.shapes.split(",") if s]
    bad = set(shapes) - set(SHAPES)
    if bad:
        ap.error(f"--shapes: unknown {', '.join(sorted(bad))} (from {', '.join(SHAPES)})")
    if not (math.isfinite(ns.duration) and ns.duration > 0):
        ap.error("--duration must be a positive number of seconds")
    jobs = [(s, k, c, ns.duration, ns.noise) for s in shapes for k in seeds for c in (False, True)]
    with Pool(max(1, ns.workers)) as pool:
        results = pool.map(one, jobs)
    got = {(s, k, c): f for s, k, c, f in results}
    print(
        f"`--noise {ns.noise}`, {ns.duration:g} s, 0.2 m/s, size 1 m, SMC leader, "
        f"seeds {ns.seeds}; "
        "before = the estimator that turns by ticks, after = the coarse-encoder estimator\n"
    )
    print("| shape | seed | lat before | lat after | rev/s before | rev/s after | w flips/s before "
          "| w flips/s after | \\|dw\\|/s before | \\|dw\\|/s after |")  # fmt: skip
    print("| --- | --- |" + " ---: |" * 8)

    def row(shape: str, seed: str, before: Figures, after: Figures) -> None:
        cells = []
        for i, fmt in enumerate(("{:.1f}", "{:.2f}", "{:.2f}", "{:.2f}")):
            cells += [fmt.format(before[i]), fmt.format(after[i])]
        print(f"| {shape} | {seed} | " + " | ".join(cells) + " |")

    for shape in shapes:
        for k in seeds:
            row(shape, str(k), got[(shape, k, False)], got[(shape, k, True)])
    for shape in shapes:
        for label, agg in (("mean", np.mean), ("worst", np.max)):
            b = _agg(agg, [got[(shape, k, False)] for k in seeds])
            a = _agg(agg, [got[(shape, k, True)] for k in seeds])
            row(f"**{shape}**", label, b, a)


if __name__ == "__main__":
    main()
