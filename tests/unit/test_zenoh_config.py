"""ZenohConfig validation, builders and the standard command-line flags (no zenoh session)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import pytest
from convoy.agents.cli.zenoh_flags import add_zenoh_args, zenoh_config_from_args
from convoy.protocol.config import (
    ZenohConfig,
    client_of,
    free_port,
    loopback_peer,
    nesting_depth,
    read_bounded,
    router,
)
from convoy.protocol.errors import ConfigError


def parse(*argv: str) -> ZenohConfig:
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    return zenoh_config_from_args(parser.parse_args(list(argv)))


def test_defaults_keep_multicast_off() -> None:
    cfg = ZenohConfig()
    assert (cfg.mode, cfg.multicast_scouting, cfg.gossip) == ("peer", False, True)
    assert cfg.max_message_size == 1024 * 1024
    assert parse().multicast_scouting is False
    assert parse("--no-multicast-scouting").multicast_scouting is False
    assert parse("--multicast-scouting").multicast_scouting is True


def test_builders() -> None:
    assert loopback_peer(7447, [7448, 7449]) == ZenohConfig(
        listen=("tcp/127.0.0.1:7447",), connect=("tcp/127.0.0.1:7448", "tcp/127.0.0.1:7449")
    )
    assert loopback_peer().listen == ("tcp/127.0.0.1:0",)  # never binds another interface
    assert client_of("tcp/127.0.0.1:7447") == ZenohConfig(
        mode="client", connect=("tcp/127.0.0.1:7447",)
    )
    assert router(["tcp/127.0.0.1:7447"]).mode == "router"
    assert 0 < free_port() < 65536


def test_flags(tmp_path: Path) -> None:
    conf = tmp_path / "zenoh.json5"
    conf.write_text("{mode: 'client'}")
    cfg = parse(
        "-m", "client", "-e", "tcp/127.0.0.1:7447", "--connect", "tcp/[::1]:7448",
        "-l", "tcp/127.0.0.1:0", "-c", str(conf),
        "--cfg", "transport/link/tx/lease:1000", "--cfg", 'metadata:{name:"a:b"}',
    )  # fmt: skip
    assert cfg.mode == "client"
    assert cfg.connect == ("tcp/127.0.0.1:7447", "tcp/[::1]:7448")
    assert cfg.listen == ("tcp/127.0.0.1:0",)
    assert cfg.config_file == str(conf)
    assert cfg.overrides == (("transport/link/tx/lease", "1000"), ("metadata", '{name:"a:b"}'))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"mode": "broker"}, "mode"),
        ({"connect": ("127.0.0.1:7447",)}, "connect"),  # no tcp/
        ({"connect": ("tcp/127.0.0.1",)}, "connect"),  # no port
        ({"connect": ("tcp/127.0.0.1:70000",)}, "connect"),
        ({"listen": ("http/127.0.0.1:80",)}, "listen"),
        ({"listen": ["tcp/127.0.0.1:80"]}, "listen"),  # a list, not a tuple
        ({"multicast_scouting": "no"}, "multicast_scouting"),
        ({"overrides": (("", "1"),)}, "overrides"),
        ({"overrides": (("a", ""),)}, "overrides"),
        ({"max_message_size": 10}, "max_message_size"),
        ({"max_message_size": True}, "max_message_size"),
        ({"lease_ms": 5}, "lease_ms"),
        ({"config_file": ""}, "config_file"),
    ],
)
def test_refusals_name_the_field(kwargs: dict[str, Any], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        ZenohConfig(**kwargs)


def test_bad_cfg_flag() -> None:
    with pytest.raises(ConfigError, match="--cfg"):
        parse("--cfg", "no-colon")
    with pytest.raises(SystemExit):
        parse("-m", "broker")


def test_other_endpoint_protocols() -> None:
    assert ZenohConfig(connect=("unixsock-stream//tmp/z.sock", "udp/10.0.0.1:7447")).connect


def test_config_file_mode_is_kept_unless_a_flag_overrides_it(tmp_path: Path) -> None:
    from convoy.protocol.zenoh_bus import to_zenoh_config

    cfg = tmp_path / "client.json5"
    cfg.write_text('{ mode: "client" }')
    parser = argparse.ArgumentParser()
    add_zenoh_args(parser)
    from_file = zenoh_config_from_args(parser.parse_args(["-c", str(cfg)]))
    assert from_file.mode is None
    assert '"client"' in to_zenoh_config(from_file).get_json("mode")
    flagged = zenoh_config_from_args(parser.parse_args(["-c", str(cfg), "-m", "peer"]))
    assert '"peer"' in to_zenoh_config(flagged).get_json("mode")
    assert zenoh_config_from_args(parser.parse_args([])).mode == "peer"


def test_the_data_queue_holds_a_simulators_step_unless_the_user_says_otherwise(
    tmp_path: Path,
) -> None:
    from convoy.protocol.zenoh_bus import TX_QUEUE_DATA, to_zenoh_config

    key = "transport/link/tx/queue/size/data"
    assert to_zenoh_config(ZenohConfig()).get_json(key) == str(TX_QUEUE_DATA)
    cfg = tmp_path / "queues.json5"
    cfg.write_text("{ transport: { link: { tx: { queue: { size: { data: 5 } } } } } }")
    assert to_zenoh_config(ZenohConfig(config_file=str(cfg))).get_json(key) == "5"
    over = ZenohConfig(overrides=((key, "7"),))
    assert to_zenoh_config(over).get_json(key) == "7"


@pytest.mark.parametrize("size", ["0", "17", "64"])
def test_a_queue_size_zenoh_would_panic_on_is_refused_naming_it(tmp_path: Path, size: str) -> None:
    from convoy.protocol.zenoh_bus import to_zenoh_config

    key = "transport/link/tx/queue/size/data"
    with pytest.raises(ConfigError, match=rf"overrides\[{key}\].*data = {size}.*1\.\.16"):
        to_zenoh_config(ZenohConfig(overrides=((key, size),)))
    cfg = tmp_path / "queues.json5"
    deep = f"{{ size: {{ control: {size} }} }}"
    cfg.write_text(f"{{ transport: {{ link: {{ tx: {{ queue: {deep} }} }} }} }}")
    with pytest.raises(ConfigError, match=r"config_file: cannot load .*queues.json5"):
        to_zenoh_config(ZenohConfig(config_file=str(cfg)))  # zenoh's own check
    # the largest it takes is fine
    assert to_zenoh_config(ZenohConfig(overrides=((key, "16"),))).get_json(key) == "16"


def test_a_config_file_is_read_bounded_and_its_nesting_checked(tmp_path: Path) -> None:
    """Before zenoh's parser sees it: a device never ends, and deep nesting crashed that parser."""
    assert nesting_depth("{a: [1, {b: '[[['}], // [[[\n /* {{{ */ c: \"{\"}") == 3
    assert nesting_depth("[" * 100_000, stop_at=64) == 65
    assert nesting_depth('"unterminated [[[') == 0
    cases: dict[str, tuple[bytes, str]] = {
        "deep.json5": (b"{a:" * 100 + b"1" + b"}" * 100, "nested more than 64"),
        "big.json5": (b"{}" + b" " * (2 << 20), "2097154 bytes, over the limit"),
        "latin1.json5": (b"{a: '\xe9'}", "not UTF-8"),
    }
    for name, (text, says) in cases.items():
        f = tmp_path / name
        f.write_bytes(text)
        with pytest.raises(ConfigError, match=f"--config {f}: {says}"):
            parse("-c", str(f))
    for path, says in [("/dev/zero", "not a regular file"), (str(tmp_path), "not a regular")]:
        with pytest.raises(ConfigError, match=says):
            parse("-c", path)
    with pytest.raises(ConfigError, match="No such file"):
        parse("-c", str(tmp_path / "missing.json5"))
    with pytest.raises(ConfigError, match="--cfg"):
        parse("--cfg", "a/b:" + "[" * 1000)
    ok = tmp_path / "ok.json5"
    ok.write_text("// a comment\n{mode: 'peer', connect: {endpoints: ['tcp/127.0.0.1:7447']}}")
    assert parse("-c", str(ok)).config_file == str(ok)
    assert read_bounded(str(ok), 1000, "x").startswith(b"// a")
