"""Fixtures for real-zenoh tests: a bus on a free loopback port, and echo peer processes that are
always killed (their whole process group) when the test ends."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.zenoh_bus import ZenohBus, open_bus

PEER_SCRIPT = Path(__file__).with_name("wire_peer.py")


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture
def bus(port: int) -> Iterator[ZenohBus]:
    with open_bus(loopback_peer(port), "tester") as b:
        yield b


@pytest.fixture
def spawn(tmp_path: Path) -> Iterator[Callable[..., subprocess.Popen[bytes]]]:
    procs: list[subprocess.Popen[bytes]] = []

    def spawn(*args: str) -> subprocess.Popen[bytes]:
        log = (tmp_path / f"peer{len(procs)}.log").open("wb")
        proc = subprocess.Popen(
            [sys.executable, str(PEER_SCRIPT), *args],
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # own process group, killed as a whole below
        )
        log.close()
        procs.append(proc)
        return proc

    try:
        yield spawn
    finally:
        for proc in procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
