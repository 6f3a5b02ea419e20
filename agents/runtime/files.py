"""Files a process reads at start: opened here, parsed by the pure code that owns their format.

core/ never opens a file (the layers test refuses ``open(`` there), so its parsers take a text
stream; this module opens the file, bounds nothing itself (the parsers read in bounded pieces)
and turns the operating system's and the decoder's errors into a ConfigError naming the file.
"""

from __future__ import annotations

from convoy.agents.core.trajectories import read_waypoints
from convoy.protocol.errors import ConfigError

__all__ = ["load_waypoints"]


def load_waypoints(file: str) -> list[tuple[float, float]]:
    """Waypoints from a CSV or JSON file (see :func:`~convoy.agents.core.trajectories.
    read_waypoints`); a UTF-8 byte-order mark is skipped. Raises ConfigError naming the file."""
    try:
        with open(file, encoding="utf-8-sig") as fh:
            return read_waypoints(file, fh)
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{file}: cannot read waypoints: {exc}") from exc
