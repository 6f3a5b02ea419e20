"""Reference trajectories: start pose, continuity, feasibility, shape geometry, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path as FsPath

import numpy as np
import pytest
from convoy.agents.core.trajectories import (
    DEFAULT_ACCEL,
    Trajectory,
    make_trajectory,
    trajectory_from_path,
)
from convoy.agents.runtime.files import load_waypoints
from convoy.protocol.angles import wrap_angle
from convoy.protocol.errors import ConfigError, InfeasibleError
from convoy.protocol.messages import Path
from convoy.protocol.robot import RobotSpec
from hypothesis import given, settings
from hypothesis import strategies as st

SPEC = RobotSpec()
VMAX = SPEC.max_linear_speed
PAPER_START = (0.0, 0.0, math.pi / 2)
WAYPOINTS = [(0.0, 0.0), (0.0, 1.0), (1.0, 1.5), (1.5, 0.5)]
SHAPES = [
    ("line", 2.0),
    ("circle", 0.5),
    ("square", 1.0),
    ("figure8", 0.4),
    ("sine", 0.3),
    ("waypoints", 0.0),
]


def build(shape: str, size: float, speed: float = 0.2, **kw: object) -> Trajectory:
    return make_trajectory(shape, size, speed, spec=SPEC, points=WAYPOINTS, **kw)  # type: ignore[arg-type]


def samples(traj: Trajectory, dt: float = 0.01) -> np.ndarray:
    ts = np.arange(0.0, traj.duration + 0.5, dt)
    rows = []
    for t in ts:
        r = traj.sample(float(t))
        rows.append((r.x, r.y, r.theta, r.v, r.w, r.dv, r.s))
    return np.array(rows)


@pytest.mark.parametrize("start", [PAPER_START, (1.0, -2.0, -2.5), (0.3, 0.4, 3.1)])
@pytest.mark.parametrize(("shape", "size"), SHAPES)
def test_shape_starts_at_the_start_pose_at_rest_and_is_continuous(
    shape: str, size: float, start: tuple[float, float, float]
) -> None:
    pts = [
        (start[0] + math.cos(start[2]) * 1.0 * k, start[1] + math.sin(start[2]) * k) for k in (0, 1)
    ]
    pts.append((pts[-1][0] + 0.7, pts[-1][1] + 0.4))
    traj = make_trajectory(shape, size, 0.2, spec=SPEC, start=start, points=pts)
    r0 = traj.sample(0.0)
    assert (r0.x, r0.y) == pytest.approx(start[:2], abs=1e-9)
    assert math.cos(r0.theta - start[2]) == pytest.approx(1.0, abs=1e-9)
    assert r0.v == 0.0
    a = samples(traj)
    dt = 0.01
    step = np.hypot(np.diff(a[:, 0]), np.diff(a[:, 1]))
    assert step.max() <= 0.2 * dt + 1e-6  # no jumps: never faster than the nominal speed
    dth = np.abs(np.angle(np.exp(1j * np.diff(a[:, 2]))))
    assert dth.max() <= VMAX / SPEC.half_track * dt  # heading continuous
    assert np.abs(np.diff(a[:, 3])).max() <= DEFAULT_ACCEL * dt + 1e-9  # bounded acceleration
    assert np.all(np.diff(a[:, 6]) >= -1e-12)  # arc length never decreases


@pytest.mark.parametrize(("shape", "size"), SHAPES)
def test_reference_respects_wheel_limit_and_is_self_consistent(shape: str, size: float) -> None:
    traj = build(shape, size, 0.25)
    a = samples(traj)
    assert np.max(np.abs(a[:, 3]) + SPEC.half_track * np.abs(a[:, 4])) <= VMAX + 1e-9
    # Integrating the reference's own (v, w) reproduces its poses: geometry and speeds agree.
    x, y, th = a[0, 0], a[0, 1], a[0, 2]
    drift = 0.0
    for k in range(len(a) - 1):
        r = traj.sample(k * 0.01 + 0.005)  # midpoint rule
        x += r.v * 0.01 * math.cos(th + 0.5 * r.w * 0.01)
        y += r.v * 0.01 * math.sin(th + 0.5 * r.w * 0.01)
        th += r.w * 0.01
        drift = max(drift, math.hypot(x - a[k + 1, 0], y - a[k + 1, 1]))
    assert drift < 0.003


@pytest.mark.parametrize(("shape", "size"), SHAPES)
def test_holds_final_pose_at_rest_after_the_end(shape: str, size: float) -> None:
    traj = build(shape, size)
    end = traj.sample(traj.duration + 10.0)
    assert end.v == 0.0 and end.w == 0.0 and end.dv == 0.0
    near = traj.sample(traj.duration - 1e-6)
    assert math.hypot(end.x - near.x, end.y - near.y) < 1e-4
    before = traj.sample(-1.0)
    assert (before.x, before.y, before.v) == (traj.start[0], traj.start[1], 0.0)
    assert end.s == pytest.approx(traj.length)


@pytest.mark.parametrize("shape", ["circle", "square", "figure8"])
def test_closed_shapes_return_to_the_start(shape: str) -> None:
    traj = build(shape, 0.5, repetitions=2)
    end = traj.sample(traj.duration + 1.0)
    assert math.hypot(end.x, end.y) < 1e-3
    assert traj.length == pytest.approx(2 * build(shape, 0.5).length, rel=1e-3)


def test_shape_geometry() -> None:
    # Circle: radius size, centre on the robot's left (turns left).
    pts = build("circle", 0.5).points(400)
    assert np.hypot(pts[:, 0] + 0.5, pts[:, 1]) == pytest.approx(np.full(400, 0.5), abs=1e-4)
    # Square: side size (the corner transitions bulge it by ~2 mm), starting mid-side, heading +y,
    # turning left.
    sq = build("square", 1.0).points(2000)
    assert sq[:, 0].max() - sq[:, 0].min() == pytest.approx(1.0, abs=4e-3)
    assert sq[:, 1].max() == pytest.approx(0.5, abs=4e-3) and sq[:, 0].max() < 1e-3
    # Sine: amplitude size about a centre line size to the left; wavelength 2 pi size.
    sine = build("sine", 0.3).points(2000)
    assert -sine[:, 0].min() == pytest.approx(0.6, abs=1e-3)  # left of +y heading is -x
    assert sine[-1, 1] == pytest.approx(2 * math.pi * 0.3, abs=1e-3)
    # Figure-eight: the start is the crossing, lobes of extent 2 size either side.
    f8 = build("figure8", 0.4)
    p = f8.points(4000)
    assert np.hypot(p[:, 0], p[:, 1]).max() == pytest.approx(0.8, abs=2e-3)
    mid = f8.sample(f8.duration / 2)
    assert math.hypot(mid.x, mid.y) < 1e-3  # crosses the start half way


def test_figure8_speed_varies() -> None:
    a = samples(build("figure8", 0.5))
    cruise = a[50:-50, 3]
    assert cruise.max() == pytest.approx(0.2, abs=1e-3)
    assert cruise.min() < 0.12  # vr varies along the lobes (the SMC singularity case)


def test_waypoints_slow_down_in_tight_corners_and_pass_near_the_points() -> None:
    pts = [(0.0, 0.0), (0.0, 1.0), (0.6, 1.0), (0.6, 1.1), (1.4, 1.1)]
    traj = make_trajectory("waypoints", 0.0, 0.4, spec=SPEC, points=pts)
    a = samples(traj)
    assert a[:, 3].max() == pytest.approx(0.4, abs=1e-3)
    assert a[len(a) // 3 : -50, 3].min() < 0.3  # the 10 cm jog forces a slow-down
    assert np.max(np.abs(a[:, 3]) + SPEC.half_track * np.abs(a[:, 4])) <= 0.9 * VMAX + 1e-3
    end = traj.sample(traj.duration + 1)
    assert math.hypot(end.x - 1.4, end.y - 1.1) < 0.01


def test_waypoints_turn_in_place_when_the_first_leg_is_off_heading() -> None:
    traj = make_trajectory("waypoints", 0.0, 0.2, spec=SPEC, points=[(0, 0), (1, 0), (1, 1)])
    r = traj.sample(0.3)
    assert r.v == 0.0 and r.w < 0 and (r.x, r.y) == (0.0, 0.0)  # turning right towards +x
    later = traj.sample(1.5)
    assert later.theta == pytest.approx(0.0, abs=1e-9) and later.v > 0


def test_waypoints_reversal_refused() -> None:
    with pytest.raises(InfeasibleError, match="turns back"):
        make_trajectory("waypoints", 0.0, 0.2, spec=SPEC, points=[(0, 0), (0, 1), (0.001, 0)])


@pytest.mark.parametrize(
    ("shape", "size", "speed", "pattern"),
    [
        ("circle", 0.1, 0.45, r"needs 0\.\d+ m/s at the outer wheel; this robot's limit is 0\.5"),
        ("sine", 0.05, 0.4, r"at most 0\.\d+ m/s"),
        ("figure8", 0.02, 0.45, r"limit is 0\.5 m/s"),
        ("line", 1.0, 0.6, r"exceeds this robot's top speed 0\.5 m/s"),
        ("square", 0.1, 0.45, r"at most 0\.\d+ m/s"),
    ],
)
def test_infeasible_requests_are_refused_with_the_limit(
    shape: str, size: float, speed: float, pattern: str
) -> None:
    with pytest.raises(InfeasibleError, match=pattern):
        build(shape, size, speed)


def test_infeasible_message_gives_a_speed_that_works() -> None:
    with pytest.raises(InfeasibleError) as info:
        build("circle", 0.1, 0.45)
    ok = float(str(info.value).split("at most ")[1].split(" ")[0])
    build("circle", 0.1, ok * 0.999)  # the suggested speed is feasible


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"size": 0.0}, "size"),
        ({"size": -1.0}, "size"),
        ({"size": math.nan}, "size"),
        ({"speed": 0.0}, "speed"),
        ({"speed": math.inf}, "speed"),
        ({"speed": -0.1}, "speed"),
        ({"shape": "spiral"}, "shape"),
        ({"repetitions": 0}, "repetitions"),
        ({"accel": 0.0}, "accel"),
        ({"start": (0.0, math.nan, 0.0)}, "start"),
    ],
)
def test_bad_arguments_raise_config_error_naming_them(
    kwargs: dict[str, object], field: str
) -> None:
    args: dict[str, object] = {"shape": "circle", "size": 0.5, "speed": 0.2} | kwargs
    shape, size, speed = args.pop("shape"), args.pop("size"), args.pop("speed")
    with pytest.raises(ConfigError, match=field):
        make_trajectory(shape, size, speed, spec=SPEC, **args)  # type: ignore[arg-type]


def test_waypoints_need_two_points() -> None:
    with pytest.raises(ConfigError, match="at least 2"):
        make_trajectory("waypoints", 0.0, 0.2, spec=SPEC, points=[(1.0, 1.0)])


def test_trajectory_from_path_message() -> None:
    msg = Path(
        path_id=1,
        shape="circle",
        size=0.4,
        speed=0.15,
        start_x=1.0,
        start_y=2.0,
        start_theta=0.0,
        repetitions=2,
    )
    traj = trajectory_from_path(msg, SPEC)
    assert traj.start == pytest.approx((1.0, 2.0, 0.0))
    assert traj.length == pytest.approx(2 * 2 * math.pi * 0.4, rel=1e-6)
    wp = Path(path_id=2, shape="waypoints", size=0.0, speed=0.2, points=((0.0, 0.0), (0.0, 1.0)))
    assert trajectory_from_path(wp, SPEC).length == pytest.approx(1.0, abs=1e-6)


def test_lateral_distance() -> None:
    traj = build("circle", 0.5)
    assert traj.lateral_distance(0.0, 0.0) < 1e-6
    assert traj.lateral_distance(-0.5, 0.0) == pytest.approx(0.5, abs=1e-4)  # the centre
    assert traj.lateral_distance(0.1, 0.0) == pytest.approx(0.1, abs=1e-4)
    assert traj.points(7).shape == (7, 2)
    # The vectorised form (the metrics' path) gives each point's scalar answer.
    xs, ys = np.array([0.0, -0.5, 0.1, 2.0]), np.array([0.0, 0.0, 0.0, -1.0])
    many = traj.lateral_distances(xs, ys)
    assert many.tolist() == [traj.lateral_distance(x, y) for x, y in zip(xs, ys, strict=True)]
    assert many[3] == pytest.approx(math.hypot(2.5, -1.0) - 0.5, abs=1e-4)  # outside the circle


@settings(max_examples=30, deadline=None)
@given(
    radius=st.floats(0.05, 3.0),
    speed=st.floats(0.01, 0.5),
)
def test_circle_is_feasible_exactly_when_the_outer_wheel_allows(
    radius: float, speed: float
) -> None:
    need = speed * (1 + SPEC.half_track / radius)
    if need > VMAX * (1 + 1e-6):
        with pytest.raises(InfeasibleError):
            build("circle", radius, speed)
    elif need < VMAX * (1 - 1e-6):
        a = samples(build("circle", radius, speed), dt=0.05)
        assert np.max(np.abs(a[:, 3]) + SPEC.half_track * np.abs(a[:, 4])) <= VMAX + 1e-9


@settings(max_examples=25, deadline=None)
@given(st.lists(st.tuples(st.floats(-2, 2), st.floats(-2, 2)), min_size=2, max_size=8))
def test_random_waypoints_give_feasible_continuous_references(
    pts: list[tuple[float, float]],
) -> None:
    try:
        traj = make_trajectory("waypoints", 0.0, 0.3, spec=SPEC, points=pts)
    except InfeasibleError as exc:
        assert "turns back" in str(exc)
        return
    except ConfigError as exc:
        assert "coincide" in str(exc) or "long once its corners" in str(exc)
        return
    a = samples(traj, dt=0.02)
    assert np.all(np.isfinite(a))
    assert np.max(np.abs(a[:, 3]) + SPEC.half_track * np.abs(a[:, 4])) <= VMAX + 1e-9
    assert np.hypot(np.diff(a[:, 0]), np.diff(a[:, 1])).max() <= 0.3 * 0.02 + 1e-6


# ------------------------------------------------------------------ waypoint files


def test_load_waypoints_csv_with_header_and_comments(tmp_path: FsPath) -> None:
    f = tmp_path / "route.csv"
    f.write_text("# a route\nx,y\n0,0\n\n 1.5 , 2 # corner\n3,-1\n")
    assert load_waypoints(str(f)) == [(0.0, 0.0), (1.5, 2.0), (3.0, -1.0)]


@pytest.mark.parametrize("doc", [[[0, 0], [1, 2.5]], {"points": [[0, 0], [1, 2.5]]}])
def test_load_waypoints_json(tmp_path: FsPath, doc: object) -> None:
    f = tmp_path / "route.json"
    f.write_text(json.dumps(doc))
    assert load_waypoints(str(f)) == [(0.0, 0.0), (1.0, 2.5)]


@pytest.mark.parametrize(
    ("name", "text", "pattern"),
    [
        ("r.csv", "x,y\n0,0\n1,oops\n", r"r\.csv:3: expected two numbers"),
        ("r.csv", "0,0\n1,2,3\n", r"r\.csv:2: expected two values"),
        ("r.csv", "0,0\n\n# c\nnan,1\n", r"r\.csv:4: non-finite"),
        ("r.csv", "0,0\n", r"r\.csv: need at least 2 waypoints"),
        ("r.json", "[[0, 0],\n [1, 2],\n ]", r"r\.json:3: invalid JSON"),
        ("r.json", '[[0, 0], [1, "a"]]', r"r\.json: points\[1\]"),
        ("r.json", '{"pts": []}', r'r\.json: a JSON object must have a "points" list'),
    ],
)
def test_load_waypoints_errors_name_file_and_line(
    tmp_path: FsPath, name: str, text: str, pattern: str
) -> None:
    f = tmp_path / name
    f.write_text(text)
    with pytest.raises(ConfigError, match=pattern):
        load_waypoints(str(f))


def test_load_waypoints_missing_file(tmp_path: FsPath) -> None:
    with pytest.raises(ConfigError, match=r"missing\.csv: cannot read"):
        load_waypoints(str(tmp_path / "missing.csv"))


def test_a_waypoint_path_too_short_to_track_is_refused_with_its_length() -> None:
    # Found by property testing: an 8 mm path that turns back on itself left nothing to sample.
    with pytest.raises(ConfigError, match="mm long once its corners"):
        make_trajectory("waypoints", 0.0, 0.3, spec=SPEC, points=[(0.0, 0.0078125), (0.0, 0.0)])


@pytest.mark.parametrize(
    "path",
    [
        Path(path_id=1, shape="circle", size=1.0, speed=0.2),
        Path(path_id=1, shape="sine", size=0.5, speed=0.25),
        Path(path_id=1, shape="figure8", size=0.6, speed=0.15),
        # Starts facing away from its first leg: a turn in place first.
        Path(
            path_id=1,
            shape="waypoints",
            size=0.0,
            points=((0.0, 0.0), (-1.0, 0.0), (-1.0, 1.0)),
            speed=0.2,
        ),
    ],
    ids=lambda p: p.shape,
)
def test_peak_wheel_speed_is_the_largest_the_reference_asks_for(path: Path) -> None:
    traj = trajectory_from_path(path, SPEC)
    sampled = 0.0
    for t in np.linspace(0.0, traj.duration, 20_000):
        ref = traj.sample(float(t))
        sampled = max(sampled, (abs(ref.v) + SPEC.half_track * abs(ref.w)) / SPEC.wheel_radius)
    assert sampled > 0.0
    # Between grid points the reference interpolates: the peak over the grid is the bound.
    assert sampled <= traj.peak_wheel_speed(SPEC) * (1 + 1e-9)
    assert sampled >= 0.99 * traj.peak_wheel_speed(SPEC)


def _reference_sample(traj: Trajectory, t: float) -> tuple[float, ...]:
    """What sample(t) computes between the ends, straight from the per-column arrays."""
    n = len(traj._x) - 1
    i = min(max(int(np.searchsorted(traj._t, t, side="right")) - 1, 0), n - 1)
    tau = t - float(traj._t[i])
    a, v0 = float(traj._a[i]), float(traj._v[i])
    v = max(0.0, v0 + a * tau)
    f = min(1.0, max(0.0, (v0 * tau + 0.5 * a * tau * tau) / traj._ds))
    g = 1.0 - f
    k0, k1 = float(traj._k[i]), float(traj._k[i + 1])
    k = g * k0 + f * k1
    dk = (k1 - k0) / traj._ds
    x = g * float(traj._x[i]) + f * float(traj._x[i + 1])
    y = g * float(traj._y[i]) + f * float(traj._y[i + 1])
    th = g * float(traj._th[i]) + f * float(traj._th[i + 1])
    return x, y, wrap_angle(th), v, k * v, a, dk * v * v + k * a, t, (i + f) * traj._ds, k


@pytest.mark.parametrize("shape", ["square", "figure8"])
def test_sample_reads_the_same_bits_as_the_arrays(shape: str) -> None:
    # The row table and the bisected time list are a faster route to the same numbers (the
    # pinned runs depend on it), at sample times, between them, and where the times repeat.
    traj = make_trajectory(shape, 0.5, 0.2, spec=RobotSpec())
    times = np.concatenate((traj._t[1:-1:7], np.linspace(1e-3, traj.duration - 1e-3, 997)))
    for t in times.tolist():
        r = traj.sample(t)
        got = (r.x, r.y, r.theta, r.v, r.w, r.dv, r.dw, r.t, r.s, r.kappa)
        assert got == _reference_sample(traj, t)


def test_polyline_distance_is_the_same_in_any_chunk_size(monkeypatch: pytest.MonkeyPatch) -> None:
    """The report's distances to the path are computed in chunks to bound its memory: the
    chunk must change no bit of any distance."""
    from convoy.agents.core import geometry

    rng = np.random.default_rng(7)
    line = np.cumsum(rng.normal(size=(300, 2)), axis=0)
    px, py = rng.normal(scale=5.0, size=(2, 1000))
    monkeypatch.setattr(geometry, "CHUNK_ELEMENTS", 10**9)  # every point in one chunk
    whole = geometry.polyline_distance(px, py, line)
    monkeypatch.setattr(geometry, "CHUNK_ELEMENTS", 1000)  # 3 points a chunk
    chunked = geometry.polyline_distance(px, py, line)
    assert whole.tobytes() == chunked.tobytes()
    # and they are distances: no point is farther from the line than from its first vertex
    assert np.all(whole <= np.hypot(px - line[0, 0], py - line[0, 1]) + 1e-12)


def test_nearest_time_keeps_the_lap_nearest_in_time_to_near_and_only_along_the_heading() -> None:
    # Five laps of a circle pass the same place five times: a leader rejoining keeps its lap.
    circle = trajectory_from_path(
        Path(path_id=1, shape="circle", size=0.4, speed=0.2, repetitions=5), RobotSpec()
    )
    lap = circle.duration / 5
    r = circle.sample(2.5 * lap)
    for near, passing in ((0.6 * lap, 0.5 * lap), (2.4 * lap, 2.5 * lap), (4.3 * lap, 4.5 * lap)):
        at = circle.nearest_time(r.x, r.y, r.theta, 0.1, near=near)
        # the laps are not exactly equal in time: the first has the start's ramp, the last the stop
        assert at is not None and abs(at - passing) < 0.5
        s = circle.sample(at)
        assert math.hypot(s.x - r.x, s.y - r.y) < 0.005
    # Facing against the circle there, no point within 0.1 m runs along the robot's heading.
    assert circle.nearest_time(r.x, r.y, r.theta + math.pi, 0.1, near=2.5 * lap) is None
