"""What the benchmarks share: the machine description and the result files."""

from __future__ import annotations

import json
import math
import subprocess
from pathlib import Path

import pytest

from benchmarks.machine_info import describe, last_change
from benchmarks.results import write_json, write_text


def test_describe_puts_the_common_keys_first_then_the_benchmarks_own() -> None:
    machine = describe(torch_threads=1, gmmbo_revision="abc")
    assert list(machine)[:5] == [
        "cpu_model",
        "cores",
        "load_average_at_start",
        "platform",
        "python",
    ]
    assert list(machine)[5:] == ["torch_threads", "gmmbo_revision"]
    assert machine["cpu_model"] and machine["cores"] >= 1
    assert len(machine["load_average_at_start"]) == 3


def test_write_json_writes_the_report_whole_with_a_newline(tmp_path: Path) -> None:
    path = tmp_path / "new" / "bench.json"  # the directory is created
    report = {"when": tmp_path, "values": [1.5, 2.0]}

    assert write_json(path, report, indent=1) == path

    text = path.read_text()
    assert text.endswith("}\n") and '\n "values"' in text
    assert json.loads(text) == {"when": str(tmp_path), "values": [1.5, 2.0]}
    assert [p.name for p in path.parent.iterdir()] == ["bench.json"]  # no .tmp left


def test_a_refused_report_leaves_the_previous_file(tmp_path: Path) -> None:
    path = write_text(tmp_path / "bench.json", '{"old": true}\n')

    with pytest.raises(ValueError):
        write_json(path, {"value": math.nan}, allow_nan=False)

    assert json.loads(path.read_text()) == {"old": True}


def test_last_change_names_the_last_commit_that_touched_the_paths(tmp_path: Path) -> None:
    def git(*args: str) -> str:
        result = subprocess.run(
            ["git", "-c", "user.name=t", "-c", "user.email=t@t", *args],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            check=True,
        )
        return result.stdout.strip()

    def commit(path: str, text: str) -> str:
        (tmp_path / path).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / path).write_text(text)
        git("add", path)
        git("commit", "-q", "-m", path)
        return git("rev-parse", "HEAD")

    git("init", "-q")
    code = commit("service/a.py", "1")
    docs = commit("docs/a.md", "2")  # touches no measured path
    paths = ("service", "client")

    assert last_change(docs, paths, tmp_path) == code
    assert last_change(docs[:7], paths, tmp_path) == code  # a short hash, as runs record
    assert last_change(code, paths, tmp_path) == code
    newer = commit("client/b.py", "3")
    assert last_change(newer, paths, tmp_path) == newer
    assert last_change(docs, paths, tmp_path) == code  # an older revision keeps its own
    # Unknown: a dirty tree's code, a revision the repository does not have.
    assert last_change(docs[:7] + "-dirty", paths, tmp_path) is None
    assert last_change("0" * 40, paths, tmp_path) is None
