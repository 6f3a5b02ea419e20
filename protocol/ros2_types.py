"""ROS 2 message types from rosbags' bundled type store: definitions, REP-2011 hashes and CDR.

Both ends of convoy that speak ROS 2 (the rmw_zenoh driver and exporter, the MCAP recorder) take
their types from here, so a recorded topic and a live one carry the same definition and the same
``RIHS01_`` hash. The store is the one rosbags ships for Jazzy: nothing is fetched at run time.
rosbags is an optional dependency (the ``ros2`` extra); it is imported on first use.
"""

from __future__ import annotations

import functools
from typing import Any

from convoy.protocol.errors import ConfigError

__all__ = ["cdr_decode", "cdr_encode", "make", "msgdef", "rihs01", "typestore"]

#: CDR's encapsulation header for little-endian plain CDR, first on every ROS 2 payload.
CDR_LE_HEADER = b"\x00\x01\x00\x00"


@functools.cache
def typestore() -> Any:
    """The Jazzy type store (rosbags' own copy of the ROS 2 message definitions)."""
    try:
        from rosbags.typesys import Stores, get_typestore
    except ImportError as exc:
        raise ConfigError("ROS 2 messages need rosbags: pip install 'zenoh-convoy[ros2]'") from exc
    return get_typestore(Stores.ROS2_JAZZY)


def _known(name: str) -> str:
    if name not in typestore().types:
        raise ConfigError(f"unknown ROS 2 message type {name!r} (expected pkg/msg/Name)")
    return name


@functools.cache
def rihs01(name: str) -> str:
    """REP-2011 type hash of ``name`` (``pkg/msg/Name``), e.g. ``RIHS01_9c45bf16...`` for Twist."""
    return str(typestore().hash_rihs01(_known(name)))


@functools.cache
def msgdef(name: str) -> str:
    """The ``ros2msg`` definition text of ``name`` with its dependencies, as rosbag2 stores it."""
    text, _digest = typestore().generate_msgdef(_known(name), ros_version=2)
    return str(text)


def make(type_name: str, /, **fields: Any) -> Any:
    """A message object of type ``type_name`` (nested messages are built with make too); a field
    may itself be called ``name`` (JointState's, DiagnosticStatus's)."""
    return typestore().types[_known(type_name)](**fields)


def cdr_encode(msg: Any, name: str) -> bytes:
    """``msg`` as a CDR payload (little-endian, with its 4-byte encapsulation header)."""
    return bytes(typestore().serialize_cdr(msg, name))


def cdr_decode(data: bytes | memoryview, name: str) -> Any:
    """A CDR payload of type ``name`` back to a message object (raises ValueError when bad)."""
    try:
        return typestore().deserialize_cdr(bytes(data), _known(name))
    except ConfigError:
        raise
    except Exception as exc:  # rosbags raises several types on truncated or garbled input
        raise ValueError(f"not a CDR {name}: {exc}") from exc
