"""What the simulator host costs per step, split by thread, in a lockstep or a real-time demo.

    .venv/bin/python benchmarks/bench_sim_host.py                          # lockstep 1+3, 20 s
    .venv/bin/python benchmarks/bench_sim_host.py --realtime --followers 10 --duration 10

Runs one ``convoy demo`` and samples the sim's threads' user+system CPU from ``/proc`` every
0.2 s over the sim's first to last status (start-up and shut-down excluded, as in
``station_cost.py``). Threads are grouped: the main loop, zenoh's own (``tx-*``, ``rx-*``,
``net-*``, ``acc-*``, ``app-*``) and the Python callback threads zenoh runs subscriptions on.
CPU per step, not wall time, is the figure to compare on a shared machine; compare trees by
running this alternately in each.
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

from bench_agents import _children, _name  # noqa: E402
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail  # noqa: E402

TICK = os.sysconf("SC_CLK_TCK")


def _group(pid: int, tid: int, comm: str) -> str:
    if tid == pid:
        return "main"
    if comm.split("-")[0] in ("tx", "rx", "net", "acc", "app"):
        return "zenoh"
    return "callbacks"


def _threads(pid: int) -> dict[str, float] | None:
    """CPU seconds so far per thread group of ``pid`` (threads gone since are not counted), None
    once the process is gone (a zero sample would break the interpolation)."""
    out: dict[str, float] = {"main": 0.0, "zenoh": 0.0, "callbacks": 0.0}
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return None
    for t in tasks:
        try:
            with open(f"/proc/{pid}/task/{t}/stat") as fh:
                st = fh.read()
        except OSError:
            continue
        comm = st[st.index("(") + 1 : st.rindex(")")]
        f = st[st.rindex(")") + 2 :].split()
        out[_group(pid, int(t), comm)] += (int(f[11]) + int(f[12])) / TICK
    return out


def _at(samples: list[tuple[int, float]], ns: float) -> float:
    # The sim may exit between its last status and the next sample: its CPU stopped there.
    if ns >= samples[-1][0]:
        return samples[-1][1]
    for (n0, c0), (n1, c1) in itertools.pairwise(samples):
        if n0 <= ns <= n1:
            return c0 + (c1 - c0) * (ns - n0) / max(1, n1 - n0)
    raise ValueError("the window is outside the samples")


def run(followers: int, duration: float, lockstep: bool) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "r.json")
        args = ["demo", "--followers", str(followers),
                "--duration", f"{duration:g}", "--report", report, "--log-dir",
                os.path.join(tmp, "logs"), "--fleet", f"bs{os.getpid()}", "--quiet"]  # fmt: skip
        if lockstep:
            args.append("--lockstep")
        log = os.path.join(tmp, "demo.log")
        proc = spawn_logged(convoy_command(args), log, cwd=str(ROOT))
        samples: dict[str, list[tuple[int, float]]] = {}
        try:
            while proc.poll() is None:
                now = time.time_ns()
                for c in _children(proc.pid):
                    if _name(c) == "sim" and (groups := _threads(c)) is not None:
                        for group, used in groups.items():
                            samples.setdefault(group, []).append((now, used))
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
    cpu = {g: _at(s, w1) - _at(s, w0) for g, s in samples.items()}
    return {
        "mode": "lockstep" if lockstep else "real time",
        "followers": followers,
        "steps": steps,
        "steps_per_s": steps * 1e9 / (w1 - w0),
        "sim_cpu_per_step_ms": {g: 1e3 * v / steps for g, v in cpu.items()},
        "recorded_steps": rep["steps"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--followers", type=int, default=3)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s")
    ap.add_argument("--realtime", action="store_true", help="50 Hz real time, not lockstep")
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    r = run(ns.followers, ns.duration, not ns.realtime)
    if ns.json:
        print(json.dumps(r, indent=2))
        return
    print(f"{r['mode']} 1+{r['followers']}: {r['steps']:.0f} steps at {r['steps_per_s']:.0f}/s, "
          f"{r['recorded_steps']} recorded by the station")  # fmt: skip
    print("| sim threads | CPU per step (ms) |\n|---|---:|")
    for k, v in r["sim_cpu_per_step_ms"].items():
        print(f"| {k} | {v:.3f} |")
    print(f"| all | {sum(r['sim_cpu_per_step_ms'].values()):.3f} |")


if __name__ == "__main__":
    main()
