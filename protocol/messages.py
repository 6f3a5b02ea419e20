"""Every message convoy puts on the wire: one frozen dataclass each.

A message is a body (its own fields) plus a :class:`Header` envelope that the publishing bus stamps:
who sent it (``source``), which run of that process (``epoch``, random per process start, so a
restarted agent is told apart from a delayed packet of the old one), a per-publisher ``seq`` and the
sender's wall-clock send time ``stamp_ns`` (used only for staleness checks on receipt; control uses
the robot's own clock carried in the body).

Each field's wire type and bounds are declared next to it with :func:`field_spec`, and the codec
(:mod:`protocol.codec`) validates every received field against exactly this table, so the table is
the normative schema (also written out in ``docs/wire.md``).

Units are SI (m, rad, s); wheel speeds are wheel angular speeds in rad/s; frames follow REP 103
(x forward, y left, theta counter-clockwise from +x).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar, Final

from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec

__all__ = [
    "CONTROLLERS",
    "MAX_FUTURE_SKEW_NS",
    "MAX_LATCH_ID",
    "MAX_WAYPOINTS",
    "MESSAGE_TYPES",
    "ROBOT_STATES",
    "ROLES",
    "SHAPES",
    "EStop",
    "EncoderFeedback",
    "FieldSpec",
    "Header",
    "Message",
    "Path",
    "Pose",
    "Resume",
    "RobotSpec",
    "SpecMessage",
    "Status",
    "WheelCommand",
    "field_spec",
    "random_bits63",
]

MAX_WAYPOINTS: Final = 10_000
#: A receiver refuses a message stamped more than this far ahead of its own wall clock (reason
#: ``future``), except an :class:`EStop`, which is applied whatever its stamp.
MAX_FUTURE_SKEW_NS: Final = 5_000_000_000
#: Largest latch id (e-stop ids and an agent's own holds): 63 random bits.
MAX_LATCH_ID: Final = 2**63 - 1
SHAPES: Final = ("line", "circle", "square", "figure8", "sine", "waypoints")
#: Control laws a path may ask for (agents/core/controllers.py implements each).
CONTROLLERS: Final = ("smc", "kanayama", "pursuit", "goto")
ROLES: Final = ("leader", "follower", "sim", "ground", "robot")
ROBOT_STATES: Final = ("idle", "tracking", "holding", "stopped", "fault")

_F64 = 1e9  # generic bound on a coordinate or rate: anything beyond is garbage, not physics
_MAX_TEXT = 256
_MAX_ID = 64


def random_bits63() -> int:
    """63 random bits from the OS (a session's epoch, a latch id). ``secrets`` would do the same
    but loads OpenSSL's libcrypto through ``hashlib``: about 4 MiB of every agent's memory."""
    return int.from_bytes(os.urandom(8), "big") >> 1


@dataclass(frozen=True)
class FieldSpec:
    """Wire type and bounds of one field.

    kind is one of ``float``, ``int``, ``str``, ``bool``, ``opt_float``, ``opt_str``, ``points``
    (a list of [x, y] float pairs), ``counts`` (a map str -> non-negative int), ``ids`` (a list of
    ints in [lo, hi], at most ``max_len``), ``spec`` (a nested :class:`RobotSpec`).
    """

    kind: str
    lo: float = -_F64
    hi: float = _F64
    max_len: int = _MAX_TEXT
    choices: tuple[str, ...] = ()


def field_spec(kind: str, default: Any = None, **bounds: Any) -> Any:
    meta = {"wire": FieldSpec(kind, **bounds)}
    if default is None and kind not in ("opt_float", "opt_str"):
        return field(metadata=meta)
    if isinstance(default, (list, dict)):
        raise TypeError("mutable default")
    return field(default=default, metadata=meta)


@dataclass(frozen=True, kw_only=True)
class Header:
    """Envelope stamped by the publisher. ``epoch`` changes on every process start."""

    source: str = ""
    epoch: int = 0
    seq: int = 0
    stamp_ns: int = 0


EMPTY_HEADER: Final = Header()


class Message:
    """Base of every message: ``SCHEMA`` and ``VERSION`` name the wire format."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    #: True when ``__post_init__`` checks nothing that the FieldSpec table does not already imply
    #: (finiteness of bounded floats, a str among its field's choices): the codec then skips it on
    #: decode. Set it only beside a ``__post_init__`` that stays so.
    POST_INIT_IMPLIED: ClassVar[bool] = False
    header: Header


def _finite(name: str, *values: float) -> None:
    if all(map(math.isfinite, values)):  # every message built or decoded passes here: one C loop
        return
    for v in values:
        if not math.isfinite(v):
            raise ConfigError(f"{name}: non-finite value {v!r}")


@dataclass(frozen=True, kw_only=True)
class Path(Message):
    """Reference path for a leader (ground station -> leader), the paper's GUI choices.

    ``shape`` is a named shape sized by ``size`` (m: line length, circle radius, square side,
    figure-eight lobe radius, sine amplitude) driven at ``speed`` (m/s), starting at the start pose,
    repeated ``repetitions`` times; or ``waypoints`` with ``points`` [[x, y], ...] (at most 10,000),
    smoothed by the leader into a feasible time-parameterised reference at ``speed``.
    ``path_id`` identifies one request so a leader can tell a new path from a re-delivery.
    ``controller`` is the law the leader drives this path with (None: the leader's configured one),
    e.g. ``goto`` for the paper's point-to-point mode.
    """

    SCHEMA: ClassVar[str] = "convoy/path"
    VERSION: ClassVar[int] = 2

    path_id: int = field_spec("int", lo=0, hi=2**63 - 1)
    shape: str = field_spec("str", choices=SHAPES)
    size: float = field_spec("float", lo=0.0, hi=1000.0)
    speed: float = field_spec("float", lo=0.0, hi=100.0)
    start_x: float = field_spec("float", 0.0, lo=-1e6, hi=1e6)
    start_y: float = field_spec("float", 0.0, lo=-1e6, hi=1e6)
    start_theta: float = field_spec("float", math.pi / 2, lo=-4 * math.pi, hi=4 * math.pi)
    repetitions: int = field_spec("int", 1, lo=1, hi=1000)
    points: tuple[tuple[float, float], ...] = field_spec(
        "points", (), lo=-1e6, hi=1e6, max_len=MAX_WAYPOINTS
    )
    controller: str | None = field_spec("opt_str", max_len=16, choices=CONTROLLERS)
    header: Header = field_spec("header", EMPTY_HEADER)

    def __post_init__(self) -> None:
        if self.controller is not None and self.controller not in CONTROLLERS:
            raise ConfigError(
                f"Path.controller must be one of {', '.join(CONTROLLERS)}, got {self.controller!r}"
            )
        _finite("Path", self.size, self.speed, self.start_x, self.start_y, self.start_theta)
        if self.shape not in SHAPES:
            raise ConfigError(f"Path.shape must be one of {', '.join(SHAPES)}, got {self.shape!r}")
        if self.shape == "waypoints" and len(self.points) < 2:
            raise ConfigError("Path: a waypoint path needs at least 2 points")
        if len(self.points) > MAX_WAYPOINTS:
            raise ConfigError(f"Path: at most {MAX_WAYPOINTS} waypoints, got {len(self.points)}")
        if self.speed <= 0:
            raise ConfigError(f"Path.speed must be > 0 m/s, got {self.speed}")
        if self.shape != "waypoints" and self.size <= 0:
            raise ConfigError(f"Path.size must be > 0 m, got {self.size}")


@dataclass(frozen=True, kw_only=True)
class EncoderFeedback(Message):
    """Wheel encoder (and compass) feedback from a robot, simulated or real.

    ``left_ticks``/``right_ticks`` are cumulative counts (signed; they may wrap at 32 bits on small
    firmware: the estimator unwraps). ``heading`` is the compass heading in rad (REP 103, None
    when the robot has no compass). ``robot_time`` is the robot's own clock in s (sim time in
    simulation). ``step`` counts feedback messages of this robot from 0; in lockstep the agent
    echoes it in its :class:`WheelCommand` so the simulator knows the step was answered.
    ``left_speed``/``right_speed`` are the wheel speeds the robot measured, rad/s (0 when the
    firmware does not measure them).
    """

    SCHEMA: ClassVar[str] = "convoy/encoder"
    VERSION: ClassVar[int] = 1

    left_ticks: int = field_spec("int", lo=-(2**63), hi=2**63 - 1)
    right_ticks: int = field_spec("int", lo=-(2**63), hi=2**63 - 1)
    ticks_per_rev: int = field_spec("int", lo=1, hi=1_000_000)
    robot_time: float = field_spec("float", lo=0.0, hi=1e9)
    step: int = field_spec("int", lo=0, hi=2**63 - 1)
    heading: float | None = field_spec("opt_float", lo=-4 * math.pi, hi=4 * math.pi)
    left_speed: float = field_spec("float", 0.0, lo=-1e4, hi=1e4)
    right_speed: float = field_spec("float", 0.0, lo=-1e4, hi=1e4)
    header: Header = field_spec("header", EMPTY_HEADER)

    POST_INIT_IMPLIED: ClassVar[bool] = True  # bounds and choices cover every rule below

    def __post_init__(self) -> None:
        _finite("EncoderFeedback", self.robot_time, self.left_speed, self.right_speed)
        if self.heading is not None:
            _finite("EncoderFeedback.heading", self.heading)


@dataclass(frozen=True, kw_only=True)
class Pose(Message):
    """A robot's pose: estimated (``pose`` key, from its agent) or true (``truth`` key, sim only).

    x, y in m; theta in rad wrapped to (-pi, pi]; v in m/s; w in rad/s; ``quality`` in [0, 1]
    (1 = fresh compass fix and consistent odometry, falls as dead reckoning drifts); ``arc_length``
    the distance travelled along the path in m (signed: reversing decreases it), which followers use
    to place themselves a gap behind. ``robot_time`` is the robot clock of the feedback this pose
    came from and ``step`` that feedback's step, so followers in lockstep use a defined pose.
    """

    SCHEMA: ClassVar[str] = "convoy/pose"
    VERSION: ClassVar[int] = 1

    x: float = field_spec("float", lo=-1e6, hi=1e6)
    y: float = field_spec("float", lo=-1e6, hi=1e6)
    theta: float = field_spec("float", lo=-4 * math.pi, hi=4 * math.pi)
    v: float = field_spec("float", 0.0, lo=-1e3, hi=1e3)
    w: float = field_spec("float", 0.0, lo=-1e4, hi=1e4)
    quality: float = field_spec("float", 1.0, lo=0.0, hi=1.0)
    arc_length: float = field_spec("float", 0.0, lo=-1e9, hi=1e9)
    robot_time: float = field_spec("float", 0.0, lo=0.0, hi=1e9)
    step: int = field_spec("int", 0, lo=0, hi=2**63 - 1)
    header: Header = field_spec("header", EMPTY_HEADER)

    POST_INIT_IMPLIED: ClassVar[bool] = True  # bounds and choices cover every rule below

    def __post_init__(self) -> None:
        _finite("Pose", self.x, self.y, self.theta, self.v, self.w, self.quality, self.arc_length)


@dataclass(frozen=True, kw_only=True)
class WheelCommand(Message):
    """Wheel command (agent -> robot): left/right wheel angular speed in rad/s.

    The robot must stop (ramp its wheels to zero) when no newer command arrives within ``ttl`` s of
    receiving this one. ``step`` echoes the :class:`EncoderFeedback` step it answers (lockstep).
    """

    SCHEMA: ClassVar[str] = "convoy/cmd"
    VERSION: ClassVar[int] = 1

    left: float = field_spec("float", lo=-1e4, hi=1e4)
    right: float = field_spec("float", lo=-1e4, hi=1e4)
    ttl: float = field_spec("float", 0.5, lo=0.0, hi=60.0)
    step: int = field_spec("int", 0, lo=0, hi=2**63 - 1)
    header: Header = field_spec("header", EMPTY_HEADER)

    POST_INIT_IMPLIED: ClassVar[bool] = True  # bounds and choices cover every rule below

    def __post_init__(self) -> None:
        _finite("WheelCommand", self.left, self.right, self.ttl)


@dataclass(frozen=True, kw_only=True)
class Status(Message):
    """Agent state, errors and counters, published periodically and on every state change.

    ``state`` is idle | tracking | holding | stopped | fault; ``follows`` the id of the robot this
    one follows (None for a leader); ``tracking_error`` the current position error in m (leader:
    to the reference point; follower: to its place a gap behind); ``rejected`` counts dropped
    messages by reason; ``detail`` a short human-readable reason for the state; ``latches`` the ids
    of the stop latches outstanding at the sender (e-stops it received and its own holds after an
    outage or a robot restart), which a :class:`Resume` must name to clear them. ``path_id`` is the
    last path a leader received (-1: none; always -1 for other roles) and ``path_refused`` whether
    it refused that one: every status repeats them, so they acknowledge a path whatever is lost.
    ``wheel_envelope`` (rad/s, 0: none) is the largest wheel speed the robot's path allows it: a
    leader's from its path, a follower's passed down from its predecessor's status, so every robot
    of a chain is bounded by the path's profile, not by a predecessor that is itself catching up.
    """

    SCHEMA: ClassVar[str] = "convoy/status"
    VERSION: ClassVar[int] = 2

    role: str = field_spec("str", choices=ROLES)
    state: str = field_spec("str", choices=ROBOT_STATES)
    follows: str | None = field_spec("opt_str", max_len=_MAX_ID)
    tracking_error: float = field_spec("float", 0.0, lo=0.0, hi=1e9)
    robot_time: float = field_spec("float", 0.0, lo=0.0, hi=1e9)
    rejected: tuple[tuple[str, int], ...] = field_spec("counts", (), max_len=64)
    detail: str = field_spec("str", "", max_len=_MAX_TEXT)
    latches: tuple[int, ...] = field_spec("ids", (), lo=0, hi=MAX_LATCH_ID, max_len=64)
    path_id: int = field_spec("int", -1, lo=-1, hi=2**63 - 1)
    path_refused: bool = field_spec("bool", False)
    wheel_envelope: float = field_spec("float", 0.0, lo=0.0, hi=1e4)
    header: Header = field_spec("header", EMPTY_HEADER)

    POST_INIT_IMPLIED: ClassVar[bool] = True  # bounds and choices cover every rule below

    def __post_init__(self) -> None:
        _finite("Status", self.tracking_error, self.robot_time, self.wheel_envelope)
        if self.role not in ROLES:
            raise ConfigError(f"Status.role must be one of {ROLES}, got {self.role!r}")
        if self.state not in ROBOT_STATES:
            raise ConfigError(f"Status.state must be one of {ROBOT_STATES}, got {self.state!r}")


@dataclass(frozen=True, kw_only=True)
class EStop(Message):
    """Fleet-wide emergency stop request: every robot stops and stays stopped until :class:`Resume`.

    This is a controlled stop request over the network, not a safety function (IEC 60204-1): the
    robots' own time-to-live on commands is what stops them when the network is gone.

    Applied on receipt whatever its stamp or sender. ``estop_id`` names this request: its sender
    picks it at random and repeats it in every retransmission, and only a Resume naming it clears
    it (no clock orders e-stops against resumes).
    """

    SCHEMA: ClassVar[str] = "convoy/estop"
    VERSION: ClassVar[int] = 1

    reason: str = field_spec("str", "", max_len=_MAX_TEXT)
    estop_id: int = field_spec("int", 0, lo=0, hi=MAX_LATCH_ID)
    header: Header = field_spec("header", EMPTY_HEADER)


@dataclass(frozen=True, kw_only=True)
class Resume(Message):
    """Explicit resume after an e-stop: the only thing that restarts motion.

    It clears exactly the latches it names in ``clears`` (the ids of e-stops and of agents' own
    holds, as reported in :attr:`Status.latches`); a receiver moves again once none is left. An
    e-stop that arrives after the sender looked is not named, so it stays in force.
    """

    SCHEMA: ClassVar[str] = "convoy/resume"
    VERSION: ClassVar[int] = 1

    reason: str = field_spec("str", "", max_len=_MAX_TEXT)
    clears: tuple[int, ...] = field_spec("ids", (), lo=0, hi=MAX_LATCH_ID, max_len=1024)
    header: Header = field_spec("header", EMPTY_HEADER)


@dataclass(frozen=True, kw_only=True)
class SpecMessage(Message):
    """A robot's :class:`RobotSpec` and compass accuracy on the wire (served by robots so agents
    need not be told). ``compass_std`` is the heading accuracy the robot states for its compass, rad
    (bias, noise and distortion combined; 0 = exact): its estimator sizes its trust in it."""

    SCHEMA: ClassVar[str] = "convoy/spec"
    VERSION: ClassVar[int] = 1

    spec: RobotSpec = field_spec("spec")
    compass_std: float = field_spec("float", DEFAULT_COMPASS_STD, lo=0.0, hi=math.pi)
    header: Header = field_spec("header", EMPTY_HEADER)


MESSAGE_TYPES: Final[dict[str, type[Message]]] = {
    cls.SCHEMA: cls
    for cls in (Path, EncoderFeedback, Pose, WheelCommand, Status, EStop, Resume, SpecMessage)
}


def wire_fields(cls: type[Message]) -> list[tuple[str, FieldSpec]]:
    """The body fields of a message type with their wire specs (the header excluded)."""
    return [
        (f.name, f.metadata["wire"])
        for f in fields(cls)  # type: ignore[arg-type]
        if f.name != "header"
    ]
