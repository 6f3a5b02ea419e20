"""convoy's exception tree. Library errors (zenoh, msgpack, tomllib) are translated at the boundary
with ``raise ... from exc`` so callers catch only these::

    ConvoyError
     +-- ConfigError          a config field, CLI flag or fleet file entry is wrong (names it)
     +-- InvalidKeyError      an id or received key breaks the key schema (names the rule)
     +-- DecodeError          a payload is not a valid message (names message, field, reason)
     +-- EncodeError          a message cannot be sent as it is (names message, field, reason)
     +-- InfeasibleError      a requested path exceeds the robot's limits (gives the limit)
     +-- BusError             the transport could not open, declare or publish
"""

from __future__ import annotations

__all__ = [
    "BusError",
    "ConfigError",
    "ConvoyError",
    "DecodeError",
    "EncodeError",
    "InfeasibleError",
    "InvalidKeyError",
]


class ConvoyError(Exception):
    """Base of every error convoy raises on purpose."""


class ConfigError(ConvoyError, ValueError):
    """A configuration value is wrong; the message names the field and what is allowed."""


class InvalidKeyError(ConvoyError, ValueError):
    """An id or key expression breaks the key schema."""


class DecodeError(ConvoyError, ValueError):
    """A payload failed to decode. ``reason`` is a short machine-friendly category for counters."""

    def __init__(self, message: str, field: str, reason: str, *, schema: str = "?") -> None:
        super().__init__(f"{schema}.{field}: {message}")
        self.schema = schema
        self.field = field
        self.reason = reason


class EncodeError(ConvoyError, ValueError):
    """A message breaks its own wire bounds or the payload size cap: a bug of the sender."""


class InfeasibleError(ConvoyError, ValueError):
    """A path or command is beyond what the robot can do."""


class BusError(ConvoyError, RuntimeError):
    """The transport failed (open, declare, publish)."""
