"""The one way orchestrators stop their children: SIGTERM, a grace, then SIGKILL of the group."""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

from convoy.agents.runtime.processes import spawn_logged, stop_groups, tail

# Ignores SIGTERM and leaves a grandchild in its group: only the SIGKILL of the group ends both.
STUBBORN = """
import os, signal, subprocess, sys, time
signal.signal(signal.SIGTERM, signal.SIG_IGN)
kid = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
print(kid.pid, flush=True)
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie still answers kill(0); its state in /proc says it is gone.
    with open(f"/proc/{pid}/stat") as fh:
        return fh.read().split(")")[-1].split()[0] != "Z"


def test_stop_groups_kills_a_child_that_ignores_sigterm_and_its_forks(tmp_path: Path) -> None:
    log = tmp_path / "stubborn.log"
    proc = spawn_logged([sys.executable, "-c", STUBBORN], log)
    give_up = time.monotonic() + 20
    while not tail(log).strip():
        assert proc.poll() is None and time.monotonic() < give_up, tail(log)
        time.sleep(0.02)  # polling interval of a condition wait
    grandchild = int(tail(log).split()[0])
    assert os.getpgid(proc.pid) == proc.pid != os.getpgid(0)  # its own session
    started = time.monotonic()
    stop_groups([[proc]], grace=0.3)
    assert proc.returncode == -9  # SIGTERM was ignored, SIGKILL ended it
    assert time.monotonic() - started < 10
    give_up = time.monotonic() + 10
    while _alive(grandchild):
        assert time.monotonic() < give_up, "the grandchild survived the group kill"
        time.sleep(0.02)  # polling interval of a condition wait


def test_stop_groups_lets_children_that_obey_sigterm_end_on_it(tmp_path: Path) -> None:
    first = spawn_logged([sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "a")
    second = spawn_logged([sys.executable, "-c", "import time; time.sleep(60)"], tmp_path / "b")
    stop_groups([[first], [second]], grace=5.0)
    # Each ended on SIGTERM within the grace: the SIGKILL after it found nothing to kill.
    assert first.returncode == -15 and second.returncode == -15
