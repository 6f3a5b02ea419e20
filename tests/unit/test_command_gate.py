"""The robot side's command rules (issue 15, item 2): the receiver caps the ttl, orders by seq per
sender run, drops stale commands and lets one commander drive at a time."""

from __future__ import annotations

import pytest
from convoy.agents.runtime.command_gate import CommandGate
from convoy.protocol.bus import Received
from convoy.protocol.codec import with_header
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Header, WheelCommand

NS = 1_000_000_000
T0 = 1_700_000_000 * NS


def cmd(
    seq: int, *, ttl: float = 0.3, source: str = "L", epoch: int = 1, at: int = T0, age: float = 0
) -> Received[WheelCommand]:
    h = Header(source=source, epoch=epoch, seq=seq, stamp_ns=at - int(age * NS))
    return Received("k", with_header(WheelCommand(left=1.0, right=1.0, ttl=ttl), h), at)


def test_the_receiver_caps_the_ttl() -> None:
    gate = CommandGate()
    assert gate.accept(cmd(1, ttl=60.0), T0) == pytest.approx(0.3)
    assert gate.accept(cmd(2, ttl=0.1), T0) == pytest.approx(0.1)
    assert gate.counts == {"cmd_ttl_capped": 1}
    assert CommandGate(max_ttl=1.0).accept(cmd(1, ttl=60.0), T0) == pytest.approx(1.0)


def test_seq_must_grow_per_sender_run() -> None:
    gate = CommandGate()
    assert gate.accept(cmd(5), T0) is not None
    assert gate.accept(cmd(5), T0) is None  # a duplicate
    assert gate.accept(cmd(4), T0) is None  # a delayed older one
    assert gate.accept(cmd(6), T0) is not None
    # A restarted agent (new epoch) starts again at 1, once the old run's command has lapsed.
    assert gate.accept(cmd(1, epoch=2, at=T0 + NS), T0 + NS) is not None
    assert gate.counts == {"cmd_seq": 2}


def test_commands_older_than_their_ttl_are_dropped() -> None:
    # Ages are measured against the sender's promptest command (its clock's offset is unknown):
    # here its clock is an hour behind this one, and the first command is the prompt one.
    gate = CommandGate()
    assert gate.accept(cmd(1, at=T0, age=0.001 + 3600), T0) is not None
    t = T0 + NS
    assert gate.accept(cmd(2, at=t, age=0.311 + 3600), t) is None
    assert gate.accept(cmd(3, ttl=60.0, at=t, age=0.5 + 3600), t) is None  # the capped ttl
    assert gate.accept(cmd(4, at=t, age=0.1 + 3600), t) is not None
    assert gate.counts["cmd_stale"] == 2
    assert CommandGate(check_stamps=False).accept(cmd(1, age=30.0), T0) is not None


def test_a_second_publisher_cannot_outvote_the_agent() -> None:
    gate = CommandGate()
    applied = []
    for k in range(1, 21):  # the agent at 50 Hz, a forger at 200 Hz in between
        t = T0 + k * NS // 50
        applied.append(gate.accept(cmd(k, at=t), t) is not None)
        for j in range(4):
            tf = t + j * NS // 200
            assert gate.accept(cmd(4 * k + j, source="X", epoch=9, at=tf), tf) is None
    assert all(applied)
    assert gate.counts["cmd_other_source"] == 80
    # Once the agent's last command has lapsed (the robot stopped), another sender may drive.
    late = T0 + 21 * NS // 50 + int(0.31 * NS)
    assert gate.accept(cmd(1000, source="X", epoch=9, at=late), late) is not None


@pytest.mark.parametrize("bad", [0.0, -1.0, 61.0, float("nan")])
def test_max_ttl_is_checked(bad: float) -> None:
    with pytest.raises(ConfigError, match="--max-ttl"):
        CommandGate(max_ttl=bad)
