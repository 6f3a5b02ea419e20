"""The layers of the code base, written down and enforced on the source (as the zenoh rule is).

Each package may import only the packages listed for it (and the standard library and third-party
packages); a lazy import inside a function counts the same as one at the top. Nothing imports
``convoy.agents.cli``, so the command line can never become a library others depend on.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

# package (as installed) -> the convoy packages it may import
ALLOWED: dict[str, set[str]] = {
    "convoy.agents": set(),  # the layers' docstring only
    "convoy.protocol": {"convoy.protocol"},
    "convoy.sim": {"convoy.protocol", "convoy.sim"},
    "convoy.agents.core": {"convoy.protocol", "convoy.agents.core"},
    "convoy.agents.runtime": {"convoy.protocol", "convoy.agents.core", "convoy.agents.runtime"},
    "convoy.agents.nodes": {
        "convoy.protocol",
        "convoy.sim",
        "convoy.agents.core",
        "convoy.agents.runtime",
        "convoy.agents.nodes",
    },
    "convoy.agents.tools": {
        "convoy.protocol",
        "convoy.sim",
        "convoy.agents.core",
        "convoy.agents.runtime",
        "convoy.agents.nodes",
        "convoy.agents.tools",
    },
    "convoy.agents.cli": {
        "convoy.protocol",
        "convoy.sim",
        "convoy.agents.core",
        "convoy.agents.runtime",
        "convoy.agents.nodes",
        "convoy.agents.tools",
        "convoy.agents.cli",
    },
}
# core is pure: no transport, no config files, no process control
CORE_FORBIDDEN = {
    "convoy.protocol.bus",
    "convoy.protocol.zenoh_bus",
    "convoy.protocol.memory",
    "convoy.protocol.config",
    "subprocess",
    "socket",
    "threading",
    "signal",
    "time",
}


def _module_of(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts.pop()
    return "convoy." + ".".join(parts)


def _package_of(module: str) -> str:
    for pkg in sorted(ALLOWED, key=len, reverse=True):
        if module == pkg or module.startswith(pkg + "."):
            return pkg
    return module


def _imports(path: pathlib.Path) -> list[tuple[int, str]]:
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
            out += [(node.lineno, f"{node.module}.{a.name}") for a in node.names]
    return out


SOURCES = sorted(p for d in ("agents", "protocol", "sim") for p in (ROOT / d).rglob("*.py"))


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_follow_the_layers(path: pathlib.Path) -> None:
    module = _module_of(path)
    own = _package_of(module)
    assert own in ALLOWED, f"{module} is in no layer: add its package to ALLOWED"
    bad = []
    for line, name in _imports(path):
        if name.split(".")[0] in ("agents", "protocol", "sim"):
            bad.append(f"{path.name}:{line} imports {name} (use the installed convoy.* name)")
        if not name.startswith("convoy."):
            if own == "convoy.agents.core" and name.split(".")[0] in CORE_FORBIDDEN:
                bad.append(f"{path.name}:{line} imports {name}: core stays pure")
            continue
        target = _package_of(name)
        if target in ALLOWED and target not in ALLOWED[own]:
            bad.append(f"{path.name}:{line}: {own} may not import {name}")
        if own == "convoy.agents.core" and name in CORE_FORBIDDEN:
            bad.append(f"{path.name}:{line} imports {name}: core stays pure")
    if own == "convoy.agents.core":
        # No file opened in core either: its parsers take a stream the caller opened.
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id == "open"
            ):
                bad.append(f"{path.name}:{node.lineno} calls open(): core reads no files")
    assert bad == []


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: str(p.relative_to(ROOT)))
def test_argparse_only_in_the_command_line(path: pathlib.Path) -> None:
    """Below the command line every node takes a typed options object: argparse, and with it a
    Namespace travelling into a node, stays in convoy.agents.cli."""
    if _package_of(_module_of(path)) == "convoy.agents.cli":
        return
    bad = [
        f"{path.name}:{line} imports {name}"
        for line, name in _imports(path)
        if name.split(".")[0] == "argparse"
    ]
    tree = ast.parse(path.read_text(), str(path))
    bad += [
        f"{path.name}:{node.lineno} uses argparse.{node.attr}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id == "argparse"
    ]
    assert bad == []


def test_no_import_cycles_between_modules() -> None:
    graph: dict[str, set[str]] = {}
    modules = {_module_of(p): p for p in SOURCES}
    for module, path in modules.items():
        deps = set()
        for _, name in _imports(path):
            while name and name not in modules:
                name = name.rpartition(".")[0]
            if name and name != module:
                deps.add(name)
        graph[module] = deps
    cycles: list[list[str]] = []
    state: dict[str, int] = {}

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                cycles.append([*stack[stack.index(d) :], d])
            elif d not in state:
                visit(d, stack)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [])
    # a package's __init__ importing its own modules is not a cycle worth refusing
    cycles = [c for c in cycles if not any(x.endswith(("convoy.agents", "__init__")) for x in c)]
    assert cycles == []
