"""What a flood of made-up robot ids costs a ``convoy ground ui`` station, on loopback: its RSS
before and after, and the size of a new page's first snapshot.

    .venv/bin/python benchmarks/bench_strangers.py                    # 100,000 ids, 20 s
    .venv/bin/python benchmarks/bench_strangers.py --ids 3000 --seconds 10

The flood is tests/integration/hostile_peer.py's ``flood-ids`` (raw zenoh and msgpack): a
``leader`` status for every id and a path for one in ten, round and round as fast as it can. A
real leader's token and status are there beside it (a second peer holding ``@alive/leader/L``
and publishing L's status at 2 Hz), so the figures also say whether L kept its row.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PEER = ROOT / "tests" / "integration" / "hostile_peer.py"

from convoy.protocol import keys  # noqa: E402
from convoy.protocol.config import ZenohConfig, free_port  # noqa: E402
from convoy.protocol.messages import Status  # noqa: E402
from convoy.protocol.zenoh_bus import open_bus  # noqa: E402


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


async def first_snapshot(url: str) -> tuple[int, dict[str, object]]:
    import aiohttp

    async with aiohttp.ClientSession() as s, s.ws_connect(url, max_msg_size=0) as ws:
        while True:
            msg = await asyncio.wait_for(ws.receive(), 30)
            data = json.loads(msg.data)
            if "robots" in data:
                return len(msg.data.encode()), data


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--ids", type=int, default=100_000)
    p.add_argument("--seconds", type=float, default=20.0)
    a = p.parse_args()
    fleet = f"bst{os.getpid()}"
    zport, hport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    log = Path(tempfile.mkdtemp()) / "ground.log"
    with open(log, "wb") as fh:
        station = subprocess.Popen(
            [sys.executable, "-m", "convoy.agents.cli", "ground", "ui", "--fleet", fleet,
             "--listen", endpoint, "--http", f"127.0.0.1:{hport}"],
            cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
    flood: subprocess.Popen[bytes] | None = None
    try:
        give_up = time.monotonic() + 60
        while not re.search(r"^convoy ui: ", log.read_text(errors="replace"), re.M):
            if time.monotonic() > give_up or station.poll() is not None:
                raise SystemExit(f"the station did not start:\n{log.read_text()[-2000:]}")
            time.sleep(0.2)  # polling for the station's start line
        cfg = ZenohConfig(mode="peer", connect=(endpoint,), listen=("tcp/127.0.0.1:0",))
        with open_bus(cfg, source="L") as leader:
            token = leader.declare_token(keys.alive_key(fleet, "leader", "L"))
            status_key = keys.status_key(fleet, "L")

            def heartbeat_for(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    leader.publish(status_key, Status(role="leader", state="tracking"))
                    time.sleep(0.5)  # the agent's status period

            heartbeat_for(2.0)
            before = rss_mib(station.pid)
            size0, _ = asyncio.run(first_snapshot(f"http://127.0.0.1:{hport}/ws"))
            flood = subprocess.Popen(
                [sys.executable, str(PEER), "flood-ids", "--connect", endpoint, "--fleet", fleet,
                 "--ids", str(a.ids), "--duration", str(a.seconds)],
                stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, start_new_session=True,
            )  # fmt: skip
            heartbeat_for(a.seconds)
            after = rss_mib(station.pid)
            size1, snap = asyncio.run(first_snapshot(f"http://127.0.0.1:{hport}/ws"))
            rows = snap["robots"]
            assert isinstance(rows, list)
            shown = {r["id"]: r["state"] for r in rows}
            token.close()
        print(f"made-up ids: {a.ids} for {a.seconds:g} s")
        print(f"station RSS: {before:.0f} MiB before, {after:.0f} MiB after")
        print(f"a new page's first snapshot: {size0} B before, {size1} B after")
        print(f"rows in it: {len(rows)}; L shown as {shown.get('L', '(no row)')}")
    finally:
        for proc in (flood, station):
            if proc is not None and proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(10)
                except subprocess.TimeoutExpired:
                    os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait()


if __name__ == "__main__":
    main()
