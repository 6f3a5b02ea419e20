"""The firmware in the loop: ``convoy mcu-sim`` (the real ELF on simavr + the sim's physics),
``convoy serial`` on its pty, a leader agent, real zenoh on loopback. Stops are measured on the
emulated H-bridge pins (``--pins-log``), never inferred from the host."""

from __future__ import annotations

import csv
import io
import itertools
import math
import os
import re
import select
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from agent_helpers import Procs, Watcher, long_circle, pose_arg, resume_all
from convoy.agents.core.metrics import polyline_distance
from convoy.agents.core.trajectories import trajectory_from_path
from convoy.agents.tools.track import RunSetup, run_track
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.messages import EncoderFeedback, WheelCommand
from convoy.protocol.messages import Path as Path_
from convoy.protocol.robot import PROFILES
from mcu_helpers import build

pytestmark = pytest.mark.integration
START = (0.0, 0.0, math.pi / 2)


@pytest.fixture(scope="module")
def firmware(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    out = tmp_path_factory.mktemp("fw")
    build(out, "default", "harness")
    build(out, "paper")
    return {
        "default": out / "default" / "convoy-fw.elf",
        "paper": out / "paper" / "convoy-fw.elf",
        "harness": out / "mcu-harness",
    }


@pytest.fixture
def env(tmp_path: Path) -> Iterator[tuple[Procs, Watcher]]:
    procs = Procs(tmp_path)
    watcher = Watcher("mcu")
    try:
        yield procs, watcher
    finally:
        procs.close()
        watcher.close()


def start_mcu(
    procs: Procs,
    watcher: Watcher,
    fw: dict[str, Path],
    tmp: Path,
    *extra: str,
    profile: str = "default",
) -> tuple[str, Path]:
    pins = tmp / "pins.csv"
    procs.spawn(
        "mcu",
        "mcu-sim",
        "--fleet",
        watcher.fleet,
        *watcher.connect_args(),
        "--robot",
        f"L@{pose_arg(START)}",
        "--robot-profile",
        profile,
        "--elf",
        str(fw[profile]),
        "--harness",
        str(fw["harness"]),
        "--pins-log",
        str(pins),
        *extra,
    )
    found: list[str] = []

    def pty_ready() -> bool:
        procs.check_running("mcu")
        m = re.search(r" on (/dev/pts/\d+)", procs.log("mcu"))
        if m:
            found.append(m.group(1))
        return bool(found)

    watcher.wait(pty_ready, 30.0, "mcu-sim's pty")
    return found[0], pins


def pins_rows(path: Path) -> list[dict[str, float]]:
    """The harness's pin log as far as it is written: it appends while the test reads, so a last
    line without its newline yet is left for the next read (parsed, it lacked fields)."""
    text = path.read_text()
    complete = text[: text.rfind("\n") + 1]
    return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(io.StringIO(complete))]


def pins_past(watcher: Watcher, path: Path, wall_s: float, chip_s: float) -> list[dict[str, float]]:
    """The pin log once it covers ``chip_s`` of the chip's own time past the step under way at
    ``wall_s`` (``time.monotonic()``, the clock of the log's ``wall_s`` column): a look at the pins
    then spans the same stretch of the chip's run however fast the test read the pty."""
    rows: list[list[dict[str, float]]] = []

    def covered() -> bool:
        got = pins_rows(path)
        start = next((r["sim_s"] for r in got if r["wall_s"] >= wall_s), None)
        if start is None or got[-1]["sim_s"] < start + chip_s:
            return False
        rows.append(got)
        return True

    watcher.wait(covered, 30.0, f"{chip_s:g} s of the chip's time in the pin log")
    return rows[0]


class PtyClient:
    """The test standing where ``convoy serial`` stands, on the raw pty."""

    def __init__(self, path: str) -> None:
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY)
        self.buf = b""

    def send(self, data: bytes) -> None:
        os.write(self.fd, data)

    def lines_until(self, pred: re.Pattern[str], timeout: float) -> list[str]:
        """Read lines until one matches ``pred``; fails on timeout."""
        give_up = time.monotonic() + timeout
        out: list[str] = []
        while time.monotonic() < give_up:
            ready, _, _ = select.select([self.fd], [], [], 0.1)
            if ready:
                self.buf += os.read(self.fd, 4096)
            *done, self.buf = self.buf.split(b"\n")
            for raw in done:
                line = raw.decode("ascii", "replace")
                out.append(line)
                if pred.search(line):
                    return out
        raise AssertionError(f"no line matching {pred.pattern!r} within {timeout} s: {out[-5:]}")

    def close(self) -> None:
        os.close(self.fd)


def test_garbage_overlong_and_bad_checksums_are_ignored_and_counted(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    procs, watcher = env
    pty, pins = start_mcu(procs, watcher, firmware, tmp_path)
    client = PtyClient(pty)
    try:
        client.lines_until(re.compile(r"^E \d+"), 10.0)
        # Each would drive the wheels if half-used: a good body with a bad checksum, a command cut
        # by a framing problem (no ttl), one beyond 128 bytes, out-of-range ttl, noise.
        client.send(b"C 5000 5000 500*00\n")
        client.send(b"C 5000 5000\n")
        client.send(b"C 5000 5000 500" + b" " * 130 + b"\n")
        client.send(b"C 5000 5000 70000\n")
        client.send(b"\x01\xff garbage C 5000\n")
        lines = client.lines_until(
            re.compile(r"rejected malformed=2 checksum=1 overlong=1 range=1"), 10.0
        )
        assert any(line.startswith("E ") for line in lines)
        # From the start to 0.2 s of the chip's time past the report: no bridge was ever driven.
        rows = pins_past(watcher, pins, time.monotonic(), 0.2)
        assert rows and all(r["mean_left"] == 0 and r["mean_right"] == 0 for r in rows)
        # and a good line still works afterwards
        client.send(b"C 5000 5000 300\n")
        watcher.wait(lambda: any(r["left"] > 0 for r in pins_rows(pins)), 10.0, "the motors driven")
    finally:
        client.close()


def test_kill9_serial_stops_motors_within_ttl_on_the_pins(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    procs, watcher = env
    ttl = 0.3
    pty, pins = start_mcu(procs, watcher, firmware, tmp_path)
    conn = [*watcher.connect_args(), "--fleet", watcher.fleet]
    procs.spawn("serial", "serial", *conn, "--robot", "L", "--port", pty, "--tty-raw")
    procs.spawn(
        "L",
        "leader",
        "--id",
        "L",
        f"--start={pose_arg(START)}",
        *conn,
        "--no-bootstrap",
        "--ttl",
        f"{ttl}",
    )
    watcher.wait(lambda: {"L", "driver-L", "mcu-L"} <= set(watcher.alive_ids()), 60.0, "up")
    watcher.send_path("L", long_circle())
    watcher.wait(lambda: watcher.moving("L", 0), 30.0, "the MCU robot moving")
    kill_wall = time.monotonic()
    procs.kill9("serial")

    def stopped() -> bool:
        rows = [r for r in pins_rows(pins) if r["wall_s"] >= kill_wall]
        return any(r["left"] == 0 and r["right"] == 0 for r in rows)

    watcher.wait(stopped, 10.0, "the bridges off after the host died")
    # and one second of the chip's time past the kill, to see that they stay off
    rows = pins_past(watcher, pins, kill_wall, ttl + 1.0)
    at_kill = next(r for r in rows if r["wall_s"] >= kill_wall)
    assert at_kill["left"] != 0 or at_kill["right"] != 0, "was not moving when killed"
    stop = next(r for r in rows if r["wall_s"] >= kill_wall and r["left"] == 0 and r["right"] == 0)
    # On the chip's own clock: the last C came before the kill, so the firmware's watchdog
    # must have cut the bridges within ttl of the kill (+ one 10 ms step of sampling).
    assert stop["sim_s"] - at_kill["sim_s"] <= ttl + 0.011
    later = [r for r in rows if r["sim_s"] > stop["sim_s"]]
    assert later and all(r["left"] == 0 and r["right"] == 0 for r in later)


def test_mcu_reset_mid_run_faults_the_agent_and_the_wheels_stay_still_until_resume(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    """The harness resets the chip mid-run: the host sees the firmware clock start again, the
    leader latches ``fault`` (robot restarted), the bridge pins stay off until a Resume names that
    latch, and then it drives again."""
    procs, watcher = env
    ttl = 0.3
    pty, pins = start_mcu(procs, watcher, firmware, tmp_path)
    conn = [*watcher.connect_args(), "--fleet", watcher.fleet]
    feedback = watcher.bus.subscribe(
        keys.encoder_key(watcher.fleet, "L"), EncoderFeedback, mode="queue", maxlen=4096
    )
    procs.spawn("serial", "serial", *conn, "--robot", "L", "--port", pty, "--tty-raw")
    procs.spawn(
        "L",
        "leader",
        "--id",
        "L",
        f"--start={pose_arg(START)}",
        *conn,
        "--no-bootstrap",
        "--ttl",
        f"{ttl}",
    )
    watcher.wait(lambda: {"L", "driver-L", "mcu-L"} <= set(watcher.alive_ids()), 60.0, "up")
    watcher.send_path("L", long_circle())

    def driven() -> bool:
        return any(r["left"] != 0 and r["right"] != 0 for r in pins_rows(pins))

    watcher.wait(driven, 30.0, "the MCU robot driven")
    seen: list[EncoderFeedback] = []

    def times() -> list[float]:
        seen.extend(rec.message for rec in feedback.drain())
        return [f.robot_time for f in seen]

    # The reset must take the clock back by more than went_back's margin: on a fast machine the
    # robot was driven 0.48 s into the chip's time, and a reset then went back by 0.46 s.
    watcher.wait(lambda: max(times(), default=0.0) > 1.5, 30.0, "1.5 s of the chip's clock")
    n_status = len(watcher.status["L"])
    procs.signal("mcu", signal.SIGUSR1)

    def went_back() -> bool:
        t = times()
        return any(b < a - 0.5 for a, b in itertools.pairwise(t))

    watcher.wait(went_back, 10.0, "the firmware clock starting again")

    def faulted() -> bool:
        return any(
            r.message.state == "fault" and "robot restarted" in r.message.detail
            for r in watcher.status["L"][n_status:]
        )

    watcher.wait(faulted, 10.0, "the leader to fault on the restart")

    def after_reset() -> list[dict[str, float]]:
        return [r for r in pins_rows(pins) if r["resets"] >= 1]

    # The agent keeps answering feedback while it holds: give it a few seconds of robot time.
    watcher.wait(
        lambda: (
            len(after_reset()) > 1 and after_reset()[-1]["sim_s"] - after_reset()[0]["sim_s"] > 3.0
        ),
        30.0,
        "3 s of the chip's time after the reset",
    )
    rows = after_reset()
    assert watcher.state("L") == "fault", watcher.status["L"][-1].message
    # A C that answered a line from before the reset may still be in flight to the new boot:
    # that one is obeyed for at most its ttl (on the chip's clock). Nothing after it moves.
    settled = rows[0]["sim_s"] + ttl + 0.011
    moving = [r for r in rows if r["sim_s"] > settled and (r["mean_left"] or r["mean_right"])]
    assert not moving, f"driven while the agent held: {moving[:3]}"
    resume_all(watcher, ["L"])
    watcher.wait(
        lambda: any(r["left"] != 0 for r in after_reset()), 15.0, "the robot driven after resume"
    )


def test_paper_mode_reports_every_40_counts_end_to_end(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    procs, watcher = env
    pty, _pins = start_mcu(
        procs, watcher, firmware, tmp_path, "--noise", "paper", "--speed", "4", profile="paper"
    )
    conn = [*watcher.connect_args(), "--fleet", watcher.fleet]
    feedback = watcher.bus.subscribe(
        keys.encoder_key(watcher.fleet, "L"), EncoderFeedback, mode="queue", maxlen=8192
    )
    procs.spawn(
        "serial",
        "serial",
        *conn,
        "--robot",
        "L",
        "--port",
        pty,
        "--tty-raw",
        "--robot-profile",
        "paper",
    )
    cmd = watcher.bus.publisher(keys.cmd_key(watcher.fleet, "L"), QoS.STATE)
    seen: list[EncoderFeedback] = []
    step = 0

    def counted() -> bool:
        nonlocal step
        step += 1
        cmd.put(WheelCommand(left=16.0, right=16.0, ttl=0.5, step=step))
        seen.extend(rec.message for rec in feedback.drain())
        return bool(seen) and max(f.left_ticks for f in seen) >= 81

    watcher.wait(counted, 60.0, "81 counts on the paper encoder")
    assert {f.ticks_per_rev for f in seen} == {2}
    for k in (40, 80):
        first = next(f for f in seen if f.left_ticks >= k or f.right_ticks >= k)
        # reported the moment the 40th count came, not at the next 20 ms tick
        assert max(first.left_ticks, first.right_ticks) == k
    gaps = [b.robot_time - a.robot_time for a, b in itertools.pairwise(seen)]
    assert min(g for g in gaps if g > 0) < 0.019, "no E line between the steady ones"


# -- end to end: the MCU leader against the pure-sim leader -------------------------------------
#: The issue's run: a 20 s circle at 0.2 m/s; the MCU leader may do at most this much worse.
CIRCLE_S = 20.0
WORSE_AT_MOST = 2.0
SEED = 3


def circle_path() -> Path_:
    return Path_(
        path_id=11,
        shape="circle",
        size=1.0,
        speed=0.2,
        start_x=START[0],
        start_y=START[1],
        start_theta=START[2],
        repetitions=2,
    )


def sim_leader_rms_lateral(path: Path_) -> float:
    """The pure-sim leader (``convoy track``, in process) on the same seed and noise profile."""
    run = RunSetup(
        followers=0,
        duration=CIRCLE_S,
        seed=SEED,
        noise="realistic",
        shape=path.shape,
        size=path.size,
        speed=path.speed,
        repetitions=path.repetitions,
        start=START,
    )
    return float(run_track(run).report["robots"]["L"]["rms_lateral_m"])


def rms_lateral(watcher: Watcher, rid: str, path: Path_, t0: float, t1: float) -> float:
    """Rms distance of the robot's true positions in robot time [t0, t1] from ``path``."""
    traj = trajectory_from_path(path, PROFILES["default"])
    lateral = [
        traj.lateral_distance(p.x, p.y)
        for p in (r.message for r in watcher.truth[rid])
        if t0 <= p.robot_time <= t1
    ]
    assert len(lateral) > 100, f"only {len(lateral)} truth samples of {rid}"
    return math.sqrt(sum(e * e for e in lateral) / len(lateral))


def lateral_to_trail(
    watcher: Watcher, rid: str, lead: str, t0: float, start: tuple[float, float, float]
) -> list[float]:
    """Distance of ``rid``'s true positions (its robot time >= t0) from ``lead``'s true trail,
    which begins with the straight segment from ``rid``'s ``start`` (the metrics' rule)."""
    trail = np.array([start[:2]] + [(r.message.x, r.message.y) for r in watcher.truth[lead]])
    pts = np.array(
        [(p.x, p.y) for p in (r.message for r in watcher.truth[rid]) if p.robot_time >= t0]
    )
    return [float(d) for d in polyline_distance(pts[:, 0], pts[:, 1], trail)]


@pytest.mark.slow
def test_mcu_leader_and_a_sim_follower_track_a_circle(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    """A mixed fleet: the firmware leader (mcu-sim + serial), a plain sim follower 30 cm behind
    it, one station. The leader's rms lateral error against truth must stay within 2x the pure-sim
    leader's (``convoy track``) on the same seed and noise profile; the follower must follow."""
    procs, watcher = env
    # Faster than real time: everything that controls runs on robot time (the firmware's clock,
    # the sim's), which the two simulators advance at the same pace; the host's wall-clock checks
    # only get more lenient if one of them lags.
    speed = 2.0
    pace = ["--speed", f"{speed:g}"]
    pty, _pins = start_mcu(procs, watcher, firmware, tmp_path, "--seed", f"{SEED}", *pace)
    conn = [*watcher.connect_args(), "--fleet", watcher.fleet]
    behind = (START[0], START[1] - 0.3, START[2])
    procs.spawn("ground", "ground", "run", *conn, "--robot", "L", "--robot", "F1:L:0.3")
    procs.spawn("serial", "serial", *conn, "--robot", "L", "--port", pty, "--tty-raw")
    procs.spawn(
        "sim", "sim", *conn, "--seed", f"{SEED}", "--robot", f"F1@{pose_arg(behind)}", *pace
    )
    # A command's ttl runs on the robot's clock (the firmware's, or the sim's), `speed` times the
    # wall's: scale it so the margin for host latency is what it is at real speed.
    ttl = ["--ttl", f"{0.3 * speed:g}"]
    procs.spawn("L", "leader", "--id", "L", f"--start={pose_arg(START)}", *conn, *ttl)
    procs.spawn(
        "F1", "follower", "--id", "F1", "--follow", "L", f"--start={pose_arg(behind)}", *conn, *ttl
    )
    want = {"L", "F1", "driver-L", "mcu-L", "sim", "ground"}
    watcher.wait(lambda: want <= set(watcher.alive_ids()), 60.0, f"{sorted(want)} alive")
    path = circle_path()
    watcher.send_path("L", path)
    first, first_f = watcher.last_truth("L"), watcher.last_truth("F1")
    assert first is not None and first_f is not None
    t0, t0_f = first.robot_time, first_f.robot_time

    def driven() -> bool:
        procs.check_running()
        last = watcher.last_truth("L")
        return last is not None and last.robot_time >= t0 + CIRCLE_S

    watcher.wait(driven, 4 * CIRCLE_S / speed + 30.0, f"{CIRCLE_S:g} s of the circle")
    mcu = rms_lateral(watcher, "L", path, t0, t0 + CIRCLE_S)
    sim = sim_leader_rms_lateral(path)
    follower = lateral_to_trail(watcher, "F1", "L", t0_f, behind)
    rms_f = math.sqrt(sum(d * d for d in follower) / len(follower))
    print(
        f"rms lateral against truth, {CIRCLE_S:g} s: mcu leader {mcu * 1e3:.1f} mm, "
        f"sim leader {sim * 1e3:.1f} mm; sim follower off the leader's trail {rms_f * 1e3:.1f} mm "
        f"(max {max(follower) * 1e3:.1f})"
    )
    arc = [r.message.arc_length for r in watcher.truth["L"] if r.message.robot_time >= t0]
    assert arc[-1] - arc[0] > 0.9 * path.speed * CIRCLE_S, "the leader did not drive the circle"
    assert mcu <= WORSE_AT_MOST * sim, f"mcu {mcu:.4f} m vs sim {sim:.4f} m"
    arc_f = [r.message.arc_length for r in watcher.truth["F1"] if r.message.robot_time >= t0_f]
    assert arc_f[-1] - arc_f[0] > 0.5 * (arc[-1] - arc[0]), "the follower did not follow"
    assert rms_f < 0.03, f"the follower {rms_f:.3f} m off the leader's trail"


def test_a_hung_main_loop_is_reset_by_the_hardware_watchdog(
    env: tuple[Procs, Watcher], firmware: dict[str, Path], tmp_path: Path
) -> None:
    """A test-only build (make DEBUG_HANG=1) hangs its main loop on a ``HANG`` line with the
    interrupts still running: the WDT must reset the chip, which says so in its boot banner."""
    procs, watcher = env
    build(tmp_path / "hang", "default", "DEBUG_HANG=1")
    hang = {**firmware, "default": tmp_path / "hang" / "default" / "convoy-fw.elf"}
    pty, pins = start_mcu(procs, watcher, hang, tmp_path)
    client = PtyClient(pty)
    try:
        client.lines_until(re.compile(r"^E \d+"), 10.0)
        client.send(b"C 5000 5000 2000\n")
        watcher.wait(lambda: any(r["left"] > 0 for r in pins_rows(pins)), 10.0, "the motors on")
        client.send(b"HANG\n")
        lines = client.lines_until(re.compile(r"^# convoy-fw .* reset=watchdog"), 10.0)
        booted = time.monotonic()
        assert not any("reset=watchdog" in line for line in lines[:-1])
    finally:
        client.close()
    # The reset leaves the bridges off, well within the command's 2 s ttl: the pins of the step
    # under way when the new boot's banner was read, and of the chip's next 0.1 s.
    rows = [r for r in pins_past(watcher, pins, booted, 0.1) if r["wall_s"] >= booted]
    assert rows and all(r["left"] == 0 and r["right"] == 0 for r in rows), rows[:3]
