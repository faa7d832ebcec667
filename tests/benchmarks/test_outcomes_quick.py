"""``python -m benchmarks.outcomes --quick``: the harness of issue 14 part 5 runs and its
numbers agree with the rollouts it records."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from benchmarks.outcomes import F1_BOUND, F2_REFERENCE, hypervolume, main


def test_hypervolume_of_a_small_front() -> None:
    # f1 up to 0.1: the second point's 0.25 below the reference; from 0.1 to 0.2: the
    # first's 0.2. The third is dominated.
    points = [(0.2, F2_REFERENCE - 0.2), (0.1, F2_REFERENCE - 0.25), (0.05, F2_REFERENCE - 0.1)]
    assert hypervolume(points) == pytest.approx(0.1 * 0.25 + 0.1 * 0.2)
    assert hypervolume([(0.0, 0.0), (0.1, F2_REFERENCE)]) == 0.0  # on the reference point


def test_the_quick_run_writes_consistent_results(tmp_path: Path) -> None:
    assert main(["--quick", "--out", str(tmp_path)]) == 0
    body = json.loads((tmp_path / "outcomes.json").read_text())
    methods = {(r["problem"], r["method"]) for r in body["runs"]}
    assert ("front", "service") in methods and ("constrained", "optuna-tpe") in methods
    for run in body["runs"]:
        assert len(run["f1"]) == len(run["f2"]) == len(run["curve"]) == 4
        pairs = list(zip(run["f1"], run["f2"], strict=True))
        if run["problem"] == "front":
            assert run["curve"] == sorted(run["curve"])  # the hypervolume never shrinks
            assert run["final"] == pytest.approx(hypervolume(pairs))
        else:
            feasible = [f2 for f1, f2 in pairs if f1 >= F1_BOUND]
            assert run["infeasible"] == 4 - len(feasible)
            assert run["final"] == (min(feasible) if feasible else None)
    assert set(body["summary"]) == {"front", "constrained"}
