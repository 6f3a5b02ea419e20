"""deploy/secure/: mutual TLS and the fleet ACL, each exercised through a real ``convoy router``.

Certificates come from ``deploy/secure/gen-certs.sh`` into a temporary directory (needs the
``openssl`` command; the module is skipped, saying so, only when it is missing). The router is a
``convoy router -c <file> -l tls/127.0.0.1:<port>`` subprocess with the certificate paths given as
``--cfg`` overrides, exactly as a deployment would; clients are ``open_bus`` sessions in client
mode with ``deploy/secure/client-mtls.json5`` and their own certificate as overrides.

Negative checks never sleep: a denied message is published, then an allowed sentinel on the same
session with the same QoS (reliable, one priority, so the link keeps their order); once the
sentinel has arrived, the denied message would have arrived before it had the router forwarded it.
"""

from __future__ import annotations

import functools
import json
import shutil
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from convoy.protocol import keys
from convoy.protocol.bus import QoS, Subscription
from convoy.protocol.config import ZenohConfig, free_port
from convoy.protocol.errors import BusError
from convoy.protocol.messages import MESSAGE_TYPES, EStop, Pose, Status, WheelCommand
from convoy.protocol.messages import Path as PathMsg
from convoy.protocol.zenoh_bus import ZenohBus, open_bus
from helpers import Processes, wait_for

pytestmark = [
    pytest.mark.integration,
    pytest.mark.skipif(
        shutil.which("openssl") is None,
        reason="the openssl command is missing (apt-get install openssl): cannot make certificates",
    ),
]

ROOT = Path(__file__).resolve().parents[2]
SECURE = ROOT / "deploy" / "secure"
FLEET = "yard"  # the one fleet deploy/secure/router-acl.json5 serves
ALL_TYPES = tuple(MESSAGE_TYPES.values())
TLS = "transport/link/tls"


def _tls(certs: Path, name: str, side: str, ca: Path | None = None) -> tuple[tuple[str, str], ...]:
    return (
        (f"{TLS}/root_ca_certificate", json.dumps(str(ca or certs / "ca.pem"))),
        (f"{TLS}/{side}_certificate", json.dumps(str(certs / f"{name}.pem"))),
        (f"{TLS}/{side}_private_key", json.dumps(str(certs / f"{name}-key.pem"))),
    )


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("certs")
    subprocess.run(
        [str(SECURE / "gen-certs.sh"), str(out), "router", "ground", "robot-L", "robot-F1"],
        check=True,
        capture_output=True,
    )
    return out


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A second, unrelated CA with its own robot-L certificate (same CN, wrong issuer)."""
    out = tmp_path_factory.mktemp("other-ca")
    subprocess.run(
        [str(SECURE / "gen-certs.sh"), str(out), "robot-L"], check=True, capture_output=True
    )
    return out


class Router:
    def __init__(self, endpoint: str, certs: Path) -> None:
        self.endpoint = endpoint
        self.certs = certs

    def client_config(self, name: str | None, *, ca: Path | None = None) -> ZenohConfig:
        """A client of this router with certificate ``name`` (None: no certificate at all)."""
        if name is None:
            overrides: tuple[tuple[str, str], ...] = (
                (f"{TLS}/root_ca_certificate", json.dumps(str(self.certs / "ca.pem"))),
                (f"{TLS}/enable_mtls", "false"),
            )
        else:
            overrides = _tls(ca or self.certs, name, "connect", self.certs / "ca.pem")
        return ZenohConfig(
            mode="client",
            connect=(self.endpoint,),
            config_file=str(SECURE / "client-mtls.json5"),
            overrides=overrides,
        )

    def connect(self, name: str, source: str, timeout: float = 20.0) -> ZenohBus:
        """Open a client session, retrying while the router process is still starting."""
        give_up = time.monotonic() + timeout
        while True:
            try:
                return open_bus(self.client_config(name), source)
            except BusError:
                if time.monotonic() > give_up:
                    raise
                time.sleep(0.1)  # polling for the router's listener, not synchronising data


@pytest.fixture(scope="module")
def start_router(
    certs: Path, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Callable[[str], Router]]:
    procs = Processes(tmp_path_factory.mktemp("router"))

    def start(config_name: str) -> Router:
        endpoint = f"tls/127.0.0.1:{free_port()}"
        argv = ["router", "-c", str(SECURE / config_name), "-l", endpoint]
        for key, value in _tls(certs, "router", "listen"):
            argv += ["--cfg", f"{key}:{value}"]
        procs.spawn(f"router{len(procs.started)}", *argv)
        return Router(endpoint, certs)

    with procs:
        yield start


# --- mutual TLS ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mtls_router(start_router: Callable[[str], Router]) -> Router:
    return start_router("router-mtls.json5")


def test_mtls_client_with_fleet_certificate_exchanges_data(mtls_router: Router) -> None:
    key = keys.pose_key(FLEET, "L")
    with (
        mtls_router.connect("ground", "ground") as ground,
        mtls_router.connect("robot-L", "L") as robot,
    ):
        sub = ground.subscribe(key, Pose)

        def heard() -> bool:
            robot.publish(key, Pose(x=1.0, y=2.0, theta=0.5))
            return sub.latest() is not None

        wait_for(ground, heard, 10.0, "the robot's pose through the mTLS router")
        rec = sub.latest()
        assert rec is not None and rec.message.x == 1.0 and rec.message.header.source == "L"


def test_mtls_refuses_client_without_certificate(mtls_router: Router) -> None:
    with mtls_router.connect("ground", "ground"):  # the router is up and accepts fleet certs
        pass
    with pytest.raises(BusError, match="Unable to connect"):
        open_bus(mtls_router.client_config(None), "intruder")


def test_mtls_refuses_certificate_from_another_ca(mtls_router: Router, other_ca: Path) -> None:
    with mtls_router.connect("ground", "ground"):
        pass
    with pytest.raises(BusError, match="Unable to connect"):
        open_bus(mtls_router.client_config("robot-L", ca=other_ca), "intruder")


def test_deploy_client_config_is_a_client_over_tls() -> None:
    text = (SECURE / "client-mtls.json5").read_text()
    assert 'mode: "client"' in text and "enable_mtls: true" in text


# --- access control --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def acl_router(start_router: Callable[[str], Router]) -> Router:
    return start_router("router-acl.json5")


def _keys_seen(recs: list[Any]) -> set[str]:
    return {r.key for r in recs}


def test_acl_robot_cannot_command_another_robot_or_send_path_or_estop(acl_router: Router) -> None:
    with (
        acl_router.connect("ground", "ground") as ground,
        acl_router.connect("robot-L", "L") as robot_l,
        acl_router.connect("robot-F1", "F1") as robot_f1,
    ):
        everything: Subscription[Any] = ground.subscribe(
            f"convoy/v1/{FLEET}/**", ALL_TYPES, mode="queue"
        )
        f1_cmd = robot_f1.subscribe(keys.cmd_key(FLEET, "F1"), WheelCommand, mode="queue")
        f1_estop = robot_f1.subscribe(keys.estop_key(FLEET), EStop, mode="queue")
        f1_pose = robot_f1.subscribe(keys.pose_key(FLEET, "L"), Pose, mode="queue")
        l_path = robot_l.subscribe(keys.path_key(FLEET, "L"), PathMsg, mode="queue")
        l_estop = robot_l.subscribe(keys.estop_key(FLEET), EStop, mode="queue")
        watch = ground.watch_alive(keys.alive_key(FLEET, keys.ANY, keys.ANY))
        seen: list[Any] = []

        # Allowed: L's own pose reaches the ground and the follower (routes are up after this).
        def heard_pose() -> bool:
            robot_l.publish(keys.pose_key(FLEET, "L"), Pose(x=0.0, y=0.0, theta=0.0))
            seen.extend(everything.drain())
            return keys.pose_key(FLEET, "L") in _keys_seen(seen) and bool(f1_pose.drain())

        wait_for(ground, heard_pose, 10.0, "robot L's pose at the ground and at F1")

        # Denied: L commanding F1, sending a path, an e-stop, impersonating F1's token.
        cmd = WheelCommand(left=5.0, right=5.0, ttl=0.5)
        robot_l.publish(keys.cmd_key(FLEET, "F1"), cmd, QoS.COMMAND)
        forged = PathMsg(path_id=9, shape="line", size=1.0, speed=0.1)
        robot_l.publish(keys.path_key(FLEET, "L"), forged, QoS.COMMAND)
        robot_l.publish(keys.estop_key(FLEET), EStop(reason="forged"), QoS.COMMAND)
        fake_token = robot_l.declare_token(keys.alive_key(FLEET, "follower", "F1"))
        # Allowed sentinels after them, on the same session: L's own cmd and status, its token.
        robot_l.publish(keys.cmd_key(FLEET, "L"), cmd, QoS.COMMAND)
        robot_l.publish(
            keys.status_key(FLEET, "L"), Status(role="leader", state="idle"), QoS.COMMAND
        )
        token = robot_l.declare_token(keys.alive_key(FLEET, "leader", "L"))
        robot_l.publish(keys.pose_key(FLEET, "L"), Pose(x=9.0, y=0.0, theta=0.0), QoS.COMMAND)

        def sentinels() -> bool:
            seen.extend(everything.drain())
            got = _keys_seen(seen)
            return (
                keys.status_key(FLEET, "L") in got
                and keys.cmd_key(FLEET, "L") in got
                and keys.alive_key(FLEET, "leader", "L") in watch.alive()
                and any(r.message.x == 9.0 for r in f1_pose.drain())
            )

        wait_for(ground, sentinels, 10.0, "robot L's allowed messages")
        got = _keys_seen(seen)
        assert keys.cmd_key(FLEET, "F1") not in got
        assert keys.path_key(FLEET, "L") not in got
        assert keys.estop_key(FLEET) not in got
        assert f1_cmd.drain() == [] and f1_estop.drain() == []
        # (L's own subscribers do hear L's denied puts: a session delivers to itself locally.)
        assert keys.alive_key(FLEET, "follower", "F1") not in watch.alive()
        fake_token.close()
        token.close()

        # Allowed from the ground: a path to L and a fleet e-stop, which every robot receives.
        ground.publish(
            keys.path_key(FLEET, "L"),
            PathMsg(path_id=1, shape="line", size=1.0, speed=0.1),
            QoS.COMMAND,
        )
        ground.publish(keys.estop_key(FLEET), EStop(reason="test"), QoS.COMMAND)
        for bus, sub, what in (
            (robot_l, l_path, "the ground's path at L"),
            (robot_l, l_estop, "the ground's e-stop at L"),
            (robot_f1, f1_estop, "the ground's e-stop at F1"),
        ):
            wait_for(bus, functools.partial(_from, sub, "ground"), 10.0, what)


def _from(sub: Any, source: str) -> bool:
    rec = sub.latest()
    return rec is not None and rec.message.header.source == source


def test_acl_robot_forgeries_of_issue_15_refused(acl_router: Router) -> None:
    """With robot-F1's certificate: tokens for another role or another id's driver, ground truth,
    another fleet's keys are refused by the router; a status claiming role ``ground`` passes the
    router (an ACL cannot read payloads) and is refused by the station, counted."""
    from convoy.agents.runtime.station import GroundStation

    other = "other"
    with (
        acl_router.connect("ground", "ground") as ground,
        acl_router.connect("robot-F1", "F1") as robot,
    ):
        everything: Subscription[Any] = ground.subscribe(
            f"convoy/v1/{FLEET}/**", ALL_TYPES, mode="queue"
        )
        other_fleet: Subscription[Any] = ground.subscribe(
            f"convoy/v1/{other}/**", ALL_TYPES, mode="queue"
        )
        station = GroundStation(ground, FLEET, serve=False, streams=("status",))
        seen: list[Any] = []

        def heard(key: str) -> Callable[[], bool]:
            def check() -> bool:
                robot.publish(keys.pose_key(FLEET, "F1"), Pose(x=0.0, y=0.0, theta=0.0))
                seen.extend(everything.drain())
                return key in _keys_seen(seen)

            return check

        wait_for(ground, heard(keys.pose_key(FLEET, "F1")), 10.0, "robot F1's pose at the ground")

        forged_tokens = [
            robot.declare_token(keys.alive_key(FLEET, role, rid))
            for role, rid in (
                ("ground", "F1"),
                ("leader", "F1"),
                ("sim", "F1"),
                ("follower", "L"),
                ("sim", "driver-L"),
                ("ground", "ground"),
            )
        ]
        robot.publish(keys.truth_key(FLEET, "F1"), Pose(x=5.0, y=5.0, theta=0.0), QoS.COMMAND)
        robot.publish(keys.pose_key(other, "F1"), Pose(x=1.0, y=0.0, theta=0.0), QoS.COMMAND)
        robot.publish(keys.status_key(other, "F1"), Status(role="follower", state="idle"))
        robot.publish(
            keys.status_key(FLEET, "F1"),
            Status(role="ground", state="tracking", detail="ALL ROBOTS NOMINAL"),
            QoS.COMMAND,
        )
        # Allowed sentinels, same session and QoS: F1's own tokens, status and pose.
        tokens = [
            robot.declare_token(keys.alive_key(FLEET, "follower", "F1")),
            robot.declare_token(keys.alive_key(FLEET, "sim", "driver-F1")),
        ]
        robot.publish(
            keys.status_key(FLEET, "F1"), Status(role="follower", state="idle"), QoS.COMMAND
        )
        robot.publish(keys.pose_key(FLEET, "F1"), Pose(x=9.0, y=0.0, theta=0.0), QoS.COMMAND)

        def sentinels() -> bool:
            seen.extend(everything.drain())
            station.poll()
            alive = station.alive_robots()
            return (
                any(isinstance(r.message, Pose) and r.message.x == 9.0 for r in seen)
                and "follower" in alive.get("F1", ())
                and "sim" in alive.get("driver-F1", ())
                and station.robots["F1"].status is not None
                and station.robots["F1"].status.role == "follower"
            )

        wait_for(ground, sentinels, 10.0, "robot F1's allowed messages")
        assert keys.truth_key(FLEET, "F1") not in _keys_seen(seen)
        assert other_fleet.drain() == []
        assert station.alive_robots() == {"F1": {"follower"}, "driver-F1": {"sim"}}
        assert station.rejected["status_role"] == 1
        for t in forged_tokens + tokens:
            t.close()


def test_acl_stops_a_robot_that_copies_the_leaders_source_and_run_id(acl_router: Router) -> None:
    """What no receiver can refuse from the header: robot F1's computer publishing on L's pose key
    with L's source, L's epoch and a seq ahead of L's (a follower would take it for L's next
    pose), and a Resume during an e-stop. The router refuses both for robot-F1's certificate;
    L's own poses and the ground's e-stop still pass."""
    import itertools

    from convoy.protocol.bus import Stamper
    from convoy.protocol.messages import Resume

    with (
        acl_router.connect("ground", "ground") as ground,
        acl_router.connect("robot-L", "L") as robot_l,
        acl_router.connect("robot-F1", "F1") as robot_f1,
        acl_router.connect("robot-F1", "L") as impostor,
    ):
        at_ground: Subscription[Pose] = ground.subscribe(
            keys.pose_key(FLEET, "L"), Pose, mode="queue"
        )
        at_f1: Subscription[Pose] = robot_f1.subscribe(
            keys.pose_key(FLEET, "L"), Pose, mode="queue"
        )
        estops_at_l: Subscription[Any] = robot_l.subscribe(
            keys.estop_key(FLEET), (EStop, Resume), mode="queue"
        )
        heard: dict[str, list[Any]] = {"ground": [], "f1": [], "l": []}

        def drain() -> None:
            heard["ground"] += at_ground.drain()
            heard["f1"] += at_f1.drain()
            heard["l"] += estops_at_l.drain()

        def l_heard(x: float) -> Callable[[], bool]:
            def check() -> bool:
                robot_l.publish(keys.pose_key(FLEET, "L"), Pose(x=x, y=0.0, theta=0.0))
                drain()
                return all(any(r.message.x == x for r in heard[w]) for w in ("ground", "f1"))

            return check

        wait_for(ground, l_heard(1.0), 10.0, "L's pose at the ground and at F1")
        ground.publish(keys.estop_key(FLEET), EStop(reason="test", estop_id=5), QoS.COMMAND)

        def l_stopped() -> bool:
            drain()
            return bool(heard["l"])

        wait_for(ground, l_stopped, 10.0, "the e-stop at L")
        real = heard["f1"][-1].message.header
        # The impostor's header is L's in every field a receiver can check: source, epoch, a seq
        # beyond L's.
        pub = impostor.publisher(keys.pose_key(FLEET, "L"))
        forged = Stamper("L", real.epoch, impostor.clock)
        forged._seq = itertools.count(real.seq + 1000)
        pub._stamper = forged
        resume = Resume(reason="forged", clears=(5,))

        def forged_then_l() -> bool:
            # Each round the forgeries first, then L's own pose as the sentinel behind them.
            pub.put(Pose(x=3.0, y=3.0, theta=0.0, v=0.2, arc_length=3.0))
            impostor.publish(keys.estop_key(FLEET), resume, QoS.COMMAND)
            return l_heard(9.0)()

        wait_for(ground, forged_then_l, 10.0, "L's later pose")
        drain()
        forged_seen = [r for w in ("ground", "f1") for r in heard[w] if r.message.x == 3.0]
        assert forged_seen == []
        assert [type(r.message).__name__ for r in heard["l"]] == ["EStop"]


def test_acl_robot_router_carries_its_robots_traffic_and_nothing_more(
    acl_router: Router,
) -> None:
    """A robot's own router (deploy/zenoh/robot-router.json5) connected to the ACL router with
    robot L's certificate: L's driver and agent, clients of it on loopback, reach the fleet as
    robot L, and what robot L may not send is still dropped at the base."""
    local = f"tcp/127.0.0.1:{free_port()}"
    tls = _tls(acl_router.certs, "robot-L", "connect")
    config = ZenohConfig(
        mode="router",
        connect=(acl_router.endpoint,),
        listen=(local,),
        config_file=str(ROOT / "deploy" / "zenoh" / "robot-router.json5"),
        overrides=(*tls, (f"{TLS}/enable_mtls", "true")),
    )
    with (
        open_bus(config, "robot-router") as _router,
        acl_router.connect("ground", "ground") as ground,
        open_bus(ZenohConfig(mode="client", connect=(local,)), "L") as agent_l,
    ):
        everything: Subscription[Any] = ground.subscribe(
            f"convoy/v1/{FLEET}/**", ALL_TYPES, mode="queue"
        )
        path_at_l = agent_l.subscribe(keys.path_key(FLEET, "L"), PathMsg, mode="queue")
        seen: list[Any] = []

        def heard_pose() -> bool:
            agent_l.publish(keys.pose_key(FLEET, "L"), Pose(x=1.0, y=0.0, theta=0.0))
            seen.extend(everything.drain())
            return keys.pose_key(FLEET, "L") in _keys_seen(seen)

        wait_for(ground, heard_pose, 15.0, "L's pose through its robot router")
        ground.publish(
            keys.path_key(FLEET, "L"),
            PathMsg(path_id=3, shape="line", size=1.0, speed=0.1),
            QoS.COMMAND,
        )
        wait_for(agent_l, lambda: bool(path_at_l.drain()), 10.0, "the ground's path at L")
        agent_l.publish(keys.cmd_key(FLEET, "F1"), WheelCommand(left=5.0, right=5.0), QoS.COMMAND)
        agent_l.publish(keys.estop_key(FLEET), EStop(reason="forged"), QoS.COMMAND)

        def sentinel() -> bool:
            agent_l.publish(keys.pose_key(FLEET, "L"), Pose(x=9.0, y=0.0, theta=0.0))
            seen.extend(everything.drain())
            return any(isinstance(r.message, Pose) and r.message.x == 9.0 for r in seen)

        wait_for(ground, sentinel, 10.0, "L's later pose")
        got = _keys_seen(seen)
        assert keys.cmd_key(FLEET, "F1") not in got
        assert keys.estop_key(FLEET) not in got
