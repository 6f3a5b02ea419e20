"""The key schema: the only place convoy builds or parses a Zenoh key string.

Every key lives under ``convoy/v1/<fleet>/``::

    convoy/v1/<fleet>/robot/<id>/<stream>     stream in STREAMS (path, encoder, pose, cmd, ...)
    convoy/v1/<fleet>/estop                   EStop and Resume, fleet-wide
    convoy/v1/<fleet>/@alive/<role>/<id>      liveliness tokens

Wildcard forms come from the same builders with :data:`ANY` in place of the robot (or role/id), so
a subscriber's expression can never drift from the publisher's key. The liveliness chunk starts with
``@`` on purpose: Zenoh never matches such a chunk with ``*`` or ``**``, so a ``convoy/v1/f/**``
subscriber does not see tokens.

Ids (fleet, robot, role) are single key chunks: :func:`validate_id` refuses anything that would
split a chunk, act as a wildcard or a selector, or be hard to type and log.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final

from convoy.protocol.errors import InvalidKeyError

__all__ = [
    "ANY",
    "PREFIX",
    "STREAMS",
    "STREAM_QOS",
    "KeyParts",
    "QoS",
    "alive_key",
    "cmd_key",
    "encoder_key",
    "estop_key",
    "parse_key",
    "path_key",
    "pose_key",
    "qos_of",
    "ref_key",
    "relative_key",
    "spec_key",
    "status_key",
    "truth_key",
    "validate_id",
]

PREFIX: Final = "convoy/v1"
#: Per-robot streams, in the order of docs/wire.md.
STREAMS: Final = (
    "path",
    "encoder",
    "pose",
    "ref",
    "cmd",
    "status",
    "truth",
    "spec",
    "relative",
)


class QoS(enum.Enum):
    """Delivery class of a key; docs/wire.md gives the class of every key.

    STATE: periodic state (pose, encoder, cmd, status, truth). Congestion DROP (a newer sample
        replaces a lost one; never stall the publisher), best-effort, normal priority, express.
    COMMAND: rare commands (estop, resume, path). Reliable, congestion BLOCK, highest priority,
        express (no batching delay).
    LOCKSTEP: periodic state in a lockstep run, where every sample counts and back-pressure is
        the point (the simulator waits for the slowest process anyway). Reliable, congestion
        BLOCK, normal priority.
    """

    STATE = "state"
    COMMAND = "command"
    LOCKSTEP = "lockstep"


#: The delivery class of every stream, declared once here (docs/wire.md gives the same table).
STREAM_QOS: Final[dict[str, QoS]] = {
    "path": QoS.COMMAND,
    "encoder": QoS.STATE,
    "pose": QoS.STATE,
    "ref": QoS.STATE,
    "cmd": QoS.STATE,
    "status": QoS.STATE,
    "truth": QoS.STATE,
    "spec": QoS.COMMAND,
    "relative": QoS.STATE,
    "estop": QoS.COMMAND,
}
#: Periodic state a lockstep run delivers reliably, with back-pressure.
_LOCKSTEP_STREAMS: Final = frozenset({"encoder", "pose", "ref", "cmd", "truth", "relative"})

#: Sentinel for "any robot / role / id" in a builder: yields the one-chunk wildcard ``*``.
ANY: Final = "*"

MAX_ID_LEN: Final = 64
_FORBIDDEN: Final = frozenset("/*$#?@")
_ALIVE: Final = "@alive"


def validate_id(value: str, what: str = "robot id") -> str:
    """Return ``value`` if it is a valid id chunk, else raise :class:`InvalidKeyError`.

    Refused: a non-string, the empty string, more than 64 characters, any of ``/ * $ # ? @``
    (chunk separator, wildcards, selector and verbatim markers), whitespace and control characters.
    """
    if not isinstance(value, str):
        raise InvalidKeyError(f"{what} must be a string, got {value!r}")
    if not value:
        raise InvalidKeyError(f"{what} must not be empty")
    if len(value) > MAX_ID_LEN:
        raise InvalidKeyError(f"{what} {value[:20]!r}...: longer than {MAX_ID_LEN} characters")
    for ch in value:
        if ch in _FORBIDDEN:
            raise InvalidKeyError(f"{what} {value!r}: must not contain {ch!r} (any of / * $ # ? @)")
        if ch.isspace() or not ch.isprintable():
            raise InvalidKeyError(f"{what} {value!r}: must not contain whitespace or control chars")
    return value


def _chunk(value: str, what: str) -> str:
    return ANY if value == ANY else validate_id(value, what)


def _robot_key(fleet: str, robot: str, stream: str) -> str:
    return f"{PREFIX}/{validate_id(fleet, 'fleet id')}/robot/{_chunk(robot, 'robot id')}/{stream}"


def path_key(fleet: str, robot: str) -> str:
    """Reference path for a leader (ground -> leader; also served to late joiners)."""
    return _robot_key(fleet, robot, "path")


def encoder_key(fleet: str, robot: str) -> str:
    """Encoder feedback (robot or sim -> agent)."""
    return _robot_key(fleet, robot, "encoder")


def pose_key(fleet: str, robot: str) -> str:
    """Estimated pose (agent -> followers, ground)."""
    return _robot_key(fleet, robot, "pose")


def ref_key(fleet: str, robot: str) -> str:
    """The reference point the robot tracks this step, as a Pose (agent -> ground, dashboard)."""
    return _robot_key(fleet, robot, "ref")


def cmd_key(fleet: str, robot: str) -> str:
    """Wheel command (agent -> robot or sim)."""
    return _robot_key(fleet, robot, "cmd")


def status_key(fleet: str, robot: str) -> str:
    """Agent status (agent -> ground)."""
    return _robot_key(fleet, robot, "status")


def truth_key(fleet: str, robot: str) -> str:
    """Ground-truth pose (sim only -> ground, metrics)."""
    return _robot_key(fleet, robot, "truth")


def spec_key(fleet: str, robot: str) -> str:
    """Robot spec (served by the robot or sim)."""
    return _robot_key(fleet, robot, "spec")


def relative_key(fleet: str, robot: str) -> str:
    """Relative measurement of the robot it follows (robot's sensor or sim -> its agent)."""
    return _robot_key(fleet, robot, "relative")


def estop_key(fleet: str) -> str:
    """Fleet-wide e-stop channel: EStop and Resume are both published here."""
    return f"{PREFIX}/{validate_id(fleet, 'fleet id')}/estop"


def alive_key(fleet: str, role: str, id: str) -> str:
    """Liveliness token key of one process; ``role`` or ``id`` may be :data:`ANY`."""
    base = f"{PREFIX}/{validate_id(fleet, 'fleet id')}/{_ALIVE}"
    return f"{base}/{_chunk(role, 'role')}/{_chunk(id, 'id')}"


@dataclass(frozen=True)
class KeyParts:
    """A parsed concrete key. ``stream`` is a STREAMS member, ``"estop"`` or ``"alive"``.

    ``robot`` is the robot id of a robot key or the id of a liveliness key (None for estop);
    ``role`` is set for liveliness keys only.
    """

    fleet: str
    robot: str | None
    stream: str
    role: str | None = None


def parse_key(key: str) -> KeyParts:
    """Split a concrete key of the schema into its parts; refuse anything else (no wildcards)."""
    if not isinstance(key, str):
        raise InvalidKeyError(f"key must be a string, got {key!r}")
    chunks = key.split("/")
    if len(chunks) < 4 or chunks[0] != "convoy" or chunks[1] != "v1":
        raise InvalidKeyError(f"key {key!r}: does not start with {PREFIX}/<fleet>/")
    fleet = validate_id(chunks[2], "fleet id")
    rest = chunks[3:]
    if rest == ["estop"]:
        return KeyParts(fleet, None, "estop")
    if len(rest) == 3 and rest[0] == "robot":
        robot = validate_id(rest[1], "robot id")
        if rest[2] not in STREAMS:
            raise InvalidKeyError(f"key {key!r}: unknown stream {rest[2]!r}")
        return KeyParts(fleet, robot, rest[2])
    if len(rest) == 3 and rest[0] == _ALIVE:
        role = validate_id(rest[1], "role")
        return KeyParts(fleet, validate_id(rest[2], "id"), "alive", role)
    raise InvalidKeyError(f"key {key!r}: not a robot, estop or liveliness key of the schema")


def qos_of(key: str, *, lockstep: bool = False) -> QoS:
    """The delivery class of a concrete key (:data:`STREAM_QOS`); in a lockstep run the periodic
    state streams are :attr:`QoS.LOCKSTEP`. Liveliness keys have none (InvalidKeyError)."""
    stream = parse_key(key).stream
    if stream not in STREAM_QOS:
        raise InvalidKeyError(f"key {key!r}: a {stream} key carries no messages")
    if lockstep and stream in _LOCKSTEP_STREAMS:
        return QoS.LOCKSTEP
    return STREAM_QOS[stream]
