"""Zenoh session settings as one frozen, validated object (no zenoh import here).

:class:`ZenohConfig` is what a process's config file and flags resolve to; ``protocol.zenoh_bus``
translates it to a ``zenoh.Config``. Multicast scouting is OFF by default everywhere: processes find
each other through explicit ``connect``/``listen`` endpoints (and gossip in peer mode), so tests and
neighbouring fleets on one LAN never join by accident.

The command line's Zenoh flags and their translation to a :class:`ZenohConfig` live in
``convoy.agents.cli.zenoh_flags``: this module names fields, never flags.
"""

from __future__ import annotations

import os
import re
import socket
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

from convoy.protocol.errors import ConfigError

__all__ = [
    "MAX_CONFIG_BYTES",
    "MAX_CONFIG_DEPTH",
    "MODES",
    "ZenohConfig",
    "check_config_file",
    "client_of",
    "free_port",
    "loopback_peer",
    "nesting_depth",
    "read_bounded",
    "router",
]

MODES: Final = ("peer", "client", "router")
_PORTED: Final = ("tcp", "udp", "tls", "quic", "ws")
_OTHER: Final = ("unixsock-stream", "unixpipe", "serial", "vsock")
# <proto>/<host>:<port>, host a name, IPv4 or [IPv6]; optional #metadata or ?params after it.
_HOST_PORT: Final = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):(\d{1,5})([#?].*)?$")


#: Largest Zenoh config file read (bytes); real ones are a few kB.
MAX_CONFIG_BYTES: Final = 1 << 20
#: Deepest nesting of ``[`` and ``{`` in a config file. Zenoh's JSON5 parser recurses once a
#: level and a deeply nested file crashed the process (SIGSEGV), before any error could be said;
#: real configs nest about six deep.
MAX_CONFIG_DEPTH: Final = 64
# What may hide a bracket: strings in either quote, line and block comments; then the brackets.
# Each alternative also ends at the end of the text, so an unterminated one costs one pass.
_JSON5_TOKENS: Final = re.compile(
    r""""(?:[^"\\]|\\.)*(?:"|\Z)|'(?:[^'\\]|\\.)*(?:'|\Z)|//[^\n]*|/\*.*?(?:\*/|\Z)|[\[\]{}]""",
    re.S,
)


def read_bounded(path: str, limit: int, what: str) -> bytes:
    """The bytes of the regular file ``path``, refusing one over ``limit`` bytes, a device
    (``/dev/zero`` never ends) or a pipe; a ConfigError says ``what`` and why."""
    try:
        st = os.stat(path)
    except OSError as exc:
        raise ConfigError(f"{what} {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{what} {path}: not a regular file")
    if st.st_size > limit:
        raise ConfigError(f"{what} {path}: {st.st_size} bytes, over the limit of {limit}")
    try:
        with open(path, "rb") as fh:
            data = fh.read(limit + 1)  # the file may have grown since the stat
    except OSError as exc:
        raise ConfigError(f"{what} {path}: cannot read: {exc.strerror}") from None
    if len(data) > limit:
        raise ConfigError(f"{what} {path}: over the limit of {limit} bytes")
    return data


def nesting_depth(text: str, stop_at: int | None = None) -> int:
    """How deep ``[`` and ``{`` nest in JSON or JSON5 ``text`` (strings and comments skipped;
    brackets need not match). Counting stops past ``stop_at``."""
    depth = deepest = 0
    for m in _JSON5_TOKENS.finditer(text):
        tok = m.group()
        if tok in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if stop_at is not None and deepest > stop_at:
                    break
        elif tok in "]}":
            depth = max(0, depth - 1)
    return deepest


def check_config_file(path: str, what: str = "config_file") -> None:
    """Refuse a Zenoh config file that is not a small regular UTF-8 file nested at most
    :data:`MAX_CONFIG_DEPTH` deep, before Zenoh's parser sees it (a ConfigError says ``what``)."""
    data = read_bounded(path, MAX_CONFIG_BYTES, what)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{what} {path}: not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None
    if nesting_depth(text, MAX_CONFIG_DEPTH) > MAX_CONFIG_DEPTH:
        raise ConfigError(f"{what} {path}: nested more than {MAX_CONFIG_DEPTH} levels deep")


def _check_endpoint(field: str, endpoint: object) -> None:
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ConfigError(
            f"{field}: endpoint {endpoint!r} must look like tcp/127.0.0.1:7447 (<proto>/<address>)"
        )
    proto, address = endpoint.split("/", 1)
    if proto in _OTHER:
        if not address:
            raise ConfigError(f"{field}: endpoint {endpoint!r} has no address")
        return
    if proto not in _PORTED:
        allowed = ", ".join(_PORTED + _OTHER)
        raise ConfigError(f"{field}: endpoint {endpoint!r}: unknown protocol {proto!r} ({allowed})")
    m = _HOST_PORT.match(address)
    if m is None or not 0 <= int(m.group(2)) <= 65535:
        raise ConfigError(f"{field}: endpoint {endpoint!r} must be {proto}/<host>:<port 0-65535>")


@dataclass(frozen=True, kw_only=True)
class ZenohConfig:
    """Settings of one Zenoh session.

    Attributes:
        mode: None to take the config file's mode; otherwise
            ``peer`` (talks to every peer it learns of), ``client`` (talks through one router) or
            ``router`` (forwards for clients).
        connect: endpoints to connect to, e.g. ``("tcp/127.0.0.1:7447",)``.
        listen: endpoints to listen on; empty means Zenoh's default for the mode.
        multicast_scouting: discover peers by UDP multicast (off: use explicit endpoints).
        gossip: gossip scouting; keep it on in peer mode, or peers that all connect to a third
            one never see each other's data.
        config_file: a Zenoh JSON5 config file applied first; every other field overrides it.
        overrides: ``(key, JSON5 value)`` pairs applied last, e.g. ``("transport/link/tx/lease",
            "1000")``; as a command line's ``KEY:VALUE`` overrides give.
        max_message_size: receive cap per message in bytes (Zenoh's default is 1 GiB).
        lease_ms: link lease in ms (how fast a frozen peer is declared gone; Zenoh default ~10 s).
    """

    mode: str | None = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    gossip: bool = True
    config_file: str | None = None
    overrides: tuple[tuple[str, str], ...] = ()
    max_message_size: int = 1024 * 1024
    lease_ms: int | None = None

    def __post_init__(self) -> None:
        if self.mode is None and self.config_file is None:
            raise ConfigError("mode: give a mode, or a config_file that sets one")
        if self.mode is not None and self.mode not in MODES:
            raise ConfigError(f"mode: {self.mode!r} is not one of {', '.join(MODES)}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if not isinstance(value, tuple):
                raise ConfigError(f"{name}: must be a tuple of endpoints, got {value!r}")
            for endpoint in value:
                _check_endpoint(name, endpoint)
        for name in ("multicast_scouting", "gossip"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}: must be true or false")
        if self.config_file is not None and (
            not isinstance(self.config_file, str) or not self.config_file
        ):
            raise ConfigError(f"config_file: must be a path, got {self.config_file!r}")
        for item in self.overrides:
            if (
                not isinstance(item, tuple)
                or len(item) != 2
                or not all(isinstance(x, str) and x for x in item)
                or any(ch.isspace() for ch in item[0])
            ):
                raise ConfigError(f"overrides: {item!r} must be a (key, JSON5 value) pair")
        size = self.max_message_size
        if isinstance(size, bool) or not isinstance(size, int) or not 1024 <= size <= 2**30:
            raise ConfigError(f"max_message_size: {size!r} must be an int in 1024..2**30 bytes")
        lease = self.lease_ms
        if lease is not None and (
            isinstance(lease, bool) or not isinstance(lease, int) or not 100 <= lease <= 3_600_000
        ):
            raise ConfigError(f"lease_ms: {lease!r} must be an int in 100..3600000 or unset")


def _loopback(port: int) -> str:
    if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
        raise ConfigError(f"port {port!r} must be an int in 0..65535")
    return f"tcp/127.0.0.1:{port}"


def loopback_peer(listen_port: int | None = None, connect_ports: Sequence[int] = ()) -> ZenohConfig:
    """A peer on 127.0.0.1 only: listens on ``listen_port`` (an ephemeral port when None, so the
    session never binds another interface) and connects to ``connect_ports``."""
    return ZenohConfig(
        mode="peer",
        listen=(_loopback(0 if listen_port is None else listen_port),),
        connect=tuple(_loopback(p) for p in connect_ports),
    )


def client_of(endpoint: str) -> ZenohConfig:
    """A client of the router at ``endpoint`` (e.g. ``tcp/127.0.0.1:7447``)."""
    return ZenohConfig(mode="client", connect=(endpoint,))


def router(listen: Sequence[str]) -> ZenohConfig:
    """A router listening on ``listen`` (run it with ``convoy.protocol.zenoh_bus.run_router``)."""
    return ZenohConfig(mode="router", listen=tuple(listen))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port
