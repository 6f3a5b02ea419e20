"""The rule that holds a tracking robot whose motion runs against its reference."""

from __future__ import annotations

import pytest
from convoy.agents.core.safety import MAX_BACKWARDS, AgainstReference

STEP = 0.02  # s, the control period


def _run(guard: AgainstReference, v: float, v_ref: float, n: int, t0: float = 0.0) -> str | None:
    why = None
    for i in range(n):
        why = guard.check(v, v_ref, t0 + i * STEP, 0.01) or why
    return why


def test_backing_while_the_reference_goes_forwards_trips_past_the_bound() -> None:
    guard = AgainstReference(1.0)
    # 0.1 m/s backwards: under the bound for 1.9 s, past it by 2.1 s.
    assert _run(guard, -0.1, 0.2, round(0.9 * MAX_BACKWARDS / 0.1 / STEP)) is None
    why = _run(guard, -0.1, 0.2, round(0.2 * MAX_BACKWARDS / 0.1 / STEP) + 1, t0=1.8)
    assert why is not None and why.startswith("driving backwards against its reference (0.2")


def test_forward_motion_rest_and_noise_never_trip() -> None:
    guard = AgainstReference(1.0)
    assert _run(guard, 0.2, 0.2, 5000) is None
    assert _run(guard, 0.0, 0.2, 5000, t0=100.0) is None
    # Encoder noise flips the estimated speed's sign: no run of backing builds up.
    for i in range(5000):
        assert guard.check(-0.05 if i % 2 else 0.05, 0.2, 200.0 + i * STEP, 0.01) is None


def test_backing_onto_a_reference_at_rest_is_no_fault() -> None:
    # A reference that has not started (or has ended) may be reached backwards a little: only a
    # reference going forwards makes backing run against it.
    assert _run(AgainstReference(1.0), -0.1, 0.0, 1000) is None


def test_a_run_of_backing_ends_when_the_robot_goes_forwards_again() -> None:
    guard = AgainstReference(1.0)
    half = round(0.6 * MAX_BACKWARDS / 0.1 / STEP)
    assert _run(guard, -0.1, 0.2, half) is None
    assert guard.check(0.05, 0.2, half * STEP, 0.01) is None
    assert guard.backed == 0.0
    assert _run(guard, -0.1, 0.2, half, t0=(half + 1) * STEP) is None


def test_a_tracking_error_past_the_bound_trips_at_once() -> None:
    guard = AgainstReference(1.0)
    assert guard.check(0.2, 0.2, 0.0, 0.99) is None
    assert guard.check(0.2, 0.2, 0.02, 1.01) == "tracking error 1.01 m past the 1 m bound"


def test_reset_forgets_the_backing_and_the_clock() -> None:
    guard = AgainstReference(1.0)
    _run(guard, -0.1, 0.2, 50)
    guard.reset()
    assert guard.backed == 0.0
    # The first check after a reset measures no time, however far the robot clock jumped.
    assert guard.check(-0.1, 0.2, 1000.0, 0.0) is None and guard.backed == 0.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
def test_bounds_must_be_positive(bad: float) -> None:
    with pytest.raises(ValueError, match="bounds must be positive"):
        AgainstReference(bad)
    with pytest.raises(ValueError, match="bounds must be positive"):
        AgainstReference(1.0, max_backwards=bad)
