"""The MCAP recorder without processes: memory stays bounded on a long run, the channel table is
capped, a closed file is readable, and an unwritable path is a clear error."""

from __future__ import annotations

import gc
import tracemalloc
from pathlib import Path

import pytest
from convoy.agents.nodes.ground import RobotEntry
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Header, Pose
from convoy.protocol.robot import RobotSpec

pytest.importorskip("mcap")
pytest.importorskip("rosbags")
from convoy.agents.nodes import mcap_recorder

LAYOUT = [RobotEntry("L"), RobotEntry("F1", "L", 0.3)]


def _feed(rec: mcap_recorder.McapRecorder, start: int, n: int, rid: str = "L") -> None:
    for k in range(start, start + n):
        h = Header(source=rid, epoch=1, seq=k, stamp_ns=1_000_000_000 + k * 20_000_000)
        msg = Pose(x=0.001 * k, y=0.5, theta=0.1, step=k, robot_time=0.02 * k, header=h)
        rec.on_message("pose", rid, Received("k", msg, h.stamp_ns + 100_000))


def test_memory_stays_bounded_as_the_recording_grows(tmp_path: Path) -> None:
    path = tmp_path / "long.mcap"
    rec = mcap_recorder.McapRecorder(str(path), layout=LAYOUT, spec=RobotSpec(), chunk_size=64_000)
    _feed(rec, 0, 2_000)
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        _feed(rec, 2_000, 40_000)  # 80,000 messages, about 7 MB of CDR
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    # What was recorded went to the file as it came, not into memory.
    assert path.stat().st_size > 500_000
    assert grown < 1_000_000, grown
    rec.close()
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 2 * 42_000
    assert len(summary.chunk_indexes) > 10


def test_channels_past_the_cap_are_counted_not_recorded(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(mcap_recorder, "MAX_CHANNELS", 3)
    rec = mcap_recorder.McapRecorder(str(tmp_path / "c.mcap"), layout=LAYOUT, spec=RobotSpec())
    for rid in ("A", "B", "C"):
        _feed(rec, 0, 1, rid)  # A: its pose and /tf; B: its pose; C's pose finds no room
    assert set(rec.written) == {"/convoy/A/pose", "/tf", "/convoy/B/pose"}
    assert rec.dropped["channels_full"] == 1
    assert rec.written["/tf"] == 3
    rec.close()
    rec.close()  # a second close is harmless


def test_an_unwritable_path_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot write the recording"):
        mcap_recorder.open_mcap(
            str(tmp_path / "no" / "such" / "dir.mcap"), layout=[], spec=RobotSpec()
        )
