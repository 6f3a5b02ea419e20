"""Robot-steps per second of the vectorised world (N = 1, 100, 10,000) against the plain loop.

Run: ``.venv/bin/python benchmarks/bench_sim.py`` (``--quick`` for a short smoke run). Every robot
drives a 1 m circle at 0.2 m/s under the ``realistic`` profile (slip, lag, compass noise all on),
and each figure is the best of ``--repeat`` timed runs, since the machine is shared and noisy. The
plain loop is timed on 100 robots (its cost per robot-step does not depend on N).

Targets (issue 3): >= 1e6 robot-steps/s at N = 10,000 on one core, and >= 50x the plain loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from convoy.protocol.robot import RobotSpec, unicycle_to_wheels
from convoy.sim.noise import load_profile
from convoy.sim.plain import PlainWorld
from convoy.sim.world import World


def _best(fn: object, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()  # type: ignore[operator]
        best = min(best, time.perf_counter() - t0)
    return best


def bench_world(spec: RobotSpec, n: int, steps: int, repeat: int, profile: str) -> float:
    world = World(spec, n, load_profile(profile), seed=1)
    left, right = unicycle_to_wheels(spec, 0.2, 0.2)
    world.set_commands(np.full(n, left), np.full(n, right))
    world.step(steps)  # warm up: first noise block, caches
    return n * steps / _best(lambda: world.step(steps), repeat)


def bench_plain(spec: RobotSpec, n: int, steps: int, repeat: int, profile: str) -> float:
    world = PlainWorld(spec, n, load_profile(profile), seed=1)
    left, right = unicycle_to_wheels(spec, 0.2, 0.2)
    for robot in world.robots:
        robot.set_command(left, right)
    world.step(steps)
    return n * steps / _best(lambda: world.step(steps), repeat)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    parser.add_argument("--repeat", type=int, default=5, help="timed runs per figure (best kept)")
    parser.add_argument("--profile", default="realistic", help="noise profile")
    args = parser.parse_args(argv)
    spec = RobotSpec()
    scale = 0.05 if args.quick else 1.0
    repeat = 1 if args.quick else args.repeat
    # Steps chosen so each timed run does ~2-4 million robot-steps (fewer for N = 1).
    plan = {1: 20_000, 100: 20_000, 10_000: 400}
    rates: dict[int, float] = {}
    for n, steps in plan.items():
        rates[n] = bench_world(spec, n, max(2, int(steps * scale)), repeat, args.profile)
        print(f"world  N={n:>6}: {rates[n]:>12,.0f} robot-steps/s")
    plain = bench_plain(spec, 100, max(2, int(200 * scale)), repeat, args.profile)
    print(f"plain  N={100:>6}: {plain:>12,.0f} robot-steps/s")
    ratio = rates[10_000] / plain
    print(f"ratio world(N=10000) / plain: {ratio:.1f}x")
    print(f"targets: >= 1e6 at N=10000 [{'ok' if rates[10_000] >= 1e6 else 'MISSED'}], ", end="")
    print(f">= 50x plain [{'ok' if ratio >= 50 else 'MISSED'}]")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
