"""``convoy ground estop`` re-sends its e-stop until every live process reports the latch: a peer
the one-shot tool had not connected to when it first sent hears a later send (docs/clocks.md)."""

from __future__ import annotations

import threading
import time

from convoy.agents.runtime.operator import ESTOP_SETTLE, Operator
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import EStop, Status

F = "estp"


def _fleet() -> tuple[Operator, MemoryNetwork]:
    net = MemoryNetwork()
    op = Operator.of(GroundStation(net.bus("cli"), F, serve=False, streams=("status",)))
    return op, net


def test_a_process_that_missed_the_first_sends_gets_a_later_one_and_is_confirmed() -> None:
    op, net = _fleet()
    agent = net.bus("L")
    agent.declare_token(keys.alive_key(F, "leader", "L"))
    msg = op.estop("test")  # sent before L subscribes: L misses every one of these
    result: list[tuple[list[str], list[str]]] = []
    confirm = threading.Thread(target=lambda: result.append(op.confirm_stopped(msg, 5.0)))
    t0 = time.monotonic()
    confirm.start()
    got = agent.subscribe(keys.estop_key(F), EStop, mode="queue")
    deadline = time.monotonic() + 5.0
    heard: list[int] = []
    while not heard and time.monotonic() < deadline:
        heard = [r.message.estop_id for r in got.drain()]
        agent.wakeup.wait(0.05)
    assert msg.estop_id in heard, "the e-stop was not sent again"
    stopped = Status(role="leader", state="stopped", follows=None, latches=(msg.estop_id,))
    agent.publish(keys.status_key(F, "L"), stopped)
    confirm.join(10.0)
    assert result == [([], [])]
    assert ESTOP_SETTLE <= time.monotonic() - t0 < 5.0


def test_a_process_that_never_reports_the_latch_is_named() -> None:
    op, net = _fleet()
    agent = net.bus("F1")
    agent.declare_token(keys.alive_key(F, "follower", "F1"))
    agent.publish(keys.status_key(F, "F1"), Status(role="follower", state="tracking", follows="L"))
    msg = op.estop("test")
    t0 = time.monotonic()
    assert op.confirm_stopped(msg, 0.5) == (["F1"], [])
    assert time.monotonic() - t0 < 2.0


def test_no_live_process_is_no_confirmation() -> None:
    op, _ = _fleet()
    assert op.confirm_stopped(op.estop("test"), 0.3) == (["no live process"], [])
