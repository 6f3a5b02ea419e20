"""Fixtures for real-zenoh tests: a bus on a free loopback port, and echo peer processes that are
always killed (their whole process group) when the test ends, by the suite's ``processes``."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.zenoh_bus import ZenohBus, open_bus
from helpers import Processes

PEER_SCRIPT = Path(__file__).with_name("wire_peer.py")


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def bus(port: int) -> Iterator[ZenohBus]:
    with open_bus(loopback_peer(port), "tester") as b:
        yield b


@pytest.fixture
def spawn(processes: Processes) -> Callable[..., subprocess.Popen[bytes]]:
    """Start an echo peer with these arguments; the ``processes`` fixture stops it."""

    def spawn(*args: str) -> subprocess.Popen[bytes]:
        name = f"peer{len(processes.started)}"
        return processes.spawn_argv(name, [sys.executable, str(PEER_SCRIPT), *args])

    return spawn
