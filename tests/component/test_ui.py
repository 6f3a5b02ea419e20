"""The web page's server without a browser: who may command (token, Origin, Host, JSON), the
form's validation, and the live state the page is sent (trails, tracking error, leader minus
follower), on the in-memory bus."""

from __future__ import annotations

import math

import pytest

pytest.importorskip("aiohttp", reason="the ui extra")
from aiohttp.test_utils import make_mocked_request
from convoy.agents.nodes.ui import UiOptions, UiServer, is_loopback, parse_http, path_from_form
from convoy.agents.runtime.station import GroundStation
from convoy.protocol import keys
from convoy.protocol.bus import QoS
from convoy.protocol.errors import ConfigError, InfeasibleError
from convoy.protocol.memory import MemoryNetwork
from convoy.protocol.messages import Pose, Status
from convoy.protocol.robot import RobotSpec

SPEC = RobotSpec()


def server(http: str, require_token: bool = False) -> tuple[UiServer, MemoryNetwork]:
    net = MemoryNetwork()
    st = GroundStation(net.bus("ground"), "lab", spec=SPEC)
    return UiServer(st, UiOptions(http=http, require_token=require_token, leader="L")), net


def test_http_addresses_and_loopback() -> None:
    assert parse_http("127.0.0.1:8080") == ("127.0.0.1", 8080)
    assert parse_http("[::1]:0") == ("::1", 0)
    for bad in ("8080", "host:", ":80", "h:99999", "h:x"):
        with pytest.raises(ConfigError, match="--http"):
            parse_http(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.5")


def test_a_token_is_required_off_loopback_or_when_asked() -> None:
    assert server("127.0.0.1:8080")[0].token is None
    assert server("127.0.0.1:8080", require_token=True)[0].token
    assert server("0.0.0.0:8080")[0].token
    assert server("10.1.2.3:8080")[0].token


def _req(method: str, path: str, **headers: str) -> object:
    return make_mocked_request(method, path, headers=headers)


JSON = {"Content-Type": "application/json"}


def test_who_may_command_on_loopback() -> None:
    ui, _ = server("127.0.0.1:8080")
    ok = {"Host": "127.0.0.1:8080", **JSON}
    assert ui._refusal(_req("POST", "/api/estop", **ok)) is None
    assert ui._refusal(_req("POST", "/api/estop", **ok, Origin="http://127.0.0.1:8080")) is None
    assert ui._refusal(_req("GET", "/", Host="localhost:8080")) is None
    refused = [
        _req("POST", "/api/estop", **ok, Origin="http://evil.example"),
        _req("POST", "/api/path", **ok, Origin="https://127.0.0.1:8080"),
        _req("POST", "/api/estop", **{**ok, "Host": "evil.example:8080"}),  # DNS rebinding
        _req("GET", "/ws", Host="evil.example:8080"),
        _req("POST", "/api/estop", Host="127.0.0.1:8080", **{"Content-Type": "text/plain"}),
    ]
    for r in refused:
        assert ui._refusal(r) is not None


def test_with_a_token_every_command_and_the_state_stream_need_it() -> None:
    ui, _ = server("127.0.0.1:8080", require_token=True)
    tok = ui.token
    assert tok
    ok = {"Host": "127.0.0.1:8080", **JSON}
    assert "token" in (ui._refusal(_req("POST", "/api/estop", **ok)) or "")
    assert ui._refusal(_req("POST", "/api/estop", **ok, **{"X-Convoy-Token": tok + "x"}))
    assert ui._refusal(_req("POST", "/api/estop", **ok, **{"X-Convoy-Token": tok})) is None
    assert ui._refusal(_req("GET", "/ws", Host="127.0.0.1:8080"))
    assert ui._refusal(_req("GET", f"/ws?token={tok}", Host="127.0.0.1:8080")) is None
    # The page itself (no state, no command) loads without it; its script reads the URL's token.
    assert ui._refusal(_req("GET", "/", Host="127.0.0.1:8080")) is None


def test_the_form_is_validated_and_an_infeasible_path_names_its_limit() -> None:
    p = path_from_form({"shape": "circle", "size": 0.5, "speed": 0.2, "repetitions": 2}, SPEC)
    assert (p.shape, p.size, p.repetitions, p.controller) == ("circle", 0.5, 2, None)
    wp = path_from_form(
        {"shape": "waypoints", "speed": 0.2, "points": [[0, 0.5], [0.5, 0.5]], "controller": "goto",
         "start": [0.0, 0.0, math.pi / 2]},
        SPEC,
    )  # fmt: skip
    assert wp.points == ((0.0, 0.5), (0.5, 0.5)) and wp.controller == "goto"
    with pytest.raises(InfeasibleError, match=r"0\.5 m/s"):
        path_from_form({"shape": "circle", "size": 0.5, "speed": 0.9}, SPEC)
    for bad, what in [
        ({"shape": "spiral"}, "shape"),
        ({"shape": "circle", "controller": "mpc"}, "controller"),
        ({"shape": "circle", "repetitions": 0}, "repetitions"),
        ({"shape": "circle", "speed": "fast"}, "speed"),
        ({"shape": "circle", "size": math.inf}, "size"),
        ({"shape": "waypoints", "points": [[0, "a"]]}, "points"),
        ({"shape": "waypoints", "points": [[0, 1]]}, "at least 2"),
        ({"shape": "circle", "start": [0, 0]}, "start"),
        ([1, 2], "JSON object"),
    ]:
        with pytest.raises(ConfigError, match=what):
            path_from_form(bad, SPEC)  # type: ignore[arg-type]


def test_live_state_trails_errors_and_leader_minus_follower() -> None:
    ui, net = server("127.0.0.1:8080")
    agent = net.bus("agent")
    _tokens = [
        agent.declare_token(keys.alive_key("lab", r, i))
        for i, r in (("L", "leader"), ("F1", "follower"))
    ]
    for rid, role, follows in (("L", "leader", None), ("F1", "follower", "L")):
        agent.publish(
            keys.status_key("lab", rid),
            Status(role=role, state="tracking", follows=follows),
            QoS.COMMAND,
        )
    ui.station.poll()  # the statuses say who follows whom
    for k in range(30):  # 50 Hz for 0.6 s: kept every 0.1 s
        t = 0.02 * k
        agent.publish(keys.ref_key("lab", "L"), Pose(x=0.0, y=0.2 * t, theta=1.0, step=k))
        agent.publish(
            keys.pose_key("lab", "L"), Pose(x=0.01, y=0.2 * t, theta=1.0, robot_time=t, step=k)
        )
        agent.publish(
            keys.pose_key("lab", "F1"),
            Pose(x=0.0, y=0.2 * t - 0.3, theta=0.9, robot_time=t, step=k),
        )
    ui.station.poll()
    ui.state.refresh_table()  # rate-limited to 5 Hz on its own
    cursor: dict[str, int] = {}
    snap, _ = ui.state.snapshot(cursor, -1)
    lead, fol = snap["series"]["L"], snap["series"]["F1"]
    assert [round(r[0], 2) for r in lead["pose"]] == [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    assert all(e == pytest.approx(0.01) for _, e in lead["err"])  # |pose - ref| of the same step
    dx, dy, dth = fol["diff"][-1][1:]
    assert (dx, dy, dth) == (pytest.approx(0.01), pytest.approx(0.3), pytest.approx(0.1))
    assert {r["id"]: r["state"] for r in snap["robots"]}.keys() >= {"L", "F1"}
    again, _ = ui.state.snapshot(cursor, 0)
    assert again["series"] == {}  # nothing new since the cursor


def test_the_measured_spacing_is_in_the_snapshot_beside_the_desired() -> None:
    from convoy.agents.nodes.ui import spacing_of

    ui, net = server("127.0.0.1:8080")
    agent = net.bus("agent")
    _tokens = [
        agent.declare_token(keys.alive_key("lab", role, rid))
        for rid, role in (("L", "leader"), ("F1", "follower"), ("F2", "follower"))
    ]
    detail = "spacing 0.297 m (desired 0.300); relative camera: fused; fused 12/14, rejected 2"
    agent.publish(keys.status_key("lab", "L"), Status(role="leader", state="tracking"), QoS.COMMAND)
    agent.publish(
        keys.status_key("lab", "F1"),
        Status(role="follower", state="tracking", follows="L", detail=detail),
        QoS.COMMAND,
    )
    agent.publish(
        keys.status_key("lab", "F2"),
        Status(role="follower", state="tracking", follows="F1", detail="predecessor stale"),
        QoS.COMMAND,
    )
    ui.station.poll()
    ui.state.refresh_table()
    snap, _ = ui.state.snapshot({}, -1)
    rows = {r["id"]: r for r in snap["robots"]}
    assert (rows["F1"]["spacing_m"], rows["F1"]["desired_spacing_m"]) == (0.297, 0.3)
    for rid in ("L", "F2"):  # no sensor, no spacing: the page shows "-"
        assert rows[rid]["spacing_m"] is None and rows[rid]["desired_spacing_m"] is None
    assert spacing_of("spacing -0.010 m (desired 0.450); x") == (-0.01, 0.45)
    assert spacing_of("relative camera silent") is None
