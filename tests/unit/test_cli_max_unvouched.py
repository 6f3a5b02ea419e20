"""``--max-unvouched``: the station's table of ids it cannot vouch for, wherever ``--max-robots``
is taken."""

from __future__ import annotations

import pytest
from convoy.agents.cli.common import options
from convoy.agents.cli.main import build_parser
from convoy.agents.nodes.ground import StationOptions
from convoy.agents.runtime.station import DEFAULT_MAX_UNVOUCHED


@pytest.mark.parametrize("action", ["run", "view", "ui"])
def test_the_flag_reaches_the_stations_options(action: str) -> None:
    parser = build_parser()
    ns = parser.parse_args(["ground", action, "--max-unvouched", "5"])
    assert options(StationOptions, ns).max_unvouched == 5
    ns = parser.parse_args(["ground", action])
    assert options(StationOptions, ns).max_unvouched == DEFAULT_MAX_UNVOUCHED


@pytest.mark.parametrize("value", ["-1", "10001", "1.5", "lots"])
def test_a_bad_value_exits_2_naming_the_flag(
    value: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["ground", "run", "--max-unvouched", value])
    assert exc.value.code == 2
    assert "--max-unvouched" in capsys.readouterr().err
