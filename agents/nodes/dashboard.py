"""The ground station's Rerun dashboard (optional ``viz`` extra): a live view and a recording.

Layout (a blueprint sent with the recording):

* ``world``: a y-up 2D map (``Transform3D(scale=[1, -1, 1])``, since Rerun's 2D views are y-down)
  with the leader's reference path, every robot's true trail (points, accumulating: the view shows
  all of the past) and estimated trail, and each robot's current pose as an arrow inside its
  18 x 13.5 cm footprint. The leader is red and followers blue as in the paper, lighter down a
  chain.
* ``paper/{dx,dy,dtheta}/<follower>``: leader minus follower x, y and heading (the paper's figures
  4-6), from ground truth.
* ``errors/<id>/...``: tracking errors (truth and estimate against the reference point).
* ``wheels/<id>/...``: commanded wheel speeds.
* ``log``: status changes, e-stops and rejected-message counts.

The timeline ``sim_time`` is the run's simulated (robot) time. Nothing here blocks: the sinks are a
file (``FileSink``) and/or a hosted gRPC server a viewer connects to later (``GrpcServerSink``,
bound to the address the user gives, loopback by default).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from typing import Any

import numpy as np
from convoy.agents.core.metrics import StepDifferences, tracking_error
from convoy.protocol.bus import Received
from convoy.protocol.messages import Path, Pose, Status, WheelCommand
from convoy.protocol.robot import RobotSpec
from convoy.protocol.text import printable

__all__ = ["RerunSink", "open_sink"]

BODY_LENGTH = 0.18
BODY_WIDTH = 0.135


def _colour(index: int, n: int, leader: bool) -> list[int]:
    if leader:
        return [220, 40, 40]
    shade = 0.0 if n <= 1 else index / max(1, n - 1)
    return [int(30 + 120 * shade), int(90 + 120 * shade), 230]


def _footprint(x: float, y: float, th: float) -> list[list[float]]:
    c, s = math.cos(th), math.sin(th)
    hl, hw = BODY_LENGTH / 2, BODY_WIDTH / 2
    pts = [(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw), (hl, hw)]
    return [[x + c * px - s * py, y + s * px + c * py] for px, py in pts]


class RerunSink:
    """Receives the ground station's messages and logs them to a Rerun recording."""

    def __init__(
        self,
        *,
        rrd: str | None,
        serve: str | None,
        layout: list[Any],
        spec: RobotSpec,
        application_id: str = "convoy",
    ) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        self.spec = spec
        self.rec = rr.RecordingStream(application_id)
        self.layout = layout
        followers = [e for e in layout if getattr(e, "follows", None)]
        self.follower_ids = [e.robot_id for e in followers]
        self.leader_ids = [e.robot_id for e in layout if not getattr(e, "follows", None)]
        self.colours: dict[str, list[int]] = {}
        for rid in self.leader_ids:
            self.colours[rid] = _colour(0, 1, True)
        for i, rid in enumerate(self.follower_ids):
            self.colours[rid] = _colour(i, len(self.follower_ids), False)
        sinks: list[Any] = []
        self.uri: str | None = None
        if rrd:
            sinks.append(rr.FileSink(rrd))
        if serve:
            host, _, port = serve.rpartition(":")
            server = rr.GrpcServerSink(bind_ip=host or "127.0.0.1", port=int(port or 9876))
            self.uri = server.uri
            sinks.append(server)
        blueprint = rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(
                    name="map",
                    origin="world",
                    time_ranges=[
                        rrb.VisibleTimeRange(
                            "sim_time",
                            start=rrb.TimeRangeBoundary.infinite(),
                            end=rrb.TimeRangeBoundary.cursor_relative(),
                        )
                    ],
                ),
                rrb.Vertical(
                    rrb.TimeSeriesView(name="leader - follower x (m)", origin="paper/dx"),
                    rrb.TimeSeriesView(name="leader - follower y (m)", origin="paper/dy"),
                    rrb.TimeSeriesView(
                        name="leader - follower heading (rad)", origin="paper/dtheta"
                    ),
                    rrb.TimeSeriesView(name="tracking errors (m)", origin="errors"),
                    rrb.TimeSeriesView(name="wheel commands (rad/s)", origin="wheels"),
                    rrb.TextLogView(name="log", origin="log"),
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )
        self.rec.set_sinks(*sinks, default_blueprint=blueprint)
        self.rec.log("world", rr.Transform3D(scale=[1.0, -1.0, 1.0]), static=True)
        # Who follows whom, so `convoy report` can read roles back from the recording alone.
        roles = [
            {
                "id": e.robot_id,
                "follows": getattr(e, "follows", None),
                "gap": getattr(e, "gap", 0.0),
            }
            for e in layout
        ]
        self.rec.log(
            "run/layout",
            rr.TextDocument(json.dumps({"robots": roles}), media_type="text/plain"),
            static=True,
        )
        self.step_time: dict[int, float] = {}
        #: the paper's figures, from the true poses of each step (the first leader's chain)
        self.differences = (
            StepDifferences(self.leader_ids[0], tuple(self.follower_ids))
            if self.leader_ids
            else None
        )
        self.ref_by_step: dict[str, dict[int, Pose]] = defaultdict(dict)
        self.last_rejected: dict[str, dict[str, int]] = {}
        self.last_state: dict[str, str] = {}

    def _time(self, t: float) -> None:
        self.rr.set_time("sim_time", duration=float(t), recording=self.rec)

    def _colour(self, rid: str) -> list[int]:
        return self.colours.get(rid, [120, 120, 120])

    # -- listener interface (called from the ground station's loop, never from zenoh threads) ----
    def on_message(self, stream: str, rid: str, rec: Received[Any]) -> None:
        rr = self.rr
        msg = rec.message
        if stream == "path" and isinstance(msg, Path):
            from convoy.agents.core.trajectories import trajectory_from_path

            try:
                pts = trajectory_from_path(msg, self.spec).points(800)
            except Exception:
                return
            self.rec.log(
                f"world/reference/{rid}",
                rr.LineStrips2D([np.asarray(pts)[:, :2]], colors=[[90, 90, 90]], radii=[0.004]),
                static=True,
            )
        elif stream == "truth" and isinstance(msg, Pose):
            self._time(msg.robot_time)
            self.step_time[msg.step] = msg.robot_time
            if len(self.step_time) > 4096:
                for k in sorted(self.step_time)[:2048]:
                    del self.step_time[k]
            col = self._colour(rid)
            self.rec.log(
                f"world/robots/{rid}/trail",
                rr.Points2D([[msg.x, msg.y]], colors=[col], radii=[0.006]),
            )
            self.rec.log(
                f"world/robots/{rid}/body",
                rr.LineStrips2D([_footprint(msg.x, msg.y, msg.theta)], colors=[col], radii=[0.003]),
            )
            self.rec.log(
                f"world/robots/{rid}/heading",
                rr.Arrows2D(
                    origins=[[msg.x, msg.y]],
                    vectors=[[0.12 * math.cos(msg.theta), 0.12 * math.sin(msg.theta)]],
                    colors=[col],
                ),
            )
            self._on_truth(rid, msg)
        elif stream == "pose" and isinstance(msg, Pose):
            self._time(msg.robot_time)
            self.rec.log(
                f"world/robots/{rid}/estimate",
                rr.Points2D([[msg.x, msg.y]], colors=[[*self._colour(rid), 110]], radii=[0.003]),
            )
        elif stream == "ref" and isinstance(msg, Pose):
            self.ref_by_step[rid][msg.step] = msg
            if len(self.ref_by_step[rid]) > 512:
                for k in sorted(self.ref_by_step[rid])[:256]:
                    del self.ref_by_step[rid][k]
        elif stream == "cmd" and isinstance(msg, WheelCommand):
            t = self.step_time.get(msg.step)
            if t is None:
                return  # a command is plotted at the time of the feedback it answers
            self._time(t)
            self.rec.log(f"wheels/{rid}/left", rr.Scalars(msg.left))
            self.rec.log(f"wheels/{rid}/right", rr.Scalars(msg.right))
        elif stream == "status" and isinstance(msg, Status):
            if self.last_state.get(rid) != msg.state:
                old = self.last_state.get(rid, "-")
                self.last_state[rid] = msg.state
                level = "WARN" if msg.state in ("holding", "stopped", "fault") else "INFO"
                self._time(msg.robot_time)
                self.rec.log(
                    "log",
                    rr.TextLog(
                        f"{rid}: {old} -> {msg.state} ({printable(msg.detail)})", level=level
                    ),
                )
            if msg.rejected and self.last_rejected.get(rid) != msg.rejected:
                self.last_rejected[rid] = msg.rejected
                counts = ", ".join(f"{printable(k)}={v}" for k, v in msg.rejected.items())
                self.rec.log("log", rr.TextLog(f"{rid}: rejected {counts}", level="WARN"))

    def _on_truth(self, rid: str, msg: Pose) -> None:
        rr = self.rr
        step = msg.step
        ref = self.ref_by_step[rid].get(step)
        if ref is not None:
            self.rec.log(
                f"errors/{rid}/position", rr.Scalars(tracking_error((msg.x, msg.y), (ref.x, ref.y)))
            )
        if self.differences is None:
            return
        for fid, _t, dx, dy, dth in self.differences.add(
            rid, step, msg.robot_time, msg.x, msg.y, msg.theta
        ):
            self.rec.log(f"paper/dx/{fid}", rr.Scalars(dx))
            self.rec.log(f"paper/dy/{fid}", rr.Scalars(dy))
            self.rec.log(f"paper/dtheta/{fid}", rr.Scalars(dth))

    def on_event(self, kind: str, msg: Any) -> None:
        self.rec.log(
            "log",
            self.rr.TextLog(
                f"{kind} from {msg.header.source}: {printable(msg.reason)}", level="WARN"
            ),
        )

    def log_report(self, report: dict[str, Any]) -> None:
        """Store the run's metrics in the recording (static), for ``convoy report``."""
        slim = {"robots": report.get("robots", {}), "steps": report.get("steps")}
        self.rec.log(
            "run/report",
            self.rr.TextDocument(json.dumps(slim), media_type="text/plain"),
            static=True,
        )

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()


def open_sink(
    *, rrd: str | None, serve: str | None, layout: list[Any], spec: RobotSpec
) -> RerunSink:
    """A dashboard sink, or a ConfigError that says recording needs the ``viz`` extra."""
    from convoy.protocol.errors import ConfigError

    try:
        import rerun  # noqa: F401
    except ImportError:
        raise ConfigError(
            "recording and the live dashboard need the Rerun SDK: pip install 'zenoh-convoy[viz]'"
        ) from None
    if serve:
        _host, sep, port = serve.rpartition(":")
        if not sep or not port.isdigit() or not 0 < int(port) < 65536:
            raise ConfigError(f"--serve expects HOST:PORT (e.g. 127.0.0.1:9876), got {serve!r}")
    return RerunSink(rrd=rrd, serve=serve, layout=layout, spec=spec)
