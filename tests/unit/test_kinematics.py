"""protocol/robot.py: unicycle <-> wheel conversion and saturation; protocol/angles.py helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from convoy.protocol.angles import arc_step, sinc, sinc_cos, wrap_angle, wrap_angles
from convoy.protocol.robot import RobotSpec, saturate_wheels, unicycle_to_wheels, wheels_to_unicycle
from hypothesis import given
from hypothesis import strategies as st

SPEC = RobotSpec()

specs = st.builds(
    RobotSpec,
    wheel_radius=st.floats(0.005, 0.5),
    half_track=st.floats(0.01, 1.0),
    ticks_per_rev=st.integers(1, 100_000),
    max_wheel_speed=st.floats(0.1, 500.0),
)
speeds = st.floats(-5.0, 5.0)
rates = st.floats(-20.0, 20.0)


def test_straight_line_has_equal_wheels() -> None:
    left, right = unicycle_to_wheels(SPEC, 0.3, 0.0)
    assert left == right == pytest.approx(0.3 / SPEC.wheel_radius)
    assert wheels_to_unicycle(SPEC, left, right) == pytest.approx((0.3, 0.0))


def test_spin_on_the_spot_has_opposite_wheels() -> None:
    left, right = unicycle_to_wheels(SPEC, 0.0, 1.5)
    assert right == pytest.approx(-left)
    assert right == pytest.approx(1.5 * SPEC.half_track / SPEC.wheel_radius)
    v, w = wheels_to_unicycle(SPEC, left, right)
    assert v == pytest.approx(0.0, abs=1e-12)
    assert w == pytest.approx(1.5)


def test_circle_radius_from_wheel_speeds() -> None:
    # Paper eq. (1)-(2): radius = v / w = L (V_R + V_L) / (V_R - V_L).
    left, right = 5.0, 7.0
    v, w = wheels_to_unicycle(SPEC, left, right)
    expected = SPEC.half_track * (right + left) / (right - left)
    assert v / w == pytest.approx(expected)
    r, half = SPEC.wheel_radius, SPEC.half_track
    # A 1 m circle at 0.2 m/s: w = 0.2 rad/s, wheels (v -/+ L w) / R.
    assert unicycle_to_wheels(SPEC, 0.2, 0.2) == pytest.approx(
        ((0.2 - half * 0.2) / r, (0.2 + half * 0.2) / r)
    )


def test_saturation_keeps_curvature_and_limit() -> None:
    left, right = unicycle_to_wheels(SPEC, 1.0, 3.0)  # far beyond the 0.5 m/s wheel limit
    sl, sr = saturate_wheels(SPEC, left, right)
    assert max(abs(sl), abs(sr)) == pytest.approx(SPEC.max_wheel_speed)
    v0, w0 = wheels_to_unicycle(SPEC, left, right)
    v1, w1 = wheels_to_unicycle(SPEC, sl, sr)
    assert w1 / v1 == pytest.approx(w0 / v0)


def test_saturation_turns_non_finite_into_stop() -> None:
    assert saturate_wheels(SPEC, math.nan, 1.0) == (0.0, 0.0)
    assert saturate_wheels(SPEC, 1.0, math.inf) == (0.0, 0.0)


@given(specs, speeds, rates)
def test_roundtrip_unicycle_wheels(spec: RobotSpec, v: float, w: float) -> None:
    left, right = unicycle_to_wheels(spec, v, w)
    v2, w2 = wheels_to_unicycle(spec, left, right)
    assert v2 == pytest.approx(v, abs=1e-9)
    assert w2 == pytest.approx(w, abs=1e-9)


@given(specs, st.floats(-1e4, 1e4), st.floats(-1e4, 1e4))
def test_saturation_properties(spec: RobotSpec, left: float, right: float) -> None:
    sl, sr = saturate_wheels(spec, left, right)
    assert max(abs(sl), abs(sr)) <= spec.max_wheel_speed * (1 + 1e-12)
    if max(abs(left), abs(right)) <= spec.max_wheel_speed:
        assert (sl, sr) == (left, right)
    else:
        # One common factor: the cross product (the curvature) is preserved.
        assert sl * right == pytest.approx(sr * left, rel=1e-9, abs=1e-9)
        assert math.copysign(1, sl) == math.copysign(1, left) or sl == 0


@given(specs, speeds, rates)
def test_feasible_matches_saturation(spec: RobotSpec, v: float, w: float) -> None:
    left, right = unicycle_to_wheels(spec, v, w)
    needs_no_scaling = saturate_wheels(spec, left, right) == (left, right)
    if spec.feasible(v, w):
        assert max(abs(left), abs(right)) <= spec.max_wheel_speed * (1 + 1e-9)
    elif needs_no_scaling:
        pytest.fail("infeasible command passed unscaled")


# -- angles -------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("a", "expected"),
    [
        (0.0, 0.0),
        (math.pi, math.pi),
        (-math.pi, math.pi),
        (3 * math.pi, math.pi),
        (7.0, 7.0 - 2 * math.pi),
        (-7.0, -7.0 + 2 * math.pi),
    ],
)
def test_wrap_angle_table(a: float, expected: float) -> None:
    assert wrap_angle(a) == pytest.approx(expected, abs=1e-12)


@given(st.floats(-1e6, 1e6))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    r = wrap_angle(a)
    assert -math.pi < r <= math.pi
    assert math.cos(r) == pytest.approx(math.cos(a), abs=1e-9)
    assert math.sin(r) == pytest.approx(math.sin(a), abs=1e-9)
    if -math.pi < a <= math.pi:
        assert r == a  # in range: unchanged, not rounded


@given(st.lists(st.floats(-1e4, 1e4), min_size=1, max_size=50))
def test_wrap_angles_matches_scalar_bit_for_bit(values: list[float]) -> None:
    arr = np.array(values)
    assert wrap_angles(arr).tolist() == [wrap_angle(a) for a in values]


@given(st.lists(st.floats(-3.0, 3.0), min_size=1, max_size=50))
def test_sinc_cos_series_matches(values: list[float]) -> None:
    arr = np.array(values)
    sn, cs = sinc_cos(arr)
    assert sn.tolist() == [sinc(u) for u in values]
    for u, s_, c_ in zip(values, sn.tolist(), cs.tolist(), strict=True):
        assert s_ == pytest.approx(math.sin(u) / u if u else 1.0, rel=1e-15, abs=1e-16)
        assert c_ == pytest.approx(math.cos(u), rel=1e-15, abs=1e-16)


def test_arc_step_closed_forms() -> None:
    # Quarter circle of radius 1 from the origin facing +x ends at (1, 1) facing +y.
    x, y, th = arc_step(0.0, 0.0, 0.0, math.pi / 2, math.pi / 2)
    assert (x, y, th) == pytest.approx((1.0, 1.0, math.pi / 2))
    # Straight, and reversing straight.
    assert arc_step(1.0, 2.0, math.pi / 2, 0.5, 0.0) == pytest.approx((1.0, 2.5, math.pi / 2))
    assert arc_step(0.0, 0.0, 0.0, -0.5, 0.0) == pytest.approx((-0.5, 0.0, 0.0))
