"""The README's code examples run as written."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
EXAMPLE = re.compile(r"<!-- readme-test: (?P<name>[\w-]+) -->\s*```python\n(?P<code>.*?)```", re.S)


def readme_examples() -> dict[str, str]:
    return {m["name"]: m["code"] for m in EXAMPLE.finditer(README.read_text())}


def test_the_readme_has_its_examples() -> None:
    assert "kernel-example" in readme_examples()


@pytest.mark.parametrize("name", sorted(readme_examples()))
def test_readme_example_runs(name: str, tmp_path: Path) -> None:
    script = tmp_path / f"{name}.py"
    script.write_text(readme_examples()[name])
    result = subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr
    if name == "kernel-example":
        relevance = re.search(r"component relevance:\s*\[(.*)\]", result.stdout)
        assert relevance is not None, result.stdout
        values = [float(v) for v in relevance.group(1).split(",")]
        assert max(values) == values[-1]  # the objective depends on the last component
