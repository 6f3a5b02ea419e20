"""One builder for a robot's logic, so every runner (``convoy track``, the leader and follower
agents, ``convoy agents``, the demo) builds the same leader or follower from the same parameters.

A :class:`RobotConfig` is everything that defines one robot's logic. Part of it is the robot's
own (its :class:`~convoy.protocol.robot.RobotSpec` and compass accuracy, which a robot serves on
``spec``); the rest is its role in the convoy (whom it follows, the gap, the controllers, the
start pose). :meth:`RobotConfig.with_robot` swaps in what the robot says about itself.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TypeVar

from convoy.agents.core.coarse_estimator import CoarseEstimator, is_coarse
from convoy.agents.core.controllers import CONTROLLERS, TRACKING_CONTROLLERS
from convoy.agents.core.logic import FollowerLogic, LeaderLogic
from convoy.protocol.errors import ConfigError
from convoy.protocol.messages import SpecMessage
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec

__all__ = [
    "CONTROLLERS",
    "FOLLOWER_MODES",
    "LEADER_START",
    "RobotConfig",
    "build_follower",
    "build_leader",
    "build_logic",
    "default_start",
]

FOLLOWER_MODES = ("track", "mimic")
LEADER_START = (0.0, 0.0, math.pi / 2)

Pose3 = tuple[float, float, float]


def default_start(gap: float | None) -> Pose3:
    """The leader at the origin facing +y; a follower ``gap`` straight behind it."""
    return LEADER_START if gap is None else (0.0, -gap, math.pi / 2)


@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    """Every parameter of one robot's logic.

    Attributes:
        follows: the robot it follows; ``None`` makes a leader.
        spec: the robot's geometry, limits and encoder resolution (what it serves on ``spec``).
        compass_std: the robot's stated compass accuracy, rad (0 = exact).
        start: initial pose (m, m, rad); ``None`` is :func:`default_start`.
        controller: the leader's law (a path may name another).
        follower_controller: a follower's inner tracking law (``None``: the follower's default).
        gap: a follower's arc-length gap behind the robot it follows, m.
        mode: a follower's mode, ``track`` (closed loop) or ``mimic`` (the paper's replay).
        window: a follower's trail length kept, m (``None``: sized from the gap by the follower).
        gains: controller gain overrides.
        headway: a follower's constant time headway, s (0: constant spacing ``gap``).
    """

    follows: str | None = None
    spec: RobotSpec = field(default_factory=RobotSpec)
    compass_std: float = DEFAULT_COMPASS_STD
    start: Pose3 | None = None
    controller: str = "smc"
    follower_controller: str | None = None
    gap: float = 0.30
    mode: str = "track"
    window: float | None = None
    gains: tuple[tuple[str, float], ...] = ()
    headway: float = 0.0

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ConfigError(
                f"controller must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        if self.follower_controller not in (None, *TRACKING_CONTROLLERS):
            raise ConfigError(
                f"a follower's controller must be one of {', '.join(TRACKING_CONTROLLERS)}"
            )
        if self.mode not in FOLLOWER_MODES:
            raise ConfigError(f"follower mode must be 'track' or 'mimic', got {self.mode!r}")
        if not (math.isfinite(self.gap) and self.gap > 0):
            raise ConfigError(f"gap must be a positive number, got {self.gap}")
        if not (math.isfinite(self.compass_std) and self.compass_std >= 0):
            raise ConfigError(f"compass accuracy must be >= 0 rad, got {self.compass_std}")

    @property
    def is_leader(self) -> bool:
        return self.follows is None

    @property
    def start_pose(self) -> Pose3:
        return (
            self.start
            if self.start is not None
            else default_start(None if self.is_leader else self.gap)
        )

    def with_robot(self, robot: SpecMessage) -> RobotConfig:
        """This configuration with the spec and compass accuracy the robot itself states."""
        return replace(self, spec=robot.spec, compass_std=robot.compass_std)

    def robot(self) -> SpecMessage:
        """What this configuration assumes the robot says about itself."""
        return SpecMessage(spec=self.spec, compass_std=self.compass_std)


def build_logic(cfg: RobotConfig) -> LeaderLogic | FollowerLogic:
    """The leader or follower logic ``cfg`` describes (nothing else builds one).

    A robot whose encoder is too coarse to turn by (:func:`~convoy.agents.core.coarse_estimator.
    is_coarse`, from the spec it serves: the paper's 2 pulses/rev) estimates its pose with
    :class:`~convoy.agents.core.coarse_estimator.CoarseEstimator`; every other keeps the logic's
    own estimator.
    """
    return build_leader(cfg) if cfg.is_leader else build_follower(cfg)


def build_leader(cfg: RobotConfig) -> LeaderLogic:
    """The leader logic ``cfg`` describes (its estimator as :func:`build_logic` says)."""
    logic = LeaderLogic(
        cfg.spec,
        controller=cfg.controller,
        start=cfg.start_pose,
        gains=dict(cfg.gains) or None,
        compass_std=cfg.compass_std,
    )
    return _estimating(cfg, logic)


def build_follower(cfg: RobotConfig) -> FollowerLogic:
    """The follower logic ``cfg`` describes (its estimator as :func:`build_logic` says)."""
    logic = FollowerLogic(
        cfg.spec,
        gap=cfg.gap,
        mode=cfg.mode,
        start=cfg.start_pose,
        controller=cfg.follower_controller,
        window=cfg.window,
        gains=dict(cfg.gains) or None,
        compass_std=cfg.compass_std,
        headway=cfg.headway,
    )
    return _estimating(cfg, logic)


_L = TypeVar("_L", LeaderLogic, FollowerLogic)


def _estimating(cfg: RobotConfig, logic: _L) -> _L:
    if is_coarse(cfg.spec):
        logic.estimator = CoarseEstimator(cfg.spec, *cfg.start_pose, compass_std=cfg.compass_std)
    return logic
