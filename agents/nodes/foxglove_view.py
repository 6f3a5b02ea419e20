"""The station's live Foxglove view (``convoy ground view --foxglove 127.0.0.1:8765``, also on
``convoy demo``): a Foxglove WebSocket server (foxglove-sdk, the ``ros2`` extra) that Foxglove's
app connects to (Open connection -> Foxglove WebSocket -> ``ws://127.0.0.1:8765``).

Channels (all in frame ``map``, x forward, y left):

* ``/convoy/scene`` (``foxglove.SceneUpdate``): each robot as an entity ``robot/<id>``, its
  18 x 13.5 cm footprint as a cube with a heading arrow (the leader red, followers blue, lighter
  down a chain) at its true pose (its estimate when no simulator tells the truth); its trail
  ``trail/<id>`` (a line strip of its last :data:`TRAIL_POINTS` positions, a point every
  :data:`TRAIL_SPACING` m); the leader's reference path ``reference``. Trails and the reference are
  re-sent every :data:`SLOW_PERIOD` s, so a viewer that connects late draws them too;
* ``/convoy/<id>/leader_minus_follower`` (JSON, one per follower): ``robot_time``, ``dx``,
  ``dy`` and ``dtheta``, the leader's pose minus this follower's at the same step (the paper's
  figures 4-6, as :class:`~convoy.agents.core.metrics.StepDifferences` defines them; true poses
  where a simulator provides them), for Foxglove's Plot panel
  (``/convoy/F1/leader_minus_follower.dx``).

The server binds the address given, loopback by default. Nothing here blocks the station: the
SDK's server runs on its own threads and drops what a slow viewer cannot take. Scene updates are
sent at most every :data:`SCENE_PERIOD` s of wall time.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import sys
import time
from collections import deque
from typing import Any, Final

from convoy.agents.core.metrics import StepDifferences
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import Path, Pose
from convoy.protocol.robot import RobotSpec

__all__ = [
    "DEFAULT_ADDRESS",
    "SCENE_TOPIC",
    "FoxgloveView",
    "minus_topic",
    "open_foxglove",
    "parse_address",
]

log = logging.getLogger("convoy.foxglove")

DEFAULT_ADDRESS: Final = "127.0.0.1:8765"
SCENE_TOPIC: Final = "/convoy/scene"
BODY_LENGTH: Final = 0.18
BODY_WIDTH: Final = 0.135
BODY_HEIGHT: Final = 0.05
#: Positions kept per trail, and the distance between two of them (m).
TRAIL_POINTS: Final = 2000
TRAIL_SPACING: Final = 0.01
#: Wall-clock s between two scene updates of the robots, and between two of trails and path.
SCENE_PERIOD: Final = 0.05
SLOW_PERIOD: Final = 1.0
_MAX_ROBOTS: Final = 256

_MINUS_SCHEMA: Final = {
    "type": "object",
    "properties": {
        "robot_time": {"type": "number", "description": "s, the robots' clock"},
        "dx": {"type": "number", "description": "leader x - follower x, m"},
        "dy": {"type": "number", "description": "leader y - follower y, m"},
        "dtheta": {"type": "number", "description": "wrapped leader - follower heading, rad"},
    },
}


def minus_topic(follower: str) -> str:
    """The plottable leader-minus-follower channel of ``follower``."""
    from convoy.agents.runtime.ros2_view import ros_token

    return f"/convoy/{ros_token(follower)}/leader_minus_follower"


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (an IP address; port 0: any free one) or a ConfigError naming the flag."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    try:
        ipaddress.ip_address(host)
    except ValueError:
        raise ConfigError(
            f"--foxglove expects IP:PORT (e.g. {DEFAULT_ADDRESS}), got {text!r}"
        ) from None
    if not sep or not port.isdigit() or not 0 <= int(port) < 65536:
        raise ConfigError(f"--foxglove expects IP:PORT (e.g. {DEFAULT_ADDRESS}), got {text!r}")
    return host, int(port)


def _colour(index: int, n: int, leader: bool) -> tuple[float, float, float]:
    if leader:
        return (0.86, 0.16, 0.16)
    shade = 0.0 if n <= 1 else index / max(1, n - 1)
    return ((30 + 120 * shade) / 255, (90 + 120 * shade) / 255, 230 / 255)


class FoxgloveView:
    """A station listener that serves the run live to Foxglove (see the module doc)."""

    def __init__(self, address: str, *, layout: list[Any], spec: RobotSpec) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self.fx = foxglove
        from foxglove import messages as m

        self.m = m
        self.spec = spec
        host, port = parse_address(address)
        # A context of our own: these channels go to this server only, never to another sink.
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(
                name="convoy", host=host, port=port, context=self.ctx
            )
        except Exception as exc:  # the SDK raises its own error types for a busy or bad address
            raise ConfigError(f"--foxglove {address}: cannot listen ({exc})") from exc
        self.url = f"ws://{host if ':' not in host else f'[{host}]'}:{self.server.port}"
        if not ipaddress.ip_address(host).is_loopback:
            log.warning("the Foxglove view listens beyond this machine, on %s", self.url)
        print(f"foxglove live view on {self.url}", file=sys.stdout, flush=True)
        self.scene = SceneUpdateChannel(SCENE_TOPIC, context=self.ctx)
        self.leaders = [e.robot_id for e in layout if not getattr(e, "follows", None)]
        self.followers = [e.robot_id for e in layout if getattr(e, "follows", None)]
        self.colours: dict[str, tuple[float, float, float]] = {
            rid: _colour(0, 1, True) for rid in self.leaders
        }
        for i, rid in enumerate(self.followers):
            self.colours[rid] = _colour(i, len(self.followers), False)
        self.minus = {
            fid: foxglove.Channel(minus_topic(fid), schema=_MINUS_SCHEMA, context=self.ctx)
            for fid in self.followers
        }
        self.poses: dict[str, Pose] = {}
        self.has_truth: set[str] = set()
        self.trails: dict[str, deque[tuple[float, float]]] = {}
        #: the paper's figures, from the poses of each step (the first leader's chain)
        self.differences = (
            StepDifferences(self.leaders[0], tuple(self.followers)) if self.leaders else None
        )
        self.reference: list[tuple[float, float]] = []
        self._scene_due = 0.0
        self._slow_due = 0.0
        self._dirty = False
        self.sent = 0

    # -- helpers ---------------------------------------------------------------------------------
    def _stamp(self, ns: int) -> Any:
        return self.m.Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _pose(self, x: float, y: float, z: float, theta: float) -> Any:
        m = self.m
        return m.Pose(
            position=m.Vector3(x=x, y=y, z=z),
            orientation=m.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2)),
        )

    def _colour(self, rid: str, alpha: float = 1.0) -> Any:
        r, g, b = self.colours.get(rid, (0.5, 0.5, 0.5))
        return self.m.Color(r=r, g=g, b=b, a=alpha)

    def _robot_entity(self, rid: str, p: Pose) -> Any:
        m = self.m
        body = m.CubePrimitive(
            pose=self._pose(p.x, p.y, BODY_HEIGHT / 2, p.theta),
            size=m.Vector3(x=BODY_LENGTH, y=BODY_WIDTH, z=BODY_HEIGHT),
            color=self._colour(rid, 0.85),
        )
        arrow = m.ArrowPrimitive(
            pose=self._pose(p.x, p.y, BODY_HEIGHT + 0.005, p.theta),
            shaft_length=0.09,
            shaft_diameter=0.01,
            head_length=0.04,
            head_diameter=0.03,
            color=self._colour(rid),
        )
        label = m.TextPrimitive(
            pose=self._pose(p.x, p.y, BODY_HEIGHT + 0.08, 0.0),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=self._colour(rid),
            text=rid,
        )
        return m.SceneEntity(
            timestamp=self._stamp(p.header.stamp_ns),
            frame_id="map",
            id=f"robot/{rid}",
            cubes=[body],
            arrows=[arrow],
            texts=[label],
        )

    def _line(self, eid: str, pts: Any, colour: Any, thickness: float) -> Any:
        m = self.m
        line = m.LinePrimitive(
            type=m.LinePrimitiveLineType.LineStrip,
            pose=self._pose(0.0, 0.0, 0.0, 0.0),
            thickness=thickness,
            scale_invariant=False,
            points=[m.Point3(x=x, y=y, z=0.0) for x, y in pts],
            color=colour,
        )
        return m.SceneEntity(
            timestamp=self._stamp(time.time_ns()), frame_id="map", id=eid, lines=[line]
        )

    # -- listener interface (called from the ground station's loop) ----------------------------
    def on_message(self, stream: str, rid: str, rec: Received[Any]) -> None:
        msg = rec.message
        if stream == "path" and isinstance(msg, Path):
            self._on_path(msg)
        elif stream in ("truth", "pose") and isinstance(msg, Pose):
            if stream == "truth":
                self.has_truth.add(rid)
            elif rid in self.has_truth:
                return  # the view draws the truth where there is one
            if rid not in self.poses and len(self.poses) >= _MAX_ROBOTS:
                return
            self.poses[rid] = msg
            trail = self.trails.setdefault(rid, deque(maxlen=TRAIL_POINTS))
            if not trail or math.dist(trail[-1], (msg.x, msg.y)) >= TRAIL_SPACING:
                trail.append((msg.x, msg.y))
            self._dirty = True
            self._on_step(rid, msg, rec.recv_ns)
        self._flush()

    def _on_path(self, msg: Path) -> None:
        from convoy.agents.core.trajectories import trajectory_from_path

        try:
            pts = trajectory_from_path(msg, self.spec).points(800)
        except ValueError:  # an infeasible path, refused by the leader too
            return
        self.reference = [(float(x), float(y)) for x, y in pts]
        self._slow_due = 0.0

    def _on_step(self, rid: str, msg: Pose, recv_ns: int) -> None:
        if self.differences is None:
            return
        for fid, t, dx, dy, dth in self.differences.add(
            rid, msg.step, msg.robot_time, msg.x, msg.y, msg.theta
        ):
            channel = self.minus.get(fid)
            if channel is not None:
                row = {"robot_time": t, "dx": dx, "dy": dy, "dtheta": dth}
                channel.log(row, log_time=recv_ns)
                self.sent += 1

    def _flush(self) -> None:
        now = time.monotonic()
        entities = []
        if self._dirty and now >= self._scene_due:
            entities += [self._robot_entity(rid, p) for rid, p in self.poses.items()]
            self._scene_due = now + SCENE_PERIOD
            self._dirty = False
        if now >= self._slow_due and (self.trails or self.reference):
            for rid, trail in self.trails.items():
                if len(trail) >= 2:
                    entities.append(
                        self._line(f"trail/{rid}", trail, self._colour(rid, 0.6), 0.006)
                    )
            if self.reference:
                grey = self.m.Color(r=0.45, g=0.45, b=0.45, a=1.0)
                entities.append(self._line("reference", self.reference, grey, 0.004))
            self._slow_due = now + SLOW_PERIOD
        if entities:
            self.scene.log(self.m.SceneUpdate(entities=entities), log_time=time.time_ns())
            self.sent += 1

    def on_event(self, kind: str, msg: Any) -> None:
        """E-stops show in the station's own status; the scene has nothing to add."""

    def log_report(self, report: dict[str, Any]) -> None:
        """A live view keeps no report."""

    def close(self) -> None:
        self.server.stop()


def open_foxglove(address: str, *, layout: list[Any], spec: RobotSpec) -> FoxgloveView:
    """A live Foxglove view, or a ConfigError that says it needs the ``ros2`` extra."""
    parse_address(address)
    try:
        import foxglove  # noqa: F401
    except ImportError:
        raise ConfigError(
            "the live Foxglove view needs foxglove-sdk: pip install 'zenoh-convoy[ros2]'"
        ) from None
    return FoxgloveView(address, layout=layout, spec=spec)
