"""What the ground station costs: its CPU per step in a lockstep demo, beside every other process's.

    .venv/bin/python benchmarks/station_cost.py                 # lockstep 1+3, 20 simulated s
    .venv/bin/python benchmarks/station_cost.py --followers 9 --duration 10
    .venv/bin/python benchmarks/station_cost.py --rrd             # the station also records Rerun

Runs one ``convoy demo --lockstep`` and samples each child's user+system CPU from ``/proc`` every
0.2 s; the window is the sim's first to last status (start-up and shut-down excluded, as in the
suite's lockstep row), and each process's CPU over it is interpolated between samples. CPU per
step, not wall time, is the figure to compare: the machine is shared and wall time moves with the
load, the CPU a step costs much less. The station's share also bounds how many messages a second
it can record (``msgs/s at 100 % of a core``).
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_agents import _children, _cpu_s, _name  # noqa: E402
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail  # noqa: E402


def _at(samples: list[tuple[int, float]], ns: float) -> float:
    for (n0, c0), (n1, c1) in itertools.pairwise(samples):
        if n0 <= ns <= n1:
            return c0 + (c1 - c0) * (ns - n0) / max(1, n1 - n0)
    raise ValueError("the window is outside the samples")


def run(followers: int, duration: float, rrd: bool = False) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "r.json")
        args = ["demo", "--lockstep", "--followers", str(followers),
                "--duration", f"{duration:g}", "--report", report, "--log-dir",
                os.path.join(tmp, "logs"), "--fleet", f"sc{os.getpid()}", "--quiet"]  # fmt: skip
        if rrd:
            args += ["--rrd", os.path.join(tmp, "run.rrd")]
        log = os.path.join(tmp, "demo.log")
        proc = spawn_logged(convoy_command(args), log, cwd=str(ROOT))
        samples: dict[str, list[tuple[int, float]]] = {}
        try:
            while proc.poll() is None:
                now = time.time_ns()
                for c in _children(proc.pid):
                    name = _name(c)
                    if name != "?":
                        samples.setdefault(name, []).append((now, _cpu_s(c)))
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(timeout=0.2)
            proc.wait(timeout=60)
        finally:
            stop_groups([[proc]], grace=10.0)
        if proc.returncode != 0:
            raise RuntimeError(f"demo failed ({proc.returncode}):\n{tail(log)}")
        with open(report) as fh:
            rep: dict[str, Any] = json.load(fh)
    pace = rep["sim_pace"]
    (w0, w1), (t0, t1) = pace["wall_ns"], pace["sim_s"]
    steps = (t1 - t0) / 0.02
    cpu = {name: _at(s, w1) - _at(s, w0) for name, s in sorted(samples.items())}
    # pose and truth from every robot each step, and the references the station follows: every
    # robot's for a recording, else the leader's only
    msgs = 3 * (followers + 1) if rrd else 2 * (followers + 1) + 1
    ground_ms = 1e3 * cpu["ground"] / steps
    return {
        "followers": followers,
        "steps": steps,
        "steps_per_s": steps * 1e9 / (w1 - w0),
        "cpu_per_step_ms": {k: 1e3 * v / steps for k, v in cpu.items()},
        "ground_us_per_msg": 1e3 * ground_ms / msgs,
        "ground_msgs_per_core_s": msgs * 1e3 / ground_ms,
        "recorded_steps": rep["steps"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s")
    ap.add_argument("--rrd", action="store_true", help="the station also records a Rerun file")
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    r = run(ns.followers, ns.duration, ns.rrd)
    if ns.json:
        print(json.dumps(r, indent=2))
        return
    print(f"lockstep 1+{r['followers']}: {r['steps']:.0f} steps at {r['steps_per_s']:.0f}/s, "
          f"{r['recorded_steps']} recorded by the station")  # fmt: skip
    print("| process | CPU per step (ms) |\n|---|---:|")
    for k, v in r["cpu_per_step_ms"].items():
        print(f"| {k} | {v:.3f} |")
    print(f"| all | {sum(r['cpu_per_step_ms'].values()):.3f} |")
    print(f"station: {r['ground_us_per_msg']:.1f} us of CPU per message it receives, "
          f"{r['ground_msgs_per_core_s']:.0f} messages/s at 100 % of a core")  # fmt: skip


if __name__ == "__main__":
    main()
