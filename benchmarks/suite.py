"""convoy's performance figures beside Zenoh's own ceiling, measured in one run (issue 12).

Prints one Markdown table (figure, value, target, raw-zenoh ceiling, ratio, verdict) and writes
the same as JSON. Ratios to the raw ceiling are taken in the same run, so the machine's noise
(shared cores) largely cancels; the absolute figures do not.

    ./scripts/bench                 # full: about 5 minutes
    ./scripts/bench --quick         # smaller sizes, under a minute: checks the suite runs
    ./scripts/bench --json out.json

Figures:

* lockstep 1+3: ``convoy demo --lockstep --followers 3``, steps/s from the difference of a short
  and a long run (start-up excluded), against ``raw_ceiling.py`` (the same message pattern, raw
  zenoh); CPU per step: every process's CPU time over the same difference of runs;
* real-time 50 Hz chain of 10 followers, one process per robot: fraction of the control steps
  whose pose, truth and reference reached the ground station from every robot;
* the same chain's command age: for every robot and simulated step, how many control periods old
  the newest command the simulator had when it applied its commands was (median / p99 / max;
  from a raw zenoh observer beside the run, ``bench_agents.Observer``, which reads encoder and
  command headers; 1 is the best a real-time loop can do: a step's command answers its feedback);
* 50 robots in one ``convoy agents`` process, real time at 50 Hz: the same fraction;
* beside both real-time rows, raw zenoh-python in the same pattern (``raw_realtime.py``: the same
  processes, puts and QoS, each agent's work a callback that puts its three messages);

Below the table, for both real-time runs, where the steps were lost: the steps for which the
observer saw every robot's encoder (the simulator published it) and every robot's pose (the
agents decided it), beside what the station recorded.
* one-way pose latency, decoded and stored in the receiver's subscription (``bench_protocol``),
  median, against raw zenoh's median in the same session;
* RSS of the agent processes (max VmRSS seen during the chain run).

Below the table too: the agents host's pass on the in-memory bus (``bench_host.py``), its CPU per
robot-step without zenoh and without the load of the other processes, against the 2,500
robot-steps a second that 50 robots at 50 Hz need; convoy's own work in a lockstep step
(``stage_profile.plain_cost``: every process's code in one process on the in-memory bus) beside
raw zenoh's CPU per step, the least the two add up to; and the latency floors: convoy's decode
after a raw put, and msgpack's own pack and unpack with no convoy code at all.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import resource
import signal
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import bench_agents  # noqa: E402
import bench_host  # noqa: E402
import bench_protocol  # noqa: E402
import raw_ceiling  # noqa: E402
import raw_realtime  # noqa: E402
import stage_profile  # noqa: E402

#: Every row the table has, in order (the test checks each appears).
ROWS = (
    "lockstep 1+3 real-time factor (50 Hz)",
    "lockstep 1+3 steps/s vs raw zenoh",
    "CPU per lockstep 1+3 step, all processes",
    "50 Hz chain, one process per robot: steps delivered",
    "50 Hz chain, one process per robot: command age when applied (median / p99 / max)",
    "50 Hz, robots in one agents process: steps delivered",
    "one-way pose latency, decoded (median)",
    "RSS per agent process (max)",
)


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _demo(followers: int, duration: float, **kw: Any) -> tuple[dict[str, Any], float]:
    cpu0 = _cpu_s()
    rep = bench_agents.run_demo(followers, duration, **kw)
    return rep, _cpu_s() - cpu0


def _cpu_at(samples: list[list[float]], ns: float) -> float:
    """Children's CPU seconds at wall time ``ns``, interpolated between samples."""
    for (n0, c0), (n1, c1) in itertools.pairwise(samples):
        if n0 <= ns <= n1:
            return c0 + (c1 - c0) * (ns - n0) / max(1, n1 - n0)
    raise ValueError("the window is outside the samples")


def lockstep(duration: float) -> dict[str, float]:
    """Pace and CPU per step of a lockstep 1+3 demo between the sim's first and last status
    (start-up and shut-down excluded)."""
    rep, _ = _demo(3, duration, lockstep=True)
    pace = rep["sim_pace"]
    (w0, w1), (t0, t1) = pace["wall_ns"], pace["sim_s"]
    steps = (t1 - t0) / 0.02
    rate = steps * 1e9 / (w1 - w0)
    cpu = _cpu_at(rep["cpu_samples"], w1) - _cpu_at(rep["cpu_samples"], w0)
    return {"steps_per_s": rate, "realtime_x": rate * 0.02, "cpu_per_step_ms": 1e3 * cpu / steps,
            "steps": steps}  # fmt: skip


def _superseded(rep: dict[str, Any]) -> int:
    """Feedback the agents' loops did not reach before a newer one (their last statuses)."""
    return sum(r.get("superseded_feedback", 0) for r in rep.get("final_rejected", {}).values())


def measure(quick: bool) -> dict[str, Any]:
    raw = raw_ceiling.run(200 if quick else 2000)
    # quick: long enough for the simulator to report its pace twice (a status every 0.5 s of wall)
    lk = lockstep(12.0 if quick else 40.0)
    chain_n = 4 if quick else 10
    many_n = 10 if quick else 50
    duration = 3.0 if quick else 20.0
    chain, _ = _demo(chain_n, duration, lockstep=False, observe=True)
    many, _ = _demo(many_n - 1, duration, lockstep=False, one_process=True, observe=True)
    raw_chain = raw_realtime.run(chain_n + 1, duration)
    raw_many = raw_realtime.run(many_n, duration, one_process=True)
    want = round(duration / 0.02)
    lat = bench_protocol.parent(200 if quick else 2000, 0.002)
    host = bench_host.run(many_n, 100 if quick else 400)
    own_ms = 1e3 * stage_profile.plain_cost(300 if quick else 1500)
    agents_rss = [v for k, v in chain["rss_kib"].items() if k not in ("sim", "ground")]
    return {
        "quick": quick,
        "raw": raw,
        "raw_chain": raw_chain,
        "raw_one_process": raw_many,
        "lockstep": lk,
        "chain": {"followers": chain_n, "delivered": chain["steps"] / want,
                  "final_states": chain["final_states"], "observed": chain["observed"],
                  "cpu_s_while_sim": chain["cpu_s_while_sim"], "want": want,
                  "station_steps": chain["steps"], "superseded": _superseded(chain)},
        "one_process": {"robots": many_n, "delivered": many["steps"] / want,
                        "final_states": many["final_states"], "observed": many["observed"],
                        "cpu_s_while_sim": many["cpu_s_while_sim"], "want": want,
                        "station_steps": many["steps"], "superseded": _superseded(many)},
        "latency": lat,
        "host": host,
        "own_work": {"cpu_ms_per_step": own_ms},
        "rss_mib": {"agent_max": max(agents_rss) / 1024 if agents_rss else float("nan"),
                    "per_process": {k: v / 1024 for k, v in chain["rss_kib"].items()}},
    }  # fmt: skip


def _ok(good: bool) -> str:
    return "meets" if good else "**misses**"


def _ratio(ours: float, raw: float) -> str:
    return f"{ours / raw:.2f}" if raw > 0 else "-"


def _where_lost(name: str, run: dict[str, Any]) -> str:
    obs, want = run["observed"]["steps_every_robot"], run["want"]
    cpu = run["cpu_s_while_sim"]
    agents = sum(v for k, v in cpu.items() if k not in ("sim", "ground"))
    dur = want * 0.02
    robot_steps = max(1, want * len(run["final_states"]))
    return (f"{name}: steps with every robot's encoder {100 * obs['encoder'] / want:.1f} %, "
            f"pose {100 * obs['pose'] / want:.1f} %, recorded by the station "
            f"{100 * run['station_steps'] / want:.1f} %; feedback superseded before the agents' "
            f"loops reached it: {run['superseded']} ({100 * run['superseded'] / robot_steps:.1f} "
            f"% of robot-steps); cores used while the sim ran: sim "
            f"{cpu.get('sim', 0) / dur:.2f}, agents {agents / dur:.2f}, "
            f"station {cpu.get('ground', 0) / dur:.2f}")  # fmt: skip


def table(f: dict[str, Any]) -> str:
    raw, lk, lat = f["raw"], f["lockstep"], f["latency"]
    age = f["chain"]["observed"]["cmd_age_steps"]
    ratio = lk["steps_per_s"] / raw["steps_per_s"]
    lat_ratio = lat["slot_median_us"] / lat["raw_median_us"]
    rss = f["rss_mib"]["agent_max"]
    rc, rm = f["raw_chain"], f["raw_one_process"]
    rage = rc["cmd_age_steps"]
    rows = [
        (ROWS[0], f"{lk['realtime_x']:.1f}x", ">= 15x", f"{raw['realtime_x']:.1f}x",
         f"{lk['realtime_x'] / raw['realtime_x']:.2f}", _ok(lk["realtime_x"] >= 15)),
        (ROWS[1], f"{lk['steps_per_s']:.0f}", ">= 40 % of raw", f"{raw['steps_per_s']:.0f}",
         f"{ratio:.2f}", _ok(ratio >= 0.40)),
        (ROWS[2], f"{lk['cpu_per_step_ms']:.2f} ms", "<= 2 ms", f"{raw['cpu_per_step_ms']:.2f} ms",
         f"{lk['cpu_per_step_ms'] / raw['cpu_per_step_ms']:.2f}", _ok(lk["cpu_per_step_ms"] <= 2)),
        (f"{ROWS[3]} ({f['chain']['followers']} followers)",
         f"{100 * f['chain']['delivered']:.1f} %", ">= 99 %", f"{100 * rc['delivered']:.1f} %",
         _ratio(f["chain"]["delivered"], rc["delivered"]), _ok(f["chain"]["delivered"] >= 0.99)),
        (f"{ROWS[4]} ({f['chain']['followers']} followers)",
         f"{age['median']:.0f} / {age['p99']:.0f} / {age['max']:.0f} periods", "<= 2 periods",
         f"{rage['median']:.0f} / {rage['p99']:.0f} / {rage['max']:.0f} periods", "",
         _ok(age["max"] <= 2)),
        (f"{ROWS[5]} ({f['one_process']['robots']} robots)",
         f"{100 * f['one_process']['delivered']:.1f} %", ">= 99 %",
         f"{100 * rm['delivered']:.1f} %", _ratio(f["one_process"]["delivered"], rm["delivered"]),
         _ok(f["one_process"]["delivered"] >= 0.99)),
        (ROWS[6], f"{lat['slot_median_us']:.0f} us", "<= 1.25x raw",
         f"{lat['raw_median_us']:.0f} us", f"{lat_ratio:.2f}", _ok(lat_ratio <= 1.25)),
        (ROWS[7], f"{rss:.1f} MiB", "<= 60 MiB", "", "", _ok(rss <= 60)),
    ]  # fmt: skip
    out = ["| figure | convoy | target | raw zenoh | ratio | |", "|---|---:|---|---:|---:|---|"]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    load = os.getloadavg()[0]
    out.append("")
    out.append("Where the real-time runs lost steps (a raw zenoh observer beside each run):")
    out.append("")
    out.append("* " + _where_lost(f"chain of {f['chain']['followers']}", f["chain"]))
    out.append("* " + _where_lost(f"{f['one_process']['robots']} robots in one process",
                                  f["one_process"]))  # fmt: skip
    out.append(f"* latency floors (`bench_protocol.py`): raw zenoh, then convoy's decode and a "
               f"wake-up in the callback, {lat['floor_median_us']:.0f} us, "
               f"x{lat['floor_median_us'] / lat['raw_median_us']:.2f} of raw; msgpack's own pack "
               f"before the put and unpack in the callback (no convoy code), "
               f"{lat['msgpack_median_us']:.0f} us, "
               f"x{lat['msgpack_median_us'] / lat['raw_median_us']:.2f} of raw")  # fmt: skip
    host = f["host"]
    out.append(f"* the {host['robots']}-robot host's pass without zenoh or load (`bench_host.py`): "
               f"{host['cpu_ms_per_robot_step']:.3f} ms of CPU a robot-step, "
               f"{host['robot_steps_per_core_s']:.0f} robot-steps per core-second "
               f"({host['robots']} robots at 50 Hz need {50 * host['robots']})")  # fmt: skip
    own = f["own_work"]["cpu_ms_per_step"]
    out.append(f"* convoy's own work in a lockstep 1+3 step without zenoh (`stage_profile.py`: "
               f"the six processes' code in one process on the in-memory bus, no thread "
               f"hand-overs): {own:.2f} ms of CPU; with raw zenoh's {raw['cpu_per_step_ms']:.2f} "
               f"ms that is {own + raw['cpu_per_step_ms']:.2f} ms before any hand-over "
               f"(target 2 ms, measured {lk['cpu_per_step_ms']:.2f} ms)")  # fmt: skip
    for name, r in (
        (f"raw chain of {f['chain']['followers']}", rc),
        (f"raw {rm['robots']} robots in one process", rm),
    ):
        c = r["cores"]
        out.append(f"* {name} (`raw_realtime.py`): cores used: sim {c['sim']:.2f}, agents "
                   f"{c['agents']:.2f}, station {c['station']:.2f}")  # fmt: skip
    out.append("")
    out.append(f"({'quick sizes; ' if f['quick'] else ''}load average at the end {load:.1f} "
               f"on {os.cpu_count()} CPUs)")  # fmt: skip
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes, under a minute")
    ap.add_argument("--json", metavar="FILE", default=str(ROOT / ".bench" / "results.json"))
    ns = ap.parse_args()

    def on_term(signum: int, frame: Any) -> None:
        raise SystemExit(143)  # unwind so every finally kills the children it started

    signal.signal(signal.SIGTERM, on_term)
    figures = measure(ns.quick)
    text = table(figures)
    print(text)
    figures["table"] = text
    out = Path(ns.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(figures, indent=2) + "\n")
    print(f"\nJSON: {out}")


if __name__ == "__main__":
    main()
