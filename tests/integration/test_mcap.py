"""The station's MCAP recording of a real multi-process demo, read back by third-party readers
(rosbags' AnyReader, mcap's reader with mcap_ros2's decoder, mcap's CRC validation), and
``convoy report`` from it against the Rerun recording of the same run."""

from __future__ import annotations

import io
import json
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from agent_helpers import run_convoy

pytestmark = pytest.mark.integration

pytest.importorskip("rosbags")
pytest.importorskip("mcap_ros2")
pytest.importorskip("rerun")
pytest.importorskip("matplotlib")

DURATION = 4.0
STEPS = int(DURATION / 0.02)
IDS = ("L", "F1", "F2")

TYPES = {
    "/convoy/path": "nav_msgs/msg/Path",
    "/tf": "tf2_msgs/msg/TFMessage",
    "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
    "/convoy/estop": "std_msgs/msg/String",
    **{f"/convoy/{r}/pose": "geometry_msgs/msg/PoseStamped" for r in IDS},
    **{f"/convoy/{r}/truth": "geometry_msgs/msg/PoseStamped" for r in IDS},
    **{f"/convoy/{r}/ref": "geometry_msgs/msg/PoseStamped" for r in IDS},
    **{f"/convoy/{r}/truth_time": "sensor_msgs/msg/TimeReference" for r in IDS},
    **{f"/convoy/{r}/cmd_vel": "geometry_msgs/msg/Twist" for r in IDS},
}


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """One lockstep 1 + 2 demo recorded to both formats at once by its station."""
    d = tmp_path_factory.mktemp("mcap")
    out = {"mcap": d / "run.mcap", "rrd": d / "run.rrd", "report": d / "run.json", "dir": d}
    res = run_convoy(
        "demo", "--lockstep", "--followers", "2", "--duration", str(DURATION),
        "--mcap", str(out["mcap"]), "--rrd", str(out["rrd"]), "--report", str(out["report"]),
        "--quiet", "--log-dir", str(d / "logs"), "--fleet", "mcaptest",
        timeout=240.0,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr + res.stdout
    return out


def _metadata(path: Path) -> dict[str, Any]:
    from mcap.reader import make_reader

    with path.open("rb") as fh:
        meta = {m.name: dict(m.metadata) for m in make_reader(fh).iter_metadata()}
    return {k: json.loads(v) if v else None for k, v in meta["convoy"].items()}


def _expected_counts(received: dict[str, int]) -> Counter[str]:
    """Topic -> messages, from what the station received per stream and robot."""
    want: Counter[str] = Counter()
    for key, n in received.items():
        stream, _, rid = key.partition("/")
        if stream == "pose":
            want[f"/convoy/{rid}/pose"] += n
            want["/tf"] += n
        elif stream == "truth":
            want[f"/convoy/{rid}/truth"] += n
            want[f"/convoy/{rid}/truth_time"] += n
        elif stream == "ref":
            want[f"/convoy/{rid}/ref"] += n
        elif stream == "cmd":
            want[f"/convoy/{rid}/cmd_vel"] += n
        elif stream == "status":
            want["/diagnostics"] += n
        elif stream == "path":
            want["/convoy/path"] += n
        elif stream == "estop":
            want["/convoy/estop"] += n
    return want


def test_rosbags_reads_every_message(run: dict[str, Path]) -> None:
    from rosbags.highlevel import AnyReader

    counts: Counter[str] = Counter()
    with AnyReader([run["mcap"]]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types == TYPES
        for conn, _t, raw in reader.messages():
            msg: Any = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] += 1
            if conn.msgtype == "geometry_msgs/msg/PoseStamped":
                assert msg.header.frame_id == "map"
    meta = _metadata(run["mcap"])
    # Every message the station received is in the file, on its topic.
    assert counts == _expected_counts(meta["received"])
    # And the station's own metrics saw the same steps: lockstep delivers every one.
    report = json.loads(run["report"].read_text())
    assert report["steps"] == STEPS
    for rid in IDS:
        assert counts[f"/convoy/{rid}/truth"] == STEPS
        assert counts[f"/convoy/{rid}/pose"] == STEPS
    assert counts["/convoy/path"] == 1
    assert counts["/convoy/estop"] >= 1  # the demo's closing e-stop


def test_mcap_reader_decodes_every_message_with_mcap_ros2(run: dict[str, Path]) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: Counter[str] = Counter()
    with run["mcap"].open("rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert summary is not None
        assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        assert {s.name for s in summary.schemas.values()} == set(TYPES.values())
        # chunked and compressed
        assert summary.chunk_indexes
        assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema is not None and schema.name == TYPES[channel.topic]
            counts[channel.topic] += 1
            # log time: the station's receipt; publish time: the sender's stamp, just before
            assert 0 <= message.log_time - message.publish_time < 10 * 10**9
            if channel.topic.endswith("/cmd_vel"):
                assert abs(decoded.linear.x) < 1.0 and decoded.linear.y == 0.0
            if channel.topic == "/tf":
                (tf,) = decoded.transforms
                assert tf.header.frame_id == "map"
                assert tf.child_frame_id in {f"{r}/base_link" for r in IDS}
    assert counts == _expected_counts(_metadata(run["mcap"])["received"])
    assert summary.statistics is not None
    assert sum(counts.values()) == summary.statistics.message_count


def test_the_mcap_package_validates_the_file(run: dict[str, Path]) -> None:
    from mcap.reader import NonSeekingReader
    from mcap.records import DataEnd, Footer

    kinds: Counter[str] = Counter()
    with run["mcap"].open("rb") as fh:
        # Reads every record, checking each chunk's CRC and the data section's.
        reader = NonSeekingReader(fh, validate_crcs=True)
        for _schema, _channel, _message in reader.iter_messages():
            kinds["message"] += 1
    from mcap.stream_reader import StreamReader

    with run["mcap"].open("rb") as fh:
        records = list(StreamReader(fh, validate_crcs=True, skip_magic=False).records)
    ends = [r for r in records if isinstance(r, DataEnd)]
    assert len(ends) == 1 and ends[0].data_section_crc != 0
    assert isinstance(records[-1], Footer)
    assert kinds["message"] > 5 * STEPS
    # The check has teeth: one flipped byte in the data section fails it.
    from mcap.stream_reader import CRCValidationError

    data = bytearray(run["mcap"].read_bytes())
    data[len(data) // 3] ^= 0xFF
    with pytest.raises(CRCValidationError):
        list(StreamReader(io.BytesIO(bytes(data)), validate_crcs=True).records)


def test_report_from_mcap_equals_report_from_rrd(run: dict[str, Path]) -> None:
    from convoy.agents.tools.report import load_run

    rep_m, trails_m = load_run(str(run["mcap"]))
    rep_r, trails_r = load_run(str(run["rrd"]))
    assert set(trails_m) == set(trails_r) == set(IDS)
    for rid in IDS:
        assert trails_m[rid].shape == trails_r[rid].shape == (STEPS, 4)
        np.testing.assert_allclose(trails_m[rid], trails_r[rid], rtol=0, atol=1e-9)
    np.testing.assert_allclose(rep_m["reference"], rep_r["reference"], rtol=0, atol=1e-9)
    assert set(rep_m["robots"]) == set(rep_r["robots"])
    for rid, row in rep_r["robots"].items():
        for key, value in row.items():
            if isinstance(value, float):
                assert rep_m["robots"][rid][key] == pytest.approx(value, abs=1e-9), (rid, key)
            else:
                assert rep_m["robots"][rid][key] == value, (rid, key)
    # The command writes the same table from either file.
    outs = {}
    for kind in ("mcap", "rrd"):
        out = run["dir"] / f"report-{kind}"
        res = run_convoy("report", str(run[kind]), "-o", str(out), timeout=120.0)
        assert res.returncode == 0, res.stderr
        outs[kind] = out
        for name in ("map.png", "error_x.png", "error_y.png", "error_theta.png"):
            assert (out / name).stat().st_size > 1000
    table = (outs["mcap"] / "metrics.md").read_text()
    assert table == (outs["rrd"] / "metrics.md").read_text()
    assert "| F2 | follower | F1 |" in table


def test_record_follows_the_extension(tmp_path: Path) -> None:
    res = run_convoy("ground", "record", str(tmp_path / "run.bag"), "--duration", "1")
    assert res.returncode == 2
    assert "must end in .rrd (Rerun) or .mcap" in res.stderr
    assert not (tmp_path / "run.bag").exists()


def test_report_refuses_a_file_that_is_not_mcap(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    res = run_convoy("report", str(bad), "-o", str(tmp_path / "out"))
    assert res.returncode == 2
    assert "not a readable convoy recording" in res.stderr


def test_ground_record_mcap_alone_records_the_stations_own_status(tmp_path: Path) -> None:
    from rosbags.highlevel import AnyReader

    out = tmp_path / "alone.mcap"
    res = run_convoy(
        "ground", "record", str(out), "--duration", "2", "--listen", "tcp/127.0.0.1:0",
        "--fleet", "mcapalone", timeout=60.0,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    names = []
    with AnyReader([out]) as reader:
        assert {c.topic for c in reader.connections} == {"/diagnostics"}
        for conn, _t, raw in reader.messages():
            msg: Any = reader.deserialize(raw, conn.msgtype)
            names += [s.name for s in msg.status]
    assert names and set(names) == {"convoy/ground"}
