"""Where a lockstep step's CPU goes: py-spy samples of every process of a lockstep ``convoy demo``
(1 leader + 3 followers, one process each), taken after start-up, folded into stages per process.

    .venv/bin/python benchmarks/profile_lockstep.py               # Markdown table on stdout
    .venv/bin/python benchmarks/profile_lockstep.py --raw out.txt # keep py-spy's folded stacks

Each sample is attributed to the innermost frame that names a stage (numpy and other library frames
count for the convoy code that called them), so "estimator" includes the numpy the estimator calls.
Each process's CPU seconds over the window come from ``/proc``; the split inside a process from
the samples (``all`` weighs each process by its CPU). The CPU per step is ``./scripts/bench``'s.
py-spy is not a project dependency (``.venv/bin/pip install py-spy``); it needs ptrace rights
(root, or ``kernel.yama.ptrace_scope = 0``).
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail

ROOT = Path(__file__).resolve().parents[1]

#: (stage, file fragment, function regex): the first rule matching a frame, walking from the
#: innermost frame outwards, names the sample's stage. Order matters only within one frame.
RULES: tuple[tuple[str, str, str], ...] = (
    ("validation", "protocol/codec.py", r"_header$|_body|_explain|_entries|_to_wire"),
    ("validation", "protocol/messages.py", r"__post_init__|_finite"),
    ("dataclass construction", "protocol/codec.py", r"with_header"),
    ("dataclass construction", "<string>", r"__init__"),
    ("dataclass construction", "dataclasses.py", r"replace|__init__"),
    ("decode", "protocol/codec.py", r"^decode$"),
    ("decode", "msgpack/", r"unpackb"),
    ("encode", "protocol/codec.py", r"^encode$"),
    ("encode", "msgpack/", r"packb"),
    ("stamp", "protocol/bus.py", r"Stamper"),
    ("put (zenoh)", "protocol/zenoh_bus.py", r"_ZenohPublisher\.put"),
    ("receive hand-over", "protocol/zenoh_bus.py", r"on_sample"),
    ("receive hand-over", "protocol/bus.py", r"deliver|drain|SubscriptionState|AliveSet"),
    ("estimator", "agents/core/estimator.py", r"."),
    ("controller", "agents/core/controllers.py", r"."),
    ("follower projection", "agents/core/follower.py", r"."),
    ("trajectory", "agents/core/trajectories.py", r"."),
    ("robot logic", "agents/core/logic.py", r"."),
    ("status", "agents/runtime/session.py", r"StatusPublisher|AgentLatches"),
    ("logging", "logging/", r"."),
    ("station ingest", "agents/nodes/ground.py", r"_ingest|poll|_serve|_last_pose"),
    ("station report", "agents/nodes/ground.py", r"report"),
    ("station report", "agents/core/metrics.py", r"."),
    ("dashboard", "agents/nodes/dashboard.py", r"."),
    ("physics", "sim/", r"."),
    ("sim loop", "agents/nodes/sim_host.py", r"."),
    ("agent loop", "agents/nodes/agent_base.py", r"."),
    ("agent loop", "agents/nodes/leader_agent.py", r"."),
    ("agent loop", "agents/nodes/follower_agent.py", r"."),
    ("agent loop", "agents/runtime/pacing.py", r"."),
    ("agent loop", "agents/nodes/executor.py", r"."),
    ("demo supervisor", "agents/tools/demo.py", r"."),
    ("wake-up wait", "threading.py", r"."),
    ("start-up/imports", "importlib", r"."),
)
STAGES = (*tuple(dict.fromkeys(s for s, _, _ in RULES)), "other")
_FRAME = re.compile(r"^(?P<func>.*) \((?P<file>[^()]*?)(:\d+)?\)$")


def stage_of(frames: list[str]) -> str:
    for frame in reversed(frames):
        m = _FRAME.match(frame)
        if m is None:
            continue
        func, file = m["func"], m["file"]
        for stage, fragment, pattern in RULES:
            if fragment in file and re.search(pattern, func):
                return stage
    return "other"


def role_of(process_frame: str) -> str:
    """A robot's agent by its id (``--id`` wherever the demo puts it); any other by command."""
    m = re.search(r"cli (\w+)", process_frame)
    if m is None:
        return "demo"
    rid = re.search(r" --id (\w+)", process_frame)
    return rid[1] if rid is not None and m[1] in ("leader", "follower") else m[1]


def fold(raw: str) -> dict[str, collections.Counter[str]]:
    """py-spy's raw (folded) output -> samples per stage per process role."""
    out: dict[str, collections.Counter[str]] = collections.defaultdict(collections.Counter)
    for line in raw.splitlines():
        stack, _, count = line.rpartition(" ")
        if not stack or not count.isdigit():
            continue
        frames = stack.split(";")
        procs = [f for f in frames if f.startswith("process ")]
        role = role_of(procs[-1]) if procs else "demo"
        code = [f for f in frames if not f.startswith("process ")]
        if not code:
            continue  # a thread with no Python frame (zenoh's own, or idle)
        out[role][stage_of(code)] += int(count)
    return out


def _children(pid: int) -> list[int]:
    kids = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            with (
                contextlib.suppress(OSError, ValueError, IndexError),
                open(f"/proc/{d}/stat") as fh,
            ):
                if int(fh.read().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(d))
    return kids


def _cpu_s(pid: int) -> float:
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open(f"/proc/{pid}/stat") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    return 0.0


def _role(pid: int) -> str:
    with contextlib.suppress(OSError), open(f"/proc/{pid}/cmdline", "rb") as fh:
        return role_of(fh.read().replace(b"\0", b" ").decode(errors="replace"))
    return "?"


def profile(window: float, rate: int, raw_path: str | None) -> str:
    pyspy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not os.path.exists(pyspy):
        raise SystemExit("py-spy not found: pip install py-spy")
    with tempfile.TemporaryDirectory() as tmp:
        duration = 600.0  # simulated s: 50 s of wall at 12x, far more than needed; cut short below
        cmd = convoy_command(["demo", "--lockstep", "--followers",
               "3", "--duration", f"{duration:g}", "--seed", "0", "--quiet", "--fleet",
               f"prof{os.getpid()}", "--log-dir", f"{tmp}/logs",
               "--report", f"{tmp}/r.json"])  # fmt: skip
        demo_log = f"{tmp}/demo.log"
        demo = spawn_logged(cmd, demo_log, cwd=str(ROOT))
        try:
            # Start-up is over when the simulator runs: its CPU time grows by itself.
            give_up = time.monotonic() + 120
            sim = None
            while sim is None and time.monotonic() < give_up and demo.poll() is None:
                sim = next((c for c in _children(demo.pid) if _role(c) == "sim"), None)
                time.sleep(0.2)  # polling /proc for the child (not synchronisation)
            if sim is None:
                raise SystemExit(f"the demo's simulator never started:\n{tail(demo_log)}")
            time.sleep(3.0)  # the simulator waits for its agents, then runs: skip that
            kids = {c: _role(c) for c in _children(demo.pid)}
            cpu0 = {c: _cpu_s(c) for c in kids}
            t0 = time.monotonic()
            out = f"{tmp}/raw.txt"
            subprocess.run(
                [pyspy, "record", "--pid", str(demo.pid), "--subprocesses", "--nonblocking",
                 "-r", str(rate), "--duration", f"{window:g}", "-f", "raw", "-o", out],
                check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            )  # fmt: skip
            wall = time.monotonic() - t0
            cpu = {kids[c]: _cpu_s(c) - cpu0[c] for c in kids}
            raw = Path(out).read_text()
            if raw_path:
                Path(raw_path).write_text(raw)
        finally:
            stop_groups([[demo]], grace=20.0)
    return table(fold(raw), cpu, wall)


def table(
    folded: dict[str, collections.Counter[str]],
    cpu: dict[str, float],
    wall: float,
) -> str:
    roles = [r for r in ("sim", "L", "F1", "F2", "F3", "ground", "demo") if r in folded or r in cpu]
    lines = [
        f"CPU seconds per process over a {wall:.1f} s window (from /proc): "
        + ", ".join(f"{r} {cpu.get(r, 0.0):.2f}" for r in roles),
        "",
        "| stage | " + " | ".join(roles) + " | all |",
        "|---" * (len(roles) + 2) + "|",
    ]
    shares = {r: sum(folded[r].values()) for r in roles}
    total_cpu = sum(cpu.get(r, 0.0) for r in roles)
    for stage in STAGES:
        cells = []
        all_s = 0.0
        for r in roles:
            n = folded[r][stage]
            s = cpu.get(r, 0.0) * n / shares[r] if shares[r] else 0.0
            all_s += s
            cells.append(f"{100 * n / shares[r]:.0f} %" if shares[r] and n else "")
        if any(cells):
            share = f"{100 * all_s / total_cpu:.0f} %" if total_cpu else ""
            lines.append(f"| {stage} | " + " | ".join(cells) + f" | {share} |")
    lines.append(
        "| samples | " + " | ".join(str(shares[r]) for r in roles) + f" | {sum(shares.values())} |"
    )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--window", type=float, default=8.0, help="s of sampling (default 8)")
    ap.add_argument("--rate", type=int, default=50, help="samples/s per process (default 50)")
    ap.add_argument("--raw", metavar="FILE", help="also write py-spy's folded stacks here")
    ns = ap.parse_args()
    print(profile(ns.window, ns.rate, ns.raw))


if __name__ == "__main__":
    main()
