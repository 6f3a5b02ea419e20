"""agents/runtime/intake.py: what a follower refuses on its predecessor's pose key, by header."""

from __future__ import annotations

from convoy.agents.runtime.intake import PoseIntake
from convoy.protocol.messages import Header

MS = 1_000_000
WINDOW = 500 * MS


def _h(source: str = "L", epoch: int = 1, seq: int = 1) -> Header:
    return Header(source=source, epoch=epoch, seq=seq, stamp_ns=0)


def test_another_source_on_the_key_is_refused_and_the_real_one_kept() -> None:
    intake = PoseIntake("L", WINDOW)
    assert intake.refuse(_h(seq=1), 0) is None
    assert intake.refuse(_h("X", epoch=9, seq=1), 10 * MS) == "wrong_source"
    assert intake.refuse(_h(seq=2), 20 * MS) is None
    assert intake.conflict(20 * MS) == ""


def test_a_shared_host_source_is_kept_until_the_predecessor_speaks_for_itself() -> None:
    intake = PoseIntake("L", WINDOW)
    assert intake.refuse(_h("agents", seq=1), 0) is None  # convoy agents: the host's id
    assert intake.refuse(_h("X", seq=1), MS) == "wrong_source"
    assert intake.refuse(_h("L", epoch=2, seq=1), 2 * MS) is None
    assert intake.refuse(_h("agents", seq=2), 3 * MS) == "wrong_source"


def test_seq_replay_within_an_epoch_is_refused() -> None:
    intake = PoseIntake("L", WINDOW)
    for k in range(1, 6):
        assert intake.refuse(_h(seq=k), k * 20 * MS) is None
    assert intake.refuse(_h(seq=3), 120 * MS) == "replay"
    assert intake.refuse(_h(seq=5), 130 * MS) == "replay"
    assert intake.refuse(_h(seq=6), 140 * MS) is None


def test_a_restart_after_silence_is_a_new_epoch_accepted() -> None:
    intake = PoseIntake("L", WINDOW)
    assert intake.refuse(_h(epoch=1, seq=100), 0) is None
    assert intake.refuse(_h(epoch=2, seq=1), 1500 * MS) is None
    assert intake.conflict(1500 * MS) == ""


def test_interleaved_epochs_refuse_both_until_one_falls_silent() -> None:
    intake = PoseIntake("L", WINDOW)
    assert intake.refuse(_h(epoch=1, seq=1), 0) is None
    t = 0
    for k in range(2, 20):
        t += 20 * MS
        assert intake.refuse(_h(epoch=0xBAD, seq=k), t) == "epoch_conflict"
        t += 20 * MS
        assert intake.refuse(_h(epoch=1, seq=k), t) == "epoch_conflict"
    assert "two senders on L's pose key" in intake.conflict(t)
    # The impostor stops: its epoch counts as live for a window, the conflict for one more.
    k, last_impostor = 20, t - 20 * MS
    while t < last_impostor + 2 * WINDOW + 40 * MS:
        t += 20 * MS
        k += 1
        intake.refuse(_h(epoch=1, seq=k), t)
    assert intake.refuse(_h(epoch=1, seq=k + 1), t + 20 * MS) is None
    assert intake.conflict(t + 20 * MS) == ""


def test_made_up_epochs_do_not_grow_memory() -> None:
    intake = PoseIntake("L", WINDOW)
    for e in range(10_000):
        intake.refuse(_h(epoch=e), e * MS)
    assert len(intake._epochs) <= 16
