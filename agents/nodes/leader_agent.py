"""A leader robot's agent: the base agent plus the path it tracks.

A ``path`` is a new reference. One that starts farther than ``--max-start-distance`` from the
robot is refused at once (``far_start_path``), whoever sent it: a station's served path at a
restart is checked as a live one is, so a path refused once cannot drive the robot after a
restart. A cheap path is built in the loop; a costly one (in real time) aside, while the loop
carries on with the old path, and refused if it takes longer than ``--path-build-timeout``
(``path_build_timeout``). An infeasible one is refused (``infeasible_path``, status ``fault``)
and the old one kept. Every status carries the last path received and whether it was refused,
and a resend of the path in force is answered again (its sender missed the acknowledgement).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor

from convoy.agents.core.build import RobotConfig, build_leader
from convoy.agents.core.logic import Decision, LeaderLogic
from convoy.agents.core.trajectories import Trajectory, trajectory_from_path
from convoy.agents.nodes.agent_base import RobotAgent
from convoy.agents.runtime.agent import AgentContext
from convoy.agents.runtime.pacing import Pacing
from convoy.protocol import keys
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConvoyError
from convoy.protocol.messages import EncoderFeedback, Path

__all__ = ["DEFAULT_MAX_START_DISTANCE", "DEFAULT_PATH_BUILD_TIMEOUT", "LeaderAgent"]

#: A live path may start at most this far from the robot, m (``--max-start-distance``).
DEFAULT_MAX_START_DISTANCE = 1.0
#: A path whose building takes longer is refused, s (``--path-build-timeout``).
DEFAULT_PATH_BUILD_TIMEOUT = 3.0


class LeaderAgent(RobotAgent[LeaderLogic]):
    """A leader's agent: tracks the path it was sent."""

    ROLE = "leader"

    def __init__(
        self,
        ctx: AgentContext,
        config: RobotConfig,
        *,
        pacing: Pacing | None = None,
        ttl: float = 0.3,
        deadline: float = 0.5,
        rearm_after: float = 2.0,
        max_start_distance: float = DEFAULT_MAX_START_DISTANCE,
        path_build_timeout: float = DEFAULT_PATH_BUILD_TIMEOUT,
    ) -> None:
        super().__init__(
            ctx, config, pacing=pacing, ttl=ttl, deadline=deadline, rearm_after=rearm_after
        )
        self.path: Path | None = None
        self.max_start_distance = max_start_distance
        self.path_build_timeout = path_build_timeout
        #: a path being built aside: (path, future, give-up time on the monotonic clock)
        self._build: tuple[Path, Future[Trajectory], float] | None = None
        self._next_path: Path | None = None  # the newest path that arrived during a build
        self._builder: ThreadPoolExecutor | None = None
        self.path_sub = ctx.bus.subscribe(
            keys.path_key(ctx.fleet, ctx.robot_id), Path, mode="queue", maxlen=16
        )

    def _new_logic(self, config: RobotConfig) -> LeaderLogic:
        return build_leader(config)

    def _decide(self, rec: Received[EncoderFeedback]) -> Decision:
        return self.logic.on_feedback(rec.message)

    def _bootstrap_more(self) -> None:
        paths = self.ctx.bus.get(
            keys.path_key(self.ctx.fleet, self.ctx.robot_id), Path, timeout=1.0
        )
        if paths:
            self._set_path(paths[-1].message)

    def _rebuilt(self) -> None:
        if self.path is not None:
            try:
                self.logic.set_path(self.path)
                self.status.envelope(self.logic.envelope)
            except (ConvoyError, ValueError) as exc:
                self.ctx.app_rejected["infeasible_path"] += 1
                self.status.path(self.path.path_id, refused=True)
                self.status.update("fault", detail=f"path {self.path.path_id} refused: {exc}")
                self.path = None

    def _resumed(self) -> None:
        self.logic.retime()

    def _poll_inputs(self) -> None:
        for prec in self.path_sub.drain():
            self._set_path(prec.message)

    def _poll_work(self) -> None:
        self._poll_build()

    def _close(self) -> None:
        if self._builder is not None:
            self._builder.shutdown(wait=False, cancel_futures=True)

    # -- the path -------------------------------------------------------------------------------
    def _set_path(self, path: Path) -> None:
        """Take a path: refused at once if it starts too far from the robot, whoever sent it (a
        station's served path at a restart is checked as a live one is: a path refused once must
        not drive the robot after a restart); built here when cheap, else aside (see
        :meth:`_poll_build`) while the loop carries on with the old path."""
        if self.logic.path_id == path.path_id:
            # A resend: the sender did not see our acknowledgement, so say it again.
            state = "stopped" if self.logic.stopped else "tracking"
            self.status.update(state, detail=f"path {path.path_id}", force=True)
            return
        if self._build is not None:
            if self._build[0].path_id != path.path_id:
                self._next_path = path  # latest wins once the running build is done
            return
        est = self.logic.estimator.current()
        far = math.hypot(path.start_x - est.x, path.start_y - est.y)
        if far > self.max_start_distance:
            self._refuse_path(
                path,
                "far_start_path",
                f"starts {far:.2f} m from the robot (at most {self.max_start_distance:g} m)",
            )
            return
        if self.pacing.builds_inline(path):
            try:
                self._adopt(path, trajectory_from_path(path, self.logic.spec))
            except (ConvoyError, ValueError) as exc:
                self._refuse_path(path, "infeasible_path", str(exc))
            return
        if self._builder is None:
            self._builder = ThreadPoolExecutor(1, thread_name_prefix="path-build")
        fut = self._builder.submit(trajectory_from_path, path, self.logic.spec)
        self._build = (path, fut, time.monotonic() + self.path_build_timeout)

    def _adopt(self, path: Path, traj: Trajectory) -> None:
        self.logic.adopt(path, traj)
        self.path = path
        self.status.path(path.path_id)
        self.status.envelope(self.logic.envelope)
        self.status.update(
            "idle" if self.logic.stopped else "tracking", detail=f"path {path.path_id}"
        )

    def _refuse_path(self, path: Path, reason: str, why: str) -> None:
        self.ctx.app_rejected[reason] += 1
        self.status.path(path.path_id, refused=True)
        self.status.update("fault", detail=f"path {path.path_id} refused: {why}")

    def _poll_build(self) -> None:
        """Adopt or refuse the path being built aside, then start the one that waited."""
        if self._build is not None:
            path, fut, give_up = self._build
            if fut.done():
                self._build = None
                try:
                    self._adopt(path, fut.result())
                except (ConvoyError, ValueError) as exc:
                    self._refuse_path(path, "infeasible_path", str(exc))
            elif time.monotonic() > give_up:
                # The thread cannot be stopped; its result is dropped (its cost is capped).
                self._build = None
                self._refuse_path(
                    path,
                    "path_build_timeout",
                    f"building it took over {self.path_build_timeout:g} s",
                )
        if self._build is None and self._next_path is not None:
            path, self._next_path = self._next_path, None
            self._set_path(path)
