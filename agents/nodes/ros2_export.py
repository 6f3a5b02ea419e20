"""``convoy ground ros2``: the convoy as ROS 2 topics on rmw_zenoh, for RViz2 and ``ros2 topic``.

A station-side process with no ROS install: it reads the fleet's keys and republishes them
through :class:`~convoy.agents.runtime.ros2_view.Ros2View` (the one convoy -> ROS 2 mapping, the
same the MCAP recorder writes) on :class:`~convoy.protocol.rmw_zenoh.RosNode` publishers:

* ``/convoy/path`` (``nav_msgs/Path``): each leader's reference, sampled along it, re-sent every
  ``path_period`` s so a late RViz sees it (rmw_zenoh's volatile topics keep no history);
* ``/convoy/<id>/pose`` (``geometry_msgs/PoseStamped``, frame ``map``) and ``/tf``
  (``map`` -> ``<id>/base_link``): the robot's estimate;
* ``/convoy/<id>/truth`` and ``truth_time``: the true pose where a simulator provides one;
* ``/convoy/<id>/ref``: the reference point; ``/diagnostics``: every status;
  ``/convoy/estop``: e-stops and resumes.

State streams are read at most every ``period`` s, the newest per robot (a slow ROS consumer
never backs up into the convoy's session); paths, e-stops and resumes each go out once.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from convoy.agents.runtime.ros2_view import Ros2Sample, Ros2View
from convoy.agents.runtime.session import BusOptions, install_stop_signals, open_bus
from convoy.protocol import keys
from convoy.protocol.bus import Bus, Received, Subscription
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import EStop, Message, Path, Pose, Resume, Status
from convoy.protocol.rmw_zenoh import RawTransport, RosNode, RosPublisher
from convoy.protocol.robot import PROFILES

__all__ = ["ExportOptions", "Ros2Export", "cmd_ros2"]

log = logging.getLogger("convoy.ros2_export")
STATE_STREAMS = ("pose", "truth", "ref", "status")


class Ros2Export:
    """Republish one fleet's keys on ``node`` (see the module doc).

    Args:
        bus: the convoy session.
        fleet: the fleet whose keys are read.
        node: the ROS 2 node the topics are published by.
        view: the convoy -> ROS 2 mapping.
        period: state streams are forwarded at most this often per robot, s.
        path_period: each leader's last path is re-sent this often, s.
    """

    def __init__(
        self,
        bus: Bus,
        fleet: str,
        node: RosNode,
        view: Ros2View,
        *,
        period: float = 0.02,
        path_period: float = 1.0,
    ) -> None:
        self.bus = bus
        self.node = node
        self.view = view
        self.period = period
        self.path_period = path_period
        any_ = keys.ANY
        builders = {
            "pose": keys.pose_key,
            "truth": keys.truth_key,
            "ref": keys.ref_key,
            "status": keys.status_key,
        }
        self.state: dict[str, Subscription[Any]] = {
            s: bus.subscribe(b(fleet, any_), Status if s == "status" else Pose, polled=True)
            for s, b in builders.items()
        }
        self.path_sub: Subscription[Path] = bus.subscribe(
            keys.path_key(fleet, any_), Path, mode="queue", maxlen=64
        )
        self.estop_sub: Subscription[Any] = bus.subscribe(
            keys.estop_key(fleet), (EStop, Resume), mode="queue", maxlen=64
        )
        self.pubs: dict[tuple[str, str], RosPublisher] = {}
        self.sent: dict[str, tuple[str, int, int]] = {}  # key -> (source, epoch, seq) last sent
        self.paths: dict[str, tuple[Path, float]] = {}  # leader -> (path, last sent, monotonic)
        self.counts: dict[str, int] = {}
        for rec in self._served_paths(fleet):
            self._path(rec)

    def _served_paths(self, fleet: str) -> list[Received[Path]]:
        try:
            return self.bus.get(keys.path_key(fleet, keys.ANY), Path, timeout=0.5)
        except Exception as exc:  # a late joiner's convenience: the live stream still comes
            log.debug("no served path: %s", exc)
            return []

    def _publish(self, samples: list[Ros2Sample]) -> None:
        for s in samples:
            pub = self.pubs.get((s.topic, s.type))
            if pub is None:
                pub = self.pubs[(s.topic, s.type)] = self.node.publisher(s.topic, s.type)
            try:
                pub.publish(s.message, stamp_ns=s.stamp_ns or None)
            except Exception as exc:  # one bad sample must not stop the export
                self.counts["publish_error"] = self.counts.get("publish_error", 0) + 1
                log.warning("publish on %s failed: %s", s.topic, exc)
                continue
            self.counts[s.topic] = self.counts.get(s.topic, 0) + 1

    def _samples(self, stream: str, key: str, msg: Message) -> list[Ros2Sample]:
        robot = keys.parse_key(key).robot or ""
        return self.view.samples(stream, robot, msg)

    def _path(self, rec: Received[Path]) -> None:
        leader = keys.parse_key(rec.key).robot or ""
        self.paths[leader] = (rec.message, time.monotonic())
        self._publish(self.view.samples("path", leader, rec.message))

    def poll(self) -> None:
        """One pass: new paths and e-stops, the newest state of every robot, due path repeats."""
        for rec in self.path_sub.drain():
            self._path(rec)
        for erec in self.estop_sub.drain():
            self._publish(self.view.samples("estop", "", erec.message))
        for stream, sub in self.state.items():
            for key, srec in sub.snapshot().items():
                h = srec.message.header
                mark = (h.source, h.epoch, h.seq)
                if self.sent.get(key) == mark:
                    continue
                self.sent[key] = mark
                self._publish(self._samples(stream, key, srec.message))
        now = time.monotonic()
        for leader, (path, last) in list(self.paths.items()):
            if now - last >= self.path_period:
                self.paths[leader] = (path, now)
                self._publish(self.view.samples("path", leader, path))

    def run(self, stop: threading.Event, duration: float | None = None) -> None:
        end = None if duration is None else time.monotonic() + duration
        while not stop.is_set() and (end is None or time.monotonic() < end):
            self.poll()
            stop.wait(self.period)  # the export's pace: state is read, not pushed


@contextlib.contextmanager
def _ros_session(bus: Bus, endpoint: str | None) -> Iterator[RawTransport]:
    from convoy.protocol.config import ZenohConfig
    from convoy.protocol.zenoh_bus import ZenohBus, open_bus

    if endpoint is None:
        if not isinstance(bus, ZenohBus):
            raise ConfigError("convoy ground ros2 needs a Zenoh session")
        yield bus
        return
    with open_bus(ZenohConfig(mode="peer", connect=(endpoint,)), source="ground-ros2") as ros:
        yield ros


@dataclass(frozen=True, kw_only=True)
class ExportOptions:
    """``convoy ground ros2``: the convoy as ROS 2 topics.

    Attributes:
        bus: the fleet's bus.
        robot_profile: the robots' geometry (for the drawn robots).
        domain: ROS_DOMAIN_ID; ros_endpoint: a second session to the ROS graph's router (None:
            the bus's own); node_name: the ROS node's name.
        rate: most state per robot a second; duration: exit after this many s (None: never).
    """

    bus: BusOptions
    robot_profile: str = "default"
    domain: int = 0
    ros_endpoint: str | None = None
    node_name: str = "convoy_ground"
    rate: float = 50.0
    duration: float | None = None


def cmd_ros2(opts: ExportOptions) -> int:
    from convoy.protocol.config import ZenohConfig
    from convoy.protocol.rmw_zenoh import node_token, validate_domain

    try:
        validate_domain(opts.domain)
        node_token(0, "0", 0, "/", opts.node_name)
    except ConfigError as exc:
        raise ConfigError(f"--node-name: {exc}") from exc
    if opts.ros_endpoint is not None:
        try:
            ZenohConfig(mode="peer", connect=(opts.ros_endpoint,))
        except ConfigError as exc:
            raise ConfigError(f"--ros-endpoint: {exc}") from exc
    view = Ros2View(PROFILES[opts.robot_profile])
    stop = threading.Event()
    with open_bus(opts.bus, source="ground-ros2") as bus:
        install_stop_signals(stop, bus)
        with _ros_session(bus, opts.ros_endpoint) as raw:
            node = RosNode(raw, opts.node_name, "/", domain=opts.domain)
            try:
                export = Ros2Export(bus, opts.bus.fleet, node, view, period=1.0 / opts.rate)
                print(
                    f"convoy ground ros2: fleet {opts.bus.fleet} on ROS 2 domain {opts.domain} "
                    f"as node /{opts.node_name}",
                    flush=True,
                )
                export.run(stop, opts.duration)
            finally:
                node.close()
    return 0
