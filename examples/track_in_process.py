"""Run a leader and two followers in one process, with no middleware, and print their metrics.

The same controller, estimator and simulator code the distributed agents run, stepped in order:
the deterministic reference every multi-process run is compared with (``convoy track``).

    python examples/track_in_process.py --shape figure8 --duration 20
"""

from __future__ import annotations

import argparse

from convoy.agents.core.metrics import format_table
from convoy.agents.tools.track import RunSetup, run_track


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--shape", default="circle", help="circle, square, figure8, line, ...")
    parser.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    parser.add_argument("--followers", type=int, default=2)
    args = parser.parse_args()

    run = RunSetup(shape=args.shape, duration=args.duration, followers=args.followers, seed=0)
    result = run_track(run)
    print(format_table(result.report))


if __name__ == "__main__":
    main()
