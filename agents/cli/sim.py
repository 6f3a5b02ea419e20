"""``convoy sim`` and ``convoy mcu-sim``: their flags and the translation to
:class:`~convoy.agents.nodes.sim_host.SimOptions` and
:class:`~convoy.agents.nodes.mcu_sim.McuOptions`."""

from __future__ import annotations

import argparse
from typing import Any

from convoy.agents.cli import logs
from convoy.agents.cli.common import bus_options, options
from convoy.agents.cli.flags import add_agent_args, add_command_args, positive
from convoy.agents.cli.robots import GRAMMAR, parse_robot, parse_robots
from convoy.agents.cli.values import parse_assignments
from convoy.agents.nodes.mcu_sim import FIRMWARE_PROFILES, McuOptions, run_mcu_sim
from convoy.agents.nodes.sim_host import SimOptions, run_sim
from convoy.protocol import keys
from convoy.protocol.errors import ConfigError
from convoy.protocol.robot import PROFILES
from convoy.sim.relative import SENSOR_NAMES

__all__ = ["register"]


def _parse_sees(text: str) -> tuple[str, str]:
    o, sep, t = text.partition("=")
    if not sep:
        raise ConfigError(f"--sees must be OBSERVER=TARGET, got {text!r}")
    return keys.validate_id(o, "--sees observer"), keys.validate_id(t, "--sees target")


def _noise_set(ns: argparse.Namespace) -> tuple[tuple[str, str], ...]:
    return tuple(parse_assignments(ns.noise_set, "--noise-set").items())


def cmd_sim(ns: argparse.Namespace) -> int:
    logs.set_source(keys.validate_id(ns.id, "--id"))
    return run_sim(
        options(
            SimOptions,
            ns,
            bus=bus_options(ns),
            robots=parse_robots(ns.robot),
            noise_set=_noise_set(ns),
            sees=tuple(_parse_sees(x) for x in ns.sees),
        )
    )


def cmd_mcu_sim(ns: argparse.Namespace) -> int:
    robot = parse_robot(ns.robot)
    logs.set_source(ns.id or f"mcu-{robot.robot_id}")
    return run_mcu_sim(
        options(McuOptions, ns, bus=bus_options(ns), robot=robot, noise_set=_noise_set(ns))
    )


def _register_sim(sub: Any) -> None:
    p = sub.add_parser("sim", help="host simulated robots (encoder + truth out, cmd in)")
    add_agent_args(p)
    p.add_argument("--id", default="sim", help="this simulator's id (default sim)")
    p.add_argument("--robot", action="append", default=[], metavar=GRAMMAR)
    p.add_argument("--robot-profile", default="default", choices=sorted(PROFILES))
    p.add_argument("--noise", default="realistic")
    p.add_argument("--noise-file", metavar="TOML")
    p.add_argument("--noise-set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=positive("--dt"), default=0.01, help="simulation step, s")
    p.add_argument(
        "--control-dt", type=positive("--control-dt"), default=0.02, help="feedback period, s"
    )
    p.add_argument("--every-ticks", type=int, default=0, help="report every N ticks instead")
    p.add_argument("--lockstep", action="store_true")
    p.add_argument(
        "--relative",
        choices=SENSOR_NAMES,
        default="none",
        help="relative sensor model of every observer named by --sees (default none)",
    )
    p.add_argument(
        "--sees",
        action="append",
        default=[],
        metavar="OBSERVER=TARGET",
        help="a hosted robot whose relative sensor measures another (repeatable)",
    )
    p.add_argument("--step-timeout", type=positive("--step-timeout"), default=5.0)
    add_command_args(p)
    p.add_argument("--start-timeout", type=positive("--start-timeout"), default=30.0)
    p.add_argument(
        "--speed",
        type=positive("--speed"),
        default=1.0,
        help="simulated s per wall s in real time (1: real; lockstep is unpaced)",
    )
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="simulated s, then exit"
    )
    p.set_defaults(func=cmd_sim)


def _register_mcu(sub: Any) -> None:
    p = sub.add_parser(
        "mcu-sim",
        help="one robot on its real firmware in an emulated microcontroller (simavr) + sim physics",
    )
    add_agent_args(p)
    p.add_argument("--robot", required=True, metavar=GRAMMAR)
    p.add_argument("--id", default=None, help="this node's id (default mcu-ID)")
    p.add_argument("--robot-profile", default="default", choices=sorted(FIRMWARE_PROFILES))
    p.add_argument("--noise", default="realistic")
    p.add_argument("--noise-file", metavar="TOML")
    p.add_argument("--noise-set", action="append", default=[], metavar="FIELD=VALUE")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dt", type=positive("--dt"), default=0.01, help="physics step, s")
    p.add_argument(
        "--omega-full",
        type=positive("--omega-full"),
        default=20.0,
        help="wheel speed at full duty, rad/s (the firmware's OMEGA_FULL_MRAD / 1000)",
    )
    p.add_argument("--compass", default="qmc5883l", choices=["qmc5883l", "hmc5883l", "none"])
    p.add_argument("--elf", default=None, help="firmware ELF (default: make it from the checkout)")
    p.add_argument("--harness", default=None, help="mcu-harness binary (with --elf)")
    p.add_argument("--link", default=None, metavar="PATH", help="symlink PATH to the pty")
    p.add_argument("--pins-log", default=None, metavar="CSV", help="bridge duties every step")
    p.add_argument(
        "--speed", type=positive("--speed"), default=1.0, help="simulated s per wall s (1: real)"
    )
    p.add_argument(
        "--duration", type=positive("--duration"), default=None, help="simulated s, then exit"
    )
    p.set_defaults(func=cmd_mcu_sim)


def register(sub: Any) -> None:
    _register_sim(sub)
    _register_mcu(sub)
