"""How many messages a second the ground station records: a feeder puts pose, truth and ref for N
robots at 50 Hz (no agents, no sim) to a real ``convoy ground run --report``.

    .venv/bin/python benchmarks/station_ingest.py                  # 50 robots: 7,500 messages/s
    .venv/bin/python benchmarks/station_ingest.py --robots 10 --duration 5

Prints the steps the station recorded from every robot (its report's ``steps``) against the steps
the feeder sent, and the station's CPU (user+system from ``/proc``) per message over the feed. The
feeder paces itself against the wall clock and says how far behind it ended: on a loaded machine
it can fall behind, and then the rate it reached is what was offered.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import zenoh  # noqa: E402
from bench_agents import _cpu_s, _rss_kib  # noqa: E402
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail  # noqa: E402
from convoy.protocol import keys  # noqa: E402
from convoy.protocol.bus import Stamper  # noqa: E402
from convoy.protocol.codec import encode  # noqa: E402
from convoy.protocol.config import free_port, loopback_peer  # noqa: E402
from convoy.protocol.messages import Pose  # noqa: E402
from convoy.protocol.zenoh_bus import to_zenoh_config  # noqa: E402

DT = 0.02


def _ids(n: int) -> list[str]:
    return ["L", *(f"F{i}" for i in range(1, n))]


def run(robots: int, duration: float) -> dict[str, Any]:
    port = free_port()
    fleet = f"si{os.getpid()}"
    ids = _ids(robots)
    layout = ["--robot", "L"]
    for prev, rid in itertools.pairwise(ids):
        layout += ["--robot", f"{rid}:{prev}:0.3"]
    with tempfile.TemporaryDirectory() as tmp:
        report = os.path.join(tmp, "r.json")
        log = os.path.join(tmp, "station.log")
        argv = convoy_command(["ground", "run", "--fleet", fleet, "--listen",
                               f"tcp/127.0.0.1:{port}", "--report", report, *layout])  # fmt: skip
        proc = spawn_logged(argv, log, cwd=str(ROOT))
        # Encoded ahead (one Stamper per robot, as its agent would stamp): the feeder's own Python
        # would otherwise be the bound at 7,500 messages/s on a shared machine.
        steps = round(duration / DT)
        streams = (keys.pose_key, keys.truth_key, keys.ref_key)
        stampers = {rid: Stamper(rid, 1) for rid in ids}

        def frame(rid: str, k: int) -> bytes:
            t = k * DT
            pose = Pose(x=0.1 * t, y=0.0, theta=0.0, v=0.1, w=0.0, arc_length=0.1 * t,
                        robot_time=t, step=k)  # fmt: skip
            return encode(stampers[rid].stamp(pose))

        frames = [[frame(rid, k) for rid in ids for _ in streams] for k in range(steps)]
        try:
            with zenoh.open(to_zenoh_config(loopback_peer(None, [port]))) as session:
                # Reliable and blocking: best-effort puts in bursts from one process are partly
                # dropped at its own transmit queue on a loaded machine, a loss that is the
                # feeder's, not the station's.
                pubs = [
                    session.declare_publisher(
                        make(fleet, rid), reliability=zenoh.Reliability.RELIABLE,
                        congestion_control=zenoh.CongestionControl.BLOCK, express=True,
                    )
                    for rid in ids
                    for make in streams
                ]  # fmt: skip
                # The station declares its token after its subscriptions.
                give_up = time.monotonic() + 60
                token = keys.alive_key(fleet, "ground", "ground")
                while not list(session.liveliness().get(token, timeout=1.0)):
                    if time.monotonic() > give_up or proc.poll() is not None:
                        raise RuntimeError("the station did not come up")
                    time.sleep(0.1)  # polling: the station is still starting
                time.sleep(0.5)  # its subscriptions' declarations reach the feeder's routing
                cpu0 = _cpu_s(proc.pid)
                t0 = time.monotonic()
                for k, row in enumerate(frames):
                    for pub, payload in zip(pubs, row, strict=True):
                        pub.put(payload)
                    lag = t0 + (k + 1) * DT - time.monotonic()
                    if lag > 0:
                        time.sleep(lag)
                wall = time.monotonic() - t0
                # A station short of CPU lags, its backlog queued in zenoh: stop it only once it
                # has gone quiet (under a tenth of a core for half a second), or after 30 s.
                quiet_by = time.monotonic() + 30
                last = _cpu_s(proc.pid)
                while time.monotonic() < quiet_by:
                    time.sleep(0.5)  # sampling interval of the station's CPU
                    now = _cpu_s(proc.pid)
                    if now - last < 0.05:
                        break
                    last = now
                cpu = _cpu_s(proc.pid) - cpu0
            peak_kib = _rss_kib(proc.pid, "VmHWM")  # what recording the run cost
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=60)
        finally:
            stop_groups([[proc]], grace=10.0)
        if proc.returncode != 0:
            raise RuntimeError(f"station failed ({proc.returncode}):\n{tail(log)}")
        with open(report) as fh:
            rep: dict[str, Any] = json.load(fh)
    msgs = steps * len(ids) * 3
    return {
        "robots": robots,
        "steps_sent": steps,
        "steps_recorded": rep["steps"],
        "recorded": rep["steps"] / steps,
        "offered_msgs_per_s": msgs / wall,
        "feeder_behind_s": wall - steps * DT,
        "station_cpu_s": cpu,
        "station_us_per_msg": 1e6 * cpu / msgs,
        "station_core_share": cpu / wall,
        "station_peak_rss_mib": peak_kib / 1024,
        "rejected": rep.get("ground_rejected", {}),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=50)
    ap.add_argument("--duration", type=float, default=10.0, help="s of feed")
    ap.add_argument("--json", action="store_true")
    ns = ap.parse_args()
    r = run(ns.robots, ns.duration)
    if ns.json:
        print(json.dumps(r, indent=2))
        return
    print(f"{r['robots']} robots x 3 streams at 50 Hz: {r['offered_msgs_per_s']:.0f} messages/s "
          f"offered (feeder {r['feeder_behind_s']:.2f} s behind)\n"
          f"station recorded {r['steps_recorded']} of {r['steps_sent']} steps "
          f"({100 * r['recorded']:.1f} %), {r['station_us_per_msg']:.1f} us of CPU per message, "
          f"{100 * r['station_core_share']:.0f} % of a core, peak RSS "
          f"{r['station_peak_rss_mib']:.0f} MiB")  # fmt: skip


if __name__ == "__main__":
    main()
