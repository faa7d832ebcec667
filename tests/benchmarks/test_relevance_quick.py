"""The relevance benchmark's --quick mode writes its files and names the right components."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
K = 4  # the default task's components


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, Any]]:
    out = tmp_path_factory.mktemp("relevance")
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.relevance", "--quick", "--no-progress", "--out", out],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    return out, json.loads((out / "relevance.json").read_text())


def _matrix_shape(rows: list[list[float]]) -> tuple[int, int]:
    assert all(len(row) == len(rows[0]) for row in rows)
    return len(rows), len(rows[0])


def test_json_holds_experiments_x_components_per_cost(
    quick_run: tuple[Path, dict[str, Any]],
) -> None:
    _, results = quick_run
    n_experiments = len(results["seeds"])
    assert results["seeds"] == [0, 1]
    assert results["K"] == K
    assert results["n"] == 30
    assert results["sweep"] == [15, 30]
    for cost in ("f1", "f2"):
        for key in ("lengthscales", "relevance"):
            assert _matrix_shape(results[cost][key]) == (n_experiments, K), (cost, key)
        assert all(v > 0 for row in results[cost]["lengthscales"] for v in row)
        for row in results[cost]["relevance"]:
            assert sum(row) == pytest.approx(1.0)
            assert min(row) >= 0
        for n in results["sweep"]:
            block = results["by_n"][str(n)][cost]
            assert _matrix_shape(block["lengthscales"]) == (n_experiments, K)
    # The main N's results are the sweep's at that N.
    assert results["f2"]["relevance"] == results["by_n"]["30"]["f2"]["relevance"]
    for key in ("machine", "date", "timings", "settings", "simulator_sensitivity"):
        assert results[key], key


def test_pictures_are_written(quick_run: tuple[Path, dict[str, Any]]) -> None:
    out, _ = quick_run
    for name in ("relevance.png", "relevance_by_n.png"):
        png = out / name
        assert png.exists() and png.stat().st_size > 0, name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name


def test_relevance_names_the_component_the_simulator_measures(
    quick_run: tuple[Path, dict[str, Any]],
) -> None:
    """At N = 30, in every quick experiment, the largest relevance falls on the component
    whose pick-freeze total effect on the simulator dominates: component 2 (0-based 1) for
    f1 and 4 (0-based 3) for f2, as docs/simulator.md measures."""
    _, results = quick_run
    assert results["expected_component"] == {"f1": 1, "f2": 3}
    for cost, component in results["expected_component"].items():
        for row in results[cost]["relevance"]:
            assert max(range(K), key=row.__getitem__) == component, (cost, row)
