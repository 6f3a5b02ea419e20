"""A convoy across hosts: four "machines" in network namespaces, one chain that crosses them.

Each host is a network namespace joined to a base namespace by its own veth link (the lab of
tests/integration/netns.py). The base runs the fleet's router and the ground station; every host
runs a router of its own connected to the base's, a ``convoy sim`` hosting that host's robots and
one or more ``convoy agents`` processes for them, all clients of the host's router, as on real
machines (deploy/README.md). The chain is contiguous per host: host 1 has L, F1..., and host 2's
first robot follows host 1's last, and so on, so every host boundary is a chain link that crosses
two veth links and three routers.

Delivery is what the benchmark suite counts: the station's report ``steps`` (the control steps
for which it recorded every robot's truth and pose) against the run's ``duration / control-dt``.

    .venv/bin/python benchmarks/scale_hosts.py                       # 4 hosts x 10 robots, 20 Hz
    .venv/bin/python benchmarks/scale_hosts.py --partition           # ... then a partition run
    .venv/bin/python benchmarks/scale_hosts.py --control-dt 0.02 --search 4x2,4x3,4x4,4x6/2
    .venv/bin/python benchmarks/scale_hosts.py --hosts 4 --per-host 2 --duration 15 --partition \
        --nice -10 --json out.json                                   # the suite's short version

``--search`` takes configurations ``HOSTSxROBOTS[/AGENTS]`` (robots per host, agents processes
per host), runs each once in the order given, and stops at the first size (total robots) that no
split of it carries at >= 99 % delivered. Needs root (``ip netns``) and iptables.

The sims start behind a gate, once every one has imported what it runs, at phases spread over
one control period (``--in-phase``: one instant); ``--nice N`` runs the fleet at niceness N.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

ROOT = FsPath(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "integration"))

from agent_helpers import Procs, pose_arg, wait_until  # noqa: E402
from convoy.agents.tools.demo import host_groups  # noqa: E402
from convoy.agents.tools.track import chain_layout, start_poses  # noqa: E402
from convoy.protocol import keys  # noqa: E402
from convoy.protocol.bus import QoS, Received, Subscription  # noqa: E402
from convoy.protocol.config import ZenohConfig  # noqa: E402
from convoy.protocol.errors import BusError  # noqa: E402
from convoy.protocol.messages import Path, Pose, Resume, Status  # noqa: E402
from convoy.protocol.zenoh_bus import ZenohBus, open_bus  # noqa: E402
from netns import Lab, unavailable_reason  # noqa: E402

CLIENT = str(ROOT / "deploy" / "zenoh" / "client.json5")
ROUTER = str(ROOT / "deploy" / "zenoh" / "router.json5")
ROBOT_ROUTER = str(ROOT / "deploy" / "zenoh" / "robot-router.json5")
BASE_LISTEN = "tcp/0.0.0.0:7447"
ON_BOARD = "tcp/127.0.0.1:7448"  # each host router's loopback listener (robot-router.json5)
GAP = 0.30
#: s the cut lasts: past the agents' --rearm-after (2 s), so the held robots latch their holds
#: and wait for an operator's resume, and short of the host router's link lease (5 s).
CUT = 3.0
PASS = 0.99
NS = 1_000_000_000


@dataclass(frozen=True)
class Split:
    """How a convoy is spread: ``hosts`` namespaces, ``per_host`` robots on each, in ``agents``
    ``convoy agents`` processes per host."""

    hosts: int
    per_host: int
    agents: int = 1

    @property
    def robots(self) -> int:
        return self.hosts * self.per_host

    def label(self) -> str:
        return f"{self.hosts}x{self.per_host}/{self.agents}"

    @staticmethod
    def parse(text: str) -> Split:
        try:
            shape, _, agents = text.partition("/")
            hosts, per_host = (int(v) for v in shape.split("x"))
            split = Split(hosts, per_host, int(agents) if agents else 1)
        except ValueError:
            raise ValueError(f"--search: {text!r} is not HOSTSxROBOTS[/AGENTS]") from None
        split.check()
        return split

    def check(self) -> None:
        if (
            not 1 <= self.hosts <= 16
            or not 1 <= self.per_host <= 200
            or not 1 <= self.agents <= self.per_host
        ):
            raise ValueError(
                f"{self.label()}: want 1-16 hosts, 1-200 robots per host and 1 to that many "
                "agents processes per host"
            )


def _cpu_s(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            f = fh.read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _machine() -> tuple[float, float]:
    """(busy, total) CPU seconds of the whole machine so far, every engineer's work included."""
    with open("/proc/stat") as fh:
        vals = [int(v) for v in fh.readline().split()[1:]]
    tck = os.sysconf("SC_CLK_TCK")
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0)
    return (sum(vals) - idle) / tck, sum(vals) / tck


def _loadavg() -> float:
    with open("/proc/loadavg") as fh:
        return float(fh.read().split()[0])


class Observer:
    """The operator's session in this (the host's) namespace, a client of the base router over
    its Unix socket: every status and liveliness token of the fleet, and the truth and pose of a
    few robots only (a host's first and last), so watching adds little to the load it measures."""

    def __init__(self, fleet: str, endpoint: str, truth_of: list[str]) -> None:
        self.fleet = fleet
        give_up = time.monotonic() + 30.0
        while True:
            try:
                self.bus: ZenohBus = open_bus(
                    ZenohConfig(mode="client", connect=(endpoint,)), source="scale-observer"
                )
                break
            except BusError:
                if time.monotonic() > give_up:
                    raise
                time.sleep(0.1)  # polling for the router's listener, not synchronising data
        self.status_sub: Subscription[Status] = self.bus.subscribe(
            keys.status_key(fleet, keys.ANY), Status, mode="queue", maxlen=500_000
        )
        self.truth_subs: dict[str, Subscription[Pose]] = {
            rid: self.bus.subscribe(keys.truth_key(fleet, rid), Pose, mode="queue", maxlen=100_000)
            for rid in truth_of
        }
        self.pose_subs: dict[str, Subscription[Pose]] = {
            rid: self.bus.subscribe(keys.pose_key(fleet, rid), Pose, mode="queue", maxlen=100_000)
            for rid in truth_of
        }
        self.alive = self.bus.watch_alive(keys.alive_key(fleet, keys.ANY, keys.ANY))
        self.status: dict[str, list[Received[Status]]] = defaultdict(list)
        self.truth: dict[str, list[Received[Pose]]] = defaultdict(list)
        self.pose: dict[str, list[Received[Pose]]] = defaultdict(list)

    def poll(self) -> None:
        for rec in self.status_sub.drain():
            self.status[keys.parse_key(rec.key).robot or "?"].append(rec)
        for rid, sub in self.truth_subs.items():
            self.truth[rid] += sub.drain()
        for rid, sub in self.pose_subs.items():
            self.pose[rid] += sub.drain()

    def wait(self, pred: Any, timeout: float, what: str, procs: Procs | None = None) -> float:
        def check() -> bool:
            self.poll()
            if procs is not None:
                procs.check_running()
            return bool(pred())

        return wait_until(check, timeout, what, poll=0.05)

    def alive_ids(self) -> set[str]:
        out = set()
        for k in self.alive.alive():
            p = keys.parse_key(k)
            if p.robot:
                out.add(p.robot)
        return out

    def since(self, rid: str, ns: int) -> list[Status]:
        return [r.message for r in self.status.get(rid, []) if r.recv_ns >= ns]

    def tracking_since(self, rid: str, ns: int) -> bool:
        s = self.since(rid, ns)
        return bool(s) and s[-1].state == "tracking"

    def moving_since(self, rid: str, ns: int, speed: float = 0.02) -> bool:
        return any(r.message.v > speed for r in self.truth.get(rid, []) if r.recv_ns >= ns)

    def latches(self, rid: str) -> tuple[int, ...]:
        s = self.status.get(rid)
        return s[-1].message.latches if s else ()

    def send_path(self, leader: str, path: Path, procs: Procs) -> None:
        """Send until acknowledged (a put made before the leader's subscription reached the
        router finds no route), as ``convoy ground path`` does."""
        sent = [0.0]

        def acked() -> bool:
            if any(r.message.path_id == path.path_id for r in self.status.get(leader, [])):
                return True
            if time.monotonic() - sent[0] > 0.5:
                self.bus.publish(keys.path_key(self.fleet, leader), path, QoS.COMMAND)
                sent[0] = time.monotonic()
            return False

        self.wait(acked, 30.0, f"{leader} to acknowledge the path", procs)

    def resume(self, ids: list[str]) -> tuple[int, ...]:
        """What ``convoy ground resume`` does: one Resume naming every latch the robots report."""
        latches = tuple(sorted({i for r in ids for i in self.latches(r)}))
        self.bus.publish(keys.estop_key(self.fleet), Resume(clears=latches), QoS.COMMAND)
        return latches

    def close(self) -> None:
        self.bus.close()


@dataclass
class Fleet:
    """One fleet on the lab: its processes, its chain and which host holds which robots."""

    lab: Lab
    split: Split
    control_dt: float
    out: FsPath
    name: str
    #: niceness of every process of the fleet (negative: ahead of the machine's other work)
    nice: int = 0
    #: whether the hosts' sims step at phases spread over one control period
    spread: bool = True
    procs: Procs = field(init=False)
    ids: list[str] = field(init=False)
    by_host: list[list[str]] = field(init=False)
    args: list[str] = field(init=False)

    def __post_init__(self) -> None:
        (self.out / self.name).mkdir(parents=True)
        self.procs = Procs(self.out / self.name)
        layout = chain_layout(self.split.robots - 1, GAP, "predecessor")
        poses = start_poses(self.split.robots - 1, GAP)
        self.ids = [rid for rid, _, _ in layout]
        self.robot_args = [
            f"{rid if follows is None else f'{rid}:{follows}:{gap!r}'}@{pose_arg(pose)}"
            for (rid, follows, gap), pose in zip(layout, poses, strict=True)
        ]
        self.sim_args = [f"{rid}@{pose_arg(p)}" for rid, p in zip(self.ids, poses, strict=True)]
        self.station_args = [
            rid if follows is None else f"{rid}:{follows}:{gap!r}" for rid, follows, gap in layout
        ]
        self.groups = host_groups(self.split.robots, self.split.hosts)
        self.by_host = [[self.ids[i] for i in g] for g in self.groups]

    def conn(self) -> list[str]:
        return ["--fleet", self.name, "-m", "client", "-e", ON_BOARD, "-c", CLIENT]

    def start(self, sim_duration: float, observer: Observer, laps: int) -> None:
        """The station, every agents process, the path (``laps`` times round a circle of 1 m
        radius at 0.2 m/s: 31.4 s a lap) acknowledged; then every host's sim. The path is only
        as long as the run needs: a far longer one stalled the leader's agents process when the
        sims started, costing its robots steps that say nothing of the hosts (docs/scale.md)."""
        station = ["ground", "run", "--fleet", self.name, "--report", str(self.report)]
        for r in self.station_args:
            station += ["--robot", r]
        base_conn = ["-m", "client", "-e", "tcp/127.0.0.1:7447", "-c", CLIENT]
        self.procs.spawn(
            "station", *station, *base_conn, wrap=_nice(self.nice, self.lab.base_prefix())
        )
        for h, group in enumerate(self.groups):
            host = self.lab.hosts[f"h{h + 1}"]
            for a, chunk in enumerate(host_groups(len(group), self.split.agents)):
                robots: list[str] = []
                for i in chunk:
                    robots += ["--robot", self.robot_args[group[i]]]
                self.procs.spawn(
                    f"agents-h{h + 1}-{a + 1}",
                    *("agents", "--id", f"agents-h{h + 1}-{a + 1}", *robots, *self.conn()),
                    wrap=_nice(self.nice, host.exec_prefix()),
                )
        want = {*self.ids, "ground"}
        observer.wait(lambda: want <= observer.alive_ids(), 120.0, "every agent alive", self.procs)
        path = Path(
            path_id=1, shape="circle", size=1.0, speed=0.2, start_x=0.0, start_y=0.0,
            start_theta=math.pi / 2, repetitions=laps,
        )  # fmt: skip
        observer.send_path("L", path, self.procs)
        # The sims start together: each imports what it runs, then waits for one go file. Four
        # machines would each import on their own cores; here the imports of the later sims
        # would otherwise starve the robots of the earlier ones, already stepping.
        go = self.out / self.name / "go"
        for h, group in enumerate(self.groups):
            host = self.lab.hosts[f"h{h + 1}"]
            sim = ["sim", "--id", f"sim-h{h + 1}", "--seed", str(h + 1)]
            sim += ["--control-dt", repr(self.control_dt), "--duration", repr(sim_duration)]
            for i in group:
                sim += ["--robot", self.sim_args[i]]
            # Four machines' sims step at unrelated phases: spread them over one period, or
            # every host's processes would wake in the same instant on the shared cores.
            phase = repr(h * self.control_dt / self.split.hosts if self.spread else 0.0)
            gate = [sys.executable, str(FsPath(__file__).resolve()), "--child-sim", str(go), phase]
            self.procs.spawn(
                f"sim-h{h + 1}",
                *sim,
                *self.conn(),
                wrap=_nice(self.nice, [*host.exec_prefix(), *gate]),
            )
        ready = [
            FsPath(f"{go}.ready.{p.pid}") for n, p in self.procs.procs.items() if n in self.sims()
        ]
        observer.wait(
            lambda: all(r.exists() for r in ready), 120.0, "every sim imported", self.procs
        )
        go.touch()

    @property
    def report(self) -> FsPath:
        return self.out / self.name / "report.json"

    def sims(self) -> list[str]:
        return [f"sim-h{h + 1}" for h in range(self.split.hosts)]

    def cpu(self, routers: Procs) -> dict[str, float]:
        """CPU s so far of each of this fleet's processes and of the lab's routers."""
        mine = {name: _cpu_s(p.pid) for name, p in self.procs.procs.items()}
        return mine | {name: _cpu_s(p.pid) for name, p in routers.procs.items()}

    def stop_station(self) -> dict[str, Any]:
        station = self.procs.procs["station"]
        os.killpg(station.pid, signal.SIGTERM)
        station.wait(timeout=60)
        rep: dict[str, Any] = json.loads(self.report.read_text())
        return rep


def child_sim(go: str, phase: float, argv: list[str]) -> int:
    """A sim held at its start: ``argv`` is the ``convoy sim`` command line; import what it
    runs, say so, wait for ``go`` to exist, then run it ``phase`` s later."""
    import convoy.agents.nodes.sim_host  # noqa: F401
    import numpy  # noqa: F401
    import zenoh  # noqa: F401
    from convoy.agents.cli.main import main as convoy_main
    from convoy.protocol import zenoh_bus  # noqa: F401

    FsPath(f"{go}.ready.{os.getpid()}").touch()
    give_up = time.monotonic() + 300.0
    while not os.path.exists(go):
        if time.monotonic() > give_up:
            return 3
        time.sleep(0.002)  # the start gate's poll, a start instant shared by every sim
    time.sleep(phase)  # this host's offset in the control period, not a synchronisation
    return convoy_main(argv[argv.index("convoy.agents.cli") + 1 :])


def _nice(nice: int, prefix: list[str]) -> list[str]:
    return ["nice", "-n", str(nice), *prefix] if nice else prefix


def start_lab(hosts: int, out: FsPath, nice: int = 0) -> tuple[Lab, Procs]:
    """The namespaces and their routers (the base's and each host's), shared by every run."""
    lab = Lab()
    procs = Procs(out)
    try:
        base = ["router", "-c", ROUTER, "-l", BASE_LISTEN, "-l", lab.router_socket]
        procs.spawn("router-base", *base, wrap=_nice(nice, lab.base_prefix()))
        for h in range(hosts):
            host = lab.add_host(f"h{h + 1}")
            # Its Unix socket is only a readiness probe: the namespace's loopback is not
            # reachable from here; the host's own processes use the loopback listener.
            sock = f"unixsock-stream/{lab.sockdir / f'h{h + 1}.sock'}"
            procs.spawn(
                f"router-h{h + 1}",
                *("router", "-c", ROBOT_ROUTER, "-e", f"tcp/{host.base_addr}:7447"),
                *("-l", ON_BOARD, "-l", sock),
                wrap=_nice(nice, host.exec_prefix()),
            )
        for endpoint in [lab.router_socket] + [
            f"unixsock-stream/{lab.sockdir / f'h{h + 1}.sock'}" for h in range(hosts)
        ]:
            Observer("probe", endpoint, []).close()
    except BaseException:
        procs.close()
        lab.close()
        raise
    return lab, procs


def _delivery(
    lab: Lab,
    routers: Procs,
    split: Split,
    control_dt: float,
    duration: float,
    out: FsPath,
    name: str,
    nice: int = 0,
    spread: bool = True,
) -> dict[str, Any]:
    """One clean run of ``duration`` simulated s: the station's steps against the run's, every
    robot's state near the end, and the CPU each process used while the sims ran."""
    fleet = Fleet(lab, split, control_dt, out, name, nice, spread)
    tail = [rid for g in fleet.by_host for rid in (g[0], g[-1])]
    observer = Observer(name, lab.router_socket, sorted(set(tail)))
    try:
        fleet.start(duration, observer, laps=2 + math.ceil(duration / 31.4))
        cpu0, (busy0, total0), wall0 = fleet.cpu(routers), _machine(), time.monotonic()
        load0 = _loadavg()
        sims = [fleet.procs.procs[s] for s in fleet.sims()]
        cpu1: dict[str, float] = {}
        last: dict[str, float] = {}

        def sims_done() -> bool:
            # Each process's CPU as last seen (a sim's is gone with it), frozen at the first
            # sim's exit: after it the others only wait.
            if not cpu1:
                last.update({k: v for k, v in fleet.cpu(routers).items() if v > 0})
                if any(p.poll() is not None for p in sims):
                    cpu1.update(last)
            return all(p.poll() is not None for p in sims)

        observer.wait(sims_done, duration * 4 + 60, "every sim's run")
        wall = time.monotonic() - wall0
        busy1, total1 = _machine()
        load1 = _loadavg()
        for s in fleet.sims():
            code = fleet.procs.procs[s].returncode
            if code != 0:
                raise RuntimeError(f"{s} exited with {code}:\n{fleet.procs.log(s)}")
        report = fleet.stop_station()
        observer.poll()
        # Each robot's last state reported while its sim still ran (the statuses after it say
        # holding: feedback stopped).
        end: dict[str, str] = {}
        for rid in fleet.ids:
            late = [r.message for r in observer.status.get(rid, [])]
            late = [s for s in late if 0 < s.robot_time <= duration - 0.5]
            end[rid] = late[-1].state if late else "none"
        superseded = sum(
            dict(observer.status[rid][-1].message.rejected).get("superseded_feedback", 0)
            for rid in fleet.ids
            if observer.status.get(rid)
        )
        # Where a step went missing: this observer's own count of the watched robots' truth
        # (the sim published it) and pose (the agent answered it).
        seen = {
            f"{stream} {rid}": sorted({t.message.step for t in got.get(rid, [])})
            for stream, got in (("truth", observer.truth), ("pose", observer.pose))
            for rid in sorted(set(tail))
        }
    finally:
        observer.close()
        fleet.procs.close()
    want = round(duration / control_dt)
    steps = int(report.get("steps", 0))
    used = {k: cpu1.get(k, v) - cpu0.get(k, 0.0) for k, v in cpu1.items()}
    n_cpu = (total1 - total0) / max(1e-9, wall)
    by_role: dict[str, float] = defaultdict(float)
    for k, v in used.items():
        by_role[k.split("-")[0]] += v / wall
    bad = {rid: s for rid, s in end.items() if s != "tracking"}
    rms = [r.get("rms_position_m", math.nan) for r in report.get("robots", {}).values()]
    return {
        "split": split.label(),
        "hosts": split.hosts,
        "per_host": split.per_host,
        "agents_per_host": split.agents,
        "robots": split.robots,
        "hz": round(1 / control_dt, 3),
        "want": want,
        "steps": steps,
        "delivered": steps / want,
        "not_tracking_at_end": bad,
        "passes": steps / want >= PASS and not bad,
        "superseded_feedback": superseded,
        "observer_steps": {
            rid: {"n": len(v), "missing": _ranges(sorted(set(range(want)) - set(v)))}
            for rid, v in seen.items()
        },
        "worst_rms_mm": round(1000 * max(rms), 1) if rms else math.nan,
        "wall_s": round(wall, 2),
        "convoy_cores": round(sum(used.values()) / wall, 3),
        "cores_by_role": {k: round(v, 3) for k, v in sorted(by_role.items())},
        "machine_busy_cores": round((busy1 - busy0) / max(1e-9, wall), 3),
        "machine_cores": round(n_cpu, 2),
        "loadavg": [load0, load1],
    }


def partition(
    lab: Lab,
    split: Split,
    control_dt: float,
    out: FsPath,
    name: str,
    cut_host: int,
    nice: int = 0,
    spread: bool = True,
) -> dict[str, Any]:
    """Cut host ``cut_host`` (1-based) off the base for CUT s while the convoy tracks, then heal
    and resume: who kept tracking, who held, and how long the rejoin took."""
    if not 1 < cut_host <= split.hosts:
        raise ValueError(f"--cut-host {cut_host}: want 2..{split.hosts} (a host with one before)")
    fleet = Fleet(lab, split, control_dt, out, name, nice, spread)
    before = [rid for g in fleet.by_host[: cut_host - 1] for rid in g]
    cut = fleet.by_host[cut_host - 1]
    after = [rid for g in fleet.by_host[cut_host:] for rid in g]
    # The one robot after the cut whose predecessor is across it: it must say holding. Those
    # behind it still see a fresh (stopped) predecessor: they stop behind it, tracking.
    next_first = after[:1]
    firsts = [g[0] for g in fleet.by_host]
    watch_truth = sorted({*firsts, *(g[-1] for g in fleet.by_host)})
    observer = Observer(name, lab.router_socket, watch_truth)
    host = lab.hosts[f"h{cut_host}"]
    try:
        fleet.start(3600.0, observer, laps=6)
        go = time.time_ns()
        observer.wait(
            lambda: (
                all(observer.tracking_since(r, go) for r in fleet.ids)
                and all(observer.moving_since(r, go) for r in watch_truth)
            ),
            90.0,
            "every robot tracking and moving",
            fleet.procs,
        )
        host.partition()
        cut_ns = time.time_ns()
        detect: dict[str, float] = {}

        def held() -> bool:
            for r in next_first:
                if r not in detect and any(s.state == "holding" for s in observer.since(r, cut_ns)):
                    detect[r] = (time.time_ns() - cut_ns) / NS
            return len(detect) == len(next_first)

        observer.wait(held, 10.0, "the first robot after the cut to hold")
        observer.wait(lambda: time.time_ns() >= cut_ns + int(CUT * NS), CUT + 5, "the cut")
        heal_ns = time.time_ns()
        # Upstream: every status they sent during the cut, and whether they kept moving in its
        # last second (by receipt: their link is not the one cut).
        up_states = sorted({s.state for r in before for s in observer.since(r, cut_ns)})
        up_heard = {r: len(observer.since(r, cut_ns)) for r in before}
        up_moving = {r: observer.moving_since(r, heal_ns - NS) for r in watch_truth if r in before}
        cut_heard = {r: len(observer.since(r, cut_ns + NS // 2)) for r in cut}
        down_v = {
            r: max(
                (
                    abs(t.message.v)
                    for t in observer.truth.get(r, [])
                    if t.recv_ns >= heal_ns - NS // 2
                ),
                default=float("nan"),
            )
            for r in watch_truth
            if r in after
        }
        host.heal()
        heard = observer.wait(
            lambda: all(observer.since(r, heal_ns) for r in cut),
            20.0,
            "the cut host's robots heard again",
        )
        # The cut host's own travel over the cut, by its sim's stamps (its truth of the cut
        # itself never crossed the link).
        travel: dict[str, float] = {}

        def stamped_after_heal() -> bool:
            for r in watch_truth:
                if r not in cut or r in travel:
                    continue
                poses = [t.message for t in observer.truth.get(r, [])]
                pre = [p for p in poses if p.header.stamp_ns <= cut_ns]
                post = [p for p in poses if p.header.stamp_ns >= heal_ns]
                if pre and post:
                    travel[r] = round(post[0].arc_length - pre[-1].arc_length, 3)
            return all(r in travel for r in watch_truth if r in cut)

        observer.wait(stamped_after_heal, 20.0, "the cut host's truth after the heal")
        observer.wait(
            lambda: all(observer.latches(r) for r in (cut[0], *next_first)),
            10.0,
            "the robots that lost their predecessor to latch their holds",
        )
        latched = [r for r in fleet.ids if observer.latches(r)]
        resume_ns = time.time_ns()
        cleared = observer.resume(fleet.ids)
        rejoin = observer.wait(
            lambda: (
                all(observer.tracking_since(r, resume_ns) for r in fleet.ids)
                and all(observer.moving_since(r, resume_ns) for r in watch_truth)
            ),
            30.0,
            "every robot tracking and moving after the resume",
            fleet.procs,
        )
        fleet.procs.check_running()
    finally:
        host.heal()
        observer.close()
        fleet.procs.close()
    return {
        "split": split.label(),
        "hz": round(1 / control_dt, 3),
        "cut_host": cut_host,
        "cut_s": CUT,
        "robots_before": len(before),
        "robots_on_cut_host": len(cut),
        "robots_after": len(after),
        "before_states_during_cut": up_states,
        "before_statuses_during_cut": sum(up_heard.values()),
        "before_silent_during_cut": sorted(r for r, n in up_heard.items() if n == 0),
        "before_moving_last_s_of_cut": up_moving,
        "cut_host_statuses_during_cut": sum(cut_heard.values()),
        "cut_host_travel_during_cut_m": travel,
        "first_after_holding_within_s": {r: round(v, 3) for r, v in detect.items()},
        "after_peak_speed_last_half_s_of_cut": {r: round(v, 4) for r, v in down_v.items()},
        "cut_host_heard_after_heal_s": round(heard, 3),
        "latched_after_heal": latched,
        "resume_cleared": list(cleared),
        "rejoin_after_resume_s": round(rejoin, 3),
    }


def _ranges(steps: list[int], most: int = 12) -> list[str]:
    """Sorted step numbers as ``a-b`` runs, the first ``most`` of them (and how many more)."""
    runs: list[list[int]] = []
    for k in steps:
        if runs and k == runs[-1][1] + 1:
            runs[-1][1] = k
        else:
            runs.append([k, k])
    out = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:most]]
    return out + ([f"... {len(runs) - most} more"] if len(runs) > most else [])


def _row(r: dict[str, Any]) -> str:
    bad = len(r["not_tracking_at_end"])
    return (
        f"{r['split']:>9} {r['robots']:>6} {r['hz']:>5g} {r['steps']:>6}/{r['want']:<6} "
        f"{100 * r['delivered']:7.1f}% {bad:>4} {r['convoy_cores']:>6.2f} "
        f"{r['machine_busy_cores']:>6.2f} {r['loadavg'][0]:>5.1f} "
        f"{'yes' if r['passes'] else 'NO':>5}"
    )


HEADER = (
    "    split robots    Hz  steps/want   deliv. !trk convoy  machine load1  pass\n"
    "  (HxN/A)                                        cores   busy"
)


def main() -> None:
    if sys.argv[1:2] == ["--child-sim"]:
        raise SystemExit(child_sim(sys.argv[2], float(sys.argv[3]), sys.argv[4:]))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--hosts", type=int, default=4)
    ap.add_argument("--per-host", type=int, default=10, help="robots per host")
    ap.add_argument("--agents-per-host", type=int, default=1, help="convoy agents processes")
    ap.add_argument("--control-dt", type=float, default=0.05, help="s (0.05: 20 Hz)")
    ap.add_argument("--duration", type=float, default=20.0, help="simulated s of a delivery run")
    ap.add_argument("--partition", action="store_true", help="then a partition run")
    ap.add_argument("--cut-host", type=int, default=2, help="the host cut off (1-based)")
    ap.add_argument("--search", default="", help="HxN[/A],... run each once, in this order")
    ap.add_argument(
        "--nice",
        type=int,
        default=0,
        help="niceness of every fleet process (-10: ahead of the machine's other work, as on "
        "machines of their own)",
    )
    ap.add_argument(
        "--in-phase",
        action="store_true",
        help="start every host's sim at one instant (default: spread over one control period)",
    )
    ap.add_argument("--json", default="", help="write every figure here")
    ap.add_argument("--keep-logs", default="", help="a directory for the processes' logs")
    ns = ap.parse_args()
    if not 0.001 <= ns.control_dt <= 1.0:
        ap.error(f"--control-dt {ns.control_dt}: want 0.001-1 s")
    if not 1.0 <= ns.duration <= 3600.0:
        ap.error(f"--duration {ns.duration}: want 1-3600 s")
    if not -20 <= ns.nice <= 19:
        ap.error(f"--nice {ns.nice}: want -20..19")
    try:
        split = Split(ns.hosts, ns.per_host, ns.agents_per_host)
        split.check()
        searched = [Split.parse(t) for t in ns.search.split(",") if t.strip()]
    except ValueError as exc:
        ap.error(str(exc))
    if ns.partition and not 1 < ns.cut_host <= split.hosts:
        ap.error(f"--cut-host {ns.cut_host}: want 2..{split.hosts} (a host with one before)")
    why = unavailable_reason()
    if why is not None:
        raise SystemExit(f"network namespaces unusable: {why}")

    def on_term(signum: int, frame: Any) -> None:
        raise SystemExit(143)  # unwind so every finally kills the processes and namespaces

    signal.signal(signal.SIGTERM, on_term)
    out = FsPath(ns.keep_logs) if ns.keep_logs else FsPath(tempfile.mkdtemp(prefix="scale-"))
    out.mkdir(parents=True, exist_ok=True)
    hosts = max([split.hosts, *(s.hosts for s in searched)])
    figures: dict[str, Any] = {"load_before": _loadavg(), "nice": ns.nice, "in_phase": ns.in_phase}
    lab, routers = start_lab(hosts, out, ns.nice)
    figures["lab"] = lab.tag
    try:
        runs = searched or [split]
        rows: list[dict[str, Any]] = []
        print(f"== delivery, {runs[0].hosts}+ hosts, logs in {out} (kept on a failure)")
        print(HEADER)
        first_fail: int | None = None
        for i, s in enumerate(runs):
            if first_fail is not None and s.robots >= first_fail:
                continue
            if searched and any(r["passes"] and r["robots"] == s.robots for r in rows):
                continue  # that size already passed with another split
            r = _delivery(
                lab, routers, s, ns.control_dt, ns.duration, out, f"s{i}", ns.nice, not ns.in_phase
            )
            rows.append(r)
            print(_row(r), flush=True)
            last_of_size = all(t.robots != s.robots for t in runs[i + 1 :])
            if (
                searched
                and last_of_size
                and not any(q["passes"] for q in rows if q["robots"] == s.robots)
            ):
                first_fail = s.robots
        figures["delivery"] = rows
        for r in rows:
            print(
                f"  {r['split']}: cores by role {r['cores_by_role']}, machine {r['machine_cores']}"
            )
        if searched:
            ok = [r["robots"] for r in rows if r["passes"]]
            print(
                f"largest passing: {f'{max(ok)} robots' if ok else 'no size tried'}; first failing:"
                f" {f'{first_fail} robots' if first_fail is not None else 'none reached'}"
            )
        if ns.partition:
            part = partition(
                lab, split, ns.control_dt, out, "part", ns.cut_host, ns.nice, not ns.in_phase
            )
            figures["partition"] = part
            print(f"\n== partition of host {ns.cut_host} for {CUT:g} s ({split.label()})")
            for k, v in part.items():
                print(f"{k:>36}: {v}")
    finally:
        routers.close()
        lab.close()
    figures["load_after"] = _loadavg()
    if not ns.keep_logs:
        shutil.rmtree(out, ignore_errors=True)  # a failed run keeps them (the exception skips this)
    print(f"\nload average before {figures['load_before']:.1f}, after {figures['load_after']:.1f}")
    if ns.json:
        FsPath(ns.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
