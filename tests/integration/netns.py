"""A small lab of Linux network namespaces for tests: one ``base`` namespace (the router) and one
namespace per robot host, each joined to the base by its own veth link, so that loss and partitions
can be put on one robot's link while the rest of the fleet stays on clean links.

Everything lives inside namespaces this module creates: the veth pairs are created directly in
them (never in the host's namespace) and the addresses (10.231.<i>.1 base side, 10.231.<i>.2 host
side, /24) exist only there, so the machine's own interfaces, addresses and firewall are never
touched. Names carry the pid and a random tag, so parallel test runs do not collide, and
:meth:`Lab.close` deletes every namespace (which deletes its veth ends and iptables rules too).

The test process itself stays in the host namespace and reaches the router through a Unix socket
(``unixsock-stream``), which network namespaces do not isolate: the watcher sees the fleet exactly
as the base would, without any link of its own.

Loss uses ``iptables -m statistic --mode random`` in the robot host's namespace, on both directions
of its link (the kernel here has no ``netem``); a partition drops everything on that link.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Host", "Lab", "remove_lab", "unavailable_reason"]


def _run(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(argv, capture_output=True, text=True, timeout=20)


def _check(*argv: str) -> None:
    out = _run(*argv)
    if out.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed ({out.returncode}): {out.stderr.strip()}")


def unavailable_reason() -> str | None:
    """Why network namespaces with iptables loss cannot be used here, or None when they can.

    Tried for real (a throwaway namespace with a statistic rule), because root alone is not
    enough: a container may lack CAP_NET_ADMIN or the statistic match."""
    for tool in ("ip", "iptables"):
        if shutil.which(tool) is None:
            return f"the {tool} command is missing (scripts/system-deps installs iproute2/iptables)"
    probe = f"cvprobe{os.getpid() % 100000}{secrets.token_hex(2)}"
    add = _run("ip", "netns", "add", probe)
    if add.returncode != 0:
        return (
            f"cannot create a network namespace (needs root / CAP_NET_ADMIN): {add.stderr.strip()}"
        )
    try:
        rule = _run(
            *("ip", "netns", "exec", probe, "iptables", "-A", "OUTPUT", "-m", "statistic"),
            *("--mode", "random", "--probability", "0.1", "-j", "DROP"),
        )
        if rule.returncode != 0:
            return f"iptables statistic match unusable in a namespace: {rule.stderr.strip()}"
    finally:
        _run("ip", "netns", "del", probe)
    return None


def remove_lab(tag: str) -> list[str]:
    """Delete every namespace named ``<tag>-...`` (a lab another process made and may not have
    closed: it was killed), killing the processes left in them first; the names removed."""
    if not tag or not tag.isalnum():
        raise ValueError(f"a lab tag is letters and digits, got {tag!r}")
    listed = _run("ip", "netns", "list").stdout.split("\n")
    names = [line.split()[0] for line in listed if line.startswith(f"{tag}-")]
    for ns in names:
        for pid in _run("ip", "netns", "pids", ns).stdout.split():
            with contextlib.suppress(ProcessLookupError, ValueError):
                os.kill(int(pid), 9)
        _run("ip", "netns", "del", ns)
    return names


@dataclass
class Host:
    """One robot host: its namespace, its end of the link and the base's address on that link."""

    name: str
    netns: str
    dev: str
    addr: str
    base_addr: str

    def exec_prefix(self) -> list[str]:
        return ["ip", "netns", "exec", self.netns]

    def _filter(self, *rules: str) -> None:
        """Replace the namespace's filter table by ``rules``, atomically, in one process (so a
        partition starts at one instant, not over several slow ``iptables`` calls)."""
        chains = ("*filter", ":INPUT ACCEPT [0:0]", ":FORWARD ACCEPT [0:0]", ":OUTPUT ACCEPT [0:0]")
        table = "\n".join((*chains, *rules, "COMMIT", ""))
        out = subprocess.run(
            [*self.exec_prefix(), "iptables-restore"],
            input=table,
            capture_output=True,
            text=True,
            timeout=20,
        )
        if out.returncode != 0:
            raise RuntimeError(f"iptables-restore in {self.netns} failed: {out.stderr.strip()}")

    def loss(self, probability: float) -> None:
        """Drop ``probability`` of the packets in each direction of this host's link (replaces any
        earlier loss or partition)."""
        if not 0.0 < probability < 1.0:
            raise ValueError(f"loss probability must be in (0, 1), got {probability}")
        match = f"-m statistic --mode random --probability {probability:g} -j DROP"
        self._filter(f"-A INPUT -i {self.dev} {match}", f"-A OUTPUT -o {self.dev} {match}")

    def partition(self) -> None:
        """Drop every packet on this host's link (the namespace's loopback stays up)."""
        self._filter(f"-A INPUT -i {self.dev} -j DROP", f"-A OUTPUT -o {self.dev} -j DROP")

    def heal(self) -> None:
        """Remove every rule this lab put in the namespace (it has no others: it is ours)."""
        self._filter()


@dataclass
class Lab:
    """The base namespace plus robot host namespaces; always :meth:`close` it (a finaliser)."""

    tag: str = field(default_factory=lambda: f"cv{os.getpid() % 100000}{secrets.token_hex(2)}")
    hosts: dict[str, Host] = field(default_factory=dict)
    namespaces: list[str] = field(default_factory=list)
    sockdir: Path = field(default_factory=lambda: Path(tempfile.mkdtemp(prefix="cvlab")))

    def __post_init__(self) -> None:
        self.base = f"{self.tag}-base"
        self._add_ns(self.base)

    def _add_ns(self, name: str) -> None:
        _check("ip", "netns", "add", name)
        self.namespaces.append(name)
        _check("ip", "-n", name, "link", "set", "lo", "up")

    @property
    def router_socket(self) -> str:
        """The router's Unix-socket endpoint, reachable from the host namespace."""
        return f"unixsock-stream/{self.sockdir / 'router.sock'}"

    def base_prefix(self) -> list[str]:
        return ["ip", "netns", "exec", self.base]

    def add_host(self, name: str) -> Host:
        i = len(self.hosts) + 1
        ns = f"{self.tag}-{name}"
        self._add_ns(ns)
        # Interface names are at most 15 characters; they are unique per namespace, not globally.
        base_dev, host_dev = f"cvb{i}", f"cvh{i}"
        _check(
            *("ip", "link", "add", base_dev, "netns", self.base, "type", "veth"),
            *("peer", "name", host_dev, "netns", ns),
        )
        base_addr, addr = f"10.231.{i}.1", f"10.231.{i}.2"
        _check("ip", "-n", self.base, "addr", "add", f"{base_addr}/24", "dev", base_dev)
        _check("ip", "-n", ns, "addr", "add", f"{addr}/24", "dev", host_dev)
        _check("ip", "-n", self.base, "link", "set", base_dev, "up")
        _check("ip", "-n", ns, "link", "set", host_dev, "up")
        host = Host(name, ns, host_dev, addr, base_addr)
        self.hosts[name] = host
        return host

    def close(self) -> None:
        """Delete every namespace of the lab (their links and rules go with them). Processes the
        test started inside should be gone already; any left are killed first, by pid, since they
        can only be this lab's."""
        for ns in reversed(self.namespaces):
            pids = _run("ip", "netns", "pids", ns).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), 9)
            _run("ip", "netns", "del", ns)
        self.namespaces.clear()
        shutil.rmtree(self.sockdir, ignore_errors=True)
