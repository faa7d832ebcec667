"""docs/architecture.md and the README's layout section describe the tree as it is.

Each names, in code spans, every module of the service, of its BO engine and of the
commands, so a module added later (as the prepared suggestions, the trust region and the
divergence bound were) fails here until the documents say where it sits.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def modules(folder: str) -> list[str]:
    """The modules and subpackages directly in ``folder`` (``__init__`` left out)."""
    here = ROOT / folder
    names = [p.stem for p in here.glob("*.py") if p.stem != "__init__"]
    names += [p.name for p in here.iterdir() if (p / "__init__.py").is_file()]
    return sorted(names)


def named_in_code(text: str) -> set[str]:
    """The identifiers inside the code spans of ``text`` (``gmmbo.service.bo`` gives
    ``gmmbo``, ``service`` and ``bo``)."""
    return {word for span in re.findall(r"`([^`\n]+)`", text) for word in re.findall(r"\w+", span)}


def readme_layout() -> str:
    readme = (ROOT / "README.md").read_text()
    section = readme.split("\n## Layout\n", 1)[1]
    return section.split("\n## ", 1)[0]


@pytest.mark.parametrize(
    "folder", ["service", "service/api", "service/bo", "service/bo/kernels", "commands"]
)
def test_the_architecture_names_every_module(folder: str) -> None:
    named = named_in_code((ROOT / "docs" / "architecture.md").read_text())
    missing = [name for name in modules(folder) if name not in named]
    assert not missing, f"docs/architecture.md does not name {folder}/: {missing}"


def test_the_readme_layout_names_every_part_of_the_service() -> None:
    named = named_in_code(readme_layout())
    missing = [name for name in modules("service") if name not in named]
    assert not missing, f"the README's layout does not name service/: {missing}"
