"""The agents' and ground station's command lines against a running convoy, and their refusals."""

from __future__ import annotations

import json
import time
from collections.abc import Iterator

import pytest
import zenoh
from agent_helpers import Procs, Watcher, all_tracking, run_convoy, start_convoy
from convoy.protocol import keys
from convoy.protocol.config import free_port, loopback_peer
from convoy.protocol.zenoh_bus import to_zenoh_config

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def convoy(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Watcher]:
    procs = Procs(tmp_path_factory.mktemp("cli"))
    watcher = Watcher("cli")
    try:
        start_convoy(procs, watcher, 2)
        watcher.wait(lambda: all_tracking(watcher, ["L", "F1", "F2"]), 30.0, "all tracking")
        yield watcher
    finally:
        procs.close()
        watcher.close()


def _ground(w: Watcher, *args: str, timeout: float = 30.0) -> tuple[int, str, str]:
    res = run_convoy(
        "ground", args[0], "--fleet", w.fleet, *w.connect_args(), *args[1:], timeout=timeout
    )
    return res.returncode, res.stdout, res.stderr


def test_ground_status_lists_live_robots_roles_and_followed(convoy: Watcher) -> None:
    code, out, err = _ground(convoy, "status", "--wait", "1.5")
    assert code == 0, err
    rows = {line.split()[0]: line.split() for line in out.splitlines()[1:] if line.strip()}
    # id role alive state age follows ...
    assert rows["L"][1:4] == ["leader", "yes", "tracking"] and rows["L"][5] == "-"
    assert rows["F1"][1:4] == ["follower", "yes", "tracking"] and rows["F1"][5] == "L"
    assert rows["F2"][1:4] == ["follower", "yes", "tracking"] and rows["F2"][5] == "F1"
    assert rows["sim"][1] == "sim"
    assert all(float(r[4].rstrip("s")) < 2.0 for r in rows.values())  # ages of fresh rows


def test_ground_status_and_watch_json(convoy: Watcher) -> None:
    code, out, err = _ground(convoy, "status", "--wait", "1.5", "--json")
    assert code == 0, err
    rows = {r["id"]: r for r in json.loads(out)}
    assert rows["L"]["state"] == "tracking" and rows["L"]["alive"] is True
    assert 0.0 <= rows["F1"]["age_s"] < 2.0 and rows["F1"]["follows"] == "L"
    code, out, err = _ground(convoy, "watch", "--duration", "1.2", "--period", "0.5", "--json")
    assert code == 0, err
    frames = [json.loads(line) for line in out.splitlines() if line.strip()]
    assert frames and all({"robots", "poses", "time"} <= set(f) for f in frames)
    assert "L" in frames[-1]["poses"]


def test_ground_watch_prints_robot_poses(convoy: Watcher) -> None:
    code, out, err = _ground(convoy, "watch", "--duration", "2", "--period", "0.5")
    assert code == 0, err
    poses = [line.split() for line in out.splitlines() if line.startswith("  ") and " x " in line]
    seen = {p[0] for p in poses}
    assert {"L", "F1", "F2"} <= seen, out
    xs = [float(p[2]) for p in poses if p[0] == "L"]
    assert all(abs(x) < 3.0 for x in xs)


#: docs/wire.md section 3: why a receiver drops a payload.
WIRE_REASONS = ("size", "msgpack", "schema", "version", "type", "missing", "extra", "range",
                "nonfinite", "length", "choice", "unexpected", "invalid")  # fmt: skip


def test_malformed_encoder_payload_counted_and_agent_keeps_running(convoy: Watcher) -> None:
    w = convoy
    key = keys.encoder_key(w.fleet, "F2")
    with zenoh.open(to_zenoh_config(loopback_peer(None, [w.port]))) as raw:
        pub = raw.declare_publisher(key)
        raw_pub: object = pub
        deadline = time.monotonic() + 10.0
        while not raw_pub.matching_status.matching:  # type: ignore[attr-defined]
            assert time.monotonic() < deadline, "raw publisher never matched F2's subscriber"
            time.sleep(0.02)
        for payload in (b"\xc1not msgpack", b"\x93\x01\x02", b"\x00" * 16):
            pub.put(payload)

        def counted() -> bool:
            s = w.status.get("F2")
            if not s:
                return False
            rej = dict(s[-1].message.rejected)
            # the wire's refusals only: a loaded loop's superseded feedback is no malformed one
            return sum(rej.get(why, 0) for why in WIRE_REASONS) >= 3

        w.wait(counted, 10.0, "F2 to count the malformed payloads")
        pub.undeclare()  # type: ignore[no-untyped-call]
    rej = dict(w.status["F2"][-1].message.rejected)
    assert rej.get("msgpack", 0) >= 1, rej
    # Still running and driving its robot on the valid feedback that keeps coming.
    since = time.time_ns()
    w.wait(lambda: w.moving("F2", since) and w.state("F2") == "tracking", 5.0, "F2 tracking")


def test_ground_path_refused_when_no_leader_alive() -> None:
    port = free_port()
    res = run_convoy(
        "ground", "path", "--fleet", "nobody", "--listen", f"tcp/127.0.0.1:{port}",
        "--wait", "1", timeout=30,
    )  # fmt: skip
    assert res.returncode == 2
    assert "no leader 'L' alive in fleet 'nobody'" in res.stderr


def test_ground_path_infeasible_refused_before_connecting() -> None:
    # A client of a router that does not exist cannot even open a session: a refusal that names
    # the limit proves the path was checked first.
    port = free_port()
    t0 = time.monotonic()
    res = run_convoy(
        "ground", "path", "--mode", "client", "--connect", f"tcp/127.0.0.1:{port}",
        "--shape", "circle", "--size", "0.05", "--speed", "0.5", timeout=30,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    assert "cannot open a zenoh session" not in res.stderr
    assert "convoy ground: error:" in res.stderr
    assert any(w in res.stderr.lower() for w in ("wheel", "limit", "infeasible", "speed")), (
        res.stderr
    )
    assert time.monotonic() - t0 < 15


@pytest.mark.parametrize(
    ("args", "flag"),
    [
        (["follower", "--id", "F1"], "--follow"),
        (["leader", "--id", "L", "--start", "1,2"], "--start"),
        (["leader", "--id", "a b"], "--id"),
        (["leader", "--id", "L", "--ttl", "-1"], "--ttl"),
        (["leader", "--id", "L", "--duration", "nan"], "--duration"),
        (["follower", "--id", "F1", "--follow", "L/x"], "--follow"),
        (["follower", "--id", "F1", "--follow", "L", "--gap", "0"], "--gap"),
        (["sim", "--robot", "a b"], "--robot"),
        (["sim", "--robot", "L@1,2"], "--robot"),
        (["sim"], "--robot"),
        (["sim", "--robot", "L", "--dt", "0"], "--dt"),
        (["sim", "--robot", "L", "--every-ticks", "-3"], "--every-ticks"),
        (["demo", "--followers", "x"], "--followers"),
        (["ground", "path", "--size", "-1"], "--size"),
    ],
)
def test_bad_agent_args_exit_2_naming_the_flag(args: list[str], flag: str) -> None:
    # A client of nothing: had the agent got as far as opening a session it would say so instead.
    res = run_convoy(*args, "--mode", "client", "--connect", "tcp/127.0.0.1:9", timeout=30)
    assert res.returncode == 2, (args, res.stderr)
    assert flag in res.stderr, (args, res.stderr)
    assert "zenoh session" not in res.stderr
