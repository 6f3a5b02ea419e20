"""``convoy track``: a deterministic in-process closed-loop run, no middleware.

The same estimator, controllers, follower logic and simulator as the distributed agents, stepped in
one process in a fixed order, so it is the reference the distributed runs are compared against.

Step order (shared with lockstep runs, which is what makes them comparable): at control step k
every robot gets its encoder feedback of step k; the leader decides on it; a follower decides on it
with its predecessor's pose of step k-1 (none at k = 0: it holds); then the world advances one
control period.
"""

from __future__ import annotations

import csv
import json
import math
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from convoy.agents.core.build import FOLLOWER_MODES, RobotConfig, build_logic
from convoy.agents.core.logic import MAX_HEADWAY, Decision, FollowerLogic, LeaderLogic
from convoy.agents.core.metrics import MetricsRecorder, string_stability
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import CONTROLLERS, SHAPES, EncoderFeedback, Path, Pose
from convoy.protocol.robot import PROFILES, RobotSpec
from convoy.sim.noise import NoiseProfile, load_profile
from convoy.sim.relative import (
    SENSOR_NAMES,
    RelativeReading,
    RelativeSensors,
    SensorModel,
    load_sensor,
)
from convoy.sim.world import World, control_substeps, simulated_spec

__all__ = [
    "Progress",
    "RunSetup",
    "TrackOptions",
    "TrackResult",
    "chain_layout",
    "cmd_track",
    "run_track",
    "start_poses",
]

TOPOLOGIES = ("predecessor", "leader")


@dataclass(frozen=True, kw_only=True)
class RunSetup:
    """Everything that defines a run; validated at construction with errors naming the field."""

    shape: str = "circle"
    size: float = 1.0
    speed: float = 0.2
    points: tuple[tuple[float, float], ...] = ()
    repetitions: int = 1
    controller: str = "smc"
    followers: int = 2
    gap: float = 0.30
    topology: str = "predecessor"
    follower_mode: str = "track"
    noise: str = "realistic"
    noise_profile: NoiseProfile | None = None
    duration: float = 60.0
    seed: int = 0
    control_dt: float = 0.02
    sim_dt: float = 0.01
    #: The robots' profile (a name in :data:`~convoy.protocol.robot.PROFILES`), and its spec
    #: unless ``spec`` is given.
    robot_profile: str = "default"
    spec: RobotSpec | None = None
    start: tuple[float, float, float] = (0.0, 0.0, math.pi / 2)
    #: The leader robot's true start pose minus the reference start (m, m, rad), known to its
    #: estimator: a tracking-convergence test. Followers start behind the reference start.
    robot_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    #: Each follower's relative sensor on the robot it follows (a name in
    #: :data:`~convoy.sim.relative.SENSOR_NAMES`; ``none``: no sensor, today's run).
    relative: str = "none"
    #: The sensor's model when not the named one's (overrides from the command line).
    relative_model: SensorModel | None = None
    #: A follower's constant time headway, s (0: constant spacing).
    headway: float = 0.0

    def __post_init__(self) -> None:
        if self.robot_profile not in PROFILES:
            raise ConfigError(
                f"--robot-profile must be one of {', '.join(sorted(PROFILES))}, "
                f"got {self.robot_profile!r}"
            )
        if self.spec is None:
            object.__setattr__(self, "spec", PROFILES[self.robot_profile])
        if len(self.robot_offset) != 3 or not all(math.isfinite(v) for v in self.robot_offset):
            raise ConfigError(f"robot_offset must be 3 finite numbers, got {self.robot_offset!r}")
        if self.shape not in SHAPES:
            raise ConfigError(f"--shape must be one of {', '.join(SHAPES)}, got {self.shape!r}")
        if self.controller not in CONTROLLERS:
            raise ConfigError(
                f"--controller must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        if self.topology not in TOPOLOGIES:
            raise ConfigError(f"--topology must be one of {', '.join(TOPOLOGIES)}")
        if self.follower_mode not in FOLLOWER_MODES:
            raise ConfigError(f"--follower-mode must be one of {', '.join(FOLLOWER_MODES)}")
        if not 0 <= self.followers <= 200:
            raise ConfigError(f"--followers must be in 0..200, got {self.followers}")
        for name in ("size", "speed", "gap", "duration"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"--{name} must be a positive number, got {v}")
        if self.duration > 24 * 3600:
            raise ConfigError("--duration must be at most 86400 s")
        control_substeps(self.control_dt, self.sim_dt)
        if self.relative not in SENSOR_NAMES:
            raise ConfigError(
                f"--relative must be one of {', '.join(SENSOR_NAMES)}, got {self.relative!r}"
            )
        if not (math.isfinite(self.headway) and 0.0 <= self.headway <= MAX_HEADWAY):
            raise ConfigError(f"--headway must be in 0..{MAX_HEADWAY} s, got {self.headway}")

    @property
    def robot_spec(self) -> RobotSpec:
        assert self.spec is not None  # set in __post_init__
        return self.spec

    @property
    def substeps(self) -> int:
        return round(self.control_dt / self.sim_dt)

    @property
    def steps(self) -> int:
        return round(self.duration / self.control_dt)

    def sensor(self) -> SensorModel | None:
        if self.relative_model is not None:
            return self.relative_model
        return load_sensor(self.relative)

    def profile(self) -> NoiseProfile:
        return self.noise_profile if self.noise_profile is not None else load_profile(self.noise)

    def path(self) -> Path:
        return Path(
            path_id=1,
            shape=self.shape,
            size=self.size,
            speed=self.speed,
            start_x=self.start[0],
            start_y=self.start[1],
            start_theta=self.start[2],
            repetitions=self.repetitions,
            points=self.points,
        )


def robot_ids(followers: int) -> list[str]:
    return ["L"] + [f"F{i}" for i in range(1, followers + 1)]


def chain_layout(followers: int, gap: float, topology: str) -> list[tuple[str, str | None, float]]:
    """(id, follows, gap along its reference) for the leader and each follower."""
    ids = robot_ids(followers)
    out: list[tuple[str, str | None, float]] = [(ids[0], None, 0.0)]
    for i in range(1, followers + 1):
        if topology == "leader":
            out.append((ids[i], ids[0], i * gap))
        else:
            out.append((ids[i], ids[i - 1], gap))
    return out


def start_poses(
    followers: int, gap: float, start: tuple[float, float, float] = (0.0, 0.0, math.pi / 2)
) -> list[tuple[float, float, float]]:
    """The leader at ``start``; follower i at i * gap straight behind it, same heading (paper)."""
    x0, y0, th = start
    return [
        (x0 - i * gap * math.cos(th), y0 - i * gap * math.sin(th), th) for i in range(followers + 1)
    ]


def robot_configs(run: RunSetup) -> list[RobotConfig]:
    """Every robot's logic configuration, in layout order, from the run and the simulated robots'
    own spec (the one the simulator serves): the demo's agents end up with exactly these."""
    robot = simulated_spec(run.robot_spec, run.profile())
    layout = chain_layout(run.followers, run.gap, run.topology)
    poses = start_poses(run.followers, run.gap, run.start)
    dx, dy, dth = run.robot_offset
    poses[0] = (poses[0][0] + dx, poses[0][1] + dy, poses[0][2] + dth)
    # Every follower of the leader keeps a trail reaching past the last one's gap.
    window = max(2.0, run.gap * (len(layout) + 2)) if run.topology == "leader" else None
    return [
        RobotConfig(
            follows=follows,
            start=poses[i],
            controller=run.controller,
            gap=gap if follows is not None else RobotConfig.gap,
            mode=run.follower_mode,
            window=window if follows is not None else None,
            headway=run.headway if follows is not None else 0.0,
        ).with_robot(robot)
        for i, (_, follows, gap) in enumerate(layout)
    ]


def feedback_of(world: World, i: int, step: int) -> EncoderFeedback:
    heading = float(world.compass()[i])
    return EncoderFeedback(
        left_ticks=int(world.left_ticks[i]),
        right_ticks=int(world.right_ticks[i]),
        ticks_per_rev=world.ticks_per_rev,
        robot_time=float(world.t),
        step=step,
        heading=heading if math.isfinite(heading) else None,
        left_speed=float(world.wheel_speed[i, 0]),
        right_speed=float(world.wheel_speed[i, 1]),
    )


@dataclass
class TrackResult:
    report: dict[str, Any]
    recorder: MetricsRecorder
    layout: list[tuple[str, str | None, float]]
    #: Each follower's relative-sensor counts by id (empty without a sensor).
    relative: dict[str, dict[str, int]] = field(default_factory=dict)
    #: The control period, s (the recorder's sample interval).
    control_dt: float = 0.02

    def string_stability(self) -> dict[str, Any]:
        """The chain's spacing-error amplification (:func:`~convoy.agents.core.metrics.
        string_stability`), kept out of ``report`` so its keys stay what they are."""
        return string_stability(self.recorder, dt=self.control_dt)


#: Called before each control step with the step and every robot's logic, in layout order: how a
#: test disturbs a run (a leader's speed step) without a second copy of the loop.
StepHook = Callable[[int, list[LeaderLogic | FollowerLogic]], None]


def run_track(
    run: RunSetup,
    progress: Callable[[float], None] | None = None,
    *,
    before_step: StepHook | None = None,
) -> TrackResult:
    """Run the whole convoy in-process and return the metrics report."""
    layout = chain_layout(run.followers, run.gap, run.topology)
    configs = robot_configs(run)
    poses = [c.start_pose for c in configs]
    n = len(layout)
    world = World(
        run.robot_spec, n, run.profile(), dt=run.sim_dt, seed=run.seed, poses=np.array(poses)
    )
    logics = [build_logic(c) for c in configs]
    leader = logics[0]
    assert isinstance(leader, LeaderLogic)
    traj = leader.set_path(run.path())
    followers = [fl for fl in logics[1:] if isinstance(fl, FollowerLogic)]
    rec = MetricsRecorder()
    series = []
    index = {rid: i for i, (rid, _, _) in enumerate(layout)}
    for i, (rid, follows, g) in enumerate(layout):
        series.append(
            rec.robot(
                rid,
                "leader" if i == 0 else "follower",
                follows,
                gap=g,
                start_gap=g,
                reference=traj if i == 0 else None,
            )
        )
    prev_poses: list[Pose | None] = [None] * n
    prev_leader_fb: EncoderFeedback | None = None
    left = np.zeros(n)
    right = np.zeros(n)
    report_every = max(1, run.steps // 100)
    model = run.sensor()
    sensors = None
    if model is not None and run.follower_mode == "track" and n > 1:
        # Follower j (world index j) measures the robot it follows.
        pairs = [(j, index[layout[j][1] or "L"]) for j in range(1, n)]
        sensors = RelativeSensors(model, pairs, seed=run.seed)
    readings: list[RelativeReading | None] = [None] * n
    for k in range(run.steps):
        if before_step is not None:
            before_step(k, logics)
        fbs = [feedback_of(world, i, k) for i in range(n)]
        if sensors is not None:
            truth = (world.x.tolist(), world.y.tolist(), world.theta.tolist())
            readings = [None, *sensors.measure(*truth, fbs[0].robot_time, k)]
        decisions: list[Decision] = [leader.on_feedback(fbs[0])]
        for j, fl in enumerate(followers, start=1):
            pred_i = index[layout[j][1] or "L"]
            if run.follower_mode == "mimic" and prev_leader_fb is not None:
                fl.on_leader_feedback(prev_leader_fb)
            # The envelope passes down the chain as the agents' statuses pass it (the newest).
            fl.envelope = logics[pred_i].envelope
            pred = prev_poses[pred_i]
            fresh = (
                (prev_leader_fb is not None) if run.follower_mode == "mimic" else pred is not None
            )
            decisions.append(fl.on_feedback(fbs[j], pred, fresh, readings[j]))
        # The spacing each follower's law just steered for (under a time headway it moves with
        # the predecessor's speed), so the metrics measure the error against the policy.
        desired = [None, *(fl.follower.gap for fl in followers)]
        for i, d in enumerate(decisions):
            left[i], right[i] = d.left, d.right
            p = d.pose
            series[i].add(
                fbs[i].robot_time,
                (float(world.x[i]), float(world.y[i]), float(world.theta[i]), float(world.s[i])),
                (p.x, p.y, p.theta, p.arc_length),
                d.ref,
                (float(world.wheel_speed[i, 0]), float(world.wheel_speed[i, 1])),
                desired[i],
            )
            prev_poses[i] = p
        prev_leader_fb = fbs[0]
        world.set_commands(left, right)
        world.step(run.substeps)
        if progress is not None and k % report_every == 0:
            progress(world.t)
    counts = {}
    if sensors is not None:
        counts = {layout[j][0]: c for j, c in enumerate(sensors.counts(), start=1)}
    return TrackResult(rec.report(), rec, layout, counts, run.control_dt)


def write_series(result: TrackResult, path: str) -> None:
    """The paper's comparison series: leader minus each follower, x, y, theta over time (CSV)."""
    leader = result.layout[0][0]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "follower", "dx_m", "dy_m", "dtheta_rad"])
        for rid, _, _ in result.layout[1:]:
            for row in result.recorder.comparison_series(leader, rid):
                w.writerow(
                    [f"{row[0]:.3f}", rid, f"{row[1]:.6f}", f"{row[2]:.6f}", f"{row[3]:.6f}"]
                )


@dataclass(frozen=True, kw_only=True)
class TrackOptions:
    """``convoy track``: one deterministic in-process run and where its results go.

    Attributes:
        run: what is run.
        series: a CSV file of leader-minus-follower x, y, theta (None: none).
        report: a JSON file of the report (None: none).
        json: print the JSON report instead of a table; quiet: no progress line.
    """

    run: RunSetup
    series: str | None = None
    report: str | None = None
    json: bool = False
    quiet: bool = False


def cmd_track(opts: TrackOptions) -> int:
    from convoy.agents.core.metrics import format_string_table, format_table

    run = opts.run
    progress = Progress(run.duration, quiet=opts.quiet or opts.json)
    result = run_track(run, progress)
    progress.done()
    if opts.series:
        write_series(result, opts.series)
    report = result.report
    stability = result.string_stability()
    if stability["links"] or result.relative:
        # Beside the report's own keys, which stay what they are.
        report = {**report, "string_stability": stability, "relative": result.relative}
    if opts.report:
        with open(opts.report, "w") as fh:
            json.dump(report, fh, indent=2)
    if opts.json:
        print(json.dumps(report, indent=2))
    else:
        print(format_table(result.report))
        if stability["links"]:
            print(format_string_table(stability))
    return 0


class Progress:
    """A one-line progress display on a terminal; silent when not a TTY or when quiet."""

    def __init__(self, total: float, *, quiet: bool = False, label: str = "sim") -> None:
        self.total = total
        self.enabled = (not quiet) and sys.stderr.isatty()
        self.label = label

    def __call__(self, t: float) -> None:
        if self.enabled:
            frac = min(1.0, t / self.total) if self.total > 0 else 1.0
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r{self.label} {t:7.2f}/{self.total:.2f} s [{bar:<30}]")
            sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()
