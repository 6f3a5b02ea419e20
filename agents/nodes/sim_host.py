"""``convoy sim``: a process hosting 1..N simulated robots behind the same keys as real ones.

For each hosted robot it obeys ``cmd`` and publishes ``encoder`` (every control period, or every
N encoder ticks of either wheel as the paper's robot does) and ``truth``. A real robot replaces a
simulated one by running a driver that does the same on the same keys: nothing else changes.

Robot obligations it implements (the same a firmware author must, see docs/wire.md):

* a command is obeyed for its time-to-live after receipt; with no fresh command the wheels ramp to
  zero through the motor lag;
* on an e-stop every wheel brakes to zero at once, and commands are ignored until a resume;
* each robot serves its ``spec``: the nominal geometry with the encoder resolution and compass
  accuracy the simulated plant really has (:func:`~convoy.sim.world.simulated_spec`);
* with ``--relative SENSOR`` and ``--sees OBSERVER=TARGET``, an observer's relative sensor
  (:mod:`convoy.sim.relative`) publishes what it sees of its target on ``relative``, in the same
  pass as the step's feedback, stamped with that step (docs/relative.md).

Modes:

* real time: the world steps at ``dt`` paced by the wall clock;
* lockstep (``--lockstep``): after publishing the feedback of step k the host waits until every
  robot's agent has answered step k (a command echoing step k), then advances. A robot whose answer
  does not come within ``--step-timeout`` gets a zero command for that step and the timeout is
  counted in the host's status and logged, never hidden.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from convoy.agents.runtime.command_gate import DEFAULT_MAX_TTL, CommandGate
from convoy.agents.runtime.session import (
    AgentContext,
    AgentLatches,
    BusOptions,
    StatusPublisher,
    agent_session,
)
from convoy.agents.runtime.station import RobotEntry
from convoy.protocol import keys
from convoy.protocol.bus import CorkedPass, Received, Subscription
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EncoderFeedback, Pose, RelativeMeasurement, WheelCommand
from convoy.protocol.robot import PROFILES, RobotSpec, saturate_wheels
from convoy.sim.noise import NoiseProfile, load_profile
from convoy.sim.relative import RelativeSensors, SensorModel, load_sensor
from convoy.sim.scalar import make_world
from convoy.sim.world import control_substeps, simulated_spec

__all__ = ["DEFAULT_START", "HostedRobot", "SimHost", "SimOptions", "run_sim"]

log = logging.getLogger("convoy.sim")
NS = 1_000_000_000


#: Where a robot given no start pose starts: the origin, facing +y.
DEFAULT_START = (0.0, 0.0, math.pi / 2)


@dataclass
class HostedRobot:
    robot_id: str
    enc_pub: Any
    truth_pub: Any
    left: float = 0.0
    right: float = 0.0
    expires_ns: int = 0
    answered_step: int = -1
    #: The newest step a command (accepted or not) was heard for, written on the transport thread.
    heard_step: int = -1
    ticks_at_last_report: tuple[int, int] = (0, 0)
    gate: CommandGate = field(default_factory=CommandGate)


class SimHost:
    """The world plus its robots' wiring. ``advance()`` is the lockstep hook: one control period."""

    def __init__(
        self,
        ctx: AgentContext,
        robots: list[tuple[str, tuple[float, float, float]]],
        spec: RobotSpec,
        noise: NoiseProfile,
        *,
        dt: float = 0.01,
        control_dt: float = 0.02,
        seed: int = 0,
        every_ticks: int = 0,
        lockstep: bool = False,
        step_timeout: float = 5.0,
        max_ttl: float = DEFAULT_MAX_TTL,
        check_stamps: bool = True,
        relative: SensorModel | None = None,
        sees: tuple[tuple[str, str], ...] = (),
    ) -> None:
        self.ctx = ctx
        bus, fleet = ctx.bus, ctx.fleet
        poses = np.array([p for _, p in robots], dtype=np.float64)
        # A handful of robots steps faster in plain floats; both plants give identical results.
        self.world = make_world(spec, len(robots), noise, dt=dt, seed=seed, poses=poses)
        self.spec = spec
        self.substeps = control_substeps(control_dt, dt)
        self.every_ticks = every_ticks
        self.lockstep = lockstep
        self.step_timeout = step_timeout

        def pub(key: str) -> Any:
            return bus.publisher(key, keys.qos_of(key, lockstep=lockstep))

        self.robots = [
            HostedRobot(
                rid,
                pub(keys.encoder_key(fleet, rid)),
                pub(keys.truth_key(fleet, rid)),
                # One gate per robot, counting into the sim's status; the world waits for
                # commands in lockstep, so their stamps say nothing there.
                gate=CommandGate(max_ttl, check_stamps and not lockstep, ctx.app_rejected),
            )
            for rid, _ in robots
        ]
        self._by_key = {keys.cmd_key(fleet, r.robot_id): r for r in self.robots}
        # Observer i of the world measures its target: the same streams as convoy track's,
        # whose world holds the same robots in the same order.
        index = {r.robot_id: i for i, r in enumerate(self.robots)}
        for o, t in sees:
            if o not in index or t not in index or o == t:
                raise ConfigError(f"--sees {o}={t}: both must be distinct hosted robots")
        self.sensors = (
            RelativeSensors(relative, [(index[o], index[t]) for o, t in sees], seed=seed)
            if relative is not None and sees
            else None
        )
        self.relative_pubs = [
            (pub(keys.relative_key(fleet, o)), t) for o, t in (sees if self.sensors else ())
        ]
        # One subscription for every robot's commands: one transport callback thread instead of
        # one per robot. Commands to robots hosted elsewhere are dropped in _poll; the queue holds
        # what a queue per robot held. In real time the loop reads them at its own pace (the wall
        # clock paces it, a command never wakes it), so they wait undecoded for the read: no
        # callback thread at all.
        self.cmd_sub: Subscription[WheelCommand] = bus.subscribe(
            keys.cmd_key(fleet, keys.ANY),
            WheelCommand,
            mode="queue",
            maxlen=64 * len(robots),
            polled=not lockstep,
        )
        #: (step, robots known to have been heard for it): how far _answered's scan got.
        self._heard_upto = (0, 0)
        if lockstep:
            # The loop has nothing to do until the step's last answer is here: one wake-up a step
            # instead of one per robot.
            self.cmd_sub.wake_when(self._answered)
        served = simulated_spec(spec, noise)
        self.spec_served = [
            bus.serve(keys.spec_key(fleet, rid), lambda: served) for rid, _ in robots
        ]
        self.token = bus.declare_token(keys.alive_key(fleet, "sim", ctx.robot_id))
        self.estop = AgentLatches(bus, fleet)
        self.status = StatusPublisher(ctx, "sim", None, latches=self.estop)
        self.step = 0
        self.lapsed: list[str] = []
        self.timeouts = 0

    # -- commands -------------------------------------------------------------------------------
    def _answered(self, rec: Received[WheelCommand]) -> bool:
        """Transport thread: whether ``rec`` completes the current step's answers.

        Each robot's heard step only grows, so robots found answered stay answered for this step
        and the scan resumes where it stopped: O(robots) per step, not per message. A stale scan
        state (another delivering thread, a step change) can only wake the loop early, which
        costs a pass, never a wake-up."""
        robot = self._by_key.get(rec.key)
        if robot is None:
            return False
        step = rec.message.step
        if step > robot.heard_step:
            robot.heard_step = step
        want = self.step
        at, i = self._heard_upto
        if at != want:
            i = 0
        robots = self.robots
        n = len(robots)
        while i < n and robots[i].heard_step >= want:
            i += 1
        self._heard_upto = (want, i)
        return i == n

    def _poll(self) -> None:
        change = self.estop.poll()
        if change == "estop":
            self.world.brake()
            for r in self.robots:
                r.left = r.right = 0.0
                r.expires_ns = 0
            log.info("e-stop: all wheels braked")
        now = time.time_ns()
        by_key, stopped = self._by_key, self.estop.stopped
        for rec in self.cmd_sub.drain():
            robot = by_key.get(rec.key)
            if robot is None:
                continue
            ttl = robot.gate.accept(rec, now)
            if ttl is None:
                continue
            cmd = rec.message
            if cmd.step > robot.answered_step:
                robot.answered_step = cmd.step
            if stopped:
                continue
            robot.left, robot.right = saturate_wheels(self.spec, cmd.left, cmd.right)
            robot.expires_ns = now + int(ttl * NS)

    def _apply(self) -> None:
        now = time.time_ns()
        n = len(self.robots)
        left = [0.0] * n
        right = [0.0] * n
        lapsed: list[str] = []
        lockstep, step, stopped = self.lockstep, self.step, self.estop.stopped
        for i, r in enumerate(self.robots):
            # Lockstep: each command is valid for its step only; real time: for its ttl.
            live = (r.answered_step >= step) if lockstep else now < r.expires_ns
            if live and not stopped:
                left[i], right[i] = r.left, r.right
            elif not live and not lockstep:
                lapsed.append(r.robot_id)
        self.lapsed = lapsed
        self.world.set_command_lists(left, right)

    # -- feedback -------------------------------------------------------------------------------
    def publish(self) -> None:
        w = self.world
        t, step, tpr = float(w.t), self.step, w.ticks_per_rev
        by_ticks = self.every_ticks > 0 and not self.lockstep
        isfinite = math.isfinite
        # Corked: the step's messages go to the transport together, in shared batches, rather
        # than each finding the link idle between two encodes and going as a write of its own.
        readings = w.readings()
        with CorkedPass(self.ctx.bus) as held:
            for r, (lt, rt, heading, sl, sr, x, y, theta, v, om, s) in zip(
                self.robots, readings, strict=True
            ):
                if by_ticks:
                    last = r.ticks_at_last_report
                    moved = max(abs(lt - last[0]), abs(rt - last[1]))
                    if moved < self.every_ticks:
                        continue
                    r.ticks_at_last_report = (lt, rt)
                r.enc_pub.put(
                    EncoderFeedback(
                        left_ticks=lt,
                        right_ticks=rt,
                        ticks_per_rev=tpr,
                        robot_time=t,
                        step=step,
                        heading=heading if isfinite(heading) else None,
                        left_speed=sl,
                        right_speed=sr,
                    )
                )
                r.truth_pub.put(
                    Pose(x=x, y=y, theta=theta, v=v, w=om, arc_length=s, robot_time=t, step=step)
                )
                held.tick()
            if self.sensors is not None:
                self._publish_relative(t, step, readings)

    def _publish_relative(self, t: float, step: int, readings: list[Any]) -> None:
        assert self.sensors is not None
        xs, ys, ths = ([r[i] for r in readings] for i in (5, 6, 7))
        seen = self.sensors.measure(xs, ys, ths, t, step)
        for (pub, target), m in zip(self.relative_pubs, seen, strict=True):
            if m is not None:
                pub.put(
                    RelativeMeasurement(
                        range=m.range,
                        bearing=m.bearing,
                        heading=m.heading,
                        range_std=m.range_std,
                        bearing_std=m.bearing_std,
                        heading_std=m.heading_std,
                        robot_time=m.robot_time,
                        step=m.step,
                        sensor=m.sensor,
                        target=target,
                    )
                )

    def wait_answers(self) -> None:
        """Lockstep: block until every robot answered the current step, or the step timeout."""
        give_up = time.monotonic() + self.step_timeout
        # Whatever set it so far is read by the poll below; a set left over from the previous
        # step would only cost a wasted pass.
        self.ctx.bus.wakeup.clear()
        while not self.ctx.stop.is_set():
            self._poll()
            missing = [r.robot_id for r in self.robots if r.answered_step < self.step]
            if not missing:
                return
            if time.monotonic() > give_up:
                self.timeouts += 1
                self.ctx.app_rejected["lockstep_timeout"] += 1
                log.warning(
                    "step %d: no answer from %s within %.1f s",
                    self.step,
                    missing,
                    self.step_timeout,
                )
                return
            self.ctx.bus.wakeup.wait(0.05)
            self.ctx.bus.wakeup.clear()

    def advance(self) -> None:
        """One control period: events, publish step k, (lockstep: wait for answers), apply, step.

        Events (e-stop, commands) are read before publishing too, so the feedback and truth of
        step k already show a brake that arrived during the previous period."""
        self._poll()
        self.publish()
        if self.lockstep:
            self.wait_answers()
        else:
            self._poll()
        self._apply()
        self.world.step(self.substeps)
        self.step += 1
        state = "stopped" if self.estop.stopped else "tracking"
        if self.lockstep:
            detail = f"lockstep timeouts {self.timeouts}"
        else:
            # The failsafe in action: robots whose command's time-to-live has lapsed coast to 0.
            detail = f"no fresh command: {','.join(self.lapsed)}" if self.lapsed else ""
        self.status.update(state, detail=detail, robot_time=float(self.world.t))

    def wait_for_agents(self, timeout: float) -> None:
        """Lockstep start: every hosted robot's agent must be alive before step 0 goes out."""
        watch = self.ctx.bus.watch_alive(keys.alive_key(self.ctx.fleet, keys.ANY, keys.ANY))
        give_up = time.monotonic() + timeout
        want = {r.robot_id for r in self.robots}
        while not self.ctx.stop.is_set():
            alive = {keys.parse_key(k).robot for k in watch.alive()}
            if want <= alive:
                return
            if time.monotonic() > give_up:
                raise ConfigError(
                    f"lockstep: agents for {sorted(want - alive)} not alive after {timeout:.0f} s"
                )
            self.ctx.bus.wakeup.wait(0.1)
            self.ctx.bus.wakeup.clear()

    def run(self, duration: float | None, realtime_factor: float = 1.0) -> None:
        period = self.substeps * self.world.dt
        t0 = time.monotonic()
        end_step = None if duration is None else round(duration / period)
        while not self.ctx.stop.is_set():
            if end_step is not None and self.step >= end_step:
                break
            self.advance()
            if not self.lockstep:
                # Pacing the simulated plant against the wall clock (not synchronisation).
                lag = t0 + self.step * period / realtime_factor - time.monotonic()
                if lag > 0:
                    self.ctx.stop.wait(lag)
        # No feedback after the last step: nobody acts on it, and a run's metrics cover exactly
        # its steps (as ``convoy track``'s do).
        self.world.brake()
        self.world.set_commands(np.zeros(len(self.robots)), np.zeros(len(self.robots)))


@dataclass(frozen=True, kw_only=True)
class SimOptions:
    """``convoy sim``: the simulated robots and their world (times in s).

    Attributes:
        bus: the fleet's bus.
        id: this simulator's id.
        robots: the hosted robots; one without a start pose starts at (0, 0) facing +y.
        robot_profile, noise, noise_file, noise_set: the plant (a profile name, a noise profile
            name, a TOML file of overrides, and ``(FIELD, VALUE)`` overrides).
        seed: the noise's seed, 0..2**32-1.
        dt, control_dt: the simulation step and the feedback period.
        every_ticks: report every N encoder ticks instead of every period (0: every period).
        lockstep, step_timeout, start_timeout: lockstep stepping, how long a step waits for its
            commands, and how long the start waits for every agent.
        relative, sees: the relative sensor model and ``(observer, target)`` id pairs.
        max_ttl, clocks_unsynced: the robots' own rules for commands (``CommandGate``).
        speed: simulated s per wall s in real time.
        duration: simulated s, then exit (None: run until stopped).
    """

    bus: BusOptions
    id: str = "sim"
    robots: tuple[RobotEntry, ...] = ()
    robot_profile: str = "default"
    noise: str = "realistic"
    noise_file: str | None = None
    noise_set: tuple[tuple[str, str], ...] = ()
    seed: int = 0
    dt: float = 0.01
    control_dt: float = 0.02
    every_ticks: int = 0
    lockstep: bool = False
    relative: str = "none"
    sees: tuple[tuple[str, str], ...] = ()
    step_timeout: float = 5.0
    max_ttl: float = DEFAULT_MAX_TTL
    clocks_unsynced: bool = False
    start_timeout: float = 30.0
    speed: float = 1.0
    duration: float | None = None


def run_sim(opts: SimOptions) -> int:
    if not opts.robots:
        raise ConfigError("convoy sim needs at least one --robot ID[@x,y,heading_deg]")
    robots = [(e.robot_id, e.start or DEFAULT_START) for e in opts.robots]
    ids = [r for r, _ in robots]
    if len(set(ids)) != len(ids):
        raise ConfigError(f"--robot ids must be unique, got {ids}")
    if opts.every_ticks < 0:
        raise ConfigError(f"--every-ticks must be >= 0, got {opts.every_ticks}")
    if not 0 <= opts.seed < 2**32:
        raise ConfigError(f"--seed must be in 0..2**32-1, got {opts.seed}")
    overrides = dict(opts.noise_set)
    noise = load_profile(opts.noise, toml_path=opts.noise_file, overrides=overrides or None)
    spec = PROFILES[opts.robot_profile]
    sim_id = keys.validate_id(opts.id, "--id")
    control_substeps(opts.control_dt, opts.dt)  # refused here, before the session opens
    sensor = load_sensor(opts.relative)
    sees = opts.sees
    if sensor is not None and not sees:
        raise ConfigError("--relative needs --sees OBSERVER=TARGET for each robot that measures")
    for o, t in sees:
        if o not in ids or t not in ids or o == t:
            raise ConfigError(f"--sees {o}={t}: both must be distinct robots given by --robot")
    with agent_session(opts.bus, "sim", sim_id) as ctx:
        host = SimHost(
            ctx,
            robots,
            spec,
            noise,
            dt=opts.dt,
            control_dt=opts.control_dt,
            seed=opts.seed,
            every_ticks=opts.every_ticks,
            lockstep=opts.lockstep,
            step_timeout=opts.step_timeout,
            max_ttl=opts.max_ttl,
            check_stamps=not opts.clocks_unsynced,
            relative=sensor,
            sees=sees,
        )
        if opts.lockstep:
            host.wait_for_agents(opts.start_timeout)
        host.run(opts.duration, opts.speed)
    return 0
