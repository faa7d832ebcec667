"""The client installs on a robot's computer as the README says: ``make dist`` builds the
wheel, ``pip install`` of it without extras brings pydantic, httpx and rich (no torch), and
the ``gmmbo`` command and the SDK work there, against the session's real service.

The wheel is built from a copy of the package sources (so no build directory is left in
the clone) into a fresh virtualenv; pip takes the client's three dependencies from the
package index.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from gmmbo.commands.local_service import LocalService, free_port
from tests.client.conftest import API_KEY

ROOT = Path(__file__).resolve().parents[2]
SOURCES = (
    "pyproject.toml", "README.md", "Makefile",
    "gmmbo", "client", "commands", "service", "simulator",
)  # fmt: skip
#: What a client-only install must not bring.
HEAVY = ("torch", "botorch", "gpytorch", "numpy", "scipy", "fastapi", "uvicorn", "sqlalchemy")


@dataclass(frozen=True)
class RobotVenv:
    """A fresh virtualenv with only the wheel (and what pip resolved for it) installed."""

    bin: Path
    wheel: Path

    def run(
        self, *args: str, env: dict[str, str] | None = None
    ) -> subprocess.CompletedProcess[str]:
        clean = {k: v for k, v in os.environ.items() if not k.startswith(("GMMBO_", "PYTHON"))}
        clean.pop("VIRTUAL_ENV", None)
        return subprocess.run(
            [str(self.bin / args[0]), *args[1:]],
            capture_output=True,
            text=True,
            timeout=300,
            cwd=self.bin.parent,  # not the clone: nothing may be imported from there
            env={**clean, **(env or {})},
        )


@pytest.fixture(scope="module")
def robot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RobotVenv]:
    work = tmp_path_factory.mktemp("install")
    source = work / "source"
    source.mkdir()
    for name in SOURCES:
        path = ROOT / name
        if path.is_dir():
            shutil.copytree(
                path, source / name, symlinks=True, ignore=shutil.ignore_patterns("__pycache__")
            )
        else:
            shutil.copy2(path, source / name)
    built = subprocess.run(
        ["make", "-C", str(source), "dist", f"VENV={sys.prefix}"],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert built.returncode == 0, built.stdout + built.stderr
    (wheel,) = (source / "dist").glob("gmmbo-*.whl")
    subprocess.run([sys.executable, "-m", "venv", str(work / "robot")], check=True, timeout=300)
    venv = RobotVenv(work / "robot" / "bin", wheel)
    installed = venv.run("python", "-m", "pip", "install", "--quiet", str(wheel))
    assert installed.returncode == 0, installed.stdout + installed.stderr
    yield venv


def test_make_dist_builds_a_wheel_of_the_gmmbo_package_only(robot: RobotVenv) -> None:
    listing = robot.run("python", "-m", "zipfile", "-l", str(robot.wheel))
    assert listing.returncode == 0, listing.stderr
    for module in ("client/schema.py", "commands/cli.py", "service/app.py", "simulator/arm.py"):
        assert f"gmmbo/{module}" in listing.stdout
    # The dashboard's files (package data) ship too, the vendored chart library's licence with it.
    for asset in ("index.html", "app.js", "app.css", "vendor/uplot/uPlot.iife.min.js"):
        assert f"gmmbo/service/ui/static/{asset}" in listing.stdout, asset
    assert "gmmbo/service/ui/static/vendor/uplot/LICENSE" in listing.stdout
    # One top-level import name: nothing that another distribution could shadow.
    tops = {
        line.split()[0].split("/")[0]
        for line in listing.stdout.splitlines()[1:]
        if line.strip() and not line.split()[0].startswith("gmmbo-")
    }
    assert tops == {"gmmbo"}, tops


def test_the_install_brings_no_torch_and_the_client_imports(robot: RobotVenv) -> None:
    frozen = robot.run("python", "-m", "pip", "list", "--format=freeze").stdout.lower()
    names = {line.split("==")[0] for line in frozen.splitlines()}
    assert {"gmmbo", "pydantic", "httpx", "rich"} <= names
    assert not names & set(HEAVY), names & set(HEAVY)
    code = textwrap.dedent(
        f"""
        import importlib.util, sys
        import gmmbo.client, gmmbo.commands.cli, gmmbo.client.schema
        from gmmbo.client import AsyncClient, Client, Study
        assert gmmbo.client.__file__.startswith(sys.prefix), gmmbo.client.__file__
        print([m for m in {HEAVY!r} if importlib.util.find_spec(m) is not None])
        """
    )
    result = robot.run("python", "-c", code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_gmmbo_help_lists_every_command(robot: RobotVenv) -> None:
    result = robot.run("gmmbo", "--help")
    assert result.returncode == 0, result.stderr
    for command in ("serve", "rollout", "fit-demos", "optimize", "demo", "studies", "wait"):
        assert command in result.stdout


@pytest.mark.parametrize(
    ("args", "extra"),
    [
        (["serve", "--port", "0"], "service"),
        (["rollout", "policy.json"], "sim"),
        (["fit-demos", "demo.csv", "-k", "2"], "sim"),
    ],
)
def test_a_command_without_its_extra_says_which_in_one_line(
    robot: RobotVenv, args: list[str], extra: str
) -> None:
    result = robot.run("gmmbo", *args)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1, result.stderr
    assert f"pip install 'gmmbo[{extra}]'" in result.stderr
    assert "Traceback" not in result.stderr


def test_the_client_reaches_a_service_from_the_bare_install(
    robot: RobotVenv, service: LocalService
) -> None:
    env = {"GMMBO_URL": service.url, "GMMBO_API_KEY": API_KEY}
    ready = robot.run("gmmbo", "wait", "--timeout", "30", env=env)
    assert ready.returncode == 0, ready.stderr
    listed = robot.run("gmmbo", "studies", "list", "--json", env=env)
    assert listed.returncode == 0, listed.stderr
    assert listed.stdout.lstrip().startswith("[")


def test_a_refused_connection_is_one_line_asking_whether_the_service_runs(
    robot: RobotVenv,
) -> None:
    url = f"http://127.0.0.1:{free_port()}"
    result = robot.run("gmmbo", "studies", "list", "--url", url)
    assert result.returncode == 1
    assert result.stderr == (
        f"gmmbo studies list: GET {url}/v1/studies: connection refused: is `gmmbo serve` "
        f"running at {url}?\n"
    )
