"""CPU of one robot's decision per feedback: ``LeaderLogic.on_feedback`` and
``FollowerLogic.on_feedback`` (estimator, controller, trajectory sample, trail projection), outside
any middleware.

A seeded in-process convoy (``convoy track``'s loop) is run once to record every feedback each
robot's logic received, with the predecessor pose, freshness and envelope a follower was given.
The leader's and the first follower's sequences are then replayed into fresh logic objects, each
replay timed (best of ``--repeat``), and printed as microseconds per decision. The replay's
decisions are checked against the recorded ones, so a faster logic that decides differently is
reported, not timed.

    .venv/bin/python benchmarks/bench_logic.py [--duration 20] [--repeat 7] [--shape circle]
        [--controller smc] [--noise realistic] [--followers 3] [--dump FILE]
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from convoy.agents.core.build import RobotConfig, build_logic  # noqa: E402
from convoy.agents.core.logic import Decision, FollowerLogic, LeaderLogic  # noqa: E402
from convoy.agents.tools.track import (  # noqa: E402
    RunSetup,
    chain_layout,
    feedback_of,
    robot_configs,
)
from convoy.protocol.messages import EncoderFeedback, Pose  # noqa: E402
from convoy.sim.world import World  # noqa: E402


@dataclass
class Recording:
    run: RunSetup
    configs: list[RobotConfig]
    leader_fbs: list[EncoderFeedback]
    leader_out: list[Decision]
    #: (feedback, predecessor pose, fresh, envelope) of the first follower, in order.
    follower_in: list[tuple[EncoderFeedback, Pose | None, bool, float | None]]
    follower_out: list[Decision]


def record(run: RunSetup) -> Recording:
    """Run the convoy as ``run_track`` does and keep what the leader and F1 were given."""
    layout = chain_layout(run.followers, run.gap, run.topology)
    configs = robot_configs(run)
    n = len(layout)
    world = World(
        run.robot_spec,
        n,
        run.profile(),
        dt=run.sim_dt,
        seed=run.seed,
        poses=np.array([c.start_pose for c in configs]),
    )
    logics = [build_logic(c) for c in configs]
    leader = logics[0]
    assert isinstance(leader, LeaderLogic)
    leader.set_path(run.path())
    followers = [fl for fl in logics[1:] if isinstance(fl, FollowerLogic)]
    index = {rid: i for i, (rid, _, _) in enumerate(layout)}
    rec = Recording(run, configs, [], [], [], [])
    prev: list[Pose | None] = [None] * n
    left, right = np.zeros(n), np.zeros(n)
    for k in range(run.steps):
        fbs = [feedback_of(world, i, k) for i in range(n)]
        decisions = [leader.on_feedback(fbs[0])]
        rec.leader_fbs.append(fbs[0])
        rec.leader_out.append(decisions[0])
        for j, fl in enumerate(followers, start=1):
            pred_i = index[layout[j][1] or "L"]
            fl.envelope = logics[pred_i].envelope
            pred = prev[pred_i]
            d = fl.on_feedback(fbs[j], pred, pred is not None)
            if j == 1:
                rec.follower_in.append((fbs[j], pred, pred is not None, fl.envelope))
                rec.follower_out.append(d)
            decisions.append(d)
        for i, d in enumerate(decisions):
            left[i], right[i] = d.left, d.right
            prev[i] = d.pose
        world.set_commands(left, right)
        world.step(run.substeps)
    return rec


def replay_leader(rec: Recording) -> tuple[float, float, list[Decision]]:
    logic = build_logic(rec.configs[0])
    assert isinstance(logic, LeaderLogic)
    logic.set_path(rec.run.path())
    step = logic.on_feedback
    fbs = rec.leader_fbs
    c0, t0 = time.process_time(), time.perf_counter()
    out = [step(fb) for fb in fbs]
    return time.perf_counter() - t0, time.process_time() - c0, out


def replay_follower(rec: Recording) -> tuple[float, float, list[Decision]]:
    logic = build_logic(rec.configs[1])
    assert isinstance(logic, FollowerLogic)
    step = logic.on_feedback
    inputs = rec.follower_in
    out = []
    c0, t0 = time.process_time(), time.perf_counter()
    for fb, pred, fresh, env in inputs:
        logic.envelope = env
        out.append(step(fb, pred, fresh))
    return time.perf_counter() - t0, time.process_time() - c0, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0, help="sim seconds recorded")
    ap.add_argument("--repeat", type=int, default=7, help="replays per robot; the best is kept")
    ap.add_argument("--shape", default="circle")
    ap.add_argument("--controller", default="smc")
    ap.add_argument("--noise", default="realistic")
    ap.add_argument("--followers", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dump", help="write every recorded decision here (repr), to diff two trees")
    ns = ap.parse_args(argv)
    run = RunSetup(
        shape=ns.shape,
        controller=ns.controller,
        noise=ns.noise,
        followers=max(1, ns.followers),
        duration=ns.duration,
        seed=ns.seed,
    )
    rec = record(run)
    if ns.dump:
        Path(ns.dump).write_text(
            "".join(f"{d!r}\n" for d in (*rec.leader_out, *rec.follower_out)), encoding="utf-8"
        )
    n = len(rec.leader_fbs)
    print(
        f"{run.shape} / {run.controller} / {run.noise}, {n} feedbacks per robot, "
        f"best of {ns.repeat} replays"
    )
    status = 0
    for name, replay, want in (
        ("leader", replay_leader, rec.leader_out),
        ("follower F1", replay_follower, rec.follower_out),
    ):
        best_wall = best_cpu = float("inf")
        for _ in range(ns.repeat):
            wall, cpu, got = replay(rec)
            best_wall, best_cpu = min(best_wall, wall), min(best_cpu, cpu)
        if got != want:
            print(f"  {name}: the replay decided differently from the recording")
            status = 1
        print(
            f"  {name:12s} {1e6 * best_wall / n:7.1f} us per decision (wall), "
            f"{1e6 * best_cpu / n:7.1f} us (process CPU)"
        )
    return status


if __name__ == "__main__":
    raise SystemExit(main())
