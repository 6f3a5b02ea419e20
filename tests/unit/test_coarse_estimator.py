"""agents/core/coarse_estimator.py: the paper's 2 pulses/rev encoder against the simulated plant
(bounded error, no heading jump at a tick, no chatter in closed loop) and its edge cases."""

from __future__ import annotations

import math

import msgspec
import numpy as np
import pytest
from convoy.agents.core.build import RobotConfig, build_logic
from convoy.agents.core.coarse_estimator import CoarseEstimator, is_coarse
from convoy.agents.core.estimator import Estimate, Estimator
from convoy.agents.tools.track import RunSetup, run_track
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec, unicycle_to_wheels
from convoy.sim.noise import PROFILES
from convoy.sim.world import World

SPEC = RobotSpec()
PAPER = msgspec.structs.replace(SPEC, ticks_per_rev=2)
START = (0.0, 0.0, math.pi / 2)


def _open_loop(
    make: type[Estimator], seed: int, seconds: float = 30.0, v: float = 0.2, w: float = 0.2
) -> dict[str, np.ndarray]:
    """A 1 m circle at 0.2 m/s under fixed wheel commands (``paper`` plant), the estimator fed at
    the control rate (50 Hz); per update the position error and the heading change's error."""
    world = World(SPEC, 1, PROFILES["paper"], seed=seed, poses=np.array([START]))
    compass_std = PROFILES["paper"].compass_accuracy
    est = make(PAPER, *START, compass_std=compass_std)
    left, right = unicycle_to_wheels(SPEC, v, w)
    world.set_commands(np.array([left]), np.array([right]))
    pos, jump = [], []
    prev: Estimate | None = None
    prev_true = float(world.theta[0])
    for _ in range(round(seconds / 0.02)):
        e = est.update(
            int(world.left_ticks[0]),
            int(world.right_ticks[0]),
            float(world.compass()[0]),
            world.t,
        )
        true_th = float(world.theta[0])
        if world.t > 1.5:  # after both wheels' first two crossings (their speeds are known)
            pos.append(math.hypot(e.x - world.x[0], e.y - world.y[0]))
        if prev is not None and world.t > 1.5:
            jump.append(abs(wrap_angle((e.theta - prev.theta) - (true_th - prev_true))))
        prev, prev_true = e, true_th
        world.step(2)
        # A steady speed from the tick intervals once they are known, never 0, 0, 0, big.
        assert world.t < 1.5 or e.v > 0.15
    return {"pos": np.array(pos), "jump": np.array(jump)}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_bounded_error_on_a_known_circle(seed: int) -> None:
    coarse = _open_loop(CoarseEstimator, seed)
    fine = _open_loop(Estimator, seed)
    # Measured (seeds 0-2, open loop, from 1.5 s on): max position error 23 / 59 / 49 mm, against
    # 211 / 143 / 164 mm for the estimator that turns by ticks.
    assert coarse["pos"].max() < 0.08
    assert fine["pos"].max() > 2 * coarse["pos"].max()


@pytest.mark.parametrize("seed", [0, 1])
def test_no_heading_jump_at_a_tick(seed: int) -> None:
    coarse = _open_loop(CoarseEstimator, seed)
    fine = _open_loop(Estimator, seed)
    # One tick is 0.8 rad of odometric turn. Measured: the largest step of the heading's error
    # between two updates is 0.8 / 0.7 deg here; 45 deg for the estimator that turns by ticks.
    assert coarse["jump"].max() < math.radians(3.0)
    assert fine["jump"].max() > math.radians(30.0)


def test_distance_between_ticks_is_interpolated_and_kept_within_the_count() -> None:
    # A straight run at one tick per 0.5 s per wheel (0.19 m/s), sampled at 50 Hz, no compass.
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0)
    m = PAPER.metres_per_tick
    worst = 0.0
    for k in range(301):
        t = 0.02 * k
        count = math.floor(t / 0.5)
        e = est.update(count, count, None, t)
        if t >= 1.0:  # after two crossings the wheel's speed is known
            worst = max(worst, abs(e.arc_length - m * t / 0.5))
        assert count * m - 1e-12 <= e.arc_length <= (count + 1) * m + 1e-12
        assert abs(e.theta) < 1e-12  # equal wheels never turn it
    assert worst < 0.005  # the fine estimator's staircase is up to a whole tick (94 mm) behind
    assert est.current().v == pytest.approx(m / 0.5)


def test_a_stopped_wheel_is_not_driven_on() -> None:
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0)
    m = PAPER.metres_per_tick
    for k in range(400):
        t = 0.02 * k
        count = min(math.floor(t / 0.5), 4)  # crossings to 2.0 s, then standstill
        e = est.update(count, count, None, t)
    assert e.arc_length <= 5 * m + 1e-12  # never beyond what count 4 allows
    assert e.v <= m / (7.98 - 2.0) + 1e-12  # at most one tick over the time since the last


def test_a_reversal_lands_within_the_count() -> None:
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0)
    m = PAPER.metres_per_tick
    counts = [0] * 25 + [1] * 25 + [2] * 25 + [3] * 25 + [2] * 25 + [1] * 25
    arcs = [est.update(c, c, None, 0.02 * k).arc_length for k, c in enumerate(counts)]
    steps = np.diff(arcs[50:])  # from the second crossing on (the first lands whole)
    # Forward it moves smoothly. Crossing back it lands on the boundary crossed, from wherever in
    # count 3 the wheel was believed to be, and waits there for the next crossing to give it a
    # speed: the turning point is not in the counts, so each of the two lands up to a tick.
    assert np.abs(steps[:48]).max() < 0.1 * m
    assert np.all(steps[50:] <= 1e-12) and np.abs(steps).max() <= 1.05 * m
    assert m - 1e-12 <= min(arcs[-20:]) and max(arcs[-20:]) <= 2 * m + 1e-12  # within count 1


def test_counter_wrap_and_a_clock_going_back_move_nothing() -> None:
    half = 1 << 15
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0, counter_bits=16)
    e = est.update(half - 1, half - 1, 0.0, 0.0)
    e = est.update(-half, -half, 0.0, 0.02)  # one tick forward across the 16-bit wrap
    m = PAPER.metres_per_tick
    assert m <= e.arc_length <= 2 * m
    before = est.current()
    after = est.update(-half, -half, 0.0, 0.01)  # the clock went back
    assert (after.x, after.y, after.arc_length) == pytest.approx(
        (before.x, before.y, before.arc_length)
    )
    est.rebase()
    e = est.update(12345, -777, 0.0, 0.5)  # a restarted robot's new counts are no movement
    assert e.arc_length == pytest.approx(before.arc_length)


def test_without_a_compass_the_heading_is_the_odometric_one() -> None:
    # The right wheel 10 % faster: the heading is what the counts say, without the 0.8 rad
    # landing all at once when a count changes (once each wheel's speed is known).
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0)
    thetas = []
    for k in range(200):
        t = 0.02 * k
        left = math.floor(t / 0.5)
        right = math.floor(t / 0.45)
        thetas.append(est.update(left, right, None, t).theta)
    assert all(math.isfinite(th) for th in thetas)
    assert np.abs(np.diff(thetas[60:])).max() < 0.05
    assert thetas[-1] > 0.0  # the faster right wheel turns it left


def test_a_rebase_keeps_the_heading_without_a_compass() -> None:
    # A restarted robot's counts start again: the odometric heading goes on from where it was.
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0)
    for k in range(200):
        t = 0.02 * k
        e = est.update(math.floor(t / 0.5), math.floor(t / 0.45), None, t)
    before = e.theta
    assert before > 0.1
    est.rebase()
    after = [est.update(0, 0, None, 4.0 + 0.02 * k).theta for k in range(10)]
    assert max(abs(th - before) for th in after) < 1e-9


def test_a_gap_in_the_feedback_does_not_carry_the_turn_rate_across() -> None:
    # Turning at 0.2 rad/s by the compass, then 3 s without feedback while the robot stood: the
    # first estimate after the gap is near the compass, not 0.6 rad further on.
    est = CoarseEstimator(PAPER, 0.0, 0.0, 0.0, compass_std=0.0)
    for k in range(200):
        t = 0.02 * k
        est.update(math.floor(t / 0.5), math.floor(t / 0.45), 0.2 * t, t)
    e = est.update(7, 8, 0.2 * 3.98, 6.98)
    assert abs(e.theta - 0.2 * 3.98) < 0.05


def test_invalid_parameters_are_refused() -> None:
    with pytest.raises(ConfigError, match="heading_gain"):
        CoarseEstimator(PAPER, 0.0, 0.0, 0.0, heading_gain=0.0)
    with pytest.raises(ConfigError, match="compass_std"):
        CoarseEstimator(PAPER, 0.0, 0.0, 0.0, compass_std=math.nan)
    with pytest.raises(ConfigError, match="robot_time"):
        CoarseEstimator(PAPER, 0.0, 0.0, 0.0).update(0, 0, None, math.inf)


def test_the_robots_served_encoder_picks_the_estimator() -> None:
    assert is_coarse(PAPER) and not is_coarse(SPEC)
    assert not is_coarse(msgspec.structs.replace(SPEC, ticks_per_rev=32))
    coarse = build_logic(RobotConfig(spec=PAPER))
    fine = build_logic(RobotConfig(follows="L", spec=SPEC))
    assert type(coarse.estimator) is CoarseEstimator
    assert type(fine.estimator) is Estimator
    assert type(build_logic(RobotConfig(follows="L", spec=PAPER)).estimator) is CoarseEstimator


def _wheel_reversals_per_s(wheels: list[tuple[float, float]], seconds: float) -> float:
    a = np.asarray(wheels)
    flips = 0
    for col in (0, 1):
        s = np.sign(a[:, col][np.abs(a[:, col]) > 1e-6])
        flips += int(np.count_nonzero(s[1:] != s[:-1]))
    return flips / seconds


@pytest.mark.parametrize("shape", ["circle", "square", "figure8"])
def test_paper_leader_meets_the_target_without_chatter(shape: str) -> None:
    # The leader alone (its run does not depend on the followers'): 60 s, 0.2 m/s, size 1 m,
    # seed 0, against ground truth. Measured: rms lateral 10.3 / 19.1 / 7.6 mm (circle, square,
    # figure-eight; 116 / 145 / 134 mm when it turned by ticks) and 0.00-0.02 wheel reversals a
    # second (3.3 / 0.65 / 6.2 before).
    result = run_track(RunSetup(shape=shape, noise="paper", followers=0, seed=0))
    leader = result.report["robots"]["L"]
    assert leader["rms_lateral_m"] <= 0.040
    series = result.recorder.series["L"]
    assert _wheel_reversals_per_s(series.wheels, series.t[-1]) < 0.1
