"""The follower's fusion of a relative sensor (agents/core/relative_fusion.py) and what it does to a
run: the frame offset converges, outliers are gated, a silent sensor is reported and its offset
held, and a follower without measurements is exactly the follower without a sensor."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from convoy.agents.core.relative_fusion import RelativeFusion
from convoy.agents.tools.track import RunSetup, run_track
from convoy.sim.relative import SENSORS, RelativeReading, RelativeSensors, load_sensor

# The predecessor's estimate frame: the truth turned by 3 deg about the origin and moved.
PHI, TX, TY = math.radians(3.0), 0.04, -0.03


def _published(x: float, y: float, th: float) -> tuple[float, float, float]:
    c, s = math.cos(PHI), math.sin(PHI)
    return c * x - s * y + TX, s * x + c * y + TY, th + PHI


def _circle(t: float, lag: float) -> tuple[float, float, float]:
    a = 0.2 * (t - lag)  # 0.2 m/s on a 1 m circle
    return math.cos(a), math.sin(a), a + math.pi / 2


def _drive(name: str, seconds: float, *, stop_at: float = math.inf) -> RelativeFusion:
    model = SENSORS[name]
    sensors = RelativeSensors(replace(model, dropout=0.0), [(1, 0)], seed=1)
    fusion = RelativeFusion()
    for k in range(round(seconds / 0.02)):
        t = k * 0.02
        p, f = _circle(t, 0.0), _circle(t, 1.5)  # 0.3 m of arc apart
        fusion.own(t, *f)  # the follower's estimate is the truth here
        if k:
            fusion.pred(t - 0.02, *_published(*_circle(t - 0.02, 0.0)))
        r = sensors.measure([p[0], f[0]], [p[1], f[1]], [p[2], f[2]], t, k)[0]
        if r is not None and t < stop_at:
            fusion.add(r)
    return fusion


def _offset_error(fusion: RelativeFusion, t: float) -> float:
    """How far the fused predecessor lands from its true position, m."""
    x, y, _ = fusion.transform(*_published(*_circle(t, 0.0)))
    tx, ty, _ = _circle(t, 0.0)
    return math.hypot(x - tx, y - ty)


@pytest.mark.parametrize(("name", "tol"), [("camera", 0.002), ("lidar", 0.004)])
def test_the_frame_offset_converges(name: str, tol: float) -> None:
    fusion = _drive(name, 10.0)
    assert fusion.active and fusion.fused > 50
    assert _offset_error(fusion, 9.9) < tol
    # The predecessor's own heading error is recovered too (the lidar through the curve).
    assert abs(fusion.transform(0.0, 0.0, 0.0)[2] + PHI) < math.radians(0.5)


def test_an_outlier_is_gated_and_counted() -> None:
    fusion = _drive("camera", 3.0)
    before = fusion.rejected
    t = 3.0
    fusion.own(t, *_circle(t, 1.5))
    bad = RelativeReading(1.3, 0.0, 0.0, t, 150, "camera", 0.001, 0.003, 0.02)
    fusion.add(bad)
    fusion.pred(t, *_published(*_circle(t, 0.0)))
    assert fusion.rejected == before  # waits for a pose newer than its stamp
    fusion.own(t + 0.02, *_circle(t + 0.02, 1.5))
    fusion.pred(t + 0.02, *_published(*_circle(t + 0.02, 0.0)))
    assert fusion.rejected == before + 1
    assert _offset_error(fusion, t) < 0.003


def test_a_silent_sensor_is_reported_and_its_offset_held() -> None:
    fusion = _drive("camera", 8.0, stop_at=4.0)
    held = fusion.transform(0.5, 0.5, 0.0)
    assert "silent (4.0 s): offset held" in fusion.detail(7.98)
    assert "fused" in fusion.detail(7.98) and fusion.received == fusion.fused + fusion.rejected
    assert fusion.transform(0.5, 0.5, 0.0) == held
    assert "never" in RelativeFusion().detail(1.0)


def _robots(**kw: object) -> dict[str, dict[str, float]]:
    run = RunSetup(duration=20.0, seed=2, **kw)  # type: ignore[arg-type]
    robots: dict[str, dict[str, float]] = run_track(run).report["robots"]
    return robots


def test_no_measurement_is_exactly_no_sensor() -> None:
    blind = load_sensor("camera", min_range=0.0, max_range=0.05)  # nothing is ever in range
    assert _robots(relative_model=blind, relative="camera") == _robots()


def test_with_dropouts_never_worse_than_no_sensor() -> None:
    none = _robots()
    lossy = _robots(relative_model=load_sensor("camera", dropout=0.6), relative="camera")
    for f in ("F1", "F2"):
        assert lossy[f]["rms_lateral_m"] <= none[f]["rms_lateral_m"]
        assert lossy[f]["rms_gap_error_m"] <= none[f]["rms_gap_error_m"]
