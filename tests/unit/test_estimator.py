"""agents/estimator.py against the simulated plant, and its edge cases (wrap, gaps, compass)."""

from __future__ import annotations

import itertools
import math

import msgspec
import numpy as np
import pytest
from convoy.agents.core.estimator import Estimate, Estimator
from convoy.protocol.angles import wrap_angle
from convoy.protocol.robot import RobotSpec, unicycle_to_wheels
from convoy.sim.noise import PROFILES
from convoy.sim.world import World

SPEC = RobotSpec()


def _circle_run(profile: str, n: int, seconds: float = 60.0) -> dict[str, np.ndarray]:
    """Open-loop 1 m circle at 0.2 m/s for ``n`` robots (seed 0), estimators fed at 100 Hz.

    Returns per robot: final and max position error with and without the compass, and the speed
    estimates (with compass) after the first second.
    """
    world = World(SPEC, n, PROFILES[profile], seed=0)
    spec = msgspec.structs.replace(SPEC, ticks_per_rev=world.ticks_per_rev)
    fused = [Estimator(spec, 0.0, 0.0, 0.0) for _ in range(n)]
    blind = [Estimator(spec, 0.0, 0.0, 0.0) for _ in range(n)]
    left, right = unicycle_to_wheels(SPEC, 0.2, 0.2)
    world.set_commands(np.full(n, left), np.full(n, right))
    max_f, max_b = np.zeros(n), np.zeros(n)
    speeds: list[float] = []
    last_f: list[Estimate] = []
    last_b: list[Estimate] = []
    for k in range(round(seconds / world.dt) + 1):
        if k:
            world.step()
        heading, lt, rt = world.compass(), world.left_ticks, world.right_ticks
        last_f, last_b = [], []
        for i in range(n):
            f = fused[i].update(int(lt[i]), int(rt[i]), float(heading[i]), world.t)
            b = blind[i].update(int(lt[i]), int(rt[i]), None, world.t)
            last_f.append(f)
            last_b.append(b)
            max_f[i] = max(max_f[i], math.hypot(f.x - world.x[i], f.y - world.y[i]))
            max_b[i] = max(max_b[i], math.hypot(b.x - world.x[i], b.y - world.y[i]))
            if world.t > 1.0:
                speeds.append(f.v)
    final_f = np.array(
        [math.hypot(e.x - world.x[i], e.y - world.y[i]) for i, e in enumerate(last_f)]
    )
    final_b = np.array(
        [math.hypot(e.x - world.x[i], e.y - world.y[i]) for i, e in enumerate(last_b)]
    )
    return {
        "final_fused": final_f,
        "max_fused": max_f,
        "final_blind": final_b,
        "max_blind": max_b,
        "speeds": np.array(speeds),
        "quality_fused": np.array([e.quality for e in last_f]),
        "quality_blind": np.array([e.quality for e in last_b]),
    }


def test_compass_bounds_drift_on_realistic_circle() -> None:
    r = _circle_run("realistic", 4)
    # Measured (seed 0, robots 0-3): fused final 0.176 0.074 0.138 0.107 m, max over the run
    # <= 0.183 m; blind final 2.29 2.50 1.87 0.91 m (a 1 % wheel mismatch turns the believed
    # circle). The fused error is bounded by the compass's 1 deg bias and 1 deg distortion (the
    # distortion alone drifts ~pi r d = 5 cm per lap), not by odometry. Bounds with margin:
    assert r["max_fused"].max() < 0.3
    assert r["final_blind"].mean() > 0.5
    assert r["final_blind"].mean() > 5 * r["final_fused"].mean()  # measured ratio ~15
    assert (r["final_blind"] > r["final_fused"]).all()
    # Speed from 360 count/rev ticks over a 0.2 s window: measured 0.198-0.202 m/s.
    assert np.abs(r["speeds"] - 0.2).max() < 0.01
    # Quality: steady fixes keep it high (measured 0.92); odometry alone for 12 m sinks it.
    assert (r["quality_fused"] > 0.8).all()
    assert (r["quality_blind"] < 0.05).all()


def test_two_tick_encoder_gives_a_sane_estimate() -> None:
    r = _circle_run("paper", 3)
    # 2 pulses/rev: 94 mm and 0.8 rad of heading per tick. Measured with the compass (seed 0,
    # robots 0-2): max error 0.28 0.21 0.23 m; speed 0.191-0.201 m/s (never 0, 0, 0, big);
    # blind: 2.2 2.4 1.8 m (drift, not explosion).
    assert r["max_fused"].max() < 0.5
    assert np.abs(r["speeds"] - 0.2).max() < 0.05
    assert np.isfinite(r["max_blind"]).all() and r["max_blind"].max() < 5.0


def _feed(est: Estimator, ticks: list[tuple[int, int]], dt: float = 0.01) -> list[Estimate]:
    return [est.update(lt, rt, None, k * dt) for k, (lt, rt) in enumerate(ticks)]


def _straight_ticks(start: int, steps: int, per_step: int) -> list[tuple[int, int]]:
    return [(start + k * per_step, start + k * per_step) for k in range(steps)]


@pytest.mark.parametrize("bits", [16, 32])
def test_counter_wrap_is_unwrapped(bits: int) -> None:
    half, mod = 1 << (bits - 1), 1 << bits
    start = half - 250  # wraps after 250 ticks (signed counter)

    def wrapped(c: int) -> int:
        return (c + half) % mod - half

    raw = _straight_ticks(start, 200, 3)
    wrapped_raw = [(wrapped(a), wrapped(b)) for a, b in raw]
    assert any(a < 0 for a, _ in wrapped_raw) and wrapped_raw[0][0] > 0  # it really wraps
    plain = _feed(Estimator(SPEC, 0, 0, 0, counter_bits=64), raw)
    wrap = _feed(Estimator(SPEC, 0, 0, 0, counter_bits=bits), wrapped_raw)
    assert wrap[-1] == plain[-1]
    assert wrap[-1].x == pytest.approx(199 * 3 * SPEC.metres_per_tick)
    # Reverse across the wrap point too.
    back = _feed(Estimator(SPEC, 0, 0, 0, counter_bits=bits), list(reversed(wrapped_raw)))
    assert back[-1].x == pytest.approx(-199 * 3 * SPEC.metres_per_tick)


def test_first_update_only_sets_reference_and_reverse_decreases_arc() -> None:
    est = Estimator(SPEC, 1.0, 2.0, 0.5)
    e0 = est.update(123_456, -77, None, 5.0)
    assert (e0.x, e0.y, e0.theta, e0.arc_length, e0.v) == (1.0, 2.0, 0.5, 0.0, 0.0)
    assert e0.quality == 1.0 and e0.robot_time == 5.0
    fwd = est.update(123_456 + 100, -77 + 100, None, 6.0)
    assert fwd.arc_length == pytest.approx(100 * SPEC.metres_per_tick)
    back = est.update(123_456 - 50, -77 - 50, None, 7.0)
    assert back.arc_length == pytest.approx(-50 * SPEC.metres_per_tick)
    assert back.x == pytest.approx(1.0 - 50 * SPEC.metres_per_tick * math.cos(0.5))


def test_speed_from_sparse_ticks_holds_then_decays() -> None:
    # One tick every 0.5 s on both wheels, fed at 100 Hz: the speed is one tick per 0.5 s
    # throughout, and after the wheel stops it decays as one tick over the time since the last.
    spec = msgspec.structs.replace(SPEC, ticks_per_rev=2)
    est = Estimator(spec, 0, 0, 0)
    v: list[float] = []
    for k in range(501):
        t = k * 0.01
        c = min(k // 50, 6)  # ticks at 0.5 s, 1.0 s, ... 3.0 s, then standstill
        v.append(est.update(c, c, None, t).v)
    tick_speed = spec.metres_per_tick / 0.5
    assert max(v) == pytest.approx(tick_speed)
    assert v[120] == pytest.approx(tick_speed) and v[299] == pytest.approx(tick_speed)
    assert v[-1] == pytest.approx(spec.metres_per_tick / 2.0)  # 2 s after the last tick
    assert all(x >= 0 for x in v)


def test_compass_innovation_is_wrapped_and_gain_sets_time_constant() -> None:
    est = Estimator(SPEC, 0, 0, 3.1, compass_gain=1.0)
    est.update(0, 0, None, 0.0)
    e = est.update(0, 0, -3.1, 1.0)  # 0.083 rad away across the +-pi seam, one time constant
    expected = wrap_angle(3.1 + (1 - math.exp(-1.0)) * wrap_angle(-3.1 - 3.1))
    assert e.theta == pytest.approx(expected)
    assert abs(e.theta) > 3.1  # went over the seam, not the long way round through 0
    ignore = Estimator(SPEC, 0, 0, 0.0, compass_gain=0.0)
    ignore.update(0, 0, None, 0.0)
    assert ignore.update(0, 0, 1.0, 1.0).theta == 0.0
    nan = Estimator(SPEC, 0, 0, 0.0)
    nan.update(0, 0, None, 0.0)
    assert nan.update(0, 0, math.nan, 1.0).theta == 0.0


def test_quality_falls_on_odometry_and_recovers_with_fixes() -> None:
    est = Estimator(SPEC, 0, 0, 0)
    est.update(0, 0, None, 0.0)
    q = [est.update(k * 10, k * 10, None, k * 0.01).quality for k in range(1, 300)]
    assert all(b < a for a, b in itertools.pairwise(q))
    low = q[-1]
    fixes = [est.update(2990, 2990, 0.0, 3.0 + k * 0.01).quality for k in range(1, 300)]
    assert fixes[-1] > 0.95 > low
    est.reset(5.0, 5.0, 1.0)
    e = est.update(7, 7, None, 9.0)
    assert (e.x, e.y, e.theta, e.quality, e.arc_length) == (5.0, 5.0, 1.0, 1.0, 0.0)


def test_backwards_time_and_bad_input() -> None:
    est = Estimator(SPEC, 0, 0, 0)
    est.update(0, 0, None, 1.0)
    est.update(10, 10, None, 1.1)
    e = est.update(20, 20, 0.5, 0.2)  # clock restarted: no time, no fix, no speed spike
    assert math.isfinite(e.v) and abs(e.v) < 1.0 and e.theta == 0.0
    with pytest.raises(ValueError):
        est.update(0, 0, None, math.nan)
    for kwargs in ({"compass_gain": -1.0}, {"counter_bits": 4}, {"speed_window": 0.0}):
        with pytest.raises(ValueError):
            Estimator(SPEC, 0, 0, 0, **kwargs)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        Estimator(SPEC, math.inf, 0, 0)
