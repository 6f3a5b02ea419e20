"""A convoy child process as data (:class:`NodeCommand`) and its one command line (``to_argv``).

The demo and ``convoy launch`` both describe their children this way, so a flag is written in one
place and both orchestrators start a node the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["NodeCommand"]

#: Roles whose command has a subcommand: the station's plain run is ``convoy ground run``.
_COMMANDS = {"ground": ("ground", "run")}


@dataclass(frozen=True)
class NodeCommand:
    """One ``convoy`` process. Values are strings as the command line takes them (the caller
    chose their exact text: a float's repr round-trips, a fleet file's text is kept); ``None``,
    an empty tuple or False leaves the flag out. ``flags`` are the role's own further flags, in
    order."""

    role: str
    command: tuple[str, ...] = ()
    fleet: str | None = None
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config: str | None = None
    cfg: tuple[str, ...] = ()
    id: str | None = None
    follow: str | None = None
    gap: str | None = None
    follower_mode: str | None = None
    start: str | None = None
    controller: str | None = None
    lockstep: bool = False
    robot_profile: str | None = None
    flags: tuple[str, ...] = ()

    def to_argv(self) -> list[str]:
        """The arguments after ``convoy``."""
        argv = list(self.command or _COMMANDS.get(self.role, (self.role,)))
        argv += ["--fleet", self.fleet] if self.fleet is not None else []
        argv += ["--mode", self.mode] if self.mode is not None else []
        for ep in self.connect:
            argv += ["--connect", ep]
        for ep in self.listen:
            argv += ["--listen", ep]
        argv += ["--config", self.config] if self.config else []
        for kv in self.cfg:
            argv += ["--cfg", kv]
        argv += ["--id", self.id] if self.id is not None else []
        argv += ["--follow", self.follow] if self.follow is not None else []
        argv += ["--gap", self.gap] if self.gap is not None else []
        argv += ["--follower-mode", self.follower_mode] if self.follower_mode is not None else []
        # The "=" form: a pose may start with "-", which argparse would take for a flag.
        argv += [f"--start={self.start}"] if self.start is not None else []
        argv += ["--controller", self.controller] if self.controller is not None else []
        argv += ["--robot-profile", self.robot_profile] if self.robot_profile is not None else []
        argv += ["--lockstep"] if self.lockstep else []
        return argv + list(self.flags)
