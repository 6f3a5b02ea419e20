"""``convoy launch FLEET.toml --host NAME``: start and supervise one machine's agents.

A fleet file names the hosts and the agents each runs. It is validated whole before anything
starts; an error names the file and the entry. Example (see ``deploy/fleet.example.toml``)::

    [fleet]
    name = "yard"
    [vars]
    ROUTER = "tcp/base.local:7447"      # override with --var ROUTER=tcp/127.0.0.1:7447
    [defaults]
    mode = "client"
    connect = ["${ROUTER}"]
    [[host]]
    name = "base"
      [[host.agent]]
      role = "router"
      listen = ["tcp/0.0.0.0:7447"]
    [[host]]
    name = "robot-1"
      [[host.agent]]
      role = "leader"
      id = "L"

Each agent becomes ``convoy <role> ...`` in its own process group, its output in
``<log-dir>/<host>-<name>.log``. Restart policy per agent: ``never``, ``on-failure`` (default) or
``always``, at most ``max_restarts`` times with a doubling back-off. Ctrl-C/SIGTERM stops robots'
agents first, then the ground station and simulator, then the router.
"""

from __future__ import annotations

import math
import os
import re
import shlex
import signal
import subprocess
import threading
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any

from convoy.agents.runtime.processes import convoy_command, spawn_logged, stop_groups
from convoy.agents.tools.node_command import NodeCommand
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError

__all__ = ["FleetFile", "LaunchEntry", "LaunchOptions", "Supervisor", "cmd_launch", "load_fleet"]

#: A fleet file is a page of text; anything larger is refused before parsing.
MAX_FLEET_BYTES = 1 << 20
ROLES = ("router", "sim", "serial", "leader", "follower", "ground")
RESTART = ("never", "on-failure", "always")
# Agents stop first (their robots' commands lapse), then drivers and the station, the router last.
_STOP_ORDER = {"leader": 0, "follower": 0, "sim": 1, "serial": 1, "ground": 1, "router": 2}
_AGENT_KEYS = {
    "role",
    "id",
    "follow",
    "gap",
    "start",
    "driver",
    "robots",
    "mode",
    "connect",
    "listen",
    "config",
    "cfg",
    "restart",
    "max_restarts",
    "args",
    "name",
    "lockstep",
    "controller",
    "follower_mode",
    "noise",
    "seed",
    "duration",
    "port",
    "baud",
}
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
# The TOML type each agent field must have (a string where a list is expected would otherwise be
# taken apart character by character).
_LISTS = {"connect", "listen", "cfg", "robots", "args"}
_STRINGS = {
    "role", "id", "follow", "start", "driver", "mode", "config", "restart", "name",
    "controller", "follower_mode", "noise", "port",
}  # fmt: skip
_INTS = {"max_restarts", "seed", "baud"}
_NUMBERS = {"gap", "duration"}
_BOOLS = {"lockstep"}


def _check_types(entry: dict[str, Any], where: str) -> None:
    """Refuse a field of the wrong TOML type, naming it; unknown fields too."""
    unknown = set(entry) - _AGENT_KEYS
    if unknown:
        raise ConfigError(f"{where}: unknown field(s) {sorted(unknown)}")
    for k, v in entry.items():
        if k in _LISTS:
            if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
                raise ConfigError(f"{where}: {k!r} must be a list of strings, got {v!r:.60}")
        elif k in _STRINGS:
            if not isinstance(v, str):
                raise ConfigError(f"{where}: {k!r} must be a string, got {v!r:.60}")
        elif k in _BOOLS:
            if not isinstance(v, bool):
                raise ConfigError(f"{where}: {k!r} must be true or false, got {v!r:.60}")
        elif k in _INTS:
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ConfigError(f"{where}: {k!r} must be a whole number >= 0, got {v!r:.60}")
        elif k in _NUMBERS:
            ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
            if not ok or v <= 0:
                raise ConfigError(f"{where}: {k!r} must be a positive number, got {v!r:.60}")


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a table, got {type(value).__name__}")
    return value


def _tables(value: Any, where: str) -> list[dict[str, Any]]:
    if not isinstance(value, list) or not all(isinstance(x, dict) for x in value):
        raise ConfigError(f"{where} must be an array of tables ([[...]] entries)")
    return value


@dataclass(frozen=True)
class LaunchEntry:
    host: str
    name: str
    role: str
    argv: tuple[str, ...]
    restart: str = "on-failure"
    max_restarts: int = 5


@dataclass(frozen=True)
class FleetFile:
    path: str
    fleet: str
    hosts: dict[str, tuple[LaunchEntry, ...]]


def _subst(value: Any, env: dict[str, str], where: str) -> Any:
    if isinstance(value, str):

        def rep(m: re.Match[str]) -> str:
            if m.group(1) not in env:
                raise ConfigError(
                    f"{where}: undefined variable ${{{m.group(1)}}} (set it in [vars] "
                    f"or with --var {m.group(1)}=...)"
                )
            return env[m.group(1)]

        return _VAR.sub(rep, value)
    if isinstance(value, list):
        return [_subst(v, env, where) for v in value]
    return value


def _agent_spec(
    a: dict[str, Any], defaults: dict[str, Any], fleet: str, where: str, name: str
) -> NodeCommand:
    role = a["role"]
    merged = {**defaults, **a}
    mode = merged.get("mode")
    connect = merged.get("connect", []) if role != "router" or "connect" in a else []
    listen = merged.get("listen", []) if (role == "router" or "listen" in a) else []
    node: dict[str, Any] = {}
    flags: list[str] = []
    if role in ("leader", "follower"):
        if "id" not in a:
            raise ConfigError(f"{where}: a {role} needs an 'id'")
        node["id"] = keys.validate_id(str(a["id"]))
        if role == "follower":
            if "follow" not in a:
                raise ConfigError(f"{where}: a follower needs 'follow' (the id it follows)")
            node["follow"] = keys.validate_id(str(a["follow"]), "follow")
            if "gap" in a:  # a positive finite number, checked with every field's type
                node["gap"] = str(a["gap"])
            if "follower_mode" in a:
                node["follower_mode"] = str(a["follower_mode"])
        if "start" in a:
            node["start"] = str(a["start"])
        if "controller" in a:
            node["controller"] = str(a["controller"])
        driver = a.get("driver", "sim")
        if driver not in ("sim", "serial"):
            raise ConfigError(f"{where}: 'driver' must be 'sim' or 'serial', got {driver!r}")
    if role == "serial":
        if "id" not in a or "port" not in a:
            raise ConfigError(f"{where}: a serial driver needs 'id' (the robot) and 'port'")
        if "baud" in a and a["baud"] <= 0:
            raise ConfigError(f"{where}: 'baud' must be a positive whole number")
        flags += ["--robot", keys.validate_id(str(a["id"])), "--port", str(a["port"])]
        if "name" in a:
            node["id"] = keys.validate_id(name, "name")
        if "baud" in a:
            flags += ["--baud", str(a["baud"])]
    if role == "sim":
        # Each simulator needs its own id: two on one fleet must not share a token or status key.
        node["id"] = keys.validate_id(name, "name")
        robots = a.get("robots", [])
        if not robots:
            raise ConfigError(f"{where}: a sim needs 'robots' = [\"ID@x,y,deg\", ...]")
        for r in robots:
            flags += ["--robot", str(r)]
        for k in ("noise", "seed", "duration"):
            if k in a:
                flags += [f"--{k}", str(a[k])]
    if role == "ground":
        for r in a.get("robots", []):
            flags += ["--robot", str(r)]
        if "duration" in a:
            flags += ["--duration", str(a["duration"])]
    flags += [str(x) for x in a.get("args", [])]
    return NodeCommand(
        role,
        fleet=fleet if role != "router" else None,
        mode=str(mode) if mode and role != "router" else None,
        connect=tuple(str(ep) for ep in connect),
        listen=tuple(str(ep) for ep in listen),
        config=str(merged["config"]) if merged.get("config") else None,
        cfg=tuple(str(kv) for kv in merged.get("cfg", [])),
        lockstep=bool(a.get("lockstep")),
        flags=tuple(flags),
        **node,
    )


def load_fleet(path: str, variables: dict[str, str] | None = None) -> FleetFile:
    """Parse and validate a fleet file; ConfigError names the file and the offending entry."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_FLEET_BYTES + 1)
        if len(raw) > MAX_FLEET_BYTES:
            raise ConfigError(f"fleet file {path}: larger than {MAX_FLEET_BYTES >> 10} KiB")
        # utf-8-sig: an editor's byte-order mark is not a TOML error.
        data = tomllib.loads(raw.decode("utf-8-sig"))
    except FileNotFoundError:
        raise ConfigError(f"fleet file {path} not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"fleet file {path}: cannot read: {exc}") from exc
    name = _table(data.get("fleet", {}), f"{path}: [fleet]").get("name", "")
    if not isinstance(name, str):
        raise ConfigError(f"{path}: [fleet] name must be a string, got {name!r:.60}")
    fleet = keys.validate_id(name, f"{path}: [fleet] name")
    env: dict[str, str] = {}
    for k, v in _table(data.get("vars", {}), f"{path}: [vars]").items():
        if isinstance(v, bool) or not isinstance(v, (str, int, float)):
            raise ConfigError(f"{path}: [vars] {k} must be a string or number, got {v!r:.60}")
        env[k] = str(v)
    env.update(variables or {})
    defaults = _table(data.get("defaults", {}), f"{path}: [defaults]")
    _check_types(defaults, f"{path}: [defaults]")
    hosts: dict[str, tuple[LaunchEntry, ...]] = {}
    raw_hosts = _tables(data.get("host", []), f"{path}: host")
    if not raw_hosts:
        raise ConfigError(f"{path}: no [[host]] entries")
    for hi, h in enumerate(raw_hosts):
        hname = h.get("name", "")
        if not hname:
            raise ConfigError(f"{path}: host #{hi + 1} has no name")
        # Host and agent names become log file names: the id rule keeps them inside --log-dir.
        if not isinstance(hname, str):
            raise ConfigError(f"{path}: host #{hi + 1} name must be a string, got {hname!r:.60}")
        keys.validate_id(hname, f"{path}: host #{hi + 1} name")
        agents: list[LaunchEntry] = []
        for ai, a in enumerate(_tables(h.get("agent", []), f"{path}: host {hname!r} agent")):
            where = f"{path}: host {hname!r} agent #{ai + 1}"
            _check_types(a, where)
            role = a.get("role")
            if role not in ROLES:
                raise ConfigError(
                    f"{where}: 'role' must be one of {', '.join(ROLES)}, got {role!r}"
                )
            a = {k: _subst(v, env, where) for k, v in a.items()}
            d = {k: _subst(v, env, where) for k, v in defaults.items()}
            restart = a.get("restart", "on-failure")
            if restart not in RESTART:
                raise ConfigError(f"{where}: 'restart' must be one of {', '.join(RESTART)}")
            mr = a.get("max_restarts", 5)
            name = keys.validate_id(a.get("name") or a.get("id") or role, f"{where}: name")
            argv = _agent_spec(a, d, fleet, where, name).to_argv()
            agents.append(LaunchEntry(hname, name, role, tuple(argv), restart, mr))
        if hname in hosts:
            raise ConfigError(f"{path}: host {hname!r} appears twice")
        hosts[hname] = tuple(agents)
    return FleetFile(path, fleet, hosts)


@dataclass
class Supervised:
    spec: LaunchEntry
    proc: subprocess.Popen[bytes] | None = None
    restarts: int = 0
    next_start: float = 0.0
    done: bool = False
    log: str = ""


@dataclass
class Supervisor:
    """Starts a host's agents, restarts them by policy, stops them in a safe order."""

    agents: list[LaunchEntry]
    log_dir: str
    stop: threading.Event = field(default_factory=threading.Event)
    items: list[Supervised] = field(default_factory=list)

    def _start(self, it: Supervised) -> None:
        os.makedirs(self.log_dir, exist_ok=True)
        it.log = os.path.join(self.log_dir, f"{it.spec.host}-{it.spec.name}.log")
        it.proc = spawn_logged(convoy_command(it.spec.argv), it.log, append=True)
        print(f"launch: started {it.spec.name} ({it.spec.role}) pid {it.proc.pid}", flush=True)

    def run(self, duration: float | None = None) -> int:
        self.items = [Supervised(a) for a in self.agents]
        # Routers first, so clients find them; robots last.
        for it in sorted(self.items, key=lambda i: -_STOP_ORDER[i.spec.role]):
            self._start(it)
        end = None if duration is None else time.monotonic() + duration
        try:
            while not self.stop.is_set() and (end is None or time.monotonic() < end):
                self._supervise()
                if all(i.done for i in self.items):
                    break
                self.stop.wait(0.2)
        finally:
            self.shutdown()
        failed = [i for i in self.items if i.done and i.proc is not None and i.proc.returncode]
        return 1 if failed else 0

    def _supervise(self) -> None:
        now = time.monotonic()
        for it in self.items:
            if it.done or it.proc is None:
                continue
            code = it.proc.poll()
            if code is None:
                continue
            if it.next_start == 0.0:
                policy = it.spec.restart
                again = policy == "always" or (policy == "on-failure" and code != 0)
                if not again or it.restarts >= it.spec.max_restarts:
                    print(f"launch: {it.spec.name} exited with {code}; not restarting", flush=True)
                    it.done = True
                    continue
                it.next_start = now + min(30.0, 0.5 * 2**it.restarts)
                print(
                    f"launch: {it.spec.name} exited with {code}; restart #{it.restarts + 1}",
                    flush=True,
                )
            elif now >= it.next_start:
                it.restarts += 1
                it.next_start = 0.0
                self._start(it)

    def shutdown(self, grace: float = 10.0) -> None:
        levels = sorted(set(_STOP_ORDER.values()))
        stop_groups(
            [
                [i.proc for i in self.items if _STOP_ORDER[i.spec.role] == lv and i.proc]
                for lv in levels
            ],
            grace,
        )


@dataclass(frozen=True, kw_only=True)
class LaunchOptions:
    """``convoy launch``: one host's agents of a fleet file, supervised.

    Attributes:
        fleet_file: the fleet file; host: the host whose agents are started.
        var: ``(NAME, VALUE)`` substitutions into the file, verbatim.
        log_dir: where the agents' logs go; duration: s, then stop them (None: until stopped).
        dry_run: print the command lines instead.
    """

    fleet_file: str
    host: str
    var: tuple[tuple[str, str], ...] = ()
    log_dir: str = "convoy-logs"
    duration: float | None = None
    dry_run: bool = False


def cmd_launch(opts: LaunchOptions) -> int:
    variables = dict(opts.var)
    fleet = load_fleet(opts.fleet_file, variables)
    if opts.host not in fleet.hosts:
        raise ConfigError(
            f"{opts.fleet_file}: no host {opts.host!r} (hosts: {', '.join(sorted(fleet.hosts))})"
        )
    agents = list(fleet.hosts[opts.host])
    if opts.dry_run:
        for a in agents:
            # Quoted for a POSIX shell: the line can be pasted and runs the same argv.
            print(shlex.join(["convoy", *a.argv]))
        return 0
    sup = Supervisor(agents, opts.log_dir)

    def on_signal(signum: int, frame: Any) -> None:
        sup.stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    return sup.run(opts.duration)
