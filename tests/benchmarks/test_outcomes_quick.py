"""``python -m benchmarks.outcomes --quick``: the harness of issue 14 part 5 runs, its
numbers agree with the rollouts it records, and a second invocation resumes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.outcomes import (
    F1_BOUND,
    F2_REFERENCE,
    QUICK_METHODS,
    hypervolume,
    main,
    quantile,
)


def test_hypervolume_of_a_small_front() -> None:
    # f1 up to 0.1: the second point's 0.25 below the reference; from 0.1 to 0.2: the
    # first's 0.2. The third is dominated.
    points = [(0.2, F2_REFERENCE - 0.2), (0.1, F2_REFERENCE - 0.25), (0.05, F2_REFERENCE - 0.1)]
    assert hypervolume(points) == pytest.approx(0.1 * 0.25 + 0.1 * 0.2)
    assert hypervolume([(0.0, 0.0), (0.1, F2_REFERENCE)]) == 0.0  # on the reference point


def test_quartiles_lie_between_the_runs_and_keep_infinity() -> None:
    assert quantile([2.0, 1.0], 0.25) == pytest.approx(np.percentile([1.0, 2.0], 25))
    assert quantile([0.1, 0.4, 0.2, 0.9, 0.5], 0.75) == pytest.approx(0.5)
    assert quantile([1.0, float("inf")], 0.75) == float("inf")  # no feasible rollout
    assert quantile([1.0, 3.0, float("inf")], 0.25) == pytest.approx(2.0)


def test_the_quick_run_writes_consistent_results_and_resumes(tmp_path: Path) -> None:
    assert main(["--quick", "--out", str(tmp_path)]) == 0
    body = json.loads((tmp_path / "outcomes.json").read_text())
    expected = {(p, m) for p, methods in QUICK_METHODS.items() for m in methods}
    assert {(r["problem"], r["method"]) for r in body["runs"]} == expected
    for run in body["runs"]:
        assert len(run["f2"]) == len(run["curve"]) == 4
        if run["problem"] == "noisy":
            # The curve is the best observed mean; the reported best's true cost comes
            # from other rollouts, so it is a positive distance but not one of the means.
            assert run["curve"] == list(np.minimum.accumulate(run["f2"]))
            assert run["final"] == run["reported"]["default"] > 0
            assert run["final"] not in run["f2"]
            continue
        pairs = list(zip(run["f1"], run["f2"], strict=True))
        if run["problem"] == "front":
            assert run["curve"] == sorted(run["curve"])  # the hypervolume never shrinks
            assert run["final"] == pytest.approx(hypervolume(pairs))
        else:
            feasible = [f2 for f1, f2 in pairs if f1 >= F1_BOUND]
            assert run["infeasible"] == 4 - len(feasible)
            assert run["final"] == (min(feasible) if feasible else None)
    (service,) = [r for r in body["runs"] if r["problem"] == "noisy" and r["method"] == "service"]
    assert set(service["reported"]) == {"default", "model", "observed"}
    assert service["reported"]["default"] == service["reported"]["model"]  # a noisy study
    assert set(body["summary"]) == {"front", "constrained", "noisy"}
    assert (tmp_path / "outcomes.png").stat().st_size > 0
    assert "| gmmbo | 1 |" in (tmp_path / "outcomes.md").read_text()

    # A second invocation finds every run done: nothing reruns, the results stay.
    assert main(["--quick", "--out", str(tmp_path)]) == 0
    again = json.loads((tmp_path / "outcomes.json").read_text())
    assert again["runs"] == body["runs"]
    # --report-only redraws the table from the runs, running nothing.
    (tmp_path / "outcomes.md").unlink()
    assert main(["--quick", "--report-only", "--seeds", "1", "--out", str(tmp_path)]) == 0
    assert "| gmmbo | 1 |" in (tmp_path / "outcomes.md").read_text()
    redrawn = json.loads((tmp_path / "outcomes.json").read_text())
    assert redrawn["runs"] == body["runs"] and redrawn["machine"] == body["machine"]
    # Another budget in the same directory is refused, not mixed in.
    with pytest.raises(SystemExit, match="budget 4"):
        main(["--budget", "5", "--out", str(tmp_path)])
