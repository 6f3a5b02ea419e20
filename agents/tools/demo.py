"""``convoy demo``: the whole convoy as separate processes on one loopback Zenoh network.

Order of events (each step waits for a condition, never for a fixed time):

1. the ground station starts and listens on a free loopback port; everyone else connects to it
   (peer mode, gossip on, multicast off: nothing leaves the machine, no router needed);
2. the leader and followers start; the demo waits for their liveliness tokens;
3. the path is sent and acknowledged by the leader (refused paths stop the demo before anything
   moves); with ``--ui`` the station serves its web page instead and the operator sends the
   path from it (the demo prints the page's URL);
4. the simulator starts (lockstep or real time) and runs ``--duration`` simulated seconds;
5. at the end, or on Ctrl-C, an e-stop stops every robot first, then every child process is
   terminated (SIGTERM to its process group, SIGKILL after a grace period): no orphans.

The ground station writes the metrics; the demo adds the pids of every process it started and
prints the ``convoy track`` table.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

from convoy.agents.core.safety import new_latch_id
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups, tail
from convoy.agents.runtime.session import NO_FEEDBACK
from convoy.agents.tools.node_command import NodeCommand
from convoy.agents.tools.report import spacing
from convoy.agents.tools.track import (
    Progress,
    RunSetup,
    chain_layout,
    robot_configs,
)
from convoy.protocol import keys
from convoy.protocol.bus import Subscription
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.errors import ConfigError, ConvoyError
from convoy.protocol.messages import EStop, Status
from convoy.protocol.zenoh_bus import open_bus

__all__ = ["Demo", "DemoOptions", "run_demo"]


class FinalStates:
    """Each robot's state at the world's last step, and its rejected counts once it has stopped.

    Read from every status the robots send (a queue, so none is missed between two looks): the
    state is that of the robot's last status decided on a feedback (a robot time above 0, see
    :class:`~convoy.agents.runtime.session.StatusPublisher`), so the holds that follow the world's
    end, whenever they arrive, do not count. A world of one step (robot time 0, like the clock's
    decisions) has none such: there the state is the robot's last status before it went holding
    for want of feedback or named the demo's closing e-stop, the first things a robot says once
    the world has stopped. The counts are those of its first status naming that e-stop, when
    nothing more can arrive to be rejected. No wall-clock sample decides either, so a run of one
    step and one of an hour report alike on any machine.
    """

    def __init__(self, ids: set[str], sub: Subscription[Status], wakeup: threading.Event) -> None:
        self.ids = ids
        self.sub = sub
        self.wakeup = wakeup
        self.stepped: dict[str, Status] = {}
        self.last: dict[str, Status] = {}
        self.closed: dict[str, Status] = {}
        #: the last status before the robot's first one from after the world's end
        self.before_end: dict[str, Status] = {}
        self._ended: set[str] = set()
        self._estop_id: int | None = None

    def poll(self) -> None:
        for rec in self.sub.drain():
            rid = keys.parse_key(rec.key).robot
            st = rec.message
            if rid not in self.ids or st.role not in ("leader", "follower"):
                continue
            self.last[rid] = st
            if st.robot_time > 0.0:
                self.stepped[rid] = st
            closing = self._estop_id is not None and self._estop_id in st.latches
            if closing:
                self.closed.setdefault(rid, st)
            if closing or st.detail.startswith(NO_FEEDBACK):
                self._ended.add(rid)
            elif rid not in self._ended:
                self.before_end[rid] = st

    def wait_stopped(self, estop_id: int, timeout: float, check: Callable[[], None]) -> None:
        """Wait (at most ``timeout``) until every robot reports the latch ``estop_id``."""
        self._estop_id = estop_id
        for rid, st in self.last.items():
            if estop_id in st.latches:
                self.closed.setdefault(rid, st)
        give_up = time.monotonic() + timeout
        while set(self.closed) < self.ids and time.monotonic() < give_up:
            check()
            self.wakeup.wait(0.1)
            self.wakeup.clear()
            self.poll()

    def states(self) -> dict[str, str]:
        out = {}
        for rid in sorted(self.ids):
            st = self.stepped.get(rid) or self.before_end.get(rid)
            out[rid] = "?" if st is None else st.state
        return out

    def rejected(self) -> dict[str, dict[str, int]]:
        out = {}
        for rid in sorted(self.ids):
            st = self.closed.get(rid) or self.last.get(rid)
            if st is not None:
                out[rid] = dict(st.rejected)
        return out


def _pose_arg(p: tuple[float, float, float]) -> str:
    """A start pose as the x,y,heading_deg flags take it, exactly: repr round-trips a float, and
    the heading is checked to come back as the same radians."""
    deg = math.degrees(p[2])
    if math.radians(deg) != p[2]:
        raise ConvoyError(f"start heading {p[2]!r} rad does not survive the flag in degrees")
    return f"{p[0]!r},{p[1]!r},{deg!r}"


def host_groups(robots: int, hosts: int) -> list[range]:
    """Robot indices (chain order) for each of ``hosts`` agents processes: contiguous runs as
    even as can be, so most followers' predecessors are hosted beside them; none for 0."""
    if hosts <= 0:
        return []
    if hosts > robots:
        raise ConfigError(f"--agent-processes {hosts}: more processes than the {robots} robots")
    size, extra = divmod(robots, hosts)
    out, start = [], 0
    for g in range(hosts):
        end = start + size + (g < extra)
        out.append(range(start, end))
        start = end
    return out


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    log: str


@dataclass
class Demo:
    run: RunSetup
    lockstep: bool
    fleet: str = "demo"
    log_dir: str = ""
    rrd: str | None = None
    #: an MCAP file (ROS 2 types) the station records, beside or instead of the Rerun file
    mcap: str | None = None
    #: IP:PORT of the station's live Foxglove view (None: none)
    foxglove: str | None = None
    quiet: bool = False
    one_agent_process: bool = False
    #: Robots' agents in this many ``convoy agents`` processes (contiguous runs of the chain);
    #: 0: a process per robot. ``one_agent_process`` is 1.
    agent_processes: int = 0
    #: HOST:PORT of the station's web page (None: no page, the demo sends the path itself).
    ui: str | None = None
    ui_token: bool = False
    ui_url: str = ""
    children: list[Child] = field(default_factory=list)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        if not self.log_dir:
            self.log_dir = tempfile.mkdtemp(prefix="convoy-demo-")
        os.makedirs(self.log_dir, exist_ok=True)
        self.port = free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"

    # -- processes ------------------------------------------------------------------------------
    def spawn(self, name: str, node: NodeCommand) -> Child:
        log = os.path.join(self.log_dir, f"{name}.log")
        proc = spawn_logged(convoy_command(replace(node, fleet=self.fleet).to_argv()), log)
        child = Child(name, proc, log)
        self.children.append(child)
        return child

    def check_children(self) -> None:
        for c in self.children:
            code = c.proc.poll()
            if code is not None and c.name != "sim":
                log_tail = tail(c.log)
                raise ConvoyError(f"{c.name} exited early with code {code}; its log:\n{log_tail}")

    def terminate(self, grace: float = 10.0) -> None:
        """Stop every child, the ground station last (it writes the report when it stops)."""
        ground = [c.proc for c in self.children if c.name == "ground"]
        rest = [c.proc for c in self.children if c.name != "ground"]
        stop_groups([rest, ground], grace)

    # -- the run --------------------------------------------------------------------------------
    def execute(self, report_path: str | None = None) -> dict[str, Any]:
        from convoy.agents.runtime.operator import Operator
        from convoy.agents.runtime.station import GroundStation

        run = self.run
        layout = chain_layout(run.followers, run.gap, run.topology)
        configs = robot_configs(run)
        poses = [c.start_pose for c in configs]
        window = configs[-1].window if len(configs) > 1 else None
        trail = [] if window is None else ["--window", repr(window)]
        report_file = report_path or os.path.join(self.log_dir, "ground-report.json")
        ground_flags = ["--report", report_file]
        ground_cmd: tuple[str, ...] = ("ground", "run")
        if self.ui is not None:
            ground_cmd = ("ground", "ui")
            ground_flags += ["--http", self.ui, "--leader", layout[0][0]]
            ground_flags += ["--require-token"] if self.ui_token else []
        for rid, follows, gap in layout:
            ground_flags += ["--robot", rid if follows is None else f"{rid}:{follows}:{gap!r}"]
        if self.rrd:
            ground_flags += ["--rrd", self.rrd]
        if self.mcap:
            ground_flags += ["--mcap", self.mcap]
        if self.foxglove:
            ground_flags += ["--foxglove", self.foxglove]
        ground = NodeCommand(
            "ground", command=ground_cmd, listen=(self.endpoint,), flags=tuple(ground_flags)
        )
        # Everyone listens on loopback only: a peer's default listener binds every interface.
        net = NodeCommand(
            "",
            connect=(self.endpoint,),
            listen=("tcp/127.0.0.1:0",),
            lockstep=self.lockstep,
            robot_profile=run.robot_profile,
        )
        self.spawn("ground", ground)
        config = loopback_peer(connect_ports=[self.port])
        with open_bus(config, source="demo") as bus:
            statuses = bus.subscribe(
                keys.status_key(self.fleet, keys.ANY), Status, mode="queue", maxlen=65536
            )
            station = GroundStation(
                bus, self.fleet, spec=run.robot_spec, serve=False, streams=("status",)
            )
            self._wait_alive(station, {"ground"}, 30.0)
            if self.ui is not None:
                self.ui_url = self._wait_url(30.0)
            hosts = 1 if self.one_agent_process else self.agent_processes
            for g, chunk in enumerate(host_groups(len(layout), hosts)):
                robots: list[str] = []
                for i in chunk:
                    rid, follows, gap = layout[i]
                    who = rid if follows is None else f"{rid}:{follows}:{gap!r}"
                    robots += ["--robot", f"{who}@{_pose_arg(poses[i])}"]
                name = "agents" if hosts == 1 else f"agents{g + 1}"
                host = replace(
                    net,
                    role="agents",
                    id=name,
                    controller=run.controller,
                    follower_mode=run.follower_mode,
                    flags=(*trail, *robots),
                )
                self.spawn(name, host)
            for i, (rid, follows, gap) in enumerate(layout):
                if hosts:
                    break
                robot = replace(net, id=rid, start=_pose_arg(poses[i]), flags=("--no-bootstrap",))
                if follows is None:
                    self.spawn(rid, replace(robot, role="leader", controller=run.controller))
                else:
                    follower = replace(
                        robot,
                        role="follower",
                        follow=follows,
                        gap=repr(gap),
                        follower_mode=run.follower_mode,
                        flags=(*robot.flags, *trail),
                    )
                    self.spawn(rid, follower)
            self._wait_alive(station, {rid for rid, _, _ in layout}, 60.0)
            if self.ui is None:
                Operator.of(station).send_path(layout[0][0], run.path(), wait=10.0)
            sim_flags = ["--seed", str(run.seed), "--duration", repr(run.duration)]
            sim_flags += ["--dt", repr(run.sim_dt), "--control-dt", repr(run.control_dt)]
            sim_flags += self._noise_args()
            if run.relative != "none" and run.follower_mode == "track":
                sim_flags += ["--relative", run.relative]
                for rid, follows, _ in layout[1:]:
                    sim_flags += ["--sees", f"{rid}={follows}"]
            for i, (rid, _, _) in enumerate(layout):
                sim_flags += ["--robot", f"{rid}@{_pose_arg(poses[i])}"]
            sim_node = replace(net, role="sim", flags=tuple(sim_flags))
            sim = self.spawn("sim", sim_node)
            progress = Progress(run.duration, quiet=self.quiet, label="demo")
            ends = FinalStates({r for r, _, _ in layout}, statuses, bus.wakeup)
            # (receipt wall opts, simulated s) of the sim's statuses: its pace without start-up
            pace: list[tuple[int, float]] = []
            while sim.proc.poll() is None and not self.stop.is_set():
                station.poll()
                ends.poll()
                self.check_children()
                simv = station.robots.get("sim")
                if simv is not None and simv.status is not None:
                    progress(simv.status.robot_time)
                    if simv.status.robot_time > 0 and (
                        not pace or simv.status.robot_time > pace[-1][1]
                    ):
                        pace.append((simv.status_ns, simv.status.robot_time))
                bus.wakeup.wait(0.2)
                bus.wakeup.clear()
            progress.done()
            # Stop every robot first, then the processes.
            estop = EStop(reason="demo finished", estop_id=new_latch_id())
            for _ in range(3):
                bus.publish(keys.estop_key(self.fleet), estop)
            sim_code = sim.proc.wait(timeout=30) if not self.stop.is_set() else None
            if not self.stop.is_set():
                ends.wait_stopped(estop.estop_id, 10.0, self.check_children)
            states, rejected = ends.states(), ends.rejected()
        self.terminate()
        if self.stop.is_set():
            raise KeyboardInterrupt
        if sim_code not in (0, None):
            log_tail = tail(sim.log)
            raise ConvoyError(f"simulator failed with code {sim_code}:\n{log_tail}")
        with open(report_file) as fh:
            report: dict[str, Any] = json.load(fh)
        report["pids"] = {c.name: c.proc.pid for c in self.children}
        report["final_states"] = states
        report["final_rejected"] = rejected
        report["mode"] = "lockstep" if self.lockstep else "realtime"
        # Each follower's true spacing beside the desired one (beside the ground's own keys).
        report["spacing"] = spacing(report)
        if len(pace) >= 2 and pace[-1][0] > pace[0][0]:
            (w0, t0), (w1, t1) = pace[0], pace[-1]
            report["sim_pace"] = {"sim_s_per_wall_s": (t1 - t0) * 1e9 / (w1 - w0),
                                  "wall_ns": [w0, w1], "sim_s": [t0, t1]}  # fmt: skip
        report["logs"] = self.log_dir
        return report

    def _noise_args(self) -> list[str]:
        from dataclasses import fields

        prof = self.run.profile()
        out = ["--noise", "ideal"]
        for f in fields(prof):
            v = getattr(prof, f.name)
            if v is None:
                continue
            out += [
                "--noise-set",
                f"{f.name}={v!r}" if not isinstance(v, bool) else f"{f.name}={v}",
            ]
        return out

    def _wait_url(self, timeout: float) -> str:
        """The page's URL, from the line the station prints when its server is up."""
        ground = next(c for c in self.children if c.name == "ground")
        give_up = time.monotonic() + timeout
        while time.monotonic() < give_up:
            self.check_children()
            for line in tail(ground.log, 100_000).splitlines():
                if line.startswith("convoy ui: "):
                    return line.split()[2]
            if self.stop.wait(0.05):
                raise KeyboardInterrupt
        raise ConvoyError(f"the station's web page did not start (log: {ground.log})")

    def _wait_alive(self, station: Any, want: set[str], timeout: float) -> None:
        give_up = time.monotonic() + timeout
        while not want <= set(station.alive_robots()):
            self.check_children()
            if self.stop.is_set():
                raise KeyboardInterrupt
            if time.monotonic() > give_up:
                missing = sorted(want - set(station.alive_robots()))
                raise ConvoyError(
                    f"agents {missing} did not come up within {timeout:.0f} s "
                    f"(logs in {self.log_dir})"
                )
            station.poll()
            station.bus.wakeup.wait(0.1)
            station.bus.wakeup.clear()


@dataclass(frozen=True, kw_only=True)
class DemoOptions:
    """``convoy demo``: a run as processes (the simulator, the agents, the station).

    Attributes:
        run: what is run (the path, the convoy, the noise, the duration; as ``convoy track``).
        fleet: the fleet's name.
        lockstep: deterministic lockstep (else real time).
        report, rrd, mcap: files to write (the report, a Rerun and an MCAP recording).
        foxglove: the station serves a live Foxglove view here (None: none).
        one_agent_process, agent_processes: every agent in one process, or in N.
        log_dir: where the children's logs go (None: a temporary directory).
        ui, require_token: the station's web page address (None: none) and its token rule.
        json, quiet: print the JSON report; no progress line.
    """

    run: RunSetup
    fleet: str = "demo"
    lockstep: bool = False
    report: str | None = None
    rrd: str | None = None
    mcap: str | None = None
    foxglove: str | None = None
    one_agent_process: bool = False
    agent_processes: int = 0
    log_dir: str | None = None
    ui: str | None = None
    require_token: bool = False
    json: bool = False
    quiet: bool = False


def run_demo(opts: DemoOptions) -> int:
    from convoy.agents.core.metrics import format_table

    run = opts.run
    if opts.rrd:
        try:
            import rerun  # noqa: F401
        except ImportError:
            raise ConfigError(
                "--rrd needs the Rerun SDK: pip install 'zenoh-convoy[viz]'"
            ) from None
    if opts.foxglove:
        from convoy.agents.nodes.foxglove_view import parse_address

        parse_address(opts.foxglove)
    if run.headway:
        raise ConfigError("--headway is convoy track's for now: the agents take no headway flag")
    if opts.one_agent_process and opts.agent_processes not in (0, 1):
        raise ConfigError("--one-agent-process is --agent-processes 1: give one of them")
    if opts.agent_processes:
        host_groups(run.followers + 1, opts.agent_processes)  # refused here, before anything starts
    if opts.ui is not None and opts.lockstep:
        raise ConfigError("--ui needs a real-time run: a lockstep run is over before you can look")
    if opts.ui is not None:
        from convoy.agents.nodes.ui import parse_http

        parse_http(opts.ui)
    demo = Demo(
        run,
        opts.lockstep,
        fleet=opts.fleet,
        log_dir=opts.log_dir or "",
        rrd=opts.rrd,
        mcap=opts.mcap,
        foxglove=opts.foxglove,
        quiet=opts.quiet or opts.json,
        one_agent_process=opts.one_agent_process,
        agent_processes=opts.agent_processes,
        ui=opts.ui,
        ui_token=opts.require_token,
    )
    out = sys.stderr if opts.json else sys.stdout
    print(_describe(run, opts), file=out, flush=True)
    if opts.ui is not None:
        # The URL appears as soon as the station's page is up: print it from a watcher.
        def announce() -> None:
            while not demo.ui_url and not demo.stop.wait(0.1):
                pass
            if demo.ui_url:
                print(f"open the station's page: {demo.ui_url}", file=out, flush=True)

        threading.Thread(target=announce, daemon=True).start()

    def on_signal(signum: int, frame: Any) -> None:
        demo.stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    try:
        report = demo.execute(opts.report)
    except BaseException:
        demo.terminate(grace=5.0)
        raise
    if opts.report:
        with open(opts.report, "w") as fh:
            json.dump(report, fh, indent=2)
    if opts.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_table(report))
        print(f"({report['mode']}, {report.get('steps', 0)} steps; logs in {report['logs']})")
        saved = opts.report or os.path.join(report["logs"], "ground-report.json")
        print(
            "to see the run: `convoy report "
            f"{saved} -o DIR` draws the map and the paper's figures 4-6; "
            "--rrd FILE.rrd records it for the Rerun viewer; --ui HOST:PORT (e.g. --ui "
            "127.0.0.1:8080) serves a live page to send paths from and watch the convoy"
        )
    return 0


def _describe(run: RunSetup, opts: DemoOptions) -> str:
    """The demo's first line: what it runs."""
    if opts.ui is not None:
        path = "no path yet: send one from the page"
    elif run.shape == "waypoints":
        path = f"{len(run.points)} waypoints at {run.speed:g} m/s"
    else:
        path = f"{run.shape} of size {run.size:g} m at {run.speed:g} m/s"
    reps = f" x{run.repetitions}" if run.repetitions > 1 else ""
    fol = f"{run.followers} follower{'s' if run.followers != 1 else ''}"
    return (
        f"demo: {path}{reps}; leader L ({run.controller}) and {fol} {run.gap:g} m apart "
        f"({run.topology}); {run.duration:g} s of "
        f"{'lockstep' if opts.lockstep else 'real-time'} simulation, {run.noise} noise, "
        f"fleet {opts.fleet}"
    )
