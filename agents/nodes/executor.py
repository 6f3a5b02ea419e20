"""Executors: what drives robot agents, so an agent only says what one pass of it does.

An agent (any :class:`Node`) is started, spun once per pass and shut down; the executor decides
when a pass happens and which agents it spins, as an rclpy executor does for its nodes:

* :class:`SessionExecutor` (``convoy leader``, ``convoy follower``): the agents on one session of
  their own, every one spun on each wake-up of the session (data arrived) and at least every
  :data:`IDLE_S` for the wall-clock supervision.
* :class:`~convoy.agents.nodes.multi_agent.HostExecutor` (``convoy agents``): many agents on one
  shared session, beside the shared bus whose routing says which agents a pass spins.
"""

from __future__ import annotations

import threading
import time
from abc import ABC, abstractmethod
from typing import Protocol

from convoy.protocol.bus import Bus

__all__ = ["IDLE_S", "Executor", "Node", "SessionExecutor"]

#: A lone agent's loop passes at least this often (s), whether or not anything arrived.
IDLE_S = 0.1


class Node(Protocol):
    """What an executor drives."""

    def start(self) -> None:
        """Say it is up, before the first pass."""

    def spin_once(self) -> None:
        """One pass: take what arrived, act on it; never raises for one bad input."""

    def shutdown(self) -> None:
        """Leave safe, after the last pass."""


class Executor(ABC):
    """Spins its nodes until ``stop`` is set or a duration has passed."""

    def __init__(self, stop: threading.Event) -> None:
        self.stop = stop
        self.nodes: list[Node] = []

    def add(self, node: Node) -> None:
        self.nodes.append(node)

    def spin(self, duration: float | None = None) -> None:
        """Start every node, pass until stopped (or ``duration`` s), then shut every node down."""
        end = None if duration is None else time.monotonic() + duration
        for n in self.nodes:
            n.start()
        while not self.stop.is_set():
            if end is not None and time.monotonic() >= end:
                break
            self.spin_once()
        for n in self.nodes:
            n.shutdown()

    @abstractmethod
    def spin_once(self) -> None:
        """Wait for something to do (bounded), then spin the nodes due."""


class SessionExecutor(Executor):
    """Agents on a session of their own: all of them at each of its wake-ups."""

    def __init__(self, bus: Bus, stop: threading.Event) -> None:
        super().__init__(stop)
        self.bus = bus

    def spin_once(self) -> None:
        self.bus.wakeup.wait(IDLE_S)
        self.bus.wakeup.clear()
        for n in self.nodes:
            n.spin_once()
