"""The ground station's Rerun recording and ``convoy report``, from a real multi-process demo."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import Processes, run_grouped

pytestmark = pytest.mark.integration

rerun = pytest.importorskip("rerun")
matplotlib = pytest.importorskip("matplotlib")

DURATION = 4.0
STEPS = int(DURATION / 0.02)  # steps 0..N-1: no feedback after the last step, as in convoy track


def _convoy(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "convoy.agents.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("dash")
    rrd, report = d / "run.rrd", d / "run.json"
    res = _convoy(
        "demo", "--lockstep", "--followers", "2", "--duration", str(DURATION),
        "--rrd", str(rrd), "--report", str(report), "--quiet", "--log-dir", str(d / "logs"),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr + res.stdout
    return {"rrd": rrd, "report": report, "dir": d}


def _entities(path: Path) -> dict[str, list[Any]]:
    from rerun.chunk import RrdReader

    raw: Any = RrdReader(str(path)).store
    store = raw() if callable(raw) else raw
    from convoy.agents.tools.report import _chunks

    out: dict[str, list[Any]] = {}
    for chunk in _chunks(store):
        out.setdefault(str(chunk.entity_path), []).append(chunk)
    return out


def _rows(chunks: list[Any], suffix: str) -> list[Any]:
    rows: list[Any] = []
    for c in chunks:
        batch = c.to_record_batch()
        names = batch.schema.names
        col = next((n for n in names if n.endswith(suffix)), None)
        if col is not None:
            rows.extend(batch.column(names.index(col)).to_pylist())
    return rows


def test_recording_reads_back_with_expected_entities(demo_run: dict[str, Path]) -> None:
    ents = _entities(demo_run["rrd"])
    for rid in ("L", "F1", "F2"):
        for part in ("trail", "body", "heading", "estimate"):
            assert f"/world/robots/{rid}/{part}" in ents, sorted(ents)
    assert "/world/reference/L" in ents
    for fid in ("F1", "F2"):
        for series in ("dx", "dy", "dtheta"):
            assert f"/paper/{series}/{fid}" in ents
    assert "/errors/L/position" in ents
    assert "/log" in ents
    assert "/run/layout" in ents and "/run/report" in ents


def test_series_have_one_sample_per_step(demo_run: dict[str, Path]) -> None:
    ents = _entities(demo_run["rrd"])
    for fid in ("F1", "F2"):
        values = _rows(ents[f"/paper/dx/{fid}"], ":scalars")
        assert len(values) == STEPS
    trail = _rows(ents["/world/robots/L/trail"], ":positions")
    assert len(trail) == STEPS
    # The map is y-up: the world entity flips y.
    scale = _rows(ents["/world"], ":scale")
    assert scale and list(scale[0][0]) == [1.0, -1.0, 1.0]


def test_recording_is_valid_for_rerun_itself(demo_run: dict[str, Path]) -> None:
    exe = Path(sys.executable).with_name("rerun")
    # The rerun command is a wrapper around a native binary: a timeout stops the whole group.
    res = run_grouped([str(exe), "rrd", "verify", str(demo_run["rrd"])], timeout=120)
    assert res.returncode == 0, res.stderr


def _map_colours(png: Path) -> tuple[float, int, int]:
    import matplotlib.image as mpimg

    img = np.asarray(mpimg.imread(str(png)))[..., :3]
    red = int(np.sum((img[..., 0] > 0.8) & (img[..., 1] < 0.3) & (img[..., 2] < 0.3)))
    blue = int(np.sum((img[..., 2] > 0.7) & (img[..., 0] < 0.4)))
    return float(img.std()), red, blue


@pytest.mark.parametrize("source", ["report", "rrd"])
def test_report_writes_figures_that_show_the_trails(demo_run: dict[str, Path], source: str) -> None:
    out = demo_run["dir"] / f"figs-{source}"
    res = _convoy("report", str(demo_run[source]), "-o", str(out))
    assert res.returncode == 0, res.stderr
    for name in ("map.png", "error_x.png", "error_y.png", "error_theta.png"):
        spread, _, _ = _map_colours(out / name)
        assert spread > 0.02, f"{name} looks blank"
    _, red, blue = _map_colours(out / "map.png")
    assert red > 200, "no leader trail (red) on the map"
    assert blue > 200, "no follower trail (blue) on the map"
    table = (out / "metrics.md").read_text()
    assert "| L | leader |" in table and "| F1 | follower | L |" in table
    report = json.loads(demo_run["report"].read_text())
    rms = report["robots"]["L"]["rms_position_m"]
    assert f"{1000 * rms:.1f}" in table


def _without_rerun(*args: str) -> subprocess.CompletedProcess[str]:
    code = (
        "import sys; sys.modules['rerun'] = None; "
        "from convoy.agents.cli.main import main; sys.exit(main(sys.argv[1:]))"
    )
    return subprocess.run(
        [sys.executable, "-c", code, *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_without_rerun_the_station_runs_and_recording_says_it_needs_viz(tmp_path: Path) -> None:
    ok = _without_rerun("ground", "run", "--duration", "0.5", "--listen", "tcp/127.0.0.1:0")
    assert ok.returncode == 0, ok.stderr
    refused = _without_rerun(
        "ground", "record", str(tmp_path / "x.rrd"), "--duration", "0.5",
        "--listen", "tcp/127.0.0.1:0",
    )  # fmt: skip
    assert refused.returncode == 2
    assert "viz" in refused.stderr and "Rerun" in refused.stderr
    assert not (tmp_path / "x.rrd").exists()
    demo = _without_rerun("demo", "--rrd", str(tmp_path / "y.rrd"), "--duration", "1")
    assert demo.returncode == 2 and "viz" in demo.stderr


def _listeners(port: int) -> set[str]:
    """Local addresses (hex, as in /proc/net/tcp) listening on ``port``."""
    out: set[str] = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            addr, hexport = parts[1].rsplit(":", 1)
            if int(hexport, 16) == port and parts[3] == "0A":  # 0A = LISTEN
                out.add(addr)
    return out


def test_view_serves_a_viewer_on_loopback_only_and_does_not_block(processes: Processes) -> None:
    import signal
    import socket
    import time

    from convoy.protocol.config import free_port

    port = free_port()
    proc = processes.spawn(
        "view", "ground", "view",
        "--serve", f"127.0.0.1:{port}",
        "--duration", "30", "--listen", "tcp/127.0.0.1:0",
    )  # fmt: skip
    give_up = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            assert proc.poll() is None, processes.log("view")
            assert time.monotonic() < give_up, "the Rerun server never listened"
            time.sleep(0.05)  # polling interval while the server starts
    assert _listeners(port) == {"0100007F"}, "the viewer server must bind loopback only"
    processes.signal("view", signal.SIGTERM)
    assert proc.wait(timeout=20) == 0
