"""Hostile files and flags (issue 15, item 6): each gets one clear line on stderr and exit 2, never
a traceback; streaming readers stop at their cap without reading the rest."""

from __future__ import annotations

import json
import os
import shlex
import tracemalloc
from pathlib import Path

import pytest
from convoy.agents.cli.main import main
from convoy.agents.runtime.files import load_waypoints
from convoy.agents.tools.launch import load_fleet
from convoy.protocol.errors import ConfigError


def _refused(capsys: pytest.CaptureFixture[str], argv: list[str], *words: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "error:" in lines[0], err
    for w in words:
        assert w in lines[0], err
    return lines[0]


# -- waypoint files ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("name", "content", "words"),
    [
        ("big.csv", "0,0\n1e308,1e308\n2,0\n", ("big.csv:2", "beyond +-1e+06 m")),
        ("big.json", "[[0, 0], [1e308, 0]]", ("points[1]", "beyond")),
        ("digits.json", "[[0, 0], [1" + "0" * 400 + ", 0]]", ("401 digits",)),
        ("deep.json", "[" * 200_000 + "]" * 200_000, ("nested too deeply",)),
        ("nan.json", "[[0, 0], [NaN, 1]]", ("NaN is not a coordinate",)),
        ("latin1.csv", b"0,0\n1,\xff\n", ("cannot read waypoints",)),
    ],
)
def test_hostile_waypoint_files(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    name: str,
    content: str | bytes,
    words: tuple[str, ...],
) -> None:
    f = tmp_path / name
    if isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content)
    _refused(capsys, ["ground", "path", "--waypoints", str(f)], *words)
    _refused(capsys, ["track", "--waypoints", str(f), "--duration", "1"], *words)


def test_waypoints_from_dev_zero(capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, ["ground", "path", "--waypoints", "/dev/zero"], "line longer than 1024")


def test_a_byte_order_mark_keeps_the_first_waypoint(tmp_path: Path) -> None:
    f = tmp_path / "bom.csv"
    f.write_bytes(b"\xef\xbb\xbf5,0\n6,0\n7,0\n")
    assert load_waypoints(str(f)) == [(5.0, 0.0), (6.0, 0.0), (7.0, 0.0)]
    j = tmp_path / "bom.json"
    j.write_bytes(b"\xef\xbb\xbf[[5, 0], [6, 0]]")
    assert load_waypoints(str(j)) == [(5.0, 0.0), (6.0, 0.0)]


@pytest.mark.slow
def test_a_two_million_line_csv_stops_at_the_cap_while_reading(tmp_path: Path) -> None:
    f = tmp_path / "huge.csv"
    f.write_text("0.001,0\n" * 2_000_000)  # 16 MB
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match=r"huge\.csv:10001: more than 10000 waypoints"):
            load_waypoints(str(f))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 4 << 20, f"peak {peak / 2**20:.1f} MiB: the file was read whole"


def test_a_huge_json_file_is_refused_before_parsing(tmp_path: Path) -> None:
    f = tmp_path / "huge.json"
    f.write_text("[" + "[0, 0]," * 1_000_000 + "[0, 0]]")
    with pytest.raises(ConfigError, match="larger than 4 MiB"):
        load_waypoints(str(f))


# -- convoy report -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("doc", "words"),
    [
        ('{"robots": 5}', ("'robots' must map",)),
        ('{"robots": {"L": 3}}', ("'robots' must map",)),
        ('{"robots": {}, "trails": {"L": "abc"}}', ("trails['L']",)),
        ('{"robots": {}, "trails": {"L": [[0, 1, 2]]}}', ("trails['L']",)),
        ('{"robots": {}, "trails": []}', ("'trails' must map",)),
        ('{"robots": {}, "trails": {"L": [[0, 0, 0, 1e999]]}}', ("non-finite",)),
        ('{"robots": {}, "reference": [1, 2]}', ("'reference'",)),
        ('{"robots": ', ("not a JSON report",)),
        ("[" * 200_000 + "]" * 200_000, ("nested too deeply",)),
        ('{"robots": {}, "n": 1' + "0" * 5000 + "}", ("cannot read the report",)),
    ],
)
def test_malformed_report_json(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], doc: str, words: tuple[str, ...]
) -> None:
    f = tmp_path / "run.json"
    f.write_text(doc)
    _refused(capsys, ["report", str(f), "-o", str(tmp_path / "out")], *words)


def test_malformed_rrd(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("rerun")
    f = tmp_path / "run.rrd"
    f.write_bytes(b"not a recording at all")
    _refused(capsys, ["report", str(f), "-o", str(tmp_path / "out")], "not a readable")


def test_report_output_onto_an_existing_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    run = tmp_path / "run.json"
    trail = [[0, 0, 0, 0], [1, 1, 0, 0]]
    run.write_text(json.dumps({"robots": {"L": {"role": "leader"}}, "trails": {"L": trail}}))
    out = tmp_path / "taken"
    out.write_text("keep me")
    _refused(capsys, ["report", str(run), "-o", str(out)], "exists and is not a directory")
    assert out.read_text() == "keep me"


# -- fleet files ---------------------------------------------------------------------------------
HOST = '[[host]]\nname = "h"\n'
SIM = '[[host.agent]]\nrole = "sim"\nrobots = ["L@0,0,90"]\n'


@pytest.mark.parametrize(
    ("toml", "words"),
    [
        ('fleet = "x"\n' + HOST + SIM, ("[fleet] must be a table",)),
        ("[fleet]\nname = 5\n" + HOST + SIM, ("[fleet] name must be a string",)),
        ('vars = [1]\n[fleet]\nname = "f"\n' + HOST + SIM, ("[vars] must be a table",)),
        ('[fleet]\nname = "f"\n[vars]\nA = [1]\n' + HOST + SIM, ("[vars] A",)),
        ('[fleet]\nname = "f"\n[defaults]\nmode = 1\n' + HOST + SIM, ("'mode' must be a str",)),
        ('host = [1]\n[fleet]\nname = "f"\n', ("host must be an array of tables",)),
        ('[fleet]\nname = "f"\n' + HOST + 'agent = "x"\n', ("agent must be an array",)),
        ('[fleet]\nname = "f"\n[[host]]\nname = 3\n', ("name must be a string",)),
        ('[fleet]\nname = "f"\n[[host]]\nname = "../../etc"\n' + SIM, ("must not contain '/'",)),
        ('[fleet]\nname = "f"\n' + HOST + SIM + 'name = "../x"\n', ("must not contain '/'",)),
        (
            '[fleet]\nname = "f"\n'
            + HOST
            + '[[host.agent]]\nrole = "follower"\nid = "F"\nfollow = "L"\ngap = nan\n',
            ("'gap' must be a positive number",),
        ),
        (
            '[fleet]\nname = "f"\n' + HOST + SIM + 'connect = "tcp/127.0.0.1:7447"\n',
            ("'connect' must be a list of strings",),
        ),
        ('[fleet]\nname = "f"\n' + HOST + SIM + 'args = "--x"\n', ("'args' must be a list",)),
        (
            '[fleet]\nname = "f"\n' + HOST + '[[host.agent]]\nrole = "sim"\nrobots = "L@0,0,90"\n',
            ("'robots' must be a list of strings",),
        ),
        ('[fleet]\nname = "f"\n' + HOST + SIM + "max_restarts = true\n", ("'max_restarts'",)),
        ('[fleet]\nname = "f"\n' + HOST + SIM + 'lockstep = "no"\n', ("true or false",)),
        ('[fleet]\nname = "f"\n' + HOST + SIM + "seed = 1.5\n", ("'seed' must be a whole",)),
        ('[fleet]\nname = "f"\n' + HOST + SIM + 'duration = "10"\n', ("'duration'",)),
        ('[fleet]\nname = "f"\n' + HOST + SIM + "id = [1]\n", ("'id' must be a string",)),
    ],
)
def test_wrong_types_in_fleet_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], toml: str, words: tuple[str, ...]
) -> None:
    f = tmp_path / "fleet.toml"
    f.write_text(toml)
    _refused(capsys, ["launch", str(f), "--host", "h", "--dry-run"], *words)


def test_fleet_file_with_a_byte_order_mark(tmp_path: Path) -> None:
    f = tmp_path / "fleet.toml"
    f.write_bytes(b"\xef\xbb\xbf" + ('[fleet]\nname = "f"\n' + HOST + SIM).encode())
    assert load_fleet(str(f)).fleet == "f"


def test_fleet_file_from_dev_zero(capsys: pytest.CaptureFixture[str]) -> None:
    _refused(capsys, ["launch", "/dev/zero", "--host", "h"], "larger than 1024 KiB")


def test_dry_run_prints_commands_a_shell_runs_unchanged(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    f = tmp_path / "fleet.toml"
    f.write_text(
        '[fleet]\nname = "f"\n'
        + HOST
        + SIM
        + 'args = ["--log-level", "INFO; rm -rf ~", "$(id)", "it\'s"]\n'
    )
    assert main(["launch", str(f), "--host", "h", "--dry-run", "--log-dir", str(tmp_path)]) == 0
    line = capsys.readouterr().out.strip()
    argv = shlex.split(line)
    assert argv[0] == "convoy" and argv[-4:] == ["--log-level", "INFO; rm -rf ~", "$(id)", "it's"]
    assert tuple(argv[1:]) == load_fleet(str(f)).hosts["h"][0].argv
    assert os.listdir(tmp_path) == ["fleet.toml"]  # a dry run starts and writes nothing
