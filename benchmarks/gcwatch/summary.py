"""Per process, the cyclic collections ``sitecustomize.py`` timed: count, total and longest per
generation, and when each full (generation 2) collection came, in s from the process's first.

    .venv/bin/python benchmarks/gcwatch/summary.py /tmp/gc
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def summary(folder: Path) -> str:
    lines = []
    for path in sorted(folder.glob("gc.*.json")):
        rec = json.loads(path.read_text())
        runs = rec["runs"]
        if not runs:
            continue
        t0 = runs[0][1]
        lines.append(f"{rec['pid']} {' '.join(rec['argv'])}")
        for gen in (0, 1, 2):
            ms = [1e3 * r[2] for r in runs if r[0] == gen]
            if ms:
                lines.append(
                    f"  gen{gen}: {len(ms)} runs, {sum(ms):.1f} ms in all, max {max(ms):.1f} ms"
                )
        full = [f"{r[1] - t0:.1f} s: {1e3 * r[2]:.1f} ms" for r in runs if r[0] == 2]
        if full:
            lines.append("  full collections at " + ", ".join(full))
    return "\n".join(lines)


if __name__ == "__main__":
    print(summary(Path(sys.argv[1] if len(sys.argv) > 1 else ".")))
