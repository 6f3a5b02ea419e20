"""The chaos soak's observer (benchmarks/chaos_soak.py) flags motion on stale commands and
commands on stale feedback from the stamps it sees, and lets fresh ones pass."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import pytest

SOAK = Path(__file__).resolve().parents[2] / "benchmarks" / "chaos_soak.py"
NS = 1_000_000_000
T = 1_800_000_000 * NS


@dataclass
class _Payload:
    data: bytes

    def to_bytes(self) -> bytes:
        return self.data


@dataclass
class _Sample:
    key_expr: str
    payload: _Payload


def _sample(stream: str, schema: str, stamp: int, body: dict[str, Any]) -> _Sample:
    msg = {"schema": schema, "v": 1, "h": ["x", 1, 1, stamp], "b": body}
    return _Sample(f"convoy/v1/f/robot/L/{stream}", _Payload(msgpack.packb(msg)))


def _cmd(stamp: int, left: float = 2.0) -> _Sample:
    return _sample("cmd", "convoy/cmd", stamp, {"left": left, "right": left, "ttl": 0.3})


def _truth(stamp: int, v: float = 0.1) -> _Sample:
    body = {"x": 0.0, "y": 0.0, "theta": 0.0, "v": v, "w": 0.0}
    return _sample("truth", "convoy/pose", stamp, body)


def _feedback(stamp: int) -> _Sample:
    return _sample("encoder", "convoy/encoder", stamp, {"left_ticks": 0, "right_ticks": 0})


@pytest.fixture(scope="module")
def observer_type() -> Any:
    import runpy

    return runpy.run_path(str(SOAK))["Observer"]


def _rules(obs: Any) -> list[str]:
    return [v["rule"] for v in obs.violations]


def test_motion_within_two_ttls_and_the_brake_of_a_command_passes_later_is_flagged(
    observer_type: Any,
) -> None:
    obs = observer_type("f", time.monotonic())
    obs.on_sample(_feedback(T))
    obs.on_sample(_cmd(T + NS // 10))
    obs.on_sample(_truth(T + NS))  # 0.9 s after the command: 2 x 0.3 + 0.5 brake allows it
    assert _rules(obs) == []
    obs.on_sample(_truth(T + 2 * NS))  # 1.9 s after it, nothing newer
    assert _rules(obs) == ["moved_on_stale_commands"]
    obs.on_sample(_truth(T + 3 * NS, v=0.0))  # standing still is never flagged
    assert len(obs.violations) == 1


def test_motion_with_no_command_at_all_is_flagged(observer_type: Any) -> None:
    obs = observer_type("f", time.monotonic())
    obs.on_sample(_truth(T))
    assert _rules(obs) == ["moved_on_stale_commands"]


def test_a_moving_command_on_feedback_older_than_the_deadline_is_flagged(
    observer_type: Any,
) -> None:
    obs = observer_type("f", time.monotonic())
    obs.on_sample(_feedback(T))
    obs.on_sample(_cmd(T + NS // 2))  # 0.5 s: within the deadline and the slack
    obs.on_sample(_cmd(T + 2 * NS, left=0.0))  # a stop is never flagged
    assert _rules(obs) == []
    obs.on_sample(_cmd(T + NS))  # 1 s after the newest feedback
    assert _rules(obs) == ["command_on_stale_feedback"]


def test_motion_in_the_brake_after_the_simulator_runs_again_passes_later_is_flagged(
    observer_type: Any,
) -> None:
    """A frozen simulator is a paused world: its robots carry their speed into its return and
    shed it within the brake; moving on past that, on no fresh command, is flagged."""
    obs = observer_type("f", time.monotonic())
    obs.on_sample(_feedback(T))
    obs.on_sample(_cmd(T + NS // 10))
    obs.world_back_ns = T + 4 * NS  # the world thawed 3.9 s after the newest command
    obs.on_sample(_truth(T + 4 * NS + NS // 10, v=0.19))
    obs.on_sample(_truth(T + 4 * NS + NS // 2, v=0.02))
    assert _rules(obs) == []
    obs.on_sample(_truth(T + 5 * NS, v=0.02))  # 1 s after the return: past the brake
    assert _rules(obs) == ["moved_on_stale_commands"]
