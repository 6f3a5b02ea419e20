"""The station's MCAP recording (``convoy ground record run.mcap``, ``convoy demo --mcap FILE``).

A listener of the ground station, like the Rerun dashboard: every message the station takes in
goes through :class:`~convoy.agents.runtime.ros2_view.Ros2View` and is written as CDR on its ROS 2
topic, so the file opens in Foxglove, plays with ``ros2 bag play`` and reads with any bag library.

* Profile ``ros2``; each schema is the type's ``ros2msg`` definition from rosbags' bundled Jazzy
  store (:mod:`convoy.protocol.ros2_types`), each channel's message encoding ``cdr``.
* A message's log time is when the station received it, its publish time the sender's stamp. An
  e-stop's log time is when the station's loop took it in (within a loop period of receipt: the
  station hands listeners the e-stop, not its receive time).
* Memory is bounded for a run of any length: messages go into zstd-compressed chunks of
  :data:`CHUNK_SIZE` bytes, each written out once full; what stays in memory until the end is a
  small index entry per chunk and the channel table, itself capped at :data:`MAX_CHANNELS` (a flood
  of made-up robot ids is counted, not recorded).
* At the end a metadata record ``convoy`` holds the run's layout, its metrics (the report the
  station computes at exit), the robot id of each topic token and the messages received per stream
  and robot, so ``convoy report run.mcap`` needs nothing but the file.

Writes happen on the station's loop (never a Zenoh thread). A write that fails (a full disk) stops
the recording with one error in the log; the station carries on.
"""

from __future__ import annotations

import json
import logging
import time
from collections import Counter
from typing import IO, Any, Final

from convoy.agents.runtime.ros2_view import Ros2Sample, Ros2View, ros_token
from convoy.protocol import ros2_types
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import RobotSpec

__all__ = ["CHUNK_SIZE", "MAX_CHANNELS", "METADATA_NAME", "McapRecorder", "open_mcap"]

log = logging.getLogger("convoy.mcap")

#: Bytes of messages gathered before a chunk is compressed and written.
CHUNK_SIZE: Final = 1 << 20
#: Channels (topics) a recording keeps; messages on a topic past it are counted and dropped.
MAX_CHANNELS: Final = 4096
#: Name of the metadata record that carries the run's layout and metrics.
METADATA_NAME: Final = "convoy"
#: Robots whose topic token is remembered for the metadata (the station's table is smaller).
_MAX_TOKENS: Final = 100_000


class McapRecorder:
    """Writes what the ground station receives to an MCAP file (see the module doc).

    ``layout`` is the station's list of expected robots (``RobotEntry``: id, follows, gap);
    ``spec`` the robot spec the ROS 2 view converts wheel speeds and builds paths with.
    """

    def __init__(
        self,
        path: str,
        *,
        layout: list[Any],
        spec: RobotSpec,
        chunk_size: int = CHUNK_SIZE,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = path
        self.view = Ros2View(spec)
        self.layout = layout
        try:
            self._fh: IO[bytes] = open(path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ConfigError(f"cannot write the recording {path}: {exc.strerror}") from exc
        self.writer = Writer(
            self._fh,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            enable_data_crcs=True,
        )
        self.writer.start(profile="ros2", library="convoy")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: Counter[int] = Counter()
        #: messages received per "stream/robot" (what the station took in)
        self.received: Counter[str] = Counter()
        #: messages written per topic
        self.written: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.tokens: dict[str, str] = {}
        self.report: dict[str, Any] | None = None
        self.failed = False
        self.closed = False

    def _channel(self, sample: Ros2Sample) -> int | None:
        cid = self._channels.get(sample.topic)
        if cid is not None:
            return cid
        if len(self._channels) >= MAX_CHANNELS:
            return None
        sid = self._schemas.get(sample.type)
        if sid is None:
            sid = self.writer.register_schema(
                name=sample.type,
                encoding="ros2msg",
                data=ros2_types.msgdef(sample.type).encode(),
            )
            self._schemas[sample.type] = sid
        cid = self.writer.register_channel(
            topic=sample.topic, message_encoding="cdr", schema_id=sid
        )
        self._channels[sample.topic] = cid
        return cid

    def _write(self, samples: list[Ros2Sample], log_ns: int) -> None:
        if self.failed or self.closed:
            return
        try:
            for s in samples:
                cid = self._channel(s)
                if cid is None:
                    self.dropped["channels_full"] += 1
                    continue
                self._seq[cid] += 1
                self.writer.add_message(
                    channel_id=cid,
                    log_time=log_ns,
                    data=s.cdr(),
                    publish_time=s.stamp_ns,
                    sequence=self._seq[cid] & 0xFFFFFFFF,
                )
                self.written[s.topic] += 1
        except OSError as exc:
            self.failed = True
            log.error("recording to %s stopped: %s", self.path, exc)

    # -- listener interface (called from the ground station's loop) ----------------------------
    def on_message(self, stream: str, rid: str, rec: Received[Any]) -> None:
        self.received[f"{stream}/{rid}"] += 1
        if rid not in self.tokens and len(self.tokens) < _MAX_TOKENS:
            self.tokens[rid] = ros_token(rid)
        self._write(self.view.samples(stream, rid, rec.message), rec.recv_ns)

    def on_event(self, kind: str, msg: Any) -> None:
        self.received["estop"] += 1
        self._write([self.view.estop(msg)], time.time_ns())

    def log_report(self, report: dict[str, Any]) -> None:
        """Keep the run's metrics for the metadata record written at close."""
        self.report = {"robots": report.get("robots", {}), "steps": report.get("steps")}

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        roles = [
            {
                "id": e.robot_id,
                "follows": getattr(e, "follows", None),
                "gap": getattr(e, "gap", 0.0),
            }
            for e in self.layout
        ]
        meta = {
            "layout": json.dumps({"robots": roles}),
            "report": json.dumps(self.report) if self.report is not None else "",
            "tokens": json.dumps({tok: rid for rid, tok in self.tokens.items()}),
            "received": json.dumps(dict(self.received)),
            "dropped": json.dumps(dict(self.dropped)),
        }
        try:
            if not self.failed:
                self.writer.add_metadata(METADATA_NAME, meta)
                self.writer.finish()  # type: ignore[no-untyped-call]
        except OSError as exc:
            log.error("recording to %s not finished: %s", self.path, exc)
        finally:
            self._fh.close()


def open_mcap(path: str, *, layout: list[Any], spec: RobotSpec) -> McapRecorder:
    """An MCAP recorder, or a ConfigError that says it needs the ``ros2`` extra."""
    try:
        import mcap  # noqa: F401

        ros2_types.typestore()
    except ImportError:
        raise ConfigError(
            "MCAP recording needs mcap and rosbags: pip install 'zenoh-convoy[ros2]'"
        ) from None
    return McapRecorder(path, layout=layout, spec=spec)
