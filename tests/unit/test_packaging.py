"""The built wheel installs one top-level name, ``convoy``, and ships every module and py.typed."""

from __future__ import annotations

import pathlib
import subprocess
import sys
import zipfile

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> zipfile.ZipFile:
    out = tmp_path_factory.mktemp("wheel")
    # no isolation: the dev extra has setuptools, and a clean build needs no network
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(out),
            str(ROOT),
        ],
        check=True,
        timeout=300,
        cwd=out,
    )
    (path,) = out.glob("zenoh_convoy-*.whl")
    return zipfile.ZipFile(path)


def test_the_only_top_level_name_is_convoy(wheel: zipfile.ZipFile) -> None:
    tops = {n.split("/")[0] for n in wheel.namelist() if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"convoy"}
    # a namespace package: another distribution may never own (or delete) convoy/__init__.py
    assert "convoy/__init__.py" not in wheel.namelist()


def test_every_source_module_and_py_typed_is_shipped(wheel: zipfile.ZipFile) -> None:
    names = set(wheel.namelist())
    expected = {
        "convoy/" + str(p.relative_to(ROOT))
        for d in ("agents", "protocol", "sim")
        for p in (ROOT / d).rglob("*")
        if p.suffix == ".py" or p.name == "py.typed"
    }
    assert expected - names == set()
    for pkg in ("agents", "protocol", "sim"):
        assert f"convoy/{pkg}/py.typed" in names


def test_the_console_script_points_into_the_namespace(wheel: zipfile.ZipFile) -> None:
    (ep,) = [n for n in wheel.namelist() if n.endswith("entry_points.txt")]
    assert "convoy = convoy.agents.cli.main:main" in wheel.read(ep).decode()


def test_the_web_page_is_shipped(wheel: zipfile.ZipFile) -> None:
    # convoy ground ui serves these from the installed package: no CDN, no source checkout.
    names = set(wheel.namelist())
    static = ROOT / "agents" / "nodes" / "ui_static"
    shipped = {f"convoy/agents/nodes/ui_static/{p.name}" for p in static.iterdir() if p.is_file()}
    assert {"index.html", "app.js", "estop.js", "app.css"} <= {p.name for p in static.iterdir()}
    assert shipped - names == set()


def test_an_agent_process_loads_no_openssl_and_no_asyncio() -> None:
    """Every agent builds the whole CLI parser; what that imports is in every agent's memory.
    ``secrets``/``hashlib`` load OpenSSL's libcrypto and the web page's server loads asyncio:
    together about 6 MiB of an agent's 60 MiB budget (issue 12), for a process that uses neither.
    """
    probe = (
        "import sys\n"
        "from convoy.agents.cli.main import build_parser\n"
        "build_parser()\n"
        "print(sorted(m for m in ('hashlib', '_hashlib', 'ssl', 'secrets', 'asyncio', 'hmac')"
        " if m in sys.modules))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.strip() == "[]"
