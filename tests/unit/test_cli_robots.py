"""The one ``--robot`` grammar (convoy.agents.cli.robots) and the commands that read it."""

from __future__ import annotations

import math

import pytest
from convoy.agents.cli.main import build_parser
from convoy.agents.cli.robots import parse_robot, parse_robots
from convoy.agents.runtime.station import RobotEntry
from convoy.protocol.errors import ConfigError, ConvoyError

GOOD: list[tuple[str, RobotEntry]] = [
    ("L", RobotEntry("L")),
    ("F1:L", RobotEntry("F1", "L", 0.30)),
    ("F1:L:0.5", RobotEntry("F1", "L", 0.5)),
    ("L@1,2,90", RobotEntry("L", None, 0.0, (1.0, 2.0, math.radians(90)))),
    ("F1:L:0.4@0,-0.4,90", RobotEntry("F1", "L", 0.4, (0.0, -0.4, math.radians(90)))),
    ("F1:L@-1.5,0,-45", RobotEntry("F1", "L", 0.30, (-1.5, 0.0, math.radians(-45)))),
]


@pytest.mark.parametrize(("text", "entry"), GOOD, ids=[t for t, _ in GOOD])
def test_every_spelling_parses_to_one_typed_value(text: str, entry: RobotEntry) -> None:
    assert parse_robot(text) == entry


def test_an_entry_without_gap_takes_the_commands_default() -> None:
    assert parse_robot("F1:L", default_gap=0.7).gap == 0.7


BAD: list[tuple[str, str]] = [
    ("", "--robot id"),
    ("a/b", "--robot id"),
    ("F1:", "--robot FOLLOWS"),
    ("F1:L:abc", "GAP must be a number"),
    ("F1:L:0", "GAP must be positive"),
    ("F1:L:nan", "GAP must be positive"),
    ("F1:L:1e308", "GAP must be at most 100"),
    ("F1:L:0.3:9", "expects ID[:FOLLOWS[:GAP]][@x,y,deg]"),
    ("F1:F1", "cannot follow itself"),
    ("L@", "expects ID[:FOLLOWS[:GAP]][@x,y,deg]"),
    ("L@1,2", "--robot L@ expects x,y,heading_deg"),
    ("L@1,2,x", "--robot L@ expects x,y,heading_deg"),
    ("L@1e308,0,90", "within +-"),
]


@pytest.mark.parametrize(("text", "says"), BAD, ids=[t or "empty" for t, _ in BAD])
def test_a_bad_entry_names_the_flag_and_the_part(text: str, says: str) -> None:
    with pytest.raises(ConvoyError) as err:
        parse_robot(text)
    assert "--robot" in str(err.value)
    assert says in str(err.value)


def test_an_id_given_twice_is_refused() -> None:
    with pytest.raises(ConfigError, match="--robot ids must be unique"):
        parse_robots(["L", "F1:L", "L@1,0,0"])


def test_one_list_of_robots_serves_sim_agents_and_ground() -> None:
    robots = ["--robot", "L@0,0,90", "--robot", "F1:L:0.3@0,-0.3,90", "--robot", "F2:F1"]
    parser = build_parser()
    want = parse_robots(["L@0,0,90", "F1:L:0.3@0,-0.3,90", "F2:F1"])
    for command in (["sim"], ["agents"], ["ground", "run"], ["ground", "ui"]):
        ns = parser.parse_args([*command, *robots])
        assert parse_robots(ns.robot) == want, command
