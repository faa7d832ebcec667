"""The client works on a bare ``pip install gmmbo``: pydantic, httpx and rich, nothing else.

Each check runs in a fresh interpreter. The first proves that importing the client's modules
imports none of the heavy packages; the second hides the extras altogether (an import hook
refuses them, as on a bare install) and runs the commands that must still work.
"""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
HEAVY = (
    "torch", "botorch", "gpytorch", "numpy", "scipy", "pymunk", "matplotlib",
    "fastapi", "sqlalchemy", "uvicorn", "gmmbo.simulator", "gmmbo.service",
)  # fmt: skip
CLIENT_MODULES = tuple(
    f"gmmbo.{name}"
    for name in (
        "client", "client.sync", "client._async", "client._base", "client.study",
        "client.exceptions", "client.schema", "commands", "commands.cli", "commands.optimize",
        "commands.demo", "commands.local_service", "commands.study_commands", "commands.wait",
    )
)  # fmt: skip


def python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )


def test_importing_the_client_imports_no_heavy_package() -> None:
    result = python(
        f"""
        import importlib, sys
        for name in {CLIENT_MODULES!r}:
            importlib.import_module(name)
        from gmmbo.client import AsyncClient, Client, Study
        Client("http://127.0.0.1:1").close()
        loaded = sorted(m for m in {HEAVY!r} if m in sys.modules)
        print("loaded:", loaded)
        """
    )
    assert result.returncode == 0, result.stderr
    assert "loaded: []" in result.stdout, result.stdout


BLOCK_EXTRAS = f"""
import importlib.abc, sys

class BareInstall(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if any(name == m or name.startswith(m + ".") for m in {HEAVY!r}):
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None

sys.meta_path.insert(0, BareInstall())
"""


def test_the_commands_work_without_the_extras() -> None:
    result = python(
        BLOCK_EXTRAS
        + """
import contextlib, io
from gmmbo.commands.cli import main

for command in ("optimize", "demo"):
    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.suppress(SystemExit):
        main([command, "--help"])
    assert "example" in out.getvalue(), out.getvalue()
print("optimize exit:", main(["optimize", "--budget", "2", "--out", "never"]))
print("rollout exit:", main(["rollout", "policy.json"]))
"""
    )
    assert result.returncode == 0, result.stderr
    assert "optimize exit: 2" in result.stdout
    assert "pip install 'gmmbo[sim]'" in result.stderr
    assert "rollout exit: 2" in result.stdout
    assert "this command needs the 'sim' extra" in result.stderr  # cli's _MissingExtra
    assert not (ROOT / "never").exists()
