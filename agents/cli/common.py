"""The Namespace -> options translation every command family shares."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import fields
from typing import Any, TypeVar

from convoy.agents.cli import logs
from convoy.agents.cli.zenoh_flags import zenoh_config_from_args
from convoy.agents.runtime.session import BusOptions
from convoy.protocol import keys

__all__ = ["bus_options", "command", "options"]

T = TypeVar("T")


def bus_options(ns: argparse.Namespace) -> BusOptions:
    """The bus from ``--fleet`` and the Zenoh flags."""
    keys.validate_id(ns.fleet, "--fleet")
    return BusOptions(zenoh=zenoh_config_from_args(ns), fleet=ns.fleet)


def options(cls: type[T], ns: argparse.Namespace, **given: Any) -> T:
    """``cls`` (an options dataclass) from the flags of the same names, ``given`` overriding:
    argparse has already typed and range-checked every value it takes as it is (a repeatable
    flag's list becomes a tuple, and ``bus`` is made from the Zenoh flags)."""
    kw: dict[str, Any] = {}
    for f in fields(cls):  # type: ignore[arg-type]
        if f.name in given:
            continue
        if f.name == "bus":
            kw["bus"] = bus_options(ns)
        elif hasattr(ns, f.name):
            value = getattr(ns, f.name)
            kw[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**kw, **given)


def command(
    run: Callable[[T], int],
    cls: type[T],
    source: Callable[[argparse.Namespace], str] | None = None,
    /,
    **convert: Callable[[argparse.Namespace], Any],
) -> Any:
    """An argparse ``func`` that runs ``run`` with ``cls`` made by :func:`options`; ``convert``
    maps a field to the function of the Namespace that makes it, and ``source`` gives the id the
    process's log lines name."""

    def cmd(ns: argparse.Namespace) -> int:
        if source is not None:
            logs.set_source(source(ns))
        return run(options(cls, ns, **{k: f(ns) for k, f in convert.items()}))

    return cmd
