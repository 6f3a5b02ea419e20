"""Times every cyclic garbage collection of each convoy process started with this directory on
``PYTHONPATH``, and writes one JSON file per process into ``$CONVOY_GC_LOG`` at its exit::

    mkdir -p /tmp/gc && CONVOY_GC_LOG=/tmp/gc PYTHONPATH=benchmarks/gcwatch \\
        .venv/bin/python benchmarks/station_ingest.py --robots 50 --duration 20
    .venv/bin/python benchmarks/gcwatch/summary.py /tmp/gc

A measuring aid only (nothing in convoy imports it): a full collection walks every tracked object,
so a process that keeps many of them pauses longer and longer as it runs.
"""

from __future__ import annotations

import atexit
import gc
import json
import os
import sys
import time

_LOG = os.environ.get("CONVOY_GC_LOG")
_started = [0.0]
_runs: list[tuple[int, float, float]] = []  # (generation, wall time at its start, seconds)


def _on_gc(phase: str, info: dict[str, int]) -> None:
    if phase == "start":
        _started[0] = time.perf_counter()
    else:
        now = time.perf_counter()
        _runs.append((info["generation"], time.time() - (now - _started[0]), now - _started[0]))


def _write() -> None:
    argv = sys.argv[1:4] if sys.argv and sys.argv[0].endswith("__main__.py") else sys.argv[:3]
    path = os.path.join(str(_LOG), f"gc.{os.getpid()}.json")
    with open(path, "w") as fh:
        json.dump({"pid": os.getpid(), "argv": argv, "runs": _runs}, fh)


if _LOG:
    gc.callbacks.append(_on_gc)
    atexit.register(_write)
