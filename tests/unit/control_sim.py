"""An exact, ideal unicycle for the control tests: wheel speeds in, exact arc step out.

Independent of ``sim/`` on purpose: the control tests judge the laws on the ideal kinematic model
(the paper's eq. (2)), optionally with a wheel gain error, nothing else.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt
from convoy.agents.core.controllers import Controller, to_wheels, tracking_errors
from convoy.agents.core.trajectories import Trajectory
from convoy.protocol.robot import RobotSpec, wheels_to_unicycle

DT = 0.01


@dataclass
class Unicycle:
    """Ideal differential-drive robot: applies wheel speeds exactly over each step."""

    spec: RobotSpec
    x: float
    y: float
    theta: float
    right_gain: float = 1.0  # actual / commanded right wheel speed (1.0 = ideal)
    v: float = 0.0
    w: float = 0.0
    s: float = 0.0  # signed arc length travelled
    peak_wheel: float = 0.0

    def step(self, left: float, right: float, dt: float = DT) -> None:
        self.peak_wheel = max(self.peak_wheel, abs(left), abs(right))
        v, w = wheels_to_unicycle(self.spec, left, right * self.right_gain)
        half = 0.5 * w * dt
        chord = v * dt * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
        self.x += chord * math.cos(self.theta + half)
        self.y += chord * math.sin(self.theta + half)
        self.theta = math.atan2(math.sin(self.theta + w * dt), math.cos(self.theta + w * dt))
        self.v, self.w = v, w
        self.s += v * dt


def offset_pose(
    start: tuple[float, float, float], along: float, left: float, dtheta: float
) -> tuple[float, float, float]:
    """The start pose moved by (along, left) in its own frame and turned by dtheta."""
    x0, y0, t0 = start
    c, s = math.cos(t0), math.sin(t0)
    return x0 + c * along - s * left, y0 + s * along + c * left, t0 + dtheta


@dataclass
class TrackRun:
    pos_err: npt.NDArray[np.float64]  # m, per step
    heading_err: npt.NDArray[np.float64]  # rad, per step
    lateral: npt.NDArray[np.float64]  # m, distance to the path every 10th step
    w: npt.NDArray[np.float64]
    wr: npt.NDArray[np.float64]
    peak_wheel: float
    robot: Unicycle = field(repr=False)

    def rms(self, frac: float = 1 / 3) -> float:
        """RMS position error after the first ``frac`` of the run (the converged part)."""
        tail = self.pos_err[int(len(self.pos_err) * frac) :]
        return float(np.sqrt(np.mean(tail**2)))

    def chatter(self, threshold: float = 0.01) -> float:
        """Sign changes per second of w - wr, counting only excursions beyond ``threshold``."""
        d = self.w - self.wr
        sig = np.sign(d)[np.abs(d) > threshold]
        return float(np.sum(sig[1:] != sig[:-1])) / (len(d) * DT)


def track(
    ctrl: Controller,
    traj: Trajectory,
    spec: RobotSpec,
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    *,
    extra: float = 2.0,
    right_gain: float = 1.0,
) -> TrackRun:
    """Run ``ctrl`` on ``traj`` from the start pose moved by ``offset`` (along, left, dtheta)."""
    robot = Unicycle(spec, *offset_pose(traj.start, *offset), right_gain=right_gain)
    ctrl.reset(0.0)
    n = int((traj.duration + extra) / DT)
    pos, head, lat, ws, wrs = [], [], [], [], []
    for k in range(n):
        ref = traj.sample(k * DT)
        v, w = ctrl.compute(robot.x, robot.y, robot.theta, ref, DT)
        left, right = to_wheels(spec, v, w)
        xe, ye, the = tracking_errors(robot.x, robot.y, robot.theta, ref)
        pos.append(math.hypot(xe, ye))
        head.append(the)
        if k % 10 == 0:
            lat.append(traj.lateral_distance(robot.x, robot.y))
        robot.step(left, right)
        ws.append(robot.w)
        wrs.append(ref.w)
    return TrackRun(
        np.array(pos),
        np.array(head),
        np.array(lat),
        np.array(ws),
        np.array(wrs),
        robot.peak_wheel,
        robot,
    )
