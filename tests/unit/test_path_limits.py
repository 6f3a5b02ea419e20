"""A Path's work is bounded before anything is built (issue 15, item 1)."""

from __future__ import annotations

import random
import time
import tracemalloc

import pytest
from convoy.agents.core.trajectories import build_cost, make_trajectory, trajectory_from_path
from convoy.protocol.errors import ConfigError, InfeasibleError
from convoy.protocol.messages import Path
from convoy.protocol.robot import RobotSpec

SPEC = RobotSpec()


def _refused_fast(path: Path, error: type[Exception], match: str) -> None:
    tracemalloc.start()
    t = time.perf_counter()
    try:
        with pytest.raises(error, match=match):
            trajectory_from_path(path, SPEC)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t < 0.5
    assert peak < 8 << 20


def test_ten_thousand_waypoints_times_a_thousand_refused_before_building() -> None:
    rnd = random.Random(1)
    pts = tuple((rnd.uniform(-5, 5), rnd.uniform(-5, 5)) for _ in range(10_000))
    path = Path(path_id=1, shape="waypoints", size=0.0, speed=0.2, points=pts, repetitions=1000)
    _refused_fast(path, ConfigError, r"10000 points x 1000 repetitions = 10000000; at most 100000")


def test_a_175_byte_figure_eight_of_size_1000_times_1000_refused() -> None:
    path = Path(path_id=1, shape="figure8", size=1000.0, speed=0.2, repetitions=1000)
    _refused_fast(path, InfeasibleError, r"about 12200000 m long .* at most 20000 m")


@pytest.mark.parametrize(
    ("shape", "size", "reps"), [("line", 1000.0, 21), ("circle", 10.0, 400), ("sine", 100.0, 30)]
)
def test_every_shape_has_a_length_bound(shape: str, size: float, reps: int) -> None:
    path = Path(path_id=1, shape=shape, size=size, speed=0.2, repetitions=reps)
    _refused_fast(path, InfeasibleError, "at most 20000 m")


def test_a_far_waypoint_counts_in_the_length() -> None:
    path = Path(path_id=1, shape="waypoints", size=0.0, speed=0.2, points=((0, 0), (1e6, 0)))
    _refused_fast(path, InfeasibleError, "about 1000000 m long")


def test_build_cost_tells_cheap_paths_from_dear_ones() -> None:
    cheap = Path(path_id=1, shape="circle", size=1.0, speed=0.2, repetitions=5)
    dear = Path(path_id=2, shape="figure8", size=1.0, speed=0.2, repetitions=1000)
    assert build_cost(cheap) < 20_000 < build_cost(dear) <= 600_000


@pytest.mark.slow
def test_the_dearest_allowed_figure_eight_stays_bounded_in_memory() -> None:
    tracemalloc.start()
    try:
        traj = make_trajectory("figure8", 1.0, 0.2, spec=SPEC, repetitions=1000)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert traj.length == pytest.approx(12_194, rel=0.01)
    assert peak < 200 << 20  # was 612 MiB before the sample caps
