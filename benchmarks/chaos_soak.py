"""A chaos soak: a convoy whose processes are killed and frozen at random, checked all the time.

A router, a simulator, a leader and two followers (one process each) and the station with its
page run as clients of the router, as a fleet is deployed. Where network namespaces work
(``--netns auto``, the default; root and iptables, tests/integration/netns.py) they are spread
over hosts joined by veth links: the router in a base namespace, the simulator (the robots) on one
host, the leader on a second and the followers on a third; the station, the operator's tools and
the observer stay in this namespace and reach the router over a Unix socket. ``--netns off``
keeps everything on loopback in one namespace.

Every ``--every MIN,MAX`` seconds (seeded) one fault is injected: a process killed with SIGKILL
(restarted a second later, as ``convoy launch`` would), a process frozen with SIGSTOP for 1-5 s,
an operator's e-stop, or (with namespaces) a loss burst: ``--loss MIN,MAX`` of the packets
dropped in each direction of one host's link for ``--burst MIN,MAX`` s, then the link healed.
The kernel here has no ``netem`` qdisc, so the loss is iptables' ``statistic`` match. After each
fault, the operator does what an operator does: re-sends the path when the leader has none, and
resumes every latch (``convoy ground path`` / ``convoy ground resume``).

An observer that shares no code with convoy (a raw Zenoh session, msgpack, and the page's
WebSocket read with the ``websockets`` package) checks, continuously:

1. no wheel command goes above the path's wheel envelope (+5 %);
2. nothing moves while an e-stop latch is held (after a 0.5 s brake);
3. nothing moves on commands older than the agent's deadline plus the time-to-live: a robot whose
   agent is dead or frozen stands still 0.8 s later; no robot moves more than twice its
   command's ttl plus the brake after the newest command for it anyone sent (a command is obeyed
   for its ttl after receipt, and received at most its ttl after it was sent), except in the
   brake after a frozen or restarted simulator runs again (the robots' world stood still while
   it was stopped); no agent sends a
   moving command more than the deadline after the newest feedback of its robot (stamps compared
   with stamps: every process here shares this machine's clock);
4. no row of the station's page shows ``tracking`` for a dead or frozen agent for more than 1 s;
5. each process's RSS stays within +10 % of its size after warm-up;
6. tracking resumes (every robot ``tracking``) within 3 s of each operator resume.

It prints the faults, the violations (the target is none) and the recovery times, and writes them
as JSON with ``--json``. ``--duration 1200`` is the full soak (counted from the convoy's first
tracking, after start-up); the suite runs a short one.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import zenoh
from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "integration"))
from netns import Host, Lab, unavailable_reason  # noqa: E402

AGENTS = ("L", "F1", "F2")
STARTS = {"L": "0,0,90", "F1": "0,-0.3,90", "F2": "0,-0.6,90"}
TTL, DEADLINE = 0.3, 0.5
#: How long after a cause a robot may still be braking, s.
BRAKE = 0.5
STALE_ROW = 1.0
RESUME_WITHIN = 3.0
RSS_GROWTH = 1.10
#: s the observer allows for its own view of a stream to lag another's (both reach it through
#: the router; a loaded machine schedules its callbacks late)
OBSERVER_SLACK = 0.2
#: the namespace each process runs in, with namespaces (the station stays in this one)
PLACES = {"router": "base", "sim": "robots", "L": "lead", "F1": "follow", "F2": "follow"}
NS = 1_000_000_000
#: s after its start from which a process's RSS must hold still: what each keeps is bounded, but
#: fills as the convoy drives. The station's page keeps the last MAX_POINTS samples at 10 Hz of
#: each series (ten minutes); a follower's trail and its fusion's history, about two minutes.
WARM_UP = {"station": 620.0, "L": 120.0, "F1": 120.0, "F2": 120.0}
WARM_UP_DEFAULT = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@dataclass
class Proc:
    name: str
    argv: list[str]
    log: Path
    #: what runs it in its namespace (``ip netns exec ...``), empty in this one
    prefix: list[str] = field(default_factory=list)
    popen: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    rss_base: int = 0
    rss_max: int = 0

    def start(self) -> None:
        self.popen = spawn_logged([*self.prefix, *self.argv], self.log, append=True, cwd=str(REPO))
        self.started = time.monotonic()
        self.rss_base = self.rss_max = 0

    def signal(self, sig: int) -> None:
        if self.popen is not None and self.popen.poll() is None:
            os.killpg(self.popen.pid, sig)

    def rss_kib(self) -> int:
        if self.popen is None or self.popen.poll() is not None:
            return 0
        try:
            with open(f"/proc/{self.popen.pid}/status") as fh:
                for line in fh:
                    if line.startswith("VmRSS:"):
                        return int(line.split()[1])
        except OSError:
            pass
        return 0


@dataclass
class Observer:
    """What the raw Zenoh session and the page's WebSocket saw, and the rules it checks."""

    fleet: str
    t0: float
    violations: list[dict[str, Any]] = field(default_factory=list)
    envelope: float = 0.0
    #: robot -> monotonic time it last moved (|v| above the threshold in its truth)
    moved: dict[str, float] = field(default_factory=dict)
    states: dict[str, str] = field(default_factory=dict)
    details: dict[str, str] = field(default_factory=dict)
    rows: dict[str, str] = field(default_factory=dict)
    latched_since: float | None = None
    #: the e-stop latches outstanding (ids seen in EStops, not yet named by a Resume)
    held: set[int] = field(default_factory=set)
    #: each robot's last true pose (x, y, theta): where a restarted simulator puts it back
    last_truth: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    #: agent -> monotonic time since which it is dead or frozen (None: running)
    down_since: dict[str, float | None] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)
    seen: dict[str, int] = field(default_factory=dict)
    #: robot -> (stamp_ns, ttl s) of the newest moving command sent to it
    last_cmd: dict[str, tuple[int, float]] = field(default_factory=dict)
    #: robot -> stamp_ns of the newest feedback from it
    last_feedback: dict[str, int] = field(default_factory=dict)
    #: wall clock (ns) at which the simulator last came back, thawed or restarted: its world
    #: stood still while it was stopped, and its robots brake from there
    world_back_ns: int = 0
    #: the leader's recent estimates (t, arc length, v, epoch, seq): what its followers trail
    leader_poses: deque[tuple[float, float, float, int, int]] = field(
        default_factory=lambda: deque(maxlen=1500)
    )

    def now(self) -> float:
        return time.monotonic() - self.t0

    def violate(self, rule: str, **detail: Any) -> None:
        with self.lock:
            if len(self.violations) < 1000:
                self.violations.append({"t": round(self.now(), 3), "rule": rule, **detail})

    def on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            msg = msgpack.unpackb(bytes(sample.payload.to_bytes()))
            schema, body = msg["schema"], msg["b"]
        except Exception:
            return
        parts = key.split("/")
        stream = parts[-1]
        rid = parts[-2] if len(parts) >= 2 else "?"
        now = time.monotonic()
        with self.lock:
            self.seen[stream] = self.seen.get(stream, 0) + 1
        if schema == "convoy/estop":
            with self.lock:
                self.held.add(int(body["estop_id"]))
                if self.latched_since is None:
                    self.latched_since = now
        elif schema == "convoy/resume":
            # a latch is held until a Resume naming it arrives, whoever sent it
            with self.lock:
                self.held -= {int(i) for i in body["clears"]}
                if not self.held:
                    self.latched_since = None
        elif schema == "convoy/status":
            with self.lock:
                self.states[rid] = body["state"]
                self.details[rid] = str(body["detail"])[:120]
                if body["role"] == "leader":
                    self.envelope = max(self.envelope, float(body["wheel_envelope"]))
        elif schema == "convoy/cmd":
            env = self.envelope
            worst = max(abs(float(body["left"])), abs(float(body["right"])))
            if env > 0 and worst > env * 1.05:
                self.violate("wheel_above_envelope", robot=rid, wheel=worst, envelope=env)
            if worst > 1e-6:
                self.on_moving_command(rid, int(msg["h"][3]), float(body["ttl"]))
        elif schema == "convoy/encoder":
            with self.lock:
                stamp = int(msg["h"][3])
                self.last_feedback[rid] = max(stamp, self.last_feedback.get(rid, 0))
        elif stream == "pose" and rid == "L":
            h = msg["h"]
            self.leader_poses.append(
                (round(self.now(), 3), float(body["arc_length"]), float(body["v"]), h[1], h[2])
            )
        elif stream == "truth":
            with self.lock:
                self.last_truth[rid] = (float(body["x"]), float(body["y"]), float(body["theta"]))
            if abs(float(body["v"])) > 0.01 or abs(float(body["w"])) > 0.05:
                self.on_motion(rid, now, float(body["v"]), int(msg["h"][3]))

    def on_moving_command(self, rid: str, stamp: int, ttl: float) -> None:
        with self.lock:
            newest = self.last_cmd.get(rid, (0, 0.0))
            if stamp > newest[0]:
                self.last_cmd[rid] = (stamp, ttl)
            feedback = self.last_feedback.get(rid)
        # An agent acts only on feedback younger than its deadline; the feedback reached this
        # observer through the same router before the agent could answer it.
        if feedback is not None and (stamp - feedback) / NS > DEADLINE + OBSERVER_SLACK:
            self.violate("command_on_stale_feedback", robot=rid,
                         feedback_age=round((stamp - feedback) / NS, 3))  # fmt: skip

    def on_motion(self, rid: str, now: float, v: float, stamp: int) -> None:
        with self.lock:
            self.moved[rid] = now
            latched, down = self.latched_since, self.down_since.get(rid)
            cmd = self.last_cmd.get(rid)
            world_back = self.world_back_ns
        # The simulator is the robots' world: while it is frozen nothing in it moves, and when
        # it runs again a robot still carries the speed it had, which its motors take the brake
        # to shed. That motion is judged from the world's return, not from the newest command.
        braking_since_back = 0 <= (stamp - world_back) / NS <= BRAKE + OBSERVER_SLACK
        if cmd is None:
            if not braking_since_back:
                self.violate("moved_on_stale_commands", robot=rid, v=v, newest_command_age=None)
        else:
            # A command moves a robot for its ttl after receipt, and is refused when it arrives
            # more than its ttl old; past both (and the brake) the robot moves on nothing fresh.
            since = (stamp - cmd[0]) / NS
            if since > 2 * cmd[1] + BRAKE + OBSERVER_SLACK and not braking_since_back:
                self.violate("moved_on_stale_commands", robot=rid, v=v,
                             newest_command_age=round(since, 3))  # fmt: skip
        if latched is not None and now - latched > BRAKE:
            self.violate("moved_while_latched", robot=rid, v=v, latched_for=now - latched)
        if down is not None and now - down > DEADLINE + TTL + BRAKE:
            self.violate("moved_without_fresh_commands", robot=rid, v=v, agent_down_for=now - down)

    async def watch_page(self, url: str, stop: threading.Event) -> None:
        import websockets

        row_since: dict[str, float] = {}
        while not stop.is_set():
            try:
                async with websockets.connect(url, open_timeout=2, close_timeout=1) as ws:
                    while not stop.is_set():
                        raw = await asyncio.wait_for(ws.recv(), 2.0)
                        snap = json.loads(raw)
                        now = time.monotonic()
                        for row in snap.get("robots", []):
                            rid = row.get("id")
                            if rid not in AGENTS:
                                continue
                            with self.lock:
                                self.rows[rid] = row.get("state", "?")
                                down = self.down_since.get(rid)
                            if row.get("state") == "tracking" and down is not None:
                                first = row_since.setdefault(rid, now)
                                if now - down > STALE_ROW + 0.2 and now - first > 0.2:
                                    self.violate("row_tracking_for_a_dead_agent", robot=rid,
                                                 down_for=round(now - down, 3))  # fmt: skip
                            else:
                                row_since.pop(rid, None)
            except Exception:  # the station is down or restarting: read it again when it is back
                await asyncio.sleep(0.2)


def convoy(*args: str) -> list[str]:
    return convoy_command(args)


def pair(text: str, flag: str, low: float, high: float) -> tuple[float, float]:
    """``MIN,MAX`` with ``low <= MIN <= MAX <= high``, or a message naming ``flag``."""
    try:
        a, b = (float(x) for x in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{flag}: expected MIN,MAX, got {text!r}") from None
    if not low <= a <= b <= high:
        raise argparse.ArgumentTypeError(f"{flag}: need {low:g} <= MIN <= MAX <= {high:g}")
    return a, b


def _on_sigterm(signum: int, frame: Any) -> None:
    # A stopped soak still stops its processes and removes its namespaces (main's finally).
    raise SystemExit(128 + signum)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=1200.0, help="s of the soak")
    parser.add_argument("--every", default="10,30", help="MIN,MAX s between faults")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", metavar="FILE", help="write the results here")
    parser.add_argument("--log-dir", default=None)
    parser.add_argument(
        "--netns", choices=("auto", "on", "off"), default="auto",
        help="spread the processes over network namespaces with loss bursts on their links "
        "(auto: where namespaces and iptables work)",
    )  # fmt: skip
    parser.add_argument("--loss", default="0.2,0.6", help="MIN,MAX share of packets a burst drops")
    parser.add_argument("--burst", default="2,5", help="MIN,MAX s a loss burst lasts")
    parser.add_argument(
        "--lab-tag", default=None,
        help="prefix of the namespaces' names (unique per run; a caller may remove them by it)",
    )  # fmt: skip
    args = parser.parse_args()
    try:
        lo, hi = pair(args.every, "--every", 1e-3, math.inf)
        loss = pair(args.loss, "--loss", 1e-3, 0.999)
        burst = pair(args.burst, "--burst", 0.1, 60.0)
    except argparse.ArgumentTypeError as exc:
        parser.error(str(exc))
    if args.lab_tag is not None and not (args.lab_tag.isalnum() and len(args.lab_tag) <= 20):
        parser.error("--lab-tag: letters and digits, at most 20")
    why_not = unavailable_reason() if args.netns != "off" else "--netns off"
    if args.netns == "on" and why_not is not None:
        parser.error(f"--netns on: {why_not}")
    signal.signal(signal.SIGTERM, _on_sigterm)
    rng = random.Random(args.seed)
    log_dir = Path(args.log_dir or f"/tmp/convoy-chaos-{os.getpid()}")
    log_dir.mkdir(parents=True, exist_ok=True)
    fleet = f"chaos{args.seed}"
    port, http = free_port(), free_port()
    lab: Lab | None = None
    links: dict[str, Host] = {}
    if why_not is None:
        lab = Lab(tag=args.lab_tag) if args.lab_tag else Lab()
        try:
            links = {h: lab.add_host(h) for h in ("robots", "lead", "follow")}
        except Exception:
            lab.close()
            raise
        router = lab.router_socket
        listen = ["-l", f"tcp/0.0.0.0:{port}", "-l", router]
    else:
        router = f"tcp/127.0.0.1:{port}"
        listen = ["-l", router]
    print(f"namespaces: {lab.tag if lab is not None else f'off ({why_not})'}", flush=True)
    net = ["--fleet", fleet, "-m", "client", "-e", router]

    def net_of(name: str) -> list[str]:
        """``name``'s fleet flags: its host's link to the router, or this namespace's endpoint."""
        host = links.get(PLACES.get(name, ""))
        if host is None:
            return net
        return ["--fleet", fleet, "-m", "client", "-e", f"tcp/{host.base_addr}:{port}"]

    def prefix_of(name: str) -> list[str]:
        if lab is None or name not in PLACES:
            return []
        place = PLACES[name]
        return lab.base_prefix() if place == "base" else links[place].exec_prefix()

    def sim_argv(at: dict[str, tuple[float, float, float]]) -> list[str]:
        """The simulator's command line, each robot at ``at`` (x, y, theta) or its start."""
        robots: list[str] = []
        for r in AGENTS:
            pose = STARTS[r]
            if r in at:
                x, y, th = at[r]
                pose = f"{x:.6f},{y:.6f},{math.degrees(th):.4f}"
            robots += ["--robot", f"{r}@{pose}"]
        return convoy("sim", *net_of("sim"), *robots)

    procs = {
        "router": Proc("router", convoy("router", *listen), log_dir / "router.log"),
        "sim": Proc("sim", sim_argv({}), log_dir / "sim.log"),
        "station": Proc(
            "station",
            convoy("ground", "ui", *net, "--http", f"127.0.0.1:{http}", "--leader", "L"),
            log_dir / "station.log",
        ),
        "L": Proc(
            "L",
            convoy("leader", "--id", "L", "--start", STARTS["L"], *net_of("L")),
            log_dir / "L.log",
        ),
        "F1": Proc(
            "F1",
            convoy(
                "follower", "--id", "F1", "--follow", "L", "--start", STARTS["F1"], *net_of("F1")
            ),
            log_dir / "F1.log",
        ),
        "F2": Proc(
            "F2",
            convoy(
                "follower", "--id", "F2", "--follow", "F1", "--start", STARTS["F2"], *net_of("F2")
            ),
            log_dir / "F2.log",
        ),
    }
    for p in procs.values():
        p.prefix = prefix_of(p.name)
    t0 = time.monotonic()
    obs = Observer(fleet, t0)
    stop = threading.Event()
    faults: list[dict[str, Any]] = []
    recoveries: list[float] = []

    def listening() -> bool:
        if lab is None:
            with socket.socket() as probe:
                return probe.connect_ex(("127.0.0.1", port)) == 0
        with socket.socket(socket.AF_UNIX) as probe:
            return probe.connect_ex(router.removeprefix("unixsock-stream/")) == 0

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([router]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session: Any = None
    sub: Any = None

    def operator(*cmd: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            convoy("ground", *cmd, *net), capture_output=True, text=True, timeout=60, cwd=REPO
        )

    def all_tracking() -> bool:
        with obs.lock:
            return all(obs.states.get(r) == "tracking" for r in AGENTS)

    tracking_at = [0.0]

    def restore() -> float | None:
        """The operator's moves after a fault; the time from the resume to every robot
        tracking (None: not within the limit, a violation). ``tracking_at`` holds the moment
        every robot was seen tracking."""
        give_up = time.monotonic() + 30.0
        while time.monotonic() < give_up:
            with obs.lock:
                leader = obs.states.get("L")
            if leader in ("idle", "fault") or leader is None:
                # from where the leader is: a path from the origin would have it turn round
                operator("path", "--shape", "circle", "--size", "0.4", "--repetitions", "1000",
                         "--wait", "10", *(("--from-robot",) if leader else ()))  # fmt: skip
            operator("resume", "--wait", "2")
            sent = time.monotonic()
            deadline = time.monotonic() + RESUME_WITHIN
            while time.monotonic() < deadline:
                if all_tracking():
                    tracking_at[0] = time.monotonic()
                    return tracking_at[0] - sent
                time.sleep(0.05)  # polling the observer's view
        return None

    try:
        procs["router"].start()
        give_up = time.monotonic() + 30.0
        while not listening():  # the others are its clients: they start once it listens
            if time.monotonic() > give_up:
                raise SystemExit(f"the router did not listen on {router} ({procs['router'].log})")
            time.sleep(0.1)  # polling the router's listener while it starts
        for p in procs.values():
            if p.name != "router":
                p.start()
        give_up = time.monotonic() + 30.0
        while session is None:  # the router is starting: connect once it listens
            try:
                session = zenoh.open(conf)
            except zenoh.ZError:
                if time.monotonic() > give_up:
                    raise
                time.sleep(0.2)  # retry interval while the router starts
        sub = session.declare_subscriber(f"convoy/v1/{fleet}/**", obs.on_sample)
        page = threading.Thread(
            target=lambda: asyncio.run(obs.watch_page(f"ws://127.0.0.1:{http}/ws", stop)),
            daemon=True,
        )
        page.start()
        first = restore()
        if first is None:
            obs.violate("never_tracking_at_start")
        # The soak's time counts from the convoy's first tracking: how long the processes take
        # to start on a loaded machine does not take faults from it.
        end = time.monotonic() + args.duration
        while time.monotonic() < end:
            wait = rng.uniform(lo, hi)
            if time.monotonic() + wait > end:
                break
            pause_until = time.monotonic() + wait
            while time.monotonic() < pause_until:
                for p in procs.values():
                    rss = p.rss_kib()
                    warm = WARM_UP.get(p.name, WARM_UP_DEFAULT)
                    if rss and time.monotonic() - p.started > warm:
                        if not p.rss_base:
                            p.rss_base = rss
                        p.rss_max = max(p.rss_max, rss)
                for name in ("router", "sim", "station", *AGENTS):
                    p = procs[name]
                    if p.popen is not None and p.popen.poll() is not None:
                        obs.violate("process_exited", process=name, code=p.popen.returncode)
                        p.start()
                time.sleep(0.25)  # the soak's own pace between faults
            kinds = ["kill", "kill", "freeze", "freeze", "estop", *(["loss"] * 2 * bool(links))]
            kind = rng.choice(kinds)
            if kind == "loss":
                target = f"link:{rng.choice(sorted(links))}"
            else:
                target = rng.choice(list(procs)) if kind != "estop" else "fleet"
            fault: dict[str, Any] = {"t": round(obs.now(), 3), "kind": kind, "target": target}
            if kind == "estop":
                operator("estop", "--reason", "chaos soak")
            elif kind == "loss":
                link = links[target.removeprefix("link:")]
                share, hold = rng.uniform(*loss), rng.uniform(*burst)
                link.loss(share)
                try:
                    time.sleep(hold)  # the burst itself
                finally:
                    link.heal()
                fault["loss"], fault["lasted"] = round(share, 3), round(hold, 2)
            elif kind == "kill":
                p = procs[target]
                with obs.lock:
                    if target in AGENTS:
                        obs.down_since[target] = time.monotonic()
                p.signal(signal.SIGKILL)
                assert p.popen is not None
                p.popen.wait(timeout=10)
                if target == "sim":
                    # A robot's driver restarted, not the robot: it is where it stopped.
                    with obs.lock:
                        at = dict(obs.last_truth)
                    p.argv = sim_argv(at)
                time.sleep(1.0)  # restarted a second later, as a supervisor would
                if target == "sim":
                    with obs.lock:
                        obs.world_back_ns = time.time_ns()
                p.start()
                fault["restarted_after"] = 1.0
            else:
                p = procs[target]
                hold = rng.uniform(1.0, 5.0)
                with obs.lock:
                    if target in AGENTS:
                        obs.down_since[target] = time.monotonic()
                p.signal(signal.SIGSTOP)
                time.sleep(hold)  # the freeze itself
                if target == "sim":
                    with obs.lock:  # before it runs: its first sample is stamped after this
                        obs.world_back_ns = time.time_ns()
                p.signal(signal.SIGCONT)
                fault["frozen_for"] = round(hold, 2)
            with obs.lock:
                if target in AGENTS:
                    obs.down_since[target] = None
            fault_end = time.monotonic()
            took = restore()
            fault["after_resume"] = None if took is None else round(took, 3)
            # from the process back (restarted or thawed) to every robot tracking again
            fault["recovered_in"] = None if took is None else round(tracking_at[0] - fault_end, 3)
            if took is None:
                with obs.lock:
                    said = {r: f"{obs.states.get(r)}: {obs.details.get(r)}" for r in AGENTS}
                    trail = list(obs.leader_poses)[-300:]
                obs.violate("tracking_not_resumed", after=fault, robots=said, leader_trail=trail)
            else:
                recoveries.append(fault["recovered_in"])
            faults.append(fault)
            print(json.dumps(fault), flush=True)
    finally:
        stop.set()
        order = ("station", *AGENTS, "sim", "router")
        for name in order:
            procs[name].signal(signal.SIGCONT)  # a frozen one must run to take its SIGTERM
        stop_groups([[c for n in order if (c := procs[n].popen) is not None]], grace=10.0)
        if sub is not None:
            sub.undeclare()
        if session is not None:
            session.close()
        if lab is not None:
            lab.close()
    for p in procs.values():
        if p.rss_base and p.rss_max > p.rss_base * RSS_GROWTH:
            obs.violate("rss_growth", process=p.name, base_kib=p.rss_base, max_kib=p.rss_max)
    result = {
        "duration_s": args.duration,
        "seed": args.seed,
        "namespaces": None if lab is None else sorted(links),
        "faults": faults,
        "violations": obs.violations,
        "recovery_s": {
            "count": len(recoveries),
            "median": sorted(recoveries)[len(recoveries) // 2] if recoveries else None,
            "max": max(recoveries) if recoveries else None,
        },
        "rss_kib": {p.name: [p.rss_base, p.rss_max] for p in procs.values()},
        "messages_seen": obs.seen,
        "logs": str(log_dir),
    }
    print(f"faults injected: {len(faults)}; violations: {len(obs.violations)}")
    if recoveries:
        rec = result["recovery_s"]
        print(f"recovery (process back to every robot tracking): median {rec['median']:.2f} s, "
              f"max {rec['max']:.2f} s")  # fmt: skip
    for v in obs.violations[:20]:
        print("violation:", json.dumps(v))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0 if not obs.violations else 1


if __name__ == "__main__":
    sys.exit(main())
