"""What one pass of ``convoy agents`` costs per hosted robot, without zenoh or a busy machine.

The real-time row "50 robots in one ``convoy agents`` process" needs the host's main thread to
decide 2,500 robot-steps a second beside the simulator and the station on two cores. Its figure
moves 2x with the host's load; this one does not: the hosted agents, on one
:class:`~convoy.agents.nodes.multi_agent.SharedBus` over the in-memory bus (which still encodes
and decodes every message), answer a simulator stepped on a fake 50 Hz clock, each pass corked as
the host corks it, and only the passes' thread CPU is counted. (The in-memory bus decodes on the
sender's thread, so the simulator's decode of the commands, about 8 us a robot, is in it.)

    .venv/bin/python benchmarks/bench_host.py                   # 50 robots, 500 steps
    .venv/bin/python benchmarks/bench_host.py --robots 20 --profile 25

``--profile N`` prints the N functions with the most own time (cProfile: it slows small
functions, so read the split there and the CPU figure without it).
"""

from __future__ import annotations

import argparse
import cProfile
import json
import math
import pstats
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # helpers: the suite's fake clock

from convoy.agents.core.build import RobotConfig  # noqa: E402
from convoy.agents.nodes.multi_agent import SharedBus  # noqa: E402
from convoy.agents.nodes.robot_agent import make_agent  # noqa: E402
from convoy.agents.nodes.sim_host import SimHost  # noqa: E402
from convoy.agents.runtime.session import AgentContext  # noqa: E402
from convoy.agents.tools.track import start_poses  # noqa: E402
from convoy.protocol import keys  # noqa: E402
from convoy.protocol.bus import CorkedPass, QoS  # noqa: E402
from convoy.protocol.memory import MemoryNetwork  # noqa: E402
from convoy.protocol.messages import Path as PathMsg  # noqa: E402
from convoy.protocol.robot import RobotSpec  # noqa: E402
from convoy.sim.noise import load_profile  # noqa: E402
from helpers import FakeClock  # noqa: E402

FLEET = "host"
PERIOD_NS = 20_000_000


def run(robots: int, steps: int, profile: int = 0, warmup: int = 100) -> dict[str, Any]:
    with FakeClock().installed() as clock:
        net = MemoryNetwork()
        spec = RobotSpec()
        ids = ["L"] + [f"F{i}" for i in range(1, robots)]
        poses = start_poses(robots - 1, 0.30)
        station = net.bus("ground")  # sends the path; subscribes to nothing (no decode here)
        host = SimHost(
            AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
            list(zip(ids, poses, strict=True)),
            spec,
            load_profile("realistic"),
            seed=1,
        )
        bus = SharedBus(net.bus("agents"), FLEET, frozenset(ids))
        agents = []
        for i, rid in enumerate(ids):
            bus.owner = i
            config = RobotConfig(
                follows=None if i == 0 else ids[i - 1], spec=spec, gap=0.30, start=poses[i]
            )
            role = "leader" if i == 0 else "follower"
            agents.append(make_agent(AgentContext(bus, FLEET, role, rid), config))
        path = PathMsg(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=50,
                       start_theta=math.pi / 2)  # fmt: skip
        station.publish(keys.path_key(FLEET, "L"), path, QoS.COMMAND)

        def step() -> float:
            host.advance()
            t0 = time.thread_time()
            bus.pump()
            with CorkedPass(bus) as held:
                for a in agents:
                    a.spin_once()
                    held.tick()
            used = time.thread_time() - t0
            clock.advance(PERIOD_NS)
            return used

        for _ in range(warmup):  # warm-up: the path adopted, every robot tracking
            step()
        prof = cProfile.Profile() if profile else None
        if prof is not None:
            prof.enable()
        cpu = sum(step() for _ in range(steps))
        if prof is not None:
            prof.disable()
            pstats.Stats(prof).sort_stats("tottime").print_stats(profile)
        states = sorted({a.status.state for a in agents})
    per = cpu / (robots * steps)
    return {
        "robots": robots,
        "steps": steps,
        "states": states,
        "cpu_ms_per_robot_step": 1e3 * per,
        "robot_steps_per_core_s": 1.0 / per,
        "robots_at_50hz_per_core": 1.0 / per / 50.0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=50)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--profile", type=int, default=0, metavar="N")
    ap.add_argument("--warmup", type=int, default=100, help="steps before the measured ones")
    args = ap.parse_args()
    if args.robots < 1 or args.steps < 1:
        ap.error("--robots and --steps must be at least 1")
    print(json.dumps(run(args.robots, args.steps, args.profile, args.warmup)))


if __name__ == "__main__":
    main()
