"""Tracking controllers on the ideal unicycle (exact arc steps, dt = 0.01 s): convergence from
10-15 cm / 0.3 rad offsets on every shape, no chattering, wheel limits, the SMC singularity."""

from __future__ import annotations

import math

import numpy as np
import pytest
from control_sim import DT, Unicycle, track
from convoy.agents.core.controllers import (
    CONTROLLERS,
    TRACKING_CONTROLLERS,
    Controller,
    PointToPointController,
    SlidingModeController,
    make_controller,
    to_wheels,
)
from convoy.agents.core.trajectories import RefSample, Trajectory, make_trajectory
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec
from hypothesis import given, settings
from hypothesis import strategies as st

SPEC = RobotSpec()
W_LIM = SPEC.max_linear_speed / SPEC.half_track
SHAPES = [
    ("line", 2.0),
    ("circle", 0.5),
    ("square", 1.0),
    ("figure8", 0.4),
    ("sine", 0.3),
    ("waypoints", 0.0),
]
OFFSETS = [(0.0, 0.12, 0.3), (-0.10, -0.12, -0.3), (0.15, 0.0, 0.0)]  # (along, left, heading)
_CACHE: dict[tuple[str, float], Trajectory] = {}


def traj(shape: str, size: float, speed: float = 0.2) -> Trajectory:
    key = (shape, size + 1000 * speed)
    if key not in _CACHE:
        pts = [(0.0, 0.0), (0.0, 1.0), (1.0, 1.5), (1.5, 0.5)]
        _CACHE[key] = make_trajectory(shape, size, speed, spec=SPEC, points=pts)
    return _CACHE[key]


@pytest.mark.parametrize("offset", OFFSETS)
@pytest.mark.parametrize(("shape", "size"), SHAPES)
@pytest.mark.parametrize("name", TRACKING_CONTROLLERS)
def test_converges_from_offsets_on_every_shape(
    name: str, shape: str, size: float, offset: tuple[float, float, float]
) -> None:
    run = track(make_controller(name, SPEC), traj(shape, size), SPEC, offset)
    assert run.pos_err[0] == pytest.approx(math.hypot(offset[0], offset[1]), abs=1e-9)
    assert run.pos_err[-1] < 0.002  # at rest on the final pose
    assert run.rms() < 0.002  # converged for the last two thirds
    assert run.lateral[len(run.lateral) // 2 :].max() < 0.003  # pursuit is the slowest to settle
    assert abs(run.heading_err[-200]) < 0.02
    assert run.chatter() < 1.0  # no chattering: under one sign change of w - wr per second
    assert run.peak_wheel <= SPEC.max_wheel_speed * (1 + 1e-12)  # limits never exceeded


@pytest.mark.parametrize("name", TRACKING_CONTROLLERS)
def test_converges_on_a_faster_figure8(name: str) -> None:
    run = track(make_controller(name, SPEC), traj("figure8", 0.5, 0.3), SPEC, (0.0, 0.15, 0.3))
    assert run.rms() < 0.003
    assert run.peak_wheel <= SPEC.max_wheel_speed * (1 + 1e-12)


@pytest.mark.parametrize(
    "gains",
    [{"k0": 0.19, "k0_frac": 0.99}, {"k0": 0.5}, {"k0": 0.5, "k0_frac": 0.95}, {"k0": 0.0}],
)
def test_smc_k0_near_or_above_vr_does_not_blow_up(gains: dict[str, float]) -> None:
    # FACTS: k0 = 0.5 > vr = 0.2 spun the robot around without the runtime cap. The figure-eight's
    # vr varies from 0.2 to under 0.1 m/s, so k0 crosses vr along the way.
    run = track(make_controller("smc", SPEC, **gains), traj("figure8", 0.4), SPEC, (0.0, 0.12, 0.3))
    assert np.all(np.isfinite(run.w))
    assert np.abs(run.w).max() <= W_LIM + 1e-9
    assert run.rms() < 0.002
    assert run.chatter() < 1.0


def test_smc_large_heading_error_and_reference_at_rest_stay_bounded() -> None:
    # Robot turned 90 degrees from a creeping reference: D = vr cos(the) + k0 sgn(ye) ~ 0.
    smc = SlidingModeController(SPEC)
    for vr in (0.0, 1e-4, 0.01, 0.2):
        for the in (math.pi / 2, -math.pi / 2, math.pi, 1.4):
            ref = RefSample(0.05, 0.05, the, vr, 0.0, 0.0, 0.0)
            smc.reset(0.0)
            for _ in range(50):
                v, w = smc.compute(0.0, 0.0, 0.0, ref, DT)
                assert math.isfinite(v) and math.isfinite(w)
                assert abs(v) <= SPEC.max_linear_speed + 1e-12 and abs(w) <= W_LIM + 1e-12


@settings(max_examples=200, deadline=None)
@given(
    name=st.sampled_from(CONTROLLERS),
    pose=st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(-10, 10)),
    ref=st.tuples(
        st.floats(-5, 5),
        st.floats(-5, 5),
        st.floats(-4, 4),
        st.floats(0, 0.5),
        st.floats(-8, 8),
        st.floats(-2, 2),
        st.floats(-50, 50),
    ),
    dt=st.floats(1e-4, 0.5),
)
def test_any_input_gives_a_finite_command_within_the_wheel_limits(
    name: str,
    pose: tuple[float, float, float],
    ref: tuple[float, float, float, float, float, float, float],
    dt: float,
) -> None:
    ctrl = make_controller(name, SPEC)
    sample = RefSample(*ref, kappa=ref[4] / ref[3] if ref[3] > 0.01 else 0.0)
    for _ in range(3):
        v, w = ctrl.compute(*pose, sample, dt)
        assert math.isfinite(v) and math.isfinite(w)
        left, right = to_wheels(SPEC, v, w)
        assert max(abs(left), abs(right)) <= SPEC.max_wheel_speed * (1 + 1e-12)


@settings(max_examples=200, deadline=None)
@given(
    v=st.floats(allow_nan=True, allow_infinity=True),
    w=st.floats(allow_nan=True, allow_infinity=True),
)
def test_to_wheels_always_within_limits_and_keeps_curvature(v: float, w: float) -> None:
    left, right = to_wheels(SPEC, v, w)
    assert max(abs(left), abs(right)) <= SPEC.max_wheel_speed * (1 + 1e-12)
    if not (math.isfinite(v) and math.isfinite(w)) or abs(v) > 1e150 or abs(w) > 1e150:
        return
    expect_l = (v - SPEC.half_track * w) / SPEC.wheel_radius
    expect_r = (v + SPEC.half_track * w) / SPEC.wheel_radius
    # Scaling both wheels by one factor keeps the ratio: the same arc, only slower.
    assert left * expect_r == pytest.approx(right * expect_l, rel=1e-9, abs=1e-9)


def test_smc_reset_sets_the_integrated_speed_and_clamps_it() -> None:
    smc = SlidingModeController(SPEC)
    smc.reset(0.15)
    assert smc.v == 0.15
    smc.reset(9.0)
    assert smc.v == SPEC.max_linear_speed  # anti-windup clamp
    smc.reset(math.nan)
    assert smc.v == 0.0


def test_smc_speed_integrator_does_not_wind_up_while_the_robot_cannot_follow() -> None:
    smc = SlidingModeController(SPEC)
    ref = RefSample(10.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0)  # 10 m ahead and moving away
    for _ in range(2000):
        v, _w = smc.compute(0.0, 0.0, 0.0, ref, DT)
    assert v == SPEC.max_linear_speed


def test_smc_beats_kanayama_with_a_right_wheel_gain_error() -> None:
    # FACTS: with a 10 % right-wheel gain error the SMC held 4-8 mm RMS vs Kanayama's 14-38 mm.
    t = traj("circle", 0.5)
    smc = track(make_controller("smc", SPEC), t, SPEC, (0.0, 0.12, 0.3), right_gain=1.1)
    kan = track(make_controller("kanayama", SPEC), t, SPEC, (0.0, 0.12, 0.3), right_gain=1.1)
    assert smc.rms() < 0.010
    assert smc.rms() < kan.rms()


@pytest.mark.parametrize("name", ["kanayama", "pursuit"])
def test_stateless_laws_are_pure(name: str) -> None:
    ref = RefSample(0.1, 0.2, 0.3, 0.2, 0.4, 0.0, 0.0, kappa=2.0)
    a: Controller = make_controller(name, SPEC)
    b: Controller = make_controller(name, SPEC)
    first = a.compute(0.0, 0.0, 0.0, ref, DT)
    a.compute(1.0, 1.0, 1.0, ref, DT)
    assert a.compute(0.0, 0.0, 0.0, ref, DT) == first == b.compute(0.0, 0.0, 0.0, ref, 0.5)


def test_on_the_reference_every_law_reproduces_the_feed_forward() -> None:
    t = traj("circle", 0.5)
    ref = t.sample(t.duration / 2)
    for name in TRACKING_CONTROLLERS:
        ctrl = make_controller(name, SPEC)
        ctrl.reset(ref.v)
        v, w = ctrl.compute(ref.x, ref.y, ref.theta, ref, DT)
        assert v == pytest.approx(ref.v, abs=1e-6) and w == pytest.approx(ref.w, abs=1e-6)


def test_robot_helper_is_exact_on_an_arc() -> None:
    robot = Unicycle(SPEC, 0.0, 0.0, 0.0)
    left, right = to_wheels(SPEC, 0.2, 0.4)  # radius 0.5 m
    for _ in range(int(math.pi / 0.4 / DT)):
        robot.step(left, right)
    assert math.hypot(robot.x, robot.y - 0.5) == pytest.approx(0.5, abs=1e-12)


@pytest.mark.parametrize(
    ("name", "gains", "pattern"),
    [
        ("smc", {"k1": -1.0}, "gain k1"),
        ("smc", {"delta2": 0.0}, "gain delta2"),
        ("smc", {"k0_frac": 1.0}, "gain k0_frac"),
        ("smc", {"P1": math.nan}, "gain P1"),
        ("kanayama", {"ky": math.inf}, "gain ky"),
        ("pursuit", {"lookahead": 0.0}, "gain lookahead"),
        ("pursuit", {"k1": 1.0}, "unknown gain 'k1' for controller pursuit"),
        ("goto", {"turn_angle": 4.0}, "gain turn_angle"),
        ("goto", {"reach": 0.0}, "gain reach"),
        ("mpc", {}, "controller must be one of smc, kanayama, pursuit, goto"),
    ],
)
def test_bad_gains_and_names_are_refused_at_construction(
    name: str, gains: dict[str, float], pattern: str
) -> None:
    with pytest.raises(ConfigError, match=pattern):
        make_controller(name, SPEC, **gains)


def test_make_controller_names_and_gains() -> None:
    for name in CONTROLLERS:
        assert make_controller(name, SPEC).name == name
    smc = make_controller("smc", SPEC, k0=0.05, Q1=0.0)
    assert isinstance(smc, SlidingModeController) and smc.gains.k0 == 0.05


# -- the paper's point-to-point law ------------------------------------------------------------
SQUARE_POINTS = [(0.0, 0.5), (-0.5, 0.5), (-0.5, 0.0), (0.0, 0.0)]


def drive_goto(
    points: list[tuple[float, float]],
    start: tuple[float, float, float] = (0.0, 0.0, math.pi / 2),
    speed: float = 0.2,
    seconds: float = 30.0,
    **gains: float,
) -> tuple[PointToPointController, Unicycle, list[int], list[float], list[float]]:
    ctrl = make_controller("goto", SPEC, **gains)
    assert isinstance(ctrl, PointToPointController)
    ctrl.set_targets(points, speed)
    robot = Unicycle(SPEC, *start)
    reached: list[int] = []  # step at which each target was passed
    vs, legs = [], []
    for k in range(int(seconds / DT)):
        before = ctrl.index
        v, w = ctrl.compute(robot.x, robot.y, robot.theta, NO_REF, DT)
        reached += [k] * (ctrl.index - before)
        if ctrl.done:
            break
        legs.append(ctrl.leg_error(robot.x, robot.y))
        vs.append(v)
        robot.step(*to_wheels(SPEC, v, w))
    return ctrl, robot, reached, vs, legs


NO_REF = RefSample(0.0, 0.0, 0.0)


def test_goto_visits_every_point_in_order_and_stops_at_the_last() -> None:
    ctrl, robot, reached, vs, legs = drive_goto(SQUARE_POINTS)
    assert ctrl.done and len(reached) == len(SQUARE_POINTS)
    assert reached == sorted(reached)
    # Stopped within reach of the last point, slowing down on the way in.
    assert math.hypot(robot.x, robot.y) <= ctrl.gains.reach + 1e-9
    assert vs[-1] < 0.06
    assert robot.peak_wheel <= SPEC.max_wheel_speed * (1 + 1e-12)
    # Straight legs: it turns in place at each corner, so it never strays far from a leg.
    assert max(legs) < 0.06


def test_goto_turns_in_place_towards_a_point_behind_it() -> None:
    ctrl = make_controller("goto", SPEC)
    assert isinstance(ctrl, PointToPointController)
    ctrl.set_targets([(0.0, -1.0)], 0.2)
    v, w = ctrl.compute(0.0, 0.0, math.pi / 2, NO_REF, DT)  # the point is 180 degrees away
    assert v == 0.0 and abs(w) == pytest.approx(W_LIM)
    e, phi = ctrl.errors(0.0, 0.0, 0.0)
    assert e == pytest.approx(1.0 - ctrl.gains.reach) and phi == pytest.approx(-math.pi / 2)


def test_goto_speed_ramps_at_the_acceleration_limit_and_never_exceeds_the_path_speed() -> None:
    _ctrl, _robot, _reached, vs, _legs = drive_goto([(0.0, 2.0)], speed=0.15)
    dv = np.diff([0.0, *vs])
    assert dv.max() <= 0.5 * DT + 1e-12
    assert max(vs) == pytest.approx(0.15)


def test_goto_with_no_targets_commands_zero_and_reset_restarts_the_series() -> None:
    ctrl = make_controller("goto", SPEC)
    assert isinstance(ctrl, PointToPointController)
    assert ctrl.done and ctrl.compute(0.0, 0.0, 0.0, NO_REF, DT) == (0.0, 0.0)
    ctrl.set_targets([(0.0, 0.0), (1.0, 0.0)], 0.2)
    ctrl.compute(0.0, 0.0, 0.0, NO_REF, DT)
    assert ctrl.index == 1  # the first point is under the robot
    ctrl.reset(0.0)
    assert ctrl.index == 0
    with pytest.raises(ConfigError, match="speed"):
        ctrl.set_targets([(1.0, 0.0)], 0.0)
    with pytest.raises(ConfigError, match="not finite"):
        ctrl.set_targets([(math.nan, 0.0)], 0.2)


def test_goto_saturation_keeps_a_tight_turn_within_the_wheel_limits() -> None:
    # A zig-zag of short legs: big heading errors at speed; the shared saturation bounds it.
    zig = [(0.1 * i, 0.15 * (i % 2)) for i in range(1, 12)]
    ctrl, robot, reached, _vs, _legs = drive_goto(zig, start=(0.0, 0.0, 0.0), speed=0.25, k_phi=8)
    assert ctrl.done and len(reached) == len(zig)
    assert robot.peak_wheel <= SPEC.max_wheel_speed * (1 + 1e-12)
