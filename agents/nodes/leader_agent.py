"""A leader robot's agent: the base agent plus the path it tracks.

A ``path`` is a new reference. One that starts farther than ``--max-start-distance`` from the
robot is refused at once (``far_start_path``), whoever sent it: a station's served path at a
restart is checked as a live one is, so a path refused once cannot drive the robot after a
restart. A cheap path is built in the loop; a costly one (in real time) aside, while the loop
carries on with the old path, and refused if it takes longer than ``--path-build-timeout``
(``path_build_timeout``). An infeasible one is refused (``infeasible_path``, status ``fault``)
and the old one kept. Every status carries the last path received and whether it was refused,
and a resend of the path in force is answered again (its sender missed the acknowledgement).

A live path is driven forwards from its start: one that starts more than
:data:`BEHIND_TOLERANCE` behind the robot, or facing more than 90 degrees away from the robot's
heading, is refused (``backwards_start_path``): the law would track it backwards. A served path
at a restart is joined where the robot is (the nearest point within ``--max-start-distance``
running along its heading, from rest), not driven from its start, which may lie behind the robot
or across the path; with no such point it is refused the same way.

While tracking, a robot that runs against its reference (backing more than
:data:`~convoy.agents.core.safety.MAX_BACKWARDS` while the reference goes forwards, or a tracking
error past ``--max-start-distance``) is held, wheels stopped, ``holding`` with the reason, latched
until a resume (``against_reference``). At the resume it rejoins its path where the robot is, if a
point of it within :data:`REJOIN_DISTANCE` runs along the robot's heading; a robot that turned
about while backing finds none, and the path is refused (``backwards_start_path``) until the
operator sends one from the robot's pose.
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor

import msgspec
from convoy.agents.core.build import RobotConfig, build_leader
from convoy.agents.core.logic import Decision, LeaderLogic
from convoy.agents.core.safety import AgainstReference
from convoy.agents.core.trajectories import Trajectory, trajectory_from_path
from convoy.agents.nodes.agent_base import RobotAgent
from convoy.agents.runtime.pacing import Pacing
from convoy.agents.runtime.session import AgentContext
from convoy.protocol import keys
from convoy.protocol.angles import wrap_angle
from convoy.protocol.bus import Received
from convoy.protocol.errors import ConvoyError
from convoy.protocol.messages import EncoderFeedback, Path

__all__ = [
    "BEHIND_TOLERANCE",
    "DEFAULT_MAX_START_DISTANCE",
    "DEFAULT_PATH_BUILD_TIMEOUT",
    "REJOIN_DISTANCE",
    "LeaderAgent",
]

#: A live path may start at most this far from the robot, m (``--max-start-distance``).
DEFAULT_MAX_START_DISTANCE = 1.0
#: A path whose building takes longer is refused, s (``--path-build-timeout``).
DEFAULT_PATH_BUILD_TIMEOUT = 3.0
#: A live path may start at most this far behind the robot (along its heading), m: the robot
#: stopped a little past where the operator read its pose.
BEHIND_TOLERANCE = 0.1
#: A leader resumed after running against its reference rejoins its path only this close to the
#: robot, m: farther, the robot stands off its path or faces against it, and the law would turn
#: it about on its way there.
REJOIN_DISTANCE = 0.1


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
        self._join_id: int | None = None  # the served path to join where the robot is
        #: the path in force and the reference time it was joined at, if it was joined
        self._joined: tuple[int, float] | None = None
        self.against = AgainstReference(max_start_distance)
        #: held for running against its reference, not yet resumed
        self._held_against = False
        self.path_sub = ctx.bus.subscribe(
            keys.path_key(ctx.fleet, ctx.robot_id), Path, mode="queue", maxlen=16
        )

    def _new_logic(self, config: RobotConfig) -> LeaderLogic:
        return build_leader(config)

    def _decide(self, rec: Received[EncoderFeedback]) -> Decision:
        d = self.logic.on_feedback(rec.message)
        if d.state != "tracking" or self.logic.controller_name == "goto":
            # The point-to-point law has no schedule to run against: it stops at every point.
            self.against.reset()
            return d
        why = self.against.check(
            d.pose.v, self.logic.ref_v, rec.message.robot_time, d.tracking_error
        )
        if why is None:
            return d
        self.ctx.app_rejected["against_reference"] += 1
        self.against.reset()
        self._held_against = True
        self._hold("holding", f"{why}: waiting for resume")
        return msgspec.structs.replace(d, left=0.0, right=0.0, state="holding", detail=why)

    def _bootstrap_more(self) -> None:
        paths = self.ctx.bus.get(
            keys.path_key(self.ctx.fleet, self.ctx.robot_id), Path, timeout=1.0
        )
        if paths:
            self._join_id = paths[-1].message.path_id
            self._set_path(paths[-1].message)

    def _rebuilt(self) -> None:
        if self.path is not None:
            try:
                self.logic.set_path(self.path)
                if self._joined is not None and self._joined[0] == self.path.path_id:
                    self.logic.join(self._joined[1])  # no feedback used yet: the same pose
                self.status.envelope(self.logic.envelope)
            except (ConvoyError, ValueError) as exc:
                self.ctx.app_rejected["infeasible_path"] += 1
                self.status.path(self.path.path_id, refused=True)
                self.status.update("fault", detail=f"path {self.path.path_id} refused: {exc}")
                self.path = None

    def _resumed(self) -> None:
        self.against.reset()
        if self._held_against:
            self._held_against = False
            self._rejoin()
        else:
            self.logic.retime()

    def _rejoin(self) -> None:
        """Resumed after running against its reference: the robot may stand ahead of it, past
        where a re-time looks, or have turned about while backing, so a re-time would put the
        reference behind it or against it again. It joins its path at the nearest point running
        along its heading, on the lap it was on, if that is within :data:`REJOIN_DISTANCE`;
        else the path is refused and the robot waits for one from its pose."""
        traj, path = self.logic.trajectory, self.path
        if traj is None or path is None:
            return
        est = self.logic.estimator.current()
        at = traj.nearest_time(est.x, est.y, est.theta, REJOIN_DISTANCE, near=self.logic.t_ref)
        if at is None:
            self.logic.drop_path()
            self.path = None
            self._refuse_path(
                path,
                "backwards_start_path",
                f"no point within {REJOIN_DISTANCE:g} m of the robot runs along its heading: "
                "send a path from the robot's pose",
            )
            return
        self.logic.join(at)
        self.logic.controller.reset(self.logic.last_v)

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
        backwards = None if path.path_id == self._join_id else self._runs_backwards(path)
        if backwards is not None:
            self._refuse_path(path, "backwards_start_path", backwards)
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

    def _runs_backwards(self, path: Path) -> str | None:
        """Why the robot would drive ``path`` backwards from where it stands (None: it would not).
        The point-to-point law turns toward each point, so any start suits it."""
        if (path.controller or self.logic.default_controller) == "goto":
            return None
        est = self.logic.estimator.current()
        along = (path.start_x - est.x) * math.cos(est.theta) + (path.start_y - est.y) * math.sin(
            est.theta
        )
        if along < -BEHIND_TOLERANCE:
            return (
                f"starts {-along:.2f} m behind the robot (at most {BEHIND_TOLERANCE:g} m): "
                "start it from the robot's pose"
            )
        turn = abs(wrap_angle(path.start_theta - est.theta))
        if turn > math.pi / 2:
            return (
                f"starts facing {math.degrees(turn):.0f} degrees from the robot's heading "
                "(at most 90): start it from the robot's pose"
            )
        return None

    def _adopt(self, path: Path, traj: Trajectory) -> None:
        joining = path.path_id == self._join_id
        self._join_id = None
        self._joined = None
        if joining:
            est = self.logic.estimator.current()
            at = traj.nearest_time(est.x, est.y, est.theta, self.max_start_distance)
            if at is None:
                self._refuse_path(
                    path,
                    "backwards_start_path",
                    f"no point within {self.max_start_distance:g} m of the robot runs along "
                    "its heading",
                )
                return
            self._joined = (path.path_id, at)
        self.logic.adopt(path, traj)
        if self._joined is not None:
            self.logic.join(self._joined[1])
        self.against.reset()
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
