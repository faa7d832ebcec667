"""What the benchmarks share: the machine description and the result files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks.machine_info import describe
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
