"""Every ``convoy`` command refuses a bad value the same way: exit 2, one line naming the flag, no
traceback, and nothing opened (no connection reaches the endpoint it was told to use)."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from agent_helpers import run_convoy

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def listener() -> Iterator[socket.socket]:
    """A TCP port that counts connections: any session a command opened would connect to it."""
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(16)
    sock.setblocking(False)
    yield sock
    sock.close()


def _endpoint(sock: socket.socket) -> str:
    return f"tcp/127.0.0.1:{sock.getsockname()[1]}"


#: (argv with {ep} for the endpoint, the flag the message must name)
CASES: list[tuple[list[str], str]] = [
    (["track", "--speed", "-1"], "--speed"),
    (["track", "--noise-set", "slip_std"], "--noise-set"),
    (["track", "--robot-profile", "huge"], "--robot-profile"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--dt", "2"], "--dt"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--control-dt", "0.015"], "--control-dt"),
    (["sim", "--connect", "{ep}", "--robot", "A@1,2"], "--robot"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--noise", "loud"], "--noise"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--relative", "camera"], "--relative"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--robot", "B", "--relative", "lidar",
      "--sees", "A=C"], "--sees"),
    (["track", "--headway", "-1"], "--headway"),
    (["track", "--relative", "radar"], "--relative"),
    (["leader", "--connect", "{ep}", "--id", "a/b"], "--id"),
    (["leader", "--connect", "{ep}", "--id", "L", "--start", "1,2"], "--start"),
    (["follower", "--connect", "{ep}", "--id", "F", "--follow", "L", "--gap", "0"], "--gap"),
    (["agents", "--connect", "{ep}", "--robot", "L:F:abc"], "--robot"),
    (["ground", "path", "--connect", "{ep}", "--speed", "0"], "--speed"),
    (["ground", "run", "--connect", "{ep}", "--robot", "x:y:abc"], "--robot"),
    (["ground", "run", "--connect", "{ep}", "--robot", "x:x"], "--robot"),
    (["ground", "run", "--connect", "{ep}", "--robot", "L@1,2"], "--robot"),
    (["ground", "run", "--connect", "{ep}", "--max-unvouched", "-1"], "--max-unvouched"),
    (["ground", "ui", "--connect", "{ep}", "--max-unvouched", "10001"], "--max-unvouched"),
    (["ground", "view", "--connect", "{ep}", "--max-unvouched", "many"], "--max-unvouched"),
    (["sim", "--connect", "{ep}", "--robot", "A:B:0"], "--robot"),
    (["sim", "--connect", "{ep}", "--robot", "A:B:0.3:1"], "--robot"),
    (["agents", "--connect", "{ep}", "--robot", "L@1,2,x"], "--robot"),
    (["agents", "--connect", "{ep}", "--robot", "L", "--max-start-distance", "0"],
     "--max-start-distance"),
    (["agents", "--connect", "{ep}", "--robot", "L", "--path-build-timeout", "1e308"],
     "--path-build-timeout"),
    (["demo", "--followers", "999"], "--followers"),
    (["demo", "--duration", "nan"], "--duration"),
    (["serial", "--connect", "{ep}", "--robot", "L", "--port", "/dev/null", "--baud", "x"],
     "--baud"),
    (["router", "--listen", "nonsense"], "--listen"),
    (["ros2", "--connect", "{ep}", "--robot", "L", "--domain", "233"], "--domain"),
    (["ground", "ros2", "--connect", "{ep}", "--domain", "x"], "--domain"),
    (["leader", "--connect", "{ep}", "--id", "L", "--ttl", "1e308"], "--ttl"),
    (["leader", "--connect", "{ep}", "--id", "L", "--start", "1e308,0,90"], "--start"),
    (["leader", "--connect", "{ep}", "--id", "L", "--path-build-timeout", "1e308"],
     "--path-build-timeout"),
    (["follower", "--connect", "{ep}", "--id", "F", "--follow", "L", "--gap", "1e308"], "--gap"),
    (["follower", "--connect", "{ep}", "--id", "F1", "--follow", "F1"], "--follow"),
    (["agents", "--connect", "{ep}", "--robot", "L", "--ttl", "inf"], "--ttl"),
    (["agents", "--connect", "{ep}", "--robot", "L", "--robot", "F:L:1e308"], "--robot"),
    (["agents", "--connect", "{ep}", "--robot", "F1:F1:0.3"], "--robot"),
    (["sim", "--connect", "{ep}", "--robot", "A", "--dt", "1e-12", "--duration", "1"], "--dt"),
    (["leader", "--connect", "{ep}", "--id", "L", "-c", "/dev/zero"], "--config"),
    (["leader", "--connect", "{ep}", "--id", "L", "-c", "{big}"], "--config"),
    (["leader", "--connect", "{ep}", "--id", "L", "-c", "{deep}"], "--config"),
    (["leader", "--connect", "{ep}", "--id", "L", "--cfg", "a/b:" + "[" * 10_000], "--cfg"),
    (["report", "-o", "{tmp}", "/dev/zero"], "/dev/zero"),
    (["report", "-o", "{tmp}", "{deepjson}"], "nested too deeply"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "flag"), CASES, ids=[" ".join(a[:2]) + " " + f for a, f in CASES])
def test_bad_value_exits_2_naming_the_flag(
    listener: socket.socket, argv: list[str], flag: str, tmp_path: Path
) -> None:
    files = {
        "{deep}": "{a:" * 100_000 + "1" + "}" * 100_000,  # segfaulted zenoh's JSON5 parser
        "{big}": "{}" + " " * (2 << 20),
        "{deepjson}": "[" * 100_000 + "]" * 100_000,
    }
    subs = {"{ep}": _endpoint(listener), "{tmp}": str(tmp_path / "out")}
    for name, text in files.items():
        if any(name in a for a in argv):
            f = tmp_path / "file.json5"
            f.write_text(text)
            subs[name] = str(f)
    args = []
    for a in argv:
        for k, v in subs.items():
            a = a.replace(k, v)
        args.append(a)
    res = run_convoy(*args, timeout=60.0)
    err = res.stderr.strip()
    assert res.returncode == 2, (res.returncode, res.stdout, err)
    assert "Traceback" not in err and "Traceback" not in res.stdout
    lines = err.splitlines()
    assert lines and flag in lines[-1], err
    assert len([ln for ln in lines if ln.startswith("convoy") and "error" in ln]) == 1, err
    with pytest.raises(BlockingIOError):
        listener.accept()  # nobody connected: nothing was opened
