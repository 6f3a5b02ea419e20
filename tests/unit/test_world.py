"""sim/world.py (and sim/plain.py, sim/noise.py): truth, determinism, encoders, limits, profiles."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec, saturate_wheels, unicycle_to_wheels
from convoy.sim.noise import PROFILES, NoiseProfile, load_profile
from convoy.sim.plain import PlainWorld
from convoy.sim.scalar import SCALAR_MAX, ScalarWorld, make_world
from convoy.sim.world import World, noise_units, noise_word

SPEC = RobotSpec()
IDEAL = PROFILES["ideal"]
# Everything switched on, and a gain error large enough to hit the wheel limit.
NOISY = dataclasses.replace(
    PROFILES["realistic"],
    right_gain_error=0.1,
    left_gain_error=-0.05,
    disturbance_v=0.02,
    disturbance_w=0.05,
    speed_offset=-0.01,
)


def _state(w: World) -> list[np.ndarray]:
    return [
        w.x.copy(),
        w.y.copy(),
        w.theta.copy(),
        w.v.copy(),
        w.w.copy(),
        w.wheel_speed.copy(),
        w.left_ticks,
        w.right_ticks,
        w.compass(),
    ]


def _drive(w: World, steps: int) -> None:
    """A varied command pattern: arcs of both signs, reverse, a saturating burst."""
    n = w.n
    idx = np.arange(n)
    for k in range(steps):
        if k % 50 == 0:
            phase = k // 50
            left = 4.0 + np.sin(idx + phase) * 3.0
            right = 6.0 - np.cos(idx * 0.7 + phase) * 5.0
            if phase % 4 == 3:
                left, right = -right, -left
            if phase % 5 == 4:
                left, right = left * 5.0, right * 5.0  # beyond the limit
            w.set_commands(left, right)
        w.step()


def test_ideal_constant_curvature_matches_closed_form() -> None:
    v, om = 0.2, 0.25  # 0.8 m radius
    poses = np.array([[0.0, 0.0, 0.0], [1.0, -2.0, 2.5], [-3.0, 0.5, -3.0]])
    w = World(SPEC, 3, IDEAL, dt=0.01, poses=poses)
    left, right = unicycle_to_wheels(SPEC, v, om)
    w.set_commands(np.full(3, left), np.full(3, right))
    w.step(6000)
    t = w.t
    assert t == pytest.approx(60.0)
    x0, y0, th0 = poses.T
    x = x0 + v / om * (np.sin(th0 + om * t) - np.sin(th0))
    y = y0 - v / om * (np.cos(th0 + om * t) - np.cos(th0))
    assert np.abs(w.x - x).max() < 1e-6
    assert np.abs(w.y - y).max() < 1e-6
    th = np.angle(np.exp(1j * (th0 + om * t)))
    assert np.abs(np.angle(np.exp(1j * (w.theta - th)))).max() < 1e-9
    assert np.allclose(w.compass(), w.theta)  # ideal compass is exact
    assert np.allclose(w.v, v) and np.allclose(w.w, om)
    assert np.allclose(w.s, v * t)  # true arc length


def test_ideal_straight_line_and_spin() -> None:
    w = World(SPEC, 2, IDEAL)
    w.set_command(0, 10.0, 10.0)
    w.set_command(1, -5.0, 5.0)
    w.step(1000)
    assert w.x[0] == pytest.approx(10.0 * SPEC.wheel_radius * 10.0, abs=1e-12)
    assert w.y[0] == 0.0 and w.theta[0] == 0.0
    assert (w.x[1], w.y[1]) == (0.0, 0.0)
    spin = 5.0 * SPEC.wheel_radius / SPEC.half_track * 10.0
    assert w.theta[1] == pytest.approx(math.remainder(spin, 2 * math.pi), abs=1e-9)


def test_fixed_seed_reproduces_bit_for_bit() -> None:
    runs = []
    for _ in range(2):
        w = World(SPEC, 7, NOISY, seed=42)
        _drive(w, 700)
        runs.append(_state(w))
    for a, b in zip(*runs, strict=True):
        assert np.array_equal(a, b)
    other = World(SPEC, 7, NOISY, seed=43)
    _drive(other, 700)
    assert not np.array_equal(other.x, runs[0][0])


def test_n_together_equals_n_single_runs() -> None:
    n = 9  # not a multiple of any SIMD width
    together = World(SPEC, n, NOISY, seed=5)
    _drive(together, 600)
    for i in range(n):
        single = World(SPEC, 1, NOISY, seed=5, first_index=i)
        # Same per-robot commands as the i-th row of the group.
        idx = float(i)
        for k in range(600):
            if k % 50 == 0:
                phase = k // 50
                left = 4.0 + math.sin(idx + phase) * 3.0
                right = 6.0 - math.cos(idx * 0.7 + phase) * 5.0
                if phase % 4 == 3:
                    left, right = -right, -left
                if phase % 5 == 4:
                    left, right = left * 5.0, right * 5.0
                single.set_commands(np.array([left]), np.array([right]))
            single.step()
        for a, b in zip(_state(together), _state(single), strict=True):
            assert np.array_equal(a[i], b[0]), i


def test_plain_loop_agrees_with_vectorised_world() -> None:
    n, steps = 4, 1500
    poses = [(0.0, 0.0, 0.0), (1.0, 1.0, 3.0), (-1.0, 0.5, -2.0), (0.0, -1.0, 1.0)]
    vec = World(SPEC, n, NOISY, seed=9, poses=poses)
    plain = PlainWorld(SPEC, n, NOISY, seed=9, poses=poses)
    for k in range(steps):
        if k % 100 == 0:
            left = [3.0 + i + k / 200 for i in range(n)]
            right = [8.0 - i for i in range(n)]
            vec.set_commands(np.array(left), np.array(right))
            for robot, lft, rgt in zip(plain.robots, left, right, strict=True):
                robot.set_command(lft, rgt)
        vec.step()
        plain.step()
    for i, robot in enumerate(plain.robots):
        # Wheel angles, ticks and compass noise come from identical arithmetic: exact.
        assert vec.wheel_angle[i].tolist() == [robot.phi_left, robot.phi_right]
        assert (vec.left_ticks[i], vec.right_ticks[i]) == (robot.left_ticks, robot.right_ticks)
        # Poses: heading vector rotation vs math.sin/cos, so agreement to rounding.
        assert vec.x[i] == pytest.approx(robot.x, abs=1e-9)
        assert vec.y[i] == pytest.approx(robot.y, abs=1e-9)
        assert vec.theta[i] == pytest.approx(robot.theta, abs=1e-9)
        assert vec.compass()[i] == pytest.approx(robot.compass(), abs=1e-9)
        assert vec.v[i] == pytest.approx(robot.v, abs=1e-9)


def test_ticks_are_floor_of_wheel_angle() -> None:
    profile = dataclasses.replace(IDEAL, ticks_per_rev=2)
    w = World(SPEC, 2, profile)
    assert w.ticks_per_rev == 2
    w.set_command(0, 1.0, -1.0)  # 0.01 rad per step each way
    w.set_command(1, 0.0, 0.0)
    counts = []
    for _ in range(400):
        w.step()
        counts.append((int(w.left_ticks[0]), int(w.right_ticks[0])))
        phi = w.wheel_angle[0]
        assert w.left_ticks[0] == math.floor(phi[0] * 2 / (2 * math.pi))
        assert w.right_ticks[0] == math.floor(phi[1] * 2 / (2 * math.pi))
    # 4 rad of rotation with 2 ticks/rev (pi rad a tick): left 0 -> 1 at pi, right -1 at once.
    assert counts[0] == (0, -1)
    assert counts[-1] == (1, -2)
    assert w.left_ticks.dtype == np.int64
    assert (w.left_ticks[1], w.right_ticks[1]) == (0, 0)
    # The spec's encoder applies without an override.
    assert World(SPEC, 1, IDEAL).ticks_per_rev == SPEC.ticks_per_rev


def test_slip_and_radius_error_are_invisible_to_encoders() -> None:
    left, right = unicycle_to_wheels(SPEC, 0.2, 0.0)
    a = World(SPEC, 1, IDEAL, seed=3)
    b = World(SPEC, 1, dataclasses.replace(IDEAL, slip_std=0.05, radius_error_std=0.02), seed=3)
    for w in (a, b):
        w.set_commands(left, right)
        w.step(500)
    assert np.array_equal(a.left_ticks, b.left_ticks)
    assert np.array_equal(a.right_ticks, b.right_ticks)
    assert abs(a.x[0] - b.x[0]) > 1e-4  # but the ground truth moved differently


def test_limits_never_exceeded_and_saturation_keeps_curvature() -> None:
    w = World(SPEC, 6, NOISY, seed=1)
    top = SPEC.max_wheel_speed
    w.set_commands(np.array([30.0, -40.0, 5.0, np.nan, 100.0, 0.0]), np.full(6, 60.0))
    cmd = w.command
    assert np.abs(cmd).max() <= top * (1 + 1e-12)
    assert cmd[0, 0] / cmd[0, 1] == pytest.approx(30.0 / 60.0)
    assert cmd[1, 0] / cmd[1, 1] == pytest.approx(-40.0 / 60.0)
    assert cmd[3].tolist() == [0.0, 0.0]  # non-finite -> stop
    for _ in range(300):
        w.step()
        assert np.abs(w.wheel_speed).max() <= top
    # The +10 % right gain error pushes the right wheel to the limit, not past it.
    assert np.abs(w.wheel_speed[:, 1]).max() == pytest.approx(top)


def test_motor_lag_is_first_order() -> None:
    tau = 0.1
    w = World(SPEC, 1, dataclasses.replace(IDEAL, motor_tau=tau), dt=0.01)
    w.set_commands(10.0, 10.0)
    w.step(10)  # one time constant
    assert w.wheel_speed[0, 0] == pytest.approx(10.0 * (1 - math.exp(-1.0)))
    w.step(200)
    assert w.wheel_speed[0, 0] == pytest.approx(10.0)


def test_brake_stops_wheels_at_once() -> None:
    w = World(SPEC, 3, dataclasses.replace(IDEAL, motor_tau=0.5))
    w.set_commands(np.full(3, 10.0), np.full(3, 10.0))
    w.step(100)
    w.brake(1)
    assert w.wheel_speed[1].tolist() == [0.0, 0.0] and w.command[1].tolist() == [0.0, 0.0]
    assert w.wheel_speed[0, 0] > 5.0
    w.brake()
    x = w.x.copy()
    w.step(10)
    assert np.array_equal(w.x, x) and not w.wheel_speed.any()


def test_disturbance_is_bounded_and_offset_applies() -> None:
    d = dataclasses.replace(IDEAL, disturbance_v=0.05, disturbance_w=0.1, speed_offset=0.01)
    w = World(SPEC, 20, d, seed=2)
    w.set_commands(np.zeros(20), np.zeros(20))
    seen_v, seen_w = [], []
    for _ in range(3000):
        w.step()
        seen_v.append(w.v.copy())
        seen_w.append(w.w.copy())
    dv = np.array(seen_v) - 0.01
    assert np.abs(dv).max() <= 0.05 + 1e-12
    assert np.abs(np.array(seen_w)).max() <= 0.1 + 1e-12
    assert np.abs(dv).max() > 0.02  # and it is really there


def test_compass_noise_std_bias_and_no_compass() -> None:
    std = math.radians(1.5)
    prof = dataclasses.replace(IDEAL, compass_noise_std=std, compass_bias=0.1)
    w = World(SPEC, 2000, prof, seed=8)
    w.step(3)
    err = np.angle(np.exp(1j * (w.compass() - w.theta)))
    assert err.mean() == pytest.approx(0.1, abs=3 * std / math.sqrt(2000) + 1e-3)
    assert err.std() == pytest.approx(std, rel=0.1)
    assert np.array_equal(w.compass(), w.compass())  # reading does not draw
    blind = World(SPEC, 3, dataclasses.replace(IDEAL, compass=False))
    assert np.isnan(blind.compass()).all()


def test_noise_words_are_well_spread() -> None:
    units = np.array([noise_units(noise_word(12345, k)) for k in range(20000)])
    assert np.abs(units.mean(axis=0)).max() < 0.05
    assert np.allclose(units.std(axis=0), 1.0, atol=0.03)
    assert np.abs(units).max() <= math.sqrt(3.0)
    assert abs(np.corrcoef(units.T)[0, 1]) < 0.05


def test_world_rejects_bad_arguments() -> None:
    with pytest.raises(ValueError):
        World(SPEC, 0, IDEAL)
    with pytest.raises(ValueError):
        World(SPEC, 2, IDEAL, dt=0.0)
    with pytest.raises(ValueError):
        World(SPEC, 2, IDEAL, poses=np.zeros((3, 3)))


# -- profiles -----------------------------------------------------------------------------------


def test_profiles() -> None:
    assert load_profile() == PROFILES["realistic"]
    assert load_profile("paper").ticks_per_rev == 2
    ideal = load_profile("ideal")
    assert ideal == NoiseProfile() and ideal.compass
    real = PROFILES["realistic"]
    assert real.ticks_per_rev == 360 and real.slip_std == 0.02 and real.motor_tau == 0.05


def test_load_profile_toml_and_overrides(tmp_path: Path) -> None:
    path = tmp_path / "noise.toml"
    path.write_text('[noise]\nslip_std = 0.03\nticks_per_rev = "spec"\ncompass = false\n')
    p = load_profile(
        "paper", toml_path=str(path), overrides={"motor_tau": "0.2", "speed_offset": -1}
    )
    assert p.slip_std == 0.03 and p.ticks_per_rev is None and not p.compass
    assert p.motor_tau == 0.2 and p.speed_offset == -1.0
    flat = tmp_path / "flat.toml"
    flat.write_text("right_gain_error = 0.1\nticks_per_rev = 20\n")
    q = load_profile(toml_path=str(flat), overrides={"compass": "false", "ticks_per_rev": "none"})
    assert q.right_gain_error == 0.1 and q.ticks_per_rev is None and not q.compass


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"slip": 0.1}, "noise.slip"),
        ({"slip_std": -0.01}, "noise.slip_std"),
        ({"slip_std": "lots"}, "noise.slip_std"),
        ({"motor_tau": True}, "noise.motor_tau"),
        ({"compass": "maybe"}, "noise.compass"),
        ({"compass": 1}, "noise.compass"),
        ({"ticks_per_rev": 2.5}, "noise.ticks_per_rev"),
        ({"ticks_per_rev": 0}, "noise.ticks_per_rev"),
        ({"left_gain_error": -1.0}, "noise.left_gain_error"),
        ({"compass_noise_std": "nan"}, "noise.compass_noise_std"),
    ],
)
def test_load_profile_refusals_name_the_field(overrides: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        load_profile(overrides=overrides)  # type: ignore[arg-type]


def test_load_profile_refusals_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="unknown"):
        load_profile("noisy")
    bad = tmp_path / "bad.toml"
    bad.write_text("[noise]\nhalf_track_error_std = -0.1\n")
    with pytest.raises(ConfigError, match=r"half_track_error_std.*bad\.toml"):
        load_profile(toml_path=str(bad))
    bad.write_text("[noise]\nwheel = 1\n")
    with pytest.raises(ConfigError, match=r"noise\.wheel.*bad\.toml"):
        load_profile(toml_path=str(bad))
    bad.write_text("[noise\n")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        load_profile(toml_path=str(bad))
    with pytest.raises(ConfigError, match=r"missing\.toml"):
        load_profile(toml_path=str(tmp_path / "missing.toml"))
    with pytest.raises(ConfigError, match="motor_tau"):
        NoiseProfile(motor_tau=-1.0)


def test_vectorised_saturation_is_saturate_wheels_bit_for_bit() -> None:
    # The sim's one vectorised copy of the rule may stay only while it equals the scalar rule.
    rng = np.random.default_rng(7)
    n = 400
    left = rng.normal(0.0, 2.0 * SPEC.max_wheel_speed, n)
    right = rng.normal(0.0, 2.0 * SPEC.max_wheel_speed, n)
    left[:4] = [np.nan, np.inf, SPEC.max_wheel_speed, -SPEC.max_wheel_speed]
    right[:4] = [1.0, 1.0, -SPEC.max_wheel_speed * 3, 0.0]
    w = World(SPEC, n, NOISY, seed=1)
    w.set_commands(left, right)
    want = [saturate_wheels(SPEC, float(a), float(b)) for a, b in zip(left, right, strict=True)]
    assert w.command.tolist() == [list(p) for p in want]
    assert (
        sum(max(abs(a), abs(b)) > SPEC.max_wheel_speed for a, b in zip(left, right, strict=True))
        > n // 4
    )


@pytest.mark.parametrize(
    "noise",
    [
        IDEAL,
        PROFILES["realistic"],
        PROFILES["paper"],
        NOISY,
        dataclasses.replace(NOISY, compass=False),
        dataclasses.replace(NOISY, motor_tau=0.0, compass_distortion=0.0),
    ],
    ids=["ideal", "realistic", "paper", "noisy", "no-compass", "no-lag"],
)
@pytest.mark.parametrize("n", [1, 4, 7])
def test_scalar_world_is_world_bit_for_bit(noise: NoiseProfile, n: int) -> None:
    rng = np.random.default_rng(n)
    poses = rng.uniform(-3.0, 3.0, (n, 3))
    a = World(SPEC, n, noise, seed=5, poses=poses)
    b = ScalarWorld(SPEC, n, noise, seed=5, poses=poses)

    def everything(w: World | ScalarWorld) -> list[np.ndarray]:
        return [
            w.x, w.y, w.theta, w.v, w.w, w.s, w.wheel_speed, w.wheel_angle, w.command,
            w.left_ticks, w.right_ticks, w.compass(), np.array(w.readings(), dtype=np.float64),
        ]  # fmt: skip

    # Past RESYNC_STEPS more than once, through saturation, reversals, NaN commands, a brake
    # and a teleport: every state variable equal with ==, not approximately.
    for k in range(1200):
        if k % 37 == 0:
            left, right = rng.uniform(-30.0, 30.0, n), rng.uniform(-30.0, 30.0, n)
            if k % 111 == 0:
                left[0] = np.nan
            a.set_commands(left, right)
            b.set_commands(left, right)
        if k == 600:
            a.brake(0)
            b.brake(0)
        if k == 700:
            a.set_pose(n - 1, 1.0, 2.0, 4.0)
            b.set_pose(n - 1, 1.0, 2.0, 4.0)
        a.step()
        b.step()
        if k % 97 == 0 or k == 1199:
            for u, v in zip(everything(a), everything(b), strict=True):
                assert np.array_equal(u, v, equal_nan=True), k
    assert a.t == b.t


def test_numpy_sin_cos_are_math_s() -> None:
    # ScalarWorld's identity with World rests on it (sim/scalar.py's docstring).
    x = np.random.default_rng(0).uniform(-100.0, 100.0, 20_000)
    assert np.sin(x).tolist() == [math.sin(v) for v in x.tolist()]
    assert np.cos(x).tolist() == [math.cos(v) for v in x.tolist()]
    assert np.cos(x[:3]).tolist() == [math.cos(v) for v in x[:3].tolist()]


def test_make_world_picks_by_size() -> None:
    assert isinstance(make_world(SPEC, SCALAR_MAX, IDEAL), ScalarWorld)
    assert isinstance(make_world(SPEC, SCALAR_MAX + 1, IDEAL), World)
