"""The zenoh-python examples' standard flags (``-m -e -l -c --cfg``, multicast scouting) and their
translation to a :class:`~convoy.protocol.config.ZenohConfig`, so a convoy process is configured
like any Zenoh example. A bad value is refused with the flag named, before any session opens.
"""

from __future__ import annotations

import argparse

from convoy.protocol.config import (
    MAX_CONFIG_BYTES,
    MAX_CONFIG_DEPTH,
    MODES,
    ZenohConfig,
    check_config_file,
    nesting_depth,
)
from convoy.protocol.errors import ConfigError

__all__ = ["add_zenoh_args", "zenoh_config_from_args"]


def add_zenoh_args(parser: argparse.ArgumentParser) -> None:
    """Add the zenoh-python examples' standard flags to ``parser``."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "-m", "--mode", choices=MODES, default=None,
        help="session mode (default: the config file's, else peer)",
    )  # fmt: skip
    group.add_argument(
        "-e", "--connect", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
    )  # fmt: skip
    group.add_argument(
        "-l", "--listen", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to listen on (repeatable)",
    )  # fmt: skip
    group.add_argument("-c", "--config", metavar="FILE", help="zenoh JSON5 config file")
    group.add_argument(
        "--cfg", action="append", default=[], metavar="KEY:VALUE",
        help="zenoh config override, VALUE in JSON5, e.g. 'transport/link/tx/lease:1000'",
    )  # fmt: skip
    group.add_argument(
        "--no-multicast-scouting", dest="no_multicast_scouting", action="store_true",
        default=True, help="disable multicast scouting (the default)",
    )  # fmt: skip
    group.add_argument(
        "--multicast-scouting", dest="no_multicast_scouting", action="store_false",
        help="enable multicast scouting",
    )  # fmt: skip


def zenoh_config_from_args(ns: argparse.Namespace) -> ZenohConfig:
    """Build the :class:`ZenohConfig` from flags added by :func:`add_zenoh_args`."""
    overrides: list[tuple[str, str]] = []
    for item in ns.cfg or ():
        key, sep, value = str(item).partition(":")
        if not sep or not key or not value:
            raise ConfigError(f"--cfg: {item!r} must be KEY:VALUE (VALUE in JSON5)")
        if (
            len(value) > MAX_CONFIG_BYTES
            or nesting_depth(value, MAX_CONFIG_DEPTH) > MAX_CONFIG_DEPTH
        ):
            raise ConfigError(
                f"--cfg: {key}'s value must be under {MAX_CONFIG_BYTES} bytes, nested at most "
                f"{MAX_CONFIG_DEPTH} deep"
            )
        overrides.append((key, value))
    if ns.config:
        check_config_file(ns.config, "--config")
    try:
        return ZenohConfig(
            mode=ns.mode if ns.mode is not None or ns.config else "peer",
            connect=tuple(ns.connect or ()),
            listen=tuple(ns.listen or ()),
            multicast_scouting=not ns.no_multicast_scouting,
            config_file=ns.config,
            overrides=tuple(overrides),
        )
    except ConfigError as exc:
        # The config's field names are the flags' names: say the flag.
        field = str(exc).partition(":")[0]
        if field in ("mode", "connect", "listen"):
            raise ConfigError(f"--{exc}") from None
        raise
