"""Per-stage cost of one lockstep 1+3 step, measured in one process with cProfile.

The processes of a lockstep demo (simulator, leader, three followers, ground station recording
pose/ref/truth) are wired to one in-memory bus, which runs the real codec on every message, and
stepped exactly as lockstep does: the simulator publishes step k, every agent answers it, the
station ingests, the simulator applies the commands and advances. Everything but Zenoh's own put
and the processes' wake-ups is in it. cProfile's cumulative time of each stage's functions is
divided by the number of steps (cProfile roughly doubles the cost of small Python functions, so
read the split, and take absolute CPU per step from ``./scripts/bench``).

    .venv/bin/python benchmarks/stage_profile.py [--steps 1500] [--top 25]
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import math
import pstats
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # helpers: the suite's fake clock

from convoy.agents.core.build import RobotConfig  # noqa: E402
from convoy.agents.nodes.agent_base import RobotAgent  # noqa: E402
from convoy.agents.nodes.follower_agent import FollowerAgent  # noqa: E402
from convoy.agents.nodes.leader_agent import LeaderAgent  # noqa: E402
from convoy.agents.nodes.sim_host import SimHost  # noqa: E402
from convoy.agents.runtime.pacing import Lockstep  # noqa: E402
from convoy.agents.runtime.session import AgentContext  # noqa: E402
from convoy.agents.runtime.station import GroundStation  # noqa: E402
from convoy.agents.tools.track import start_poses  # noqa: E402
from convoy.protocol import keys  # noqa: E402
from convoy.protocol.bus import QoS  # noqa: E402
from convoy.protocol.memory import MemoryNetwork  # noqa: E402
from convoy.protocol.messages import Path as PathMsg  # noqa: E402
from convoy.protocol.robot import RobotSpec  # noqa: E402
from convoy.sim.noise import load_profile  # noqa: E402
from helpers import FakeClock  # noqa: E402

FLEET = "prof"

#: stage -> (file fragment, function name) pairs whose cumulative time is the stage's. Nested
#: stages (validation inside decode) are listed under their parent, indented.
STAGES: tuple[tuple[str, tuple[tuple[str, str], ...]], ...] = (
    ("decode (all of it)", (("protocol/codec.py", "decode"),)),
    ("  header check", (("protocol/codec.py", "_header_check"),)),
    ("  generated straight-line decode", (("<convoy.protocol.codec", "fast_decode"),)),
    ("  cross-field checks (__post_init__)", (("protocol/messages.py", "__post_init__"),)),
    (
        "encode (stamp included)",
        (("protocol/codec.py", "encode"), ("protocol/codec.py", "encode_stamped")),
    ),
    ("  generated straight-line encode", (("<convoy.protocol.codec", "fast_encode"),)),
    # stamp() is stamped() with the next seq and the clock: counting stamped covers both.
    ("stamp (header + copy)", (("protocol/bus.py", "stamped"),)),
    ("message construction (dataclass __init__)", (("<string>", "__init__"),)),
    ("estimator", (("agents/core/estimator.py", "update"),)),
    ("leader controller + reference", (("agents/core/logic.py", "on_feedback"),)),
    ("  controller", (("agents/core/controllers.py", "compute"),)),
    ("  trajectory sample", (("agents/core/trajectories.py", "sample"),)),
    ("  follower projection", (("agents/core/follower.py", "compute"),)),
    ("agent handle_feedback", (("agents/nodes/agent_base.py", "handle_feedback"),)),
    (
        "agent status",
        (("agents/runtime/session.py", "update"), ("agents/runtime/session.py", "refresh")),
    ),
    ("sim publish (feedback + truth)", (("agents/nodes/sim_host.py", "publish"),)),
    ("sim physics", (("sim/world.py", "step"),)),
    ("station ingest", (("agents/nodes/ground.py", "_ingest"),)),
    ("logging", (("logging/__init__.py", "info"), ("logging/__init__.py", "debug"))),
)


def build(followers: int = 3) -> tuple[Callable[[], None], GroundStation]:
    net = MemoryNetwork()
    spec = RobotSpec()
    ids = ["L"] + [f"F{i}" for i in range(1, followers + 1)]
    poses = start_poses(followers, 0.30)
    station = GroundStation(net.bus("ground"), FLEET, record_steps=True,
                            streams=("pose", "truth", "ref", "status", "path"))  # fmt: skip
    host = SimHost(
        AgentContext(net.bus("sim"), FLEET, "sim", "sim"),
        list(zip(ids, poses, strict=True)),
        spec,
        load_profile("realistic"),
        lockstep=True,
    )
    agents: list[RobotAgent[Any]] = [
        LeaderAgent(AgentContext(net.bus("L"), FLEET, "leader", "L"),
                    RobotConfig(spec=spec, start=poses[0]), pacing=Lockstep())]  # fmt: skip
    for i in range(1, followers + 1):
        agents.append(
            FollowerAgent(
                AgentContext(net.bus(ids[i]), FLEET, "follower", ids[i]),
                RobotConfig(follows=ids[i - 1], spec=spec, gap=0.30, start=poses[i]),
                pacing=Lockstep(),
            )
        )
    path = PathMsg(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=50,
                   start_theta=math.pi / 2)  # fmt: skip
    station.bus.publish(keys.path_key(FLEET, "L"), path, QoS.COMMAND)
    station.poll()
    agents[0].spin_once()
    wait = host.wait_answers

    def answer() -> None:
        for a in agents:
            a.spin_once()
        station.poll()
        wait()

    host.wait_answers = answer  # type: ignore[method-assign]
    return host.advance, station


@contextlib.contextmanager
def _rig() -> Iterator[Callable[[], None]]:
    """The built rig, warmed up (the path adopted, every robot tracking), on the fake clock: each
    call of what it yields is one lockstep step and 20 ms of that clock."""
    # Simulated wall time: the rig never waits, and staleness checks see a steady 50 Hz.
    with FakeClock().installed() as clock:
        step, _station = build()

        def advance() -> None:
            step()
            clock.advance(20_000_000)

        for _ in range(50):
            advance()
        yield advance


def plain_cost(steps: int) -> float:
    """CPU seconds per lockstep 1+3 step of every process's own work (the rig above, no
    profiler): what convoy adds to zenoh's work in a step, but for the hand-overs between a
    transport's threads and the loops, which the in-memory bus does not have."""
    with _rig() as advance:
        t0 = time.process_time()
        for _ in range(steps):
            advance()
        return (time.process_time() - t0) / steps


def profile(steps: int) -> tuple[pstats.Stats, float]:
    with _rig() as advance:
        t0 = time.perf_counter()
        for _ in range(steps):
            advance()
        plain = (time.perf_counter() - t0) / steps
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(steps):
            advance()
        prof.disable()
    return pstats.Stats(prof), plain


def stage_table(stats: pstats.Stats, steps: int, plain: float) -> str:
    raw: dict[tuple[str, int, str], Any] = stats.stats  # type: ignore[attr-defined]
    total = max(v[3] for v in raw.values())  # the outermost call's cumulative time
    rows = [
        f"{steps} steps of a lockstep 1+3 step in one process: {plain * 1e6:.0f} us per step "
        f"without the profiler, {total / steps * 1e6:.0f} us with it.",
        "",
        "| stage | calls per step | us per step (profiled) | share |",
        "|---|---:|---:|---:|",
    ]
    for name, funcs in STAGES:
        calls = 0
        cum = 0.0
        for (file, _line, func), (cc, _nc, _tt, ct, _callers) in raw.items():
            if any(frag in file.replace("\\", "/") and func == fn for frag, fn in funcs):
                calls += cc
                cum += ct
        per_step = cum / steps * 1e6
        rows.append(
            f"| {name} | {calls / steps:.1f} | {per_step:.0f} | {100 * cum / total:.0f} % |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument(
        "--top", type=int, default=0, help="also print the top N functions by self time"
    )
    ns = ap.parse_args()
    stats, plain = profile(ns.steps)
    print(stage_table(stats, ns.steps, plain))
    if ns.top:
        print()
        stats.sort_stats("tottime").print_stats(ns.top)


if __name__ == "__main__":
    main()
