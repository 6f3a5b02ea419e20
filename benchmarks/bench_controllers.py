"""smc / kanayama / pursuit / goto across shapes and noise profiles, in-process (``run_track``).

Prints a Markdown table of the leader's rms lateral and position error and the first follower's
rms lateral and gap error, in mm against ground truth (seed 0, one follower, 60 s of sim time,
size 1 m, 0.2 m/s). Runs on two worker processes. ``goto`` (the paper's point-to-point law) has no
time schedule, so its position error against the timed reference mostly measures how far ahead or
behind schedule it is: compare it on the lateral columns.

    .venv/bin/python benchmarks/bench_controllers.py [--duration S] [--workers N]
        [--controllers smc,goto] [--shapes circle,square] [--noises ideal,realistic]
"""

from __future__ import annotations

import argparse
import time
from multiprocessing import Pool

from convoy.agents.tools.track import RunSetup, run_track

SHAPES = ("line", "circle", "square", "figure8", "sine")
NOISES = ("ideal", "realistic", "paper")
CONTROLLERS = ("smc", "kanayama", "pursuit", "goto")


def one(job: tuple[str, str, str, float]) -> tuple[str, str, str, list[float]]:
    shape, noise, controller, duration = job
    robots = run_track(
        RunSetup(shape=shape, noise=noise, controller=controller, followers=1, duration=duration)
    ).report["robots"]
    lead, fol = robots["L"], robots["F1"]
    keys = [
        (lead, "rms_lateral_m"),
        (lead, "rms_position_m"),
        (fol, "rms_lateral_m"),
        (fol, "rms_gap_error_m"),
    ]
    return shape, noise, controller, [1000.0 * float(r[k]) for r, k in keys]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--controllers", default=",".join(CONTROLLERS))
    ap.add_argument("--shapes", default=",".join(SHAPES))
    ap.add_argument("--noises", default=",".join(NOISES))
    ns = ap.parse_args()
    pick = {
        name: [x for x in getattr(ns, name).split(",") if x]
        for name in ("controllers", "shapes", "noises")
    }
    for name, allowed in (("controllers", CONTROLLERS), ("shapes", SHAPES), ("noises", NOISES)):
        bad = set(pick[name]) - set(allowed)
        if bad:
            ap.error(f"--{name}: unknown {', '.join(sorted(bad))} (from {', '.join(allowed)})")
    jobs = [
        (s, n, c, ns.duration)
        for n in pick["noises"]
        for s in pick["shapes"]
        for c in pick["controllers"]
    ]
    t0 = time.perf_counter()
    with Pool(ns.workers) as pool:
        rows = pool.map(one, jobs)
    print(
        "| noise | shape | controller | leader lat mm | leader pos mm | follower lat mm "
        "| follower gap mm |"
    )
    print("| --- | --- | --- | ---: | ---: | ---: | ---: |")
    for shape, noise, controller, v in rows:
        print(f"| {noise} | {shape} | {controller} | " + " | ".join(f"{x:.1f}" for x in v) + " |")
    print(f"\n{len(jobs)} runs of {ns.duration:g} s in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
