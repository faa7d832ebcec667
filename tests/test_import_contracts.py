"""The layer contracts of pyproject.toml's ``[tool.importlinter]`` catch what they forbid.

``make test`` runs ``lint-imports`` on the tree as it is; these cases run it on a copy of the
package (the symlinked folders copied as real files) with one forbidden import added, and
expect exactly the contracts it breaks to break, so a contract that stopped matching anything (a
renamed package, a typo in a module name) fails here instead of passing silently.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).with_name("lint-imports")

BO_PURE = "gmmbo.service.bo imports no web or database code"
CLIENT_ALONE = "gmmbo.client imports nothing of the service, the simulator, the commands or torch"
SIMULATOR_NO_SERVICE = "gmmbo.simulator imports nothing of the service"
SERVICE_LAYERS = "gmmbo.service's layers import downwards only"
CONTRACTS = (BO_PURE, CLIENT_ALONE, SIMULATOR_NO_SERVICE, SERVICE_LAYERS)


def lint_copy(tmp_path: Path, module: str = "", line: str = "") -> subprocess.CompletedProcess[str]:
    """Run lint-imports on a copy of ``gmmbo``, with ``line`` appended to ``module``'s file."""
    shutil.copytree(
        REPO / "gmmbo", tmp_path / "gmmbo", ignore=shutil.ignore_patterns("__pycache__")
    )
    if module:
        path = tmp_path.joinpath(*module.split(".")).with_suffix(".py")
        assert path.is_file(), path
        path.write_text(path.read_text() + f"\n{line}\n")
    # PYTHONPATH puts the copy ahead of the editable install's finder; a wide terminal keeps
    # each contract's line whole.
    env = {**os.environ, "PYTHONPATH": str(tmp_path), "COLUMNS": "300"}
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--config", str(REPO / "pyproject.toml")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_unchanged_copy_keeps_every_contract(tmp_path: Path) -> None:
    result = lint_copy(tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    for name in CONTRACTS:
        assert f"{name} KEPT" in result.stdout


@pytest.mark.parametrize(
    ("module", "line", "broken"),
    [
        ("gmmbo.service.bo.model", "import fastapi", BO_PURE),
        # Indirect: storage imports SQLAlchemy, so the BO engine may not import storage (and
        # storage is a layer above it).
        ("gmmbo.service.bo.suggest", "import gmmbo.service.storage", (BO_PURE, SERVICE_LAYERS)),
        ("gmmbo.client.study", "import gmmbo.service.settings", CLIENT_ALONE),
        ("gmmbo.client.schema", "import gmmbo.simulator.task", CLIENT_ALONE),
        ("gmmbo.client.sync", "from gmmbo.commands import wait", CLIENT_ALONE),
        ("gmmbo.client.schema", "import torch", CLIENT_ALONE),
        ("gmmbo.simulator.task", "from gmmbo.service.bo import space", SIMULATOR_NO_SERVICE),
        # Upwards: storage under the operations that call it.
        ("gmmbo.service.storage.sql", "import gmmbo.service.operations", SERVICE_LAYERS),
        # Sideways: the model cache and the prepared suggestions know nothing of each other.
        ("gmmbo.service.prepared", "import gmmbo.service.model_cache", SERVICE_LAYERS),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    tmp_path: Path, module: str, line: str, broken: str | tuple[str, ...]
) -> None:
    result = lint_copy(tmp_path, module, line)
    assert result.returncode == 1, result.stdout + result.stderr
    expected = {broken} if isinstance(broken, str) else set(broken)
    for name in CONTRACTS:
        assert f"{name} {'BROKEN' if name in expected else 'KEPT'}" in result.stdout, name
