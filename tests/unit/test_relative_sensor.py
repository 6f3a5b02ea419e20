"""The simulator's relative sensor (sim/relative.py): seeded noise statistics, field of view,
range limits, occlusion by a robot in between, dropouts and its own rate."""

from __future__ import annotations

import math

import numpy as np
import pytest
from convoy.protocol.errors import ConfigError
from convoy.sim.relative import (
    SENSORS,
    RelativeReading,
    RelativeSensors,
    load_sensor,
    relative_pose,
)


def _run(
    name: str, poses: list[tuple[float, float, float]], steps: int, seed: int = 0, **over: float
) -> tuple[list[RelativeReading], RelativeSensors]:
    model = load_sensor(name, **over)
    assert model is not None
    sensors = RelativeSensors(model, [(1, 0)], seed=seed)
    xs, ys, ths = ([p[i] for p in poses] for i in range(3))
    out = []
    for k in range(steps):
        r = sensors.measure(xs, ys, ths, k * 0.02, k)[0]
        if r is not None:
            out.append(r)
    return out, sensors


# The predecessor 0.3 m ahead and 0.05 m to the left of a follower facing +y, turned by 0.1 rad.
POSES = [(-0.05, 0.30, math.pi / 2 + 0.1), (0.0, 0.0, math.pi / 2)]
TRUE = relative_pose(*POSES[1], *POSES[0])


def test_relative_pose_is_rep103() -> None:
    r, b, h = relative_pose(0.0, 0.0, math.pi / 2, -0.1, 0.0, math.pi)
    # Facing +y, a target at -x is on the left (+y of the body): bearing +90 deg.
    assert r == pytest.approx(0.1) and b == pytest.approx(math.pi / 2)
    assert h == pytest.approx(math.pi / 2)


@pytest.mark.parametrize("name", sorted(SENSORS))
def test_noise_has_the_stated_sigmas_and_no_bias(name: str) -> None:
    got, _ = _run(name, POSES, 6000)
    m = SENSORS[name]
    assert len(got) > 100
    dr = np.array([g.range - TRUE[0] for g in got])
    db = np.array([g.bearing - TRUE[1] for g in got])
    sr = m.sigma_range(TRUE[0])
    assert abs(dr.mean()) < 4 * sr / math.sqrt(len(dr))
    assert dr.std() == pytest.approx(sr, rel=0.15)
    assert db.std() == pytest.approx(m.bearing_std, rel=0.15)
    assert all(g.range_std == sr and g.sensor == name for g in got)
    if m.heading_std is None:
        assert all(g.heading is None for g in got)
    else:
        dh = np.array([g.heading - TRUE[2] for g in got if g.heading is not None])
        assert dh.std() == pytest.approx(m.heading_std, rel=0.15)


def test_seeded_and_reproducible() -> None:
    a, _ = _run("camera", POSES, 300, seed=4)
    b, _ = _run("camera", POSES, 300, seed=4)
    c, _ = _run("camera", POSES, 300, seed=5)
    assert a == b
    assert [g.range for g in a] != [g.range for g in c]


def test_rate_is_its_own() -> None:
    # 10 s of 50 Hz control steps: the lidar samples at 10 Hz, the camera at 30 Hz.
    for name, hz in (("lidar", 10), ("camera", 30)):
        _, s = _run(name, POSES, 500, dropout=0.0)
        assert s.counts()[0]["samples"] == pytest.approx(10 * hz, abs=1)


def test_field_of_view_and_range() -> None:
    behind = [(0.0, -0.3, math.pi / 2), (0.0, 0.0, math.pi / 2)]
    got, s = _run("camera", behind, 100)
    assert not got and s.counts()[0]["fov"] == s.counts()[0]["samples"]
    got, _ = _run("lidar", behind, 100)  # 360 deg
    assert got
    far = [(0.0, 3.0, math.pi / 2), (0.0, 0.0, math.pi / 2)]
    got, s = _run("camera", far, 100)  # beyond its 2 m
    assert not got and s.counts()[0]["range"] > 0


def test_occlusion_by_a_robot_in_between() -> None:
    model = load_sensor("lidar", dropout=0.0)
    assert model is not None
    xs, ys, ths = [0.0, 0.0, 0.0], [0.6, 0.3, 0.0], [math.pi / 2] * 3
    s = RelativeSensors(model, [(2, 0), (1, 0)], seed=0)
    out = s.measure(xs, ys, ths, 0.0, 0)
    assert out[0] is None and out[1] is not None  # robot 1 hides 0 from 2, not from itself
    assert s.counts()[0]["occluded"] == 1
    xs[1] = 0.2  # stepped aside
    out = s.measure(xs, ys, ths, 0.1, 5)
    assert out[0] is not None


def test_dropout_share() -> None:
    _, s = _run("uwb", POSES, 5000, dropout=0.2)
    c = s.counts()[0]
    assert c["dropout"] / c["samples"] == pytest.approx(0.2, abs=0.03)
    assert c["delivered"] + c["dropout"] == c["samples"]


def test_bad_names_and_fields() -> None:
    assert load_sensor("none") is None
    with pytest.raises(ConfigError, match="--relative"):
        load_sensor("radar")
    with pytest.raises(ConfigError, match="no field"):
        load_sensor("camera", colour=1.0)
    with pytest.raises(ConfigError, match="rate"):
        load_sensor("camera", rate=0.0)
