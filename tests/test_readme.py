"""The README's code examples run as written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from gmmbo.commands.local_service import LocalService
from tests import readme_shell
from tests.conftest import SERVE_EFFORT

README = Path(__file__).resolve().parents[1] / "README.md"
EXAMPLE = re.compile(
    r"<!-- readme-test: (?P<name>[\w-]+)(?P<server> \(needs a server\))? -->\s*"
    r"```python\n(?P<code>.*?)```",
    re.S,
)


def readme_examples() -> dict[str, tuple[str, bool]]:
    return {m["name"]: (m["code"], bool(m["server"])) for m in EXAMPLE.finditer(README.read_text())}


def test_the_readme_has_its_examples_and_commands() -> None:
    text = README.read_text()
    assert {"kernel-example", "sdk-example"} <= set(readme_examples())
    assert "make demo" in text and "make test" in text


def run_example(code: str, tmp_path: Path, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "example.py"
    script.write_text(code)
    return subprocess.run(
        [sys.executable, str(script)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
        env=env,
    )


def test_the_kernel_example_names_the_component_the_objective_depends_on(tmp_path: Path) -> None:
    code, _ = readme_examples()["kernel-example"]
    result = run_example(code, tmp_path, dict(os.environ))
    assert result.returncode == 0, result.stderr
    relevance = re.search(r"component relevance:\s*\[(.*)\]", result.stdout)
    assert relevance is not None, result.stdout
    values = [float(v) for v in relevance.group(1).split(",")]
    assert max(values) == values[-1]  # the objective depends on the last component


def test_the_sdk_example_runs_against_a_real_service(tmp_path: Path) -> None:
    code, needs_server = readme_examples()["sdk-example"]
    assert needs_server
    (tmp_path / "service").mkdir()
    with LocalService(tmp_path / "service") as service:
        env = {**os.environ, "GMMBO_URL": service.url}
        env.pop("GMMBO_API_KEY", None)
        result = run_example(code, tmp_path, env)
    assert result.returncode == 0, result.stderr
    numbers = sorted(int(n) for n in re.findall(r"^trial +(\d+) by ", result.stdout, re.M))
    assert numbers == list(range(16))
    assert re.search(r"^best cost [0-9.e+-]+ at trial \d+$", result.stdout, re.M), result.stdout


@pytest.mark.parametrize(
    "path", ["docs/kernels.md", "docs/latency.md", "docs/simulator.md", "docs/client.md"]
)
def test_the_docs_the_readme_links_exist(path: str) -> None:
    assert path in README.read_text()
    assert (README.parent / path).is_file()


# A dozen GP asks on a `gmmbo serve` at its full acquisition effort, and a python process
# per `gmmbo rollout`: over 600 s on 2 busy cores (load 10-16), so the walk-through's own
# limit (readme_shell.run, 900 s) applies rather than pytest's default.
@pytest.mark.timeout(1200)
def test_the_walkthrough_runs_as_written_and_prints_what_the_readme_shows(
    tmp_path: Path,
) -> None:
    """Every ``$`` command of the HTTP walk-through, pasted into one bash in a fresh
    directory (``tests/readme_shell.py``): each exits 0, prints what the README shows (up
    to ids, times and numbers), and the service it started stops without a traceback."""
    found = readme_shell.commands()
    texts = [command.text for command in found]
    assert texts[0].startswith("source .venv/bin/activate")
    assert any(t.startswith("gmmbo serve") and " > serve.log 2>&1 &" in t for t in texts)
    assert any(t.startswith("gmmbo wait") for t in texts)
    assert texts[-1].startswith("kill %1")
    ran = readme_shell.run(found, tmp_path, settings=SERVE_EFFORT)
    failed = [(t, s) for t, s in zip(texts, ran.statuses, strict=True) if s != 0]
    assert failed == [], ran.stderr
    problems = readme_shell.mismatches(found, ran)
    assert problems == [], "\n\n".join(problems)
    log = (tmp_path / "serve.log").read_text()
    assert "Application shutdown complete" in log
    assert "Traceback" not in log


def test_the_route_table_lists_every_operation_of_the_api(tmp_path: Path) -> None:
    from gmmbo.service.app import create_app
    from gmmbo.service.settings import Settings

    app = create_app(Settings(database_url=f"sqlite:///{tmp_path / 'unused.db'}"))
    document = app.openapi()
    table = README.read_text().split("### Routes", 1)[1].split("###", 1)[0]
    rows = set(re.findall(r"^\| `(\w+)` \| `([^`]+)`", table, re.M))
    operations = {
        (method.upper(), path.replace("{study_id}", "{id}"))  # the table's shorter name
        for path, methods in document["paths"].items()
        for method in methods
        if method in {"get", "post", "put", "patch", "delete"}
    }
    assert operations - rows == set(), "routes missing from the README's table"
