"""``convoy mcu-sim``: one robot whose microcontroller is emulated: the real firmware
(deploy/firmware) on simavr, driving the project's own physics.

It stands where a real robot stands: what ``convoy serial --port <pty>`` talks to is the
firmware's UART, not a model of it. The split (one source of physics):

* ``mcu-harness`` (C, libsimavr) runs the firmware ELF and is plumbing only: encoder edges in,
  compass registers answered, H-bridge pins and the UART out (deploy/firmware/harness);
* this node owns the plant: a one-robot :class:`~convoy.sim.world.World` (the same model, noise
  profile and seed streams as ``convoy sim``) whose wheel commands are the bridges' duty times the
  motor's full-duty speed, and whose encoder counts and compass heading go back to the harness.

Per step of ``dt`` the node advances the chip ``dt``, reads the duties, steps the world, and sends
the new cumulative counts and the magnetometer reading for the next step; it publishes ``truth``
(every ``truth_dt``, as ``convoy sim`` does) and Status (role ``sim``). It never touches the
robot's ``encoder`` or ``cmd`` keys: those belong to ``convoy serial``.

SIGUSR1 pulses the chip's reset line (the board's reset button); ``--pins-log`` writes what the
bridge pins showed at every step, for tests that measure stops on the pins.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from convoy.agents.runtime.session import (
    AgentContext,
    BusOptions,
    StatusPublisher,
    agent_session,
)
from convoy.agents.runtime.station import RobotEntry
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Pose
from convoy.protocol.robot import PROFILES, RobotSpec
from convoy.sim.noise import NoiseProfile, load_profile
from convoy.sim.world import World

__all__ = [
    "FIRMWARE_DIR",
    "Harness",
    "HarnessStep",
    "McuOptions",
    "McuSim",
    "build_firmware",
    "magnetometer",
    "run_mcu_sim",
]

log = logging.getLogger("convoy.mcu_sim")
#: The firmware sources beside a source checkout (an installed wheel has none: pass --elf).
FIRMWARE_DIR = Path(__file__).resolve().parents[2] / "deploy" / "firmware"
#: Per robot profile: the firmware build profile and its encoder decoding.
FIRMWARE_PROFILES = {"default": ("default", "quad"), "paper": ("paper", "single")}
#: Magnetometer field amplitude, raw LSB (about 0.3 G horizontal at the QMC5883L's 8 G range).
FIELD_LSB = 1000


@dataclass(frozen=True)
class HarnessStep:
    """What the bridge pins showed over one step: duty in [-1, 1], mean and at its end."""

    t_us: int
    mean_left: float
    mean_right: float
    last_left: float
    last_right: float


def build_firmware(profile: str, firmware_dir: Path = FIRMWARE_DIR) -> tuple[Path, Path]:
    """``make`` the firmware for ``profile`` and the harness (quick when up to date)."""
    if not (firmware_dir / "Makefile").exists():
        raise ConfigError(
            f"no firmware sources at {firmware_dir}: pass --elf and --harness (built with make "
            "in deploy/firmware of a source checkout)"
        )
    try:
        result = subprocess.run(
            ["make", "-C", str(firmware_dir), f"PROFILE={profile}", "all", "harness"],
            capture_output=True,
            text=True,
            timeout=300,
        )
    except FileNotFoundError:
        raise ConfigError("building the firmware needs make (scripts/system-deps)") from None
    if result.returncode != 0:
        tail = (result.stderr or result.stdout).strip().splitlines()[-3:]
        raise ConfigError(
            "cannot build the firmware (gcc-avr, avr-libc, libsimavr-dev: scripts/system-deps): "
            + " / ".join(tail)
        )
    build = firmware_dir / "build"
    return build / profile / "convoy-fw.elf", build / "mcu-harness"


def magnetometer(heading: float) -> tuple[int, int, int]:
    """Raw (x, y, z) of a level sensor (x forward, y left) at ``heading`` (rad, CCW from the
    field); a NaN heading (no compass in the profile) reads all zeros, which the firmware takes as
    no heading."""
    if not math.isfinite(heading):
        return 0, 0, 0
    return round(FIELD_LSB * math.cos(heading)), round(-FIELD_LSB * math.sin(heading)), -400


class Harness:
    """The ``mcu-harness`` child process: the firmware ELF on a simulated chip, in lockstep."""

    def __init__(
        self, harness: Path, elf: Path, *, encoder: str = "quad", compass: str = "qmc5883l"
    ) -> None:
        for what, path in (("--harness", harness), ("--elf", elf)):
            if not path.is_file():
                raise ConfigError(f"{what} {path}: no such file")
        self.proc = subprocess.Popen(
            [str(harness), "--elf", str(elf), "--encoder", encoder, "--compass", compass],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            bufsize=1,
            # Signals to this node's process group (SIGUSR1: reset) are the node's to handle; the
            # harness ends when its stdin closes, however the node ends.
            start_new_session=True,
        )
        hello = self._readline()
        if not hello.startswith("P "):
            raise ConfigError(f"mcu-harness did not start: {hello!r}")
        self.pty = hello[2:].strip()

    def _readline(self) -> str:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            code = self.proc.wait(timeout=5)
            raise RuntimeError(f"mcu-harness exited (status {code})")
        return line

    def _request(self, line: str) -> str:
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            raise RuntimeError("mcu-harness is gone") from None
        reply = self._readline()
        if reply.startswith("ERR"):
            raise RuntimeError(f"mcu-harness refused {line!r}: {reply.strip()}")
        return reply

    def step(self, dt_us: int, left: int, right: int, mag: tuple[int, int, int]) -> HarnessStep:
        """Run ``dt_us`` with the encoders moving to ``left``/``right`` cumulative counts."""
        f = self._request(f"A {dt_us} {left} {right} {mag[0]} {mag[1]} {mag[2]}").split()
        return HarnessStep(int(f[1]), float(f[2]), float(f[3]), float(f[4]), float(f[5]))

    def reset(self) -> None:
        """Pulse the chip's reset line."""
        self._request("R")

    def close(self) -> None:
        if self.proc.poll() is None:
            with contextlib.suppress(Exception):
                self._request("Q")
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class McuSim:
    """The world of one robot and the harness running its firmware, stepped together."""

    def __init__(
        self,
        ctx: AgentContext,
        robot_id: str,
        pose: tuple[float, float, float],
        harness: Harness,
        spec: RobotSpec,
        noise: NoiseProfile,
        *,
        dt: float = 0.01,
        truth_dt: float = 0.02,
        seed: int = 0,
        omega_full: float = 20.0,
        pins_log: IO[str] | None = None,
    ) -> None:
        self.ctx = ctx
        self.robot_id = robot_id
        self.harness = harness
        self.world = World(spec, 1, noise, dt=dt, seed=seed, poses=[pose])
        self.dt_us = round(dt * 1e6)
        self.truth_every = max(1, round(truth_dt / dt))
        self.omega_full = omega_full
        self.pins_log = pins_log
        bus, fleet = ctx.bus, ctx.fleet
        self.truth_pub = bus.publisher(keys.truth_key(fleet, robot_id))
        self.token = bus.declare_token(keys.alive_key(fleet, "sim", ctx.robot_id))
        self.status = StatusPublisher(ctx, "sim", None)
        self.step = 0
        self.resets = 0
        self.reset_requested = threading.Event()
        self.last = HarnessStep(0, 0.0, 0.0, 0.0, 0.0)
        if pins_log is not None:
            pins_log.write("wall_s,sim_s,mean_left,mean_right,left,right,resets\n")

    def advance(self) -> None:
        """One step: the chip runs dt seeing the encoders move, then the world follows its pins."""
        if self.reset_requested.is_set():
            self.reset_requested.clear()
            self.harness.reset()
            self.resets += 1
            log.warning("MCU reset (reset line pulsed)")
        w = self.world
        mag = magnetometer(float(w.compass()[0]))
        pins = self.harness.step(self.dt_us, int(w.left_ticks[0]), int(w.right_ticks[0]), mag)
        self.last = pins
        # The bridges' mean duty over the step times the motor's full-duty speed is what the
        # motors are driven at; lag, gain error and slip are the world's.
        w.set_command(0, pins.mean_left * self.omega_full, pins.mean_right * self.omega_full)
        w.step()
        self.step += 1
        if self.pins_log is not None:
            self.pins_log.write(
                f"{time.monotonic():.6f},{pins.t_us / 1e6:.6f},{pins.mean_left:.4f},"
                f"{pins.mean_right:.4f},{pins.last_left:.4f},{pins.last_right:.4f},"
                f"{self.resets}\n"
            )
        if self.step % self.truth_every == 0:
            self.publish_truth()
            moving = pins.last_left != 0.0 or pins.last_right != 0.0
            self.status.update(
                "tracking" if moving else "idle",
                detail=f"duty {pins.last_left:+.3f} {pins.last_right:+.3f}, resets {self.resets}",
                robot_time=float(w.t),
            )

    def publish_truth(self) -> None:
        w = self.world
        self.truth_pub.put(
            Pose(
                x=float(w.x[0]),
                y=float(w.y[0]),
                theta=float(w.theta[0]),
                v=float(w.v[0]),
                w=float(w.w[0]),
                arc_length=float(w.s[0]),
                robot_time=float(w.t),
                step=self.step,
            )
        )

    def run(self, duration: float | None, realtime_factor: float = 1.0) -> None:
        dt = self.world.dt
        end_step = None if duration is None else round(duration / dt)
        t0 = time.monotonic()
        while not self.ctx.stop.is_set():
            if end_step is not None and self.step >= end_step:
                break
            self.advance()
            # Pacing the emulated chip and plant against the wall clock (not synchronisation):
            # the host on the pty lives in real time.
            lag = t0 + self.step * dt / realtime_factor - time.monotonic()
            if lag > 0:
                self.ctx.stop.wait(lag)
        self.publish_truth()


@dataclass(frozen=True, kw_only=True)
class McuOptions:
    """``convoy mcu-sim``: one robot on its firmware in an emulated chip, with simulated physics.

    Attributes:
        bus: the fleet's bus.
        robot: the robot (its id and start pose; none: the origin facing +y).
        id: this node's id (None: ``mcu-<robot id>``).
        robot_profile, noise, noise_file, noise_set, seed: the plant, as ``convoy sim``'s.
        dt: the physics step, s.
        omega_full: wheel speed at full duty, rad/s.
        compass: the emulated compass chip.
        elf, harness: the firmware ELF and the harness binary (None: build from the checkout).
        link: a symlink to make to the chip's pty (None: none).
        pins_log: a CSV file of the bridge duties at every step (None: none).
        speed: simulated s per wall s; duration: simulated s, then exit (None: until stopped).
    """

    bus: BusOptions
    robot: RobotEntry
    id: str | None = None
    robot_profile: str = "default"
    noise: str = "realistic"
    noise_file: str | None = None
    noise_set: tuple[tuple[str, str], ...] = ()
    seed: int = 0
    dt: float = 0.01
    omega_full: float = 20.0
    compass: str = "qmc5883l"
    elf: str | None = None
    harness: str | None = None
    link: str | None = None
    pins_log: str | None = None
    speed: float = 1.0
    duration: float | None = None


def run_mcu_sim(opts: McuOptions) -> int:
    from convoy.agents.nodes.sim_host import DEFAULT_START

    robot_id, pose = opts.robot.robot_id, opts.robot.start or DEFAULT_START
    if not 0 <= opts.seed < 2**32:
        raise ConfigError(f"--seed must be in 0..2**32-1, got {opts.seed}")
    spec = PROFILES[opts.robot_profile]
    overrides = dict(opts.noise_set)
    noise = load_profile(opts.noise, toml_path=opts.noise_file, overrides=overrides or None)
    fw_profile, encoder = FIRMWARE_PROFILES[opts.robot_profile]
    tpr = noise.ticks_per_rev if noise.ticks_per_rev is not None else spec.ticks_per_rev
    if tpr != spec.ticks_per_rev:
        raise ConfigError(
            f"the noise profile's encoder ({tpr} counts/rev) is not the firmware's "
            f"({spec.ticks_per_rev} for --robot-profile {opts.robot_profile}): pick matching "
            "profiles (e.g. --robot-profile paper --noise paper)"
        )
    if opts.elf is None:
        elf, harness_bin = build_firmware(fw_profile)
    else:
        elf = Path(opts.elf)
        harness_bin = Path(opts.harness) if opts.harness else FIRMWARE_DIR / "build" / "mcu-harness"
    sim_id = keys.validate_id(opts.id or f"mcu-{robot_id}", "--id")
    harness = Harness(harness_bin, elf, encoder=encoder, compass=opts.compass)
    pins_log = open(opts.pins_log, "w", buffering=1) if opts.pins_log else None  # noqa: SIM115
    link = Path(opts.link) if opts.link else None
    try:
        if link is not None:
            with contextlib.suppress(FileNotFoundError):
                link.unlink()
            os.symlink(harness.pty, link)
        with agent_session(opts.bus, "sim", sim_id) as ctx:
            node = McuSim(
                ctx,
                robot_id,
                pose,
                harness,
                spec,
                noise,
                dt=opts.dt,
                seed=opts.seed,
                omega_full=opts.omega_full,
                pins_log=pins_log,
            )
            signal.signal(signal.SIGUSR1, lambda signum, frame: node.reset_requested.set())
            print(
                f"convoy mcu-sim: robot {robot_id} firmware {elf} on {harness.pty}"
                + (f" (link {link})" if link else ""),
                flush=True,
            )
            node.run(opts.duration, opts.speed)
    finally:
        harness.close()
        if pins_log is not None:
            pins_log.close()
        if link is not None:
            with contextlib.suppress(OSError):
                link.unlink()
    return 0
