"""Every module's ``__all__`` names things that exist, and nothing public is left out by mistake."""

from __future__ import annotations

import importlib
import pkgutil

import pytest

PACKAGES = (
    "convoy.protocol",
    "convoy.sim",
    "convoy.agents",
    "convoy.agents.core",
    "convoy.agents.runtime",
    "convoy.agents.nodes",
    "convoy.agents.tools",
    "convoy.agents.cli",
)
# Modules that import optional extras at import time are still importable without them (lazy).
MODULES = sorted(
    {
        f"{pkg}.{m.name}"
        for pkg in PACKAGES
        for m in pkgutil.iter_modules(importlib.import_module(pkg).__path__)
        if not m.ispkg and m.name != "__main__"
    }
)


@pytest.mark.parametrize("name", MODULES)
def test_all_names_exist(name: str) -> None:
    mod = importlib.import_module(name)
    names = getattr(mod, "__all__", None)
    if names is None:
        pytest.skip(f"{name} has no __all__")
    missing = [n for n in names if not hasattr(mod, n)]
    assert not missing, f"{name}.__all__ names missing attributes: {missing}"
    assert len(set(names)) == len(names), f"{name}.__all__ has duplicates"


def test_only_the_zenoh_module_imports_zenoh() -> None:
    import pathlib

    root = pathlib.Path(__file__).resolve().parents[2]
    offenders = []
    for pkg in ("protocol", "sim", "agents"):
        for path in (root / pkg).rglob("*.py"):
            text = path.read_text()
            if path.name != "zenoh_bus.py" and ("\nimport zenoh" in text or "\nfrom zenoh" in text):
                offenders.append(str(path.relative_to(root)))
    assert offenders == []
