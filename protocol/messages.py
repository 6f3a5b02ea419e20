"""Every message convoy puts on the wire: one frozen msgspec Struct each, which *is* its schema.

A message is a body (its own fields) plus a :class:`Header` envelope that the publishing bus stamps:
who sent it (``source``), which run of that process (``epoch``, random per process start, so a
restarted agent is told apart from a delayed packet of the old one), a per-publisher ``seq`` and the
sender's wall-clock send time ``stamp_ns`` (used only for staleness checks on receipt; control uses
the robot's own clock carried in the body).

Each field's wire type and bounds are its annotation (``Annotated[float, Meta(ge=..., le=...)]``),
which msgspec checks on every decode: the classes below are the normative schema (written out in
``docs/wire.md``, whose tables a test derives from them). A bounded float refuses NaN and +-inf,
so every float field is finite once decoded; the codec (:mod:`protocol.codec`) names that reason
``nonfinite``. msgspec checks nothing on construction: ``encode`` refuses a message that breaks a
bound (a Pose with a NaN is built, and refused before any put). Path alone has a
``__post_init__``: its cross-field rules, checked on construction too, since paths are built from
an operator's input. Body fields are declared in their wire order: the float fields, then the int
fields, then the rest.

Units are SI (m, rad, s); wheel speeds are wheel angular speeds in rad/s; frames follow REP 103
(x forward, y left, theta counter-clockwise from +x).
"""

from __future__ import annotations

import math
import os
from typing import TYPE_CHECKING, Annotated, ClassVar, Final, Literal, get_args

import msgspec
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import DEFAULT_COMPASS_STD, RobotSpec
from msgspec import Meta, Struct

__all__ = [
    "CONTROLLERS",
    "EMPTY_HEADER",
    "MAX_FUTURE_SKEW_NS",
    "MAX_LATCH_ID",
    "MAX_WAYPOINTS",
    "MESSAGE_TYPES",
    "ROBOT_STATES",
    "ROLES",
    "SHAPES",
    "EStop",
    "EncoderFeedback",
    "Header",
    "Message",
    "Path",
    "Pose",
    "RelativeMeasurement",
    "Resume",
    "RobotSpec",
    "SpecMessage",
    "Status",
    "WheelCommand",
    "random_bits63",
]

MAX_WAYPOINTS: Final = 10_000
#: A receiver refuses a message stamped more than this far ahead of its own wall clock (reason
#: ``future``), except an :class:`EStop`, which is applied whatever its stamp.
MAX_FUTURE_SKEW_NS: Final = 5_000_000_000
#: Largest latch id (e-stop ids and an agent's own holds): 63 random bits.
MAX_LATCH_ID: Final = 2**63 - 1
# A choice field is a Literal on the wire, which msgspec checks in C, and a plain str to a type
# checker: callers pass what an operator typed, and construction (Path) or encode refuses a wrong
# one.
_Shape = Literal["line", "circle", "square", "figure8", "sine", "waypoints"]
#: Control laws a path may ask for (agents/core/controllers.py implements each).
_Controller = Literal["smc", "kanayama", "pursuit", "goto"]
_Role = Literal["leader", "follower", "sim", "ground", "robot"]
_State = Literal["idle", "tracking", "holding", "stopped", "fault"]
if TYPE_CHECKING:
    ShapeName = str
    ControllerName = str
    RoleName = str
    StateName = str
else:
    ShapeName, ControllerName, RoleName, StateName = _Shape, _Controller, _Role, _State
SHAPES: Final[tuple[str, ...]] = get_args(_Shape)
CONTROLLERS: Final[tuple[str, ...]] = get_args(_Controller)
ROLES: Final[tuple[str, ...]] = get_args(_Role)
ROBOT_STATES: Final[tuple[str, ...]] = get_args(_State)


def random_bits63() -> int:
    """63 random bits from the OS (a session's epoch, a latch id). ``secrets`` would do the same
    but loads OpenSSL's libcrypto through ``hashlib``: about 4 MiB of every agent's memory."""
    return int.from_bytes(os.urandom(8), "big") >> 1


# --- wire types: a field's annotation is its wire type and bounds (inclusive) ---------------------

U63 = Annotated[int, Meta(ge=0, le=2**63 - 1)]
I64 = Annotated[int, Meta(ge=-(2**63), le=2**63 - 1)]
LatchId = Annotated[int, Meta(ge=0, le=MAX_LATCH_ID)]
Coord = Annotated[float, Meta(ge=-1e6, le=1e6)]
Angle = Annotated[float, Meta(ge=-4 * math.pi, le=4 * math.pi)]
Time = Annotated[float, Meta(ge=0.0, le=1e9)]
WheelSpeed = Annotated[float, Meta(ge=-1e4, le=1e4)]
Text = Annotated[str, Meta(max_length=256)]
Id = Annotated[str, Meta(max_length=64)]
Points = Annotated[tuple[tuple[Coord, Coord], ...], Meta(max_length=MAX_WAYPOINTS)]
Counts = Annotated[dict[Id, U63], Meta(max_length=64)]


class Header(Struct, frozen=True, kw_only=True, array_like=True, forbid_unknown_fields=True):
    """Envelope stamped by the publisher. ``epoch`` changes on every process start. On the wire an
    array ``[source, epoch, seq, stamp_ns]``."""

    source: Id = ""
    epoch: U63 = 0
    seq: U63 = 0
    stamp_ns: U63 = 0


#: The header of a message no bus has stamped yet.
EMPTY_HEADER: Final = Header()


def _unstamped() -> Header:
    # One shared instance, so the codec can tell a body that smuggled a "header" key (decoded into
    # a new Header) from one without (this very instance).
    return EMPTY_HEADER


class Message(Struct, frozen=True, kw_only=True, forbid_unknown_fields=True):
    """Base of every message: ``SCHEMA`` and ``VERSION`` name the wire format. ``header`` travels
    in the envelope, every other field in the body."""

    SCHEMA: ClassVar[str]
    VERSION: ClassVar[int]
    header: Header = msgspec.field(default_factory=_unstamped)


def _finite(name: str, *values: float) -> None:
    if all(map(math.isfinite, values)):  # one C loop
        return
    for v in values:
        if not math.isfinite(v):
            raise ConfigError(f"{name}: non-finite value {v!r}")


class Path(Message, frozen=True, kw_only=True):
    """Reference path for a leader (ground station -> leader), the paper's GUI choices.

    ``shape`` is a named shape sized by ``size`` (m: line length, circle radius, square side,
    figure-eight lobe radius, sine amplitude) driven at ``speed`` (m/s), starting at the start pose,
    repeated ``repetitions`` times; or ``waypoints`` with ``points`` [[x, y], ...] (at most 10,000),
    smoothed by the leader into a feasible time-parameterised reference at ``speed``.
    ``path_id`` identifies one request so a leader can tell a new path from a re-delivery.
    ``controller`` is the law the leader drives this path with (None: the leader's configured one),
    e.g. ``goto`` for the paper's point-to-point mode.

    Built from an operator's input, so every rule is checked at construction too (ConfigError).
    """

    SCHEMA: ClassVar[str] = "convoy/path"
    VERSION: ClassVar[int] = 2

    size: Annotated[float, Meta(ge=0.0, le=1000.0)]
    speed: Annotated[float, Meta(ge=0.0, le=100.0)]
    start_x: Coord = 0.0
    start_y: Coord = 0.0
    start_theta: Angle = math.pi / 2
    path_id: U63
    repetitions: Annotated[int, Meta(ge=1, le=1000)] = 1
    shape: ShapeName
    points: Points = ()
    controller: ControllerName | None = None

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


class EncoderFeedback(Message, frozen=True, kw_only=True):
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

    robot_time: Time
    left_speed: WheelSpeed = 0.0
    right_speed: WheelSpeed = 0.0
    left_ticks: I64
    right_ticks: I64
    ticks_per_rev: Annotated[int, Meta(ge=1, le=1_000_000)]
    step: U63
    heading: Angle | None = None


class Pose(Message, frozen=True, kw_only=True):
    """A robot's pose: estimated (``pose`` key, from its agent) or true (``truth`` key, sim only).

    x, y in m; theta in rad wrapped to (-pi, pi]; v in m/s; w in rad/s; ``quality`` in [0, 1]
    (1 = fresh compass fix and consistent odometry, falls as dead reckoning drifts); ``arc_length``
    the distance travelled along the path in m (signed: reversing decreases it), which followers use
    to place themselves a gap behind. ``robot_time`` is the robot clock of the feedback this pose
    came from and ``step`` that feedback's step, so followers in lockstep use a defined pose.
    """

    SCHEMA: ClassVar[str] = "convoy/pose"
    VERSION: ClassVar[int] = 1

    x: Coord
    y: Coord
    theta: Angle
    v: Annotated[float, Meta(ge=-1e3, le=1e3)] = 0.0
    w: Annotated[float, Meta(ge=-1e4, le=1e4)] = 0.0
    quality: Annotated[float, Meta(ge=0.0, le=1.0)] = 1.0
    arc_length: Annotated[float, Meta(ge=-1e9, le=1e9)] = 0.0
    robot_time: Time = 0.0
    step: U63 = 0


class WheelCommand(Message, frozen=True, kw_only=True):
    """Wheel command (agent -> robot): left/right wheel angular speed in rad/s.

    The robot must stop (ramp its wheels to zero) when no newer command arrives within ``ttl`` s of
    receiving this one. ``step`` echoes the :class:`EncoderFeedback` step it answers (lockstep).
    """

    SCHEMA: ClassVar[str] = "convoy/cmd"
    VERSION: ClassVar[int] = 1

    left: WheelSpeed
    right: WheelSpeed
    ttl: Annotated[float, Meta(ge=0.0, le=60.0)] = 0.5
    step: U63 = 0


class Status(Message, frozen=True, kw_only=True):
    """Agent state, errors and counters, published periodically and on every state change.

    ``state`` is idle | tracking | holding | stopped | fault; ``follows`` the id of the robot this
    one follows (None for a leader); ``tracking_error`` the current position error in m (leader:
    to the reference point; follower: to its place a gap behind); ``rejected`` counts dropped
    messages by reason (a map reason -> count); ``detail`` a short human-readable reason for the
    state; ``latches`` the ids of the stop latches outstanding at the sender (e-stops it received
    and its own holds after an outage or a robot restart), which a :class:`Resume` must name to
    clear them. ``path_id`` is the last path a leader received (-1: none; always -1 for other
    roles) and ``path_refused`` whether it refused that one: every status repeats them, so they
    acknowledge a path whatever is lost.
    ``wheel_envelope`` (rad/s, 0: none) is the largest wheel speed the robot's path allows it: a
    leader's from its path, a follower's passed down from its predecessor's status, so every robot
    of a chain is bounded by the path's profile, not by a predecessor that is itself catching up.
    """

    SCHEMA: ClassVar[str] = "convoy/status"
    VERSION: ClassVar[int] = 2

    tracking_error: Annotated[float, Meta(ge=0.0, le=1e9)] = 0.0
    robot_time: Time = 0.0
    wheel_envelope: Annotated[float, Meta(ge=0.0, le=1e4)] = 0.0
    path_id: Annotated[int, Meta(ge=-1, le=2**63 - 1)] = -1
    role: RoleName
    state: StateName
    follows: Id | None = None
    rejected: Counts = {}
    detail: Text = ""
    latches: Annotated[tuple[LatchId, ...], Meta(max_length=64)] = ()
    path_refused: bool = False


class RelativeMeasurement(Message, frozen=True, kw_only=True):
    """A robot's measurement of the robot it follows (its relative sensor -> its agent).

    The target's body centre seen from the observer's, in the observer's body frame ``base_link``
    (REP 103: x forward, y left): ``range`` m, ``bearing`` rad (counter-clockwise from x), and for
    a sensor that sees the target's orientation (a tag) ``heading``, the target's heading minus
    the observer's in rad (None otherwise). The ``*_std`` fields are the sensor's one-sigma
    accuracy for this measurement, at least 1e-6 (``heading_std`` None with ``heading``).
    ``robot_time`` is the observer's robot clock when the measurement was taken (the instant, not
    the arrival) and ``step`` its feedback step then (lockstep); ``sensor`` names the kind
    (``lidar``, ``uwb``, ``camera``, free text for others) and ``target`` the robot measured
    (empty: the one followed)."""

    SCHEMA: ClassVar[str] = "convoy/relative"
    VERSION: ClassVar[int] = 1

    range: Annotated[float, Meta(ge=0.0, le=1e3)]
    bearing: Angle
    range_std: Annotated[float, Meta(ge=1e-6, le=1e3)]
    bearing_std: Annotated[float, Meta(ge=1e-6, le=math.pi)]
    robot_time: Time
    step: U63 = 0
    heading: Angle | None = None
    heading_std: Annotated[float, Meta(ge=1e-6, le=math.pi)] | None = None
    sensor: Annotated[str, Meta(max_length=32)] = ""
    target: Id = ""


class EStop(Message, frozen=True, kw_only=True):
    """Fleet-wide emergency stop request: every robot stops and stays stopped until :class:`Resume`.

    This is a controlled stop request over the network, not a safety function (IEC 60204-1): the
    robots' own time-to-live on commands is what stops them when the network is gone.

    Applied on receipt whatever its stamp or sender. ``estop_id`` names this request: its sender
    picks it at random and repeats it in every retransmission, and only a Resume naming it clears
    it (no clock orders e-stops against resumes).
    """

    SCHEMA: ClassVar[str] = "convoy/estop"
    VERSION: ClassVar[int] = 1

    estop_id: LatchId = 0
    reason: Text = ""


class Resume(Message, frozen=True, kw_only=True):
    """Explicit resume after an e-stop: the only thing that restarts motion.

    It clears exactly the latches it names in ``clears`` (the ids of e-stops and of agents' own
    holds, as reported in :attr:`Status.latches`); a receiver moves again once none is left. An
    e-stop that arrives after the sender looked is not named, so it stays in force.
    """

    SCHEMA: ClassVar[str] = "convoy/resume"
    VERSION: ClassVar[int] = 1

    reason: Text = ""
    clears: Annotated[tuple[LatchId, ...], Meta(max_length=1024)] = ()


class SpecMessage(Message, frozen=True, kw_only=True):
    """A robot's :class:`RobotSpec` and compass accuracy on the wire (served by robots so agents
    need not be told). ``compass_std`` is the heading accuracy the robot states for its compass, rad
    (bias, noise and distortion combined; 0 = exact): its estimator sizes its trust in it."""

    SCHEMA: ClassVar[str] = "convoy/spec"
    VERSION: ClassVar[int] = 1

    compass_std: Annotated[float, Meta(ge=0.0, le=math.pi)] = DEFAULT_COMPASS_STD
    spec: RobotSpec


MESSAGE_TYPES: Final[dict[str, type[Message]]] = {
    cls.SCHEMA: cls
    for cls in (
        Path,
        EncoderFeedback,
        Pose,
        WheelCommand,
        Status,
        EStop,
        Resume,
        SpecMessage,
        RelativeMeasurement,
    )
}
