"""NodeCommand.to_argv: the one command line the demo and ``convoy launch`` give a child."""

from __future__ import annotations

from convoy.agents.tools.node_command import NodeCommand


def test_to_argv_writes_each_set_field_once_and_leaves_the_rest_out() -> None:
    node = NodeCommand(
        "follower",
        fleet="yard",
        connect=("tcp/127.0.0.1:7447",),
        listen=("tcp/127.0.0.1:0",),
        id="F1",
        follow="L",
        gap="0.3",
        start="-1.5,0,90",
        lockstep=True,
        robot_profile="default",
        flags=("--no-bootstrap",),
    )
    assert node.to_argv() == [
        "follower", "--fleet", "yard", "--connect", "tcp/127.0.0.1:7447",
        "--listen", "tcp/127.0.0.1:0", "--id", "F1", "--follow", "L", "--gap", "0.3",
        "--start=-1.5,0,90", "--robot-profile", "default", "--lockstep", "--no-bootstrap",
    ]  # fmt: skip


def test_the_station_runs_as_ground_run_unless_told_otherwise() -> None:
    assert NodeCommand("ground").to_argv() == ["ground", "run"]
    assert NodeCommand("ground", command=("ground", "ui")).to_argv() == ["ground", "ui"]
    assert NodeCommand("router", listen=("tcp/0.0.0.0:7447",)).to_argv() == [
        "router", "--listen", "tcp/0.0.0.0:7447",
    ]  # fmt: skip
