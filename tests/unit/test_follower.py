"""Followers on the ideal unicycle: the trail, gap keeping with curvature feed-forward, stops,
reversals and holds, chains of 10 in both topologies, and the open-loop mimic follower."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from control_sim import DT, Unicycle
from convoy.agents.core.controllers import to_wheels
from convoy.agents.core.follower import MimicFollower, PathFollower, Trail
from convoy.agents.core.trajectories import Trajectory, make_trajectory
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec, unicycle_to_wheels

SPEC = RobotSpec()
GAP = 0.30


# ------------------------------------------------------------------ Trail


def test_trail_is_seeded_with_a_straight_segment_behind_the_start() -> None:
    trail = Trail(1.0, 2.0, math.pi / 2, 0.0, window=1.0)
    x, y, th, k = trail.at(-GAP)
    assert (x, y, th, k) == pytest.approx((1.0, 2.0 - GAP, math.pi / 2, 0.0), abs=1e-12)
    assert trail.distance_to(1.0, 1.5) < 1e-12
    assert trail.latest_s == 0.0 and trail.oldest_s == pytest.approx(-1.0)


def test_trail_interpolates_a_circle_with_its_curvature() -> None:
    r = 0.5
    trail = Trail(0.0, 0.0, math.pi / 2, 0.0, window=2.0)
    for k in range(1, 800):
        s = k * 0.002
        a = s / r
        trail.add(-r + r * math.cos(a), r * math.sin(a), math.pi / 2 + a, s)
    x, y, th, kappa = trail.at(1.0)
    assert (x, y) == pytest.approx((-r + r * math.cos(2.0), r * math.sin(2.0)), abs=1e-5)
    assert th == pytest.approx(math.pi / 2 + 2.0 - 2 * math.pi, abs=1e-9)  # wrapped
    assert kappa == pytest.approx(1 / r, rel=1e-6)
    s_p, lat = trail.project(-r + 0.6 * math.cos(1.0), 0.6 * math.sin(1.0), 0.0, 1.5)
    assert s_p == pytest.approx(r * 1.0, abs=1e-4) and lat == pytest.approx(-0.1, abs=1e-4)


def test_trail_dedupes_tiny_moves_and_stays_bounded() -> None:
    trail = Trail(0.0, 0.0, 0.0, 0.0, window=1.0, max_points=256)
    assert not trail.add(1e-5, 0.0, 0.0, 1e-5)  # below min_ds
    assert not trail.add(0.5, 0.0, 0.0, -0.1)  # going backwards is not recorded
    for k in range(1, 100_000):
        trail.add(k * 1e-3, 0.0, 0.0, k * 1e-3)
    assert len(trail) <= 256
    assert trail.latest_s == pytest.approx(99.999, abs=0.01)
    assert trail.oldest_s <= trail.latest_s - trail.window  # the window is still covered
    assert trail.oldest_s > trail.latest_s - 2 * trail.window  # and not much more
    assert trail.at(trail.latest_s - 0.5)[0] == pytest.approx(trail.latest_s - 0.5, abs=1e-9)


def test_trail_rejects_bad_construction() -> None:
    with pytest.raises(ConfigError, match="window"):
        Trail(0, 0, 0, window=0.0)
    with pytest.raises(ConfigError, match="max_points"):
        Trail(0, 0, 0, max_points=3)


# ------------------------------------------------------------------ PathFollower


@dataclass
class Body:
    """A robot on the ideal unicycle plus the pose fields a follower publishes."""

    robot: Unicycle

    @property
    def pose(self) -> tuple[float, float, float, float, float]:
        r = self.robot
        return r.x, r.y, r.theta, r.v, r.s


def behind(traj: Trajectory, dist: float) -> Body:
    x0, y0, t0 = traj.start
    robot = Unicycle(SPEC, x0 - dist * math.cos(t0), y0 - dist * math.sin(t0), t0, s=-dist)
    return Body(robot)


def drive(body: Body, v: float, w: float) -> None:
    body.robot.step(*to_wheels(SPEC, v, w))


@dataclass
class ChainRun:
    lateral: np.ndarray  # (steps, followers) signed lateral error to the predecessor's trail
    gap_error: np.ndarray
    path_dev: np.ndarray  # (samples, followers) distance to the leader's reference path
    bodies: list[Body]
    states: list[list[str]]


def run_chain(
    traj: Trajectory,
    n: int = 1,
    topology: str = "predecessor",
    controller: str = "kanayama",
    extra: float = 3.0,
) -> ChainRun:
    """The leader drives the reference exactly; followers start in line, ``GAP`` apart."""
    followers = []
    for i in range(1, n + 1):
        if topology == "predecessor":
            followers.append(PathFollower(SPEC, GAP, controller))
        else:
            followers.append(PathFollower(SPEC, i * GAP, controller, window=i * GAP + 1.0))
    bodies = [behind(traj, i * GAP) for i in range(1, n + 1)]
    steps = int((traj.duration + extra) / DT)
    lat = np.zeros((steps, n))
    gap = np.zeros((steps, n))
    dev = []
    states: list[list[str]] = [[] for _ in range(n)]
    for k in range(steps):
        ref = traj.sample(k * DT)
        leader = (ref.x, ref.y, ref.theta, ref.v, ref.s)
        outs = []
        for i, (f, b) in enumerate(zip(followers, bodies, strict=True)):
            pred = leader if topology == "leader" or i == 0 else bodies[i - 1].pose
            outs.append(f.compute(b.robot.x, b.robot.y, b.robot.theta, *pred, DT))
        for i, (out, b) in enumerate(zip(outs, bodies, strict=True)):
            drive(b, out.v, out.w)
            lat[k, i], gap[k, i] = out.lateral_error, out.gap_error
            states[i].append(out.state)
        if k % 20 == 0:
            dev.append(
                [
                    traj.lateral_distance(b.robot.x, b.robot.y) if b.robot.s > 0 else 0.0
                    for b in bodies
                ]
            )
    return ChainRun(lat, gap, np.array(dev), bodies, states)


def test_follower_keeps_its_gap_on_the_figure8() -> None:
    traj = make_trajectory("figure8", 0.5, 0.2, spec=SPEC)
    run = run_chain(traj, 1)
    assert np.abs(run.lateral).max() < 0.002  # < 2 mm off the leader's path, ideal
    assert run.path_dev.max() < 0.002
    assert math.sqrt(float(np.mean(run.gap_error**2))) < 0.002  # rms gap error
    assert abs(run.gap_error[-1, 0]) < 0.002  # at rest at the gap when the leader stops
    assert set(run.states[0]) == {"tracking"}
    end = run.bodies[0].robot
    assert end.v == pytest.approx(0.0, abs=1e-3)
    # "30 cm behind" is arc length: the follower ends 0.30 m of path behind the leader.
    assert end.s == pytest.approx(traj.length - GAP, abs=0.002)


def test_smc_inner_law_also_keeps_the_path() -> None:
    traj = make_trajectory("figure8", 0.4, 0.2, spec=SPEC)
    run = run_chain(traj, 1, controller="smc")
    assert np.abs(run.lateral).max() < 0.002
    assert math.sqrt(float(np.mean(run.gap_error**2))) < 0.005


def test_straight_line_distance_dips_on_a_curve_while_the_arc_gap_holds() -> None:
    traj = make_trajectory("circle", 0.15, 0.1, spec=SPEC)
    follower = PathFollower(SPEC, GAP)
    body = behind(traj, GAP)
    chord = []
    for k in range(int(traj.duration / DT)):
        ref = traj.sample(k * DT)
        out = follower.compute(
            body.robot.x, body.robot.y, body.robot.theta, ref.x, ref.y, ref.theta, ref.v, ref.s, DT
        )
        drive(body, out.v, out.w)
        if k > 0.6 * traj.duration / DT:
            chord.append(math.hypot(ref.x - body.robot.x, ref.y - body.robot.y))
            assert abs(out.gap_error) < 0.002
    expected = 2 * 0.15 * math.sin(GAP / (2 * 0.15))  # chord of a 0.30 m arc on r = 0.15 m
    assert np.median(chord) == pytest.approx(expected, abs=0.003)
    assert expected < 0.26


def test_predecessor_stop_brings_the_follower_to_rest_at_the_gap() -> None:
    # The leader drives 1 m and stops (a line ends at rest), then stays stopped for 5 s.
    traj = make_trajectory("line", 1.0, 0.2, spec=SPEC)
    run = run_chain(traj, 1, extra=5.0)
    end = run.bodies[0].robot
    assert end.v == pytest.approx(0.0, abs=1e-4)
    assert run.gap_error[-1, 0] == pytest.approx(0.0, abs=0.002)
    assert math.hypot(end.x, end.y - (1.0 - GAP)) < 0.002
    assert set(run.states[0]) == {"tracking"}  # a stop is not a hold


def test_predecessor_reversing_makes_the_follower_hold() -> None:
    f = PathFollower(SPEC, GAP)
    out = f.compute(0.0, -GAP, math.pi / 2, 0.0, 0.0, math.pi / 2, 0.0, 0.0, DT)
    assert out.state == "tracking"
    for k in range(1, 100):  # predecessor drives forward 0.2 m
        out = f.compute(0.0, -GAP, math.pi / 2, 0.0, k * 0.002, math.pi / 2, 0.2, k * 0.002, DT)
    assert out.state == "tracking" and out.v > 0
    # Reversing: speed < 0, then arc length decreasing while the reported speed is 0.
    back = f.compute(0.0, -GAP, math.pi / 2, 0.0, 0.19, math.pi / 2, -0.05, 0.19, DT)
    assert (back.v, back.w, back.state) == (0.0, 0.0, "holding")
    back = f.compute(0.0, -GAP, math.pi / 2, 0.0, 0.18, math.pi / 2, 0.0, 0.18, DT)
    assert (back.v, back.w, back.state) == (0.0, 0.0, "holding")
    # Forward again beyond the trail's newest point: tracking resumes.
    fwd = f.compute(0.0, -GAP, math.pi / 2, 0.0, 0.21, math.pi / 2, 0.2, 0.21, DT)
    assert fwd.state == "tracking" and fwd.v > 0


def test_hold_and_non_finite_input_give_a_zero_command() -> None:
    f = PathFollower(SPEC, GAP)
    f.compute(0.0, -GAP, math.pi / 2, 0.0, 0.1, math.pi / 2, 0.2, 0.1, DT)
    held = f.hold()
    assert (held.v, held.w, held.state) == (0.0, 0.0, "holding")
    bad = f.compute(math.nan, 0.0, 0.0, 0.0, 0.1, math.pi / 2, 0.2, 0.1, DT)
    assert (bad.v, bad.w, bad.state) == (0.0, 0.0, "holding")


def test_follower_command_is_always_bounded() -> None:
    rng = np.random.default_rng(1)
    f = PathFollower(SPEC, GAP)
    w_lim = SPEC.max_linear_speed / SPEC.half_track
    s = 0.0
    for _ in range(2000):
        s += abs(rng.normal(0.002, 0.002))
        ox, oy, px, py = (float(c) for c in rng.uniform(-3, 3, 4))
        oth, pth = (float(c) for c in rng.uniform(-4, 4, 2))
        pv = float(rng.uniform(0, 0.5))
        out = f.compute(ox, oy, oth, px, py, pth, pv, s, DT)
        assert 0.0 <= out.v <= SPEC.max_linear_speed and abs(out.w) <= w_lim
        left, right = to_wheels(SPEC, out.v, out.w)
        assert max(abs(left), abs(right)) <= SPEC.max_wheel_speed * (1 + 1e-12)


def test_follower_validation() -> None:
    with pytest.raises(ConfigError, match="gap"):
        PathFollower(SPEC, 0.0)
    with pytest.raises(ConfigError, match="window"):
        PathFollower(SPEC, 1.0, window=0.5)
    with pytest.raises(ConfigError, match="unknown gain"):
        PathFollower(SPEC, GAP, nonsense=1.0)
    with pytest.raises(ConfigError, match="k_gap"):
        PathFollower(SPEC, GAP, k_gap=-1.0)


def wheel_profile(traj: Trajectory) -> float:
    """The largest wheel speed (rad/s) the reference itself asks for."""
    peak = 0.0
    for t in np.linspace(0.0, traj.duration, 2000):
        r = traj.sample(float(t))
        peak = max(peak, *(abs(x) for x in to_wheels(SPEC, r.v, r.w)))
    return peak


@pytest.mark.parametrize("soft", [False, True])
def test_a_follower_held_behind_closes_the_gap_without_a_sprint(soft: bool) -> None:
    # The leader drives on while the follower holds for 3 s (a partition): 0.6 m of arc lost.
    # Before the governor it closed that at the wheel cap (16.7 rad/s against a 7.1 rad/s
    # profile); now no wheel exceeds the profile + 10 %, and the gap still closes.
    traj = make_trajectory("circle", 1.0, 0.2, spec=SPEC)
    profile = wheel_profile(traj)
    f = PathFollower(SPEC, GAP)
    body = behind(traj, GAP)
    peak, gaps, lateral = 0.0, [], []
    for k in range(int(40.0 / DT)):
        ref = traj.sample(k * DT)
        if 1.0 <= k * DT < 4.0:
            out = f.hold()
        else:
            if soft and abs(k * DT - 4.0) < DT / 2:
                f.soft_start()  # what a resume does
            out = f.compute(*body.pose[:3], ref.x, ref.y, ref.theta, ref.v, ref.s, DT)
        drive(body, out.v, out.w)
        peak = max(peak, *(abs(x) for x in to_wheels(SPEC, out.v, out.w)))
        gaps.append(out.gap_error)
        lateral.append(abs(out.lateral_error))
    assert max(gaps) > 0.5  # it really fell behind
    assert peak <= 1.1 * profile, (peak, profile)
    # The gap closes, slowly: at most 5 % above the leader's speed until the leader stops at
    # the end of its lap (31.8 s), then at the floor of the cap.
    assert gaps[-1] < max(gaps) - 0.4, gaps[-1]
    # Near its predecessor's trail all along: the reference stays at most 2 cm ahead of the
    # follower (it was 0.6 m ahead, round the curve: 8.4 cm off the trail, at the wheel cap).
    assert max(lateral) < 0.04, max(lateral)


@pytest.mark.parametrize("topology", ["predecessor", "leader"])
def test_chain_of_ten(topology: str) -> None:
    traj = make_trajectory("figure8", 0.35, 0.2, spec=SPEC)
    run = run_chain(traj, 10, topology)
    worst = np.abs(run.lateral).max(axis=0)
    assert worst.max() < 0.002  # every follower within 2 mm of its predecessor's trail
    assert run.path_dev.max() < 0.003  # and of the leader's path
    assert np.sqrt(np.mean(run.gap_error**2, axis=0)).max() < 0.002
    if topology == "predecessor":
        # Curvature feed-forward stops lateral errors growing down the chain.
        assert worst[-1] <= 2 * worst[0]
    # At rest, each follower is GAP of arc behind its predecessor (to 2 mm). In the predecessor
    # topology those per-link errors add up along the chain; in the leader topology they cannot.
    ends = [traj.length] + [b.robot.s for b in run.bodies]
    for i in range(1, len(ends)):
        link = GAP if topology == "predecessor" else i * GAP
        ahead = ends[i - 1] if topology == "predecessor" else traj.length
        assert ahead - ends[i] == pytest.approx(link, abs=0.002)


# ------------------------------------------------------------------ MimicFollower


def run_mimic(traj: Trajectory, right_gain: float = 1.0) -> tuple[np.ndarray, MimicFollower]:
    """Leader drives the reference's wheel speeds open loop; the mimic replays its ticks."""
    mimic = MimicFollower(SPEC, GAP)
    leader = Unicycle(SPEC, *traj.start)
    follower = behind(traj, GAP).robot
    follower.right_gain = right_gain
    phi_l = phi_r = 0.0
    per_rad = SPEC.ticks_per_rev / (2 * math.pi)
    dev = []
    for k in range(int((traj.duration + 2.0) / DT)):
        t = k * DT
        mimic.on_leader_feedback(math.floor(phi_l * per_rad), math.floor(phi_r * per_rad), t)
        follower.step(*mimic.command(t))
        ref = traj.sample(t)
        left, right = unicycle_to_wheels(SPEC, ref.v, ref.w)
        leader.step(left, right)
        phi_l += left * DT
        phi_r += right * DT
        if k % 10 == 0:
            dev.append(traj.lateral_distance(follower.x, follower.y) if follower.s > 0 else 0.0)
    return np.array(dev), mimic


def test_mimic_follower_replays_the_leader_in_the_ideal_case() -> None:
    traj = make_trajectory("figure8", 0.5, 0.2, spec=SPEC)
    dev, mimic = run_mimic(traj)
    assert dev.max() < 0.005  # on the leader's path to within encoder quantisation
    assert dev[-1] < 0.002
    assert mimic.delay == pytest.approx(1.6, abs=0.2)  # 0.4 s ramp + 0.26 m at 0.2 m/s


def test_mimic_follower_drifts_with_a_wheel_gain_error() -> None:
    # The paper: "the error may be large in the follower path at the end". Open loop, a 2 %
    # right-wheel gain error is never corrected.
    traj = make_trajectory("figure8", 0.5, 0.2, spec=SPEC)
    dev, _ = run_mimic(traj, right_gain=1.02)
    assert dev[-1] > 0.10
    assert dev[len(dev) // 2 :].max() > 0.3
    assert dev[len(dev) // 2 :].max() > 5 * dev[: len(dev) // 10].max()  # grows along the path


def test_mimic_follower_waits_then_moves_with_the_leader_and_stays_saturated() -> None:
    mimic = MimicFollower(SPEC, GAP)
    assert mimic.command(0.0) == (0.0, 0.0)
    mimic.on_leader_feedback(0, 0, 0.0)
    assert mimic.command(0.01) == (0.0, 0.0)  # leader has not moved
    mimic.on_leader_feedback(10_000, 10_000, 0.02)  # a wild jump in the leader's ticks
    left, right = mimic.command(0.02)
    assert max(abs(left), abs(right)) <= SPEC.max_wheel_speed
    with pytest.raises(ConfigError, match="gap"):
        MimicFollower(SPEC, -1.0)


def _reference_project(trail: Trail, x: float, y: float, i0: int, i1: int) -> tuple[float, float]:
    """The search as a whole-array numpy expression (how it was first written)."""
    d = trail._buf[i0:i1]
    ax, ay, sa = d[:-1, 0], d[:-1, 1], d[:-1, 3]
    dx, dy, dsg = d[1:, 0] - ax, d[1:, 1] - ay, d[1:, 3] - sa
    l2 = np.maximum(dx * dx + dy * dy, 1e-18)
    u = np.clip(((x - ax) * dx + (y - ay) * dy) / l2, 0.0, 1.0)
    ex, ey = x - (ax + u * dx), y - (ay + u * dy)
    k = int(np.argmin(ex * ex + ey * ey))
    cross = float(dx[k] * ey[k] - dy[k] * ex[k])
    dist = math.hypot(float(ex[k]), float(ey[k]))
    return float(sa[k] + u[k] * dsg[k]), math.copysign(dist, cross) if dist > 0 else 0.0


def test_trail_lookups_are_bit_identical_to_whole_array_numpy() -> None:
    # The scalar look-ups and the cached segments must give numpy's own bits (the pinned runs
    # depend on it), through compactions too.
    rng = np.random.default_rng(4)
    trail = Trail(0.0, 0.0, 0.3, 0.0, window=0.6, max_points=64)
    s = 0.0
    for _ in range(400):
        s += float(rng.uniform(0.005, 0.02))
        trail.add(math.cos(s) + 0.01 * rng.normal(), math.sin(2 * s), float(rng.normal()), s)
        ss = trail._buf[: len(trail), 3]
        for q in (*rng.uniform(ss[0] - 0.05, ss[-1] + 0.05, 3), ss[0], ss[-1], ss[len(ss) // 2]):
            q = float(q)
            if ss[0] <= q <= ss[-1]:
                assert trail._theta_at(q) == float(np.interp(q, ss, trail._buf[: len(trail), 2]))
        px, py = math.cos(s) + float(rng.normal(0, 0.05)), math.sin(2 * s)
        assert trail.project(px, py) == _reference_project(trail, px, py, 0, len(trail))
        n = len(trail)
        i0 = int(rng.integers(0, n - 2))
        i1 = int(rng.integers(i0 + 2, n + 1))
        got = trail.project(px, py, float(ss[i0 + 1]) - 1e-9, float(ss[i1 - 1]) - 1e-9)
        assert got == _reference_project(trail, px, py, i0, i1)
