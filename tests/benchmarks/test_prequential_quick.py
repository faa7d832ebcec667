"""benchmarks.prequential: replaying a search's rollouts to score the kernels on them."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import torch

from benchmarks import prequential, search
from gmmbo.service.bo.selection import candidate_kernels

TASK = "T0-f2"


def fake_search(path: Path, n: int = 6) -> dict[str, Any]:
    """A search file with one run of random policies of ``TASK`` (really evaluated), one
    of them a failed rollout."""
    space = search.get_space(TASK)
    task = search.get_task(TASK)
    u = torch.rand(n, space.dim, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    values: list[float | None] = [
        float(task.evaluate(search.unit_policy(space, row.tolist()))[task.metric]) for row in u
    ]
    values[2] = None  # failed: dropped from the replay
    run = {
        "task": TASK,
        "method": "auto",
        "seed": 0,
        "status": "ok",
        "u": u.tolist(),
        "values": values,
    }
    results = {"runs": [run, {**run, "seed": 1, "status": "failed"}]}
    path.write_text(json.dumps(results))
    return run


def test_the_quick_replay_scores_every_candidate_and_resumes(tmp_path: Path) -> None:
    file = tmp_path / "search.json"
    run = fake_search(file)
    out = tmp_path / "out"
    argv = ["--search", str(file), "--out", str(out), "--quick"]
    assert prequential.main(argv) == 0
    results = json.loads((out / "prequential.json").read_text())
    (record,) = results["records"]  # the failed run is not replayed
    assert prequential.record_key(record) == (TASK, "auto", 0, 4)
    space = search.get_space(TASK)
    assert set(record["kernels"]) == set(candidate_kernels(space))
    for scores in record["kernels"].values():
        assert all(isinstance(scores[s], float) for s in ("loo", "evidence", "next"))
    # The checkpoint's 4 training points are the first 4 completed rollouts, the next one is
    # the rollout after the failed one.
    x, y = prequential.run_points(run)
    assert x.shape[0] == 5 and float(y[3]) == run["values"][4]
    table = (out / "prequential.md").read_text()
    assert f"| {TASK} | 1 |" in table and "| **all** | 1 |" in table
    # A second invocation keeps the record rather than fitting it again.
    assert prequential.main(argv) == 0
    again = json.loads((out / "prequential.json").read_text())
    assert again["records"] == results["records"] and len(again["invocations"]) == 2
    with pytest.raises(SystemExit, match="other settings"):
        prequential.main([*argv, "--horizon", "2"])


def test_each_rule_is_scored_against_the_kernel_that_predicted_the_next_rollouts_best() -> None:
    def record(task: str, **scores: tuple[float, float, float]) -> dict[str, Any]:
        kernels = {k: {"loo": a, "evidence": b, "next": c} for k, (a, b, c) in scores.items()}
        return {"task": task, "kernels": kernels}

    records = [
        # loo picks trajectory, evidence euclidean; trajectory predicted best.
        record("T1", euclidean=(0.1, 0.9, -1.0), trajectory=(0.5, 0.2, 0.5)),
        # loo picks euclidean, evidence trajectory; euclidean predicted best, by 2 nats.
        record("T2", euclidean=(0.7, 0.1, 1.0), trajectory=(0.2, 0.3, -1.0)),
        {"task": "T2", "kernels": {"euclidean": {"error": "x"}}},  # no fit: not a cell
    ]
    stats = prequential.summarise(records)
    assert stats["T1"]["rules"]["loo"] == {
        "n": 1,
        "best_share": 1.0,
        "mean_loss": 0.0,
        "median_loss": 0.0,
    }
    assert stats["T1"]["rules"]["evidence"]["mean_loss"] == pytest.approx(1.5)
    assert stats["T2"]["n_cells"] == 1
    assert stats["T2"]["rules"]["evidence"]["mean_loss"] == pytest.approx(2.0)
    assert stats["all"]["rules"]["loo"]["best_share"] == 1.0
    assert stats["all"]["rules"]["trajectory"]["best_share"] == 0.5
    assert stats["all"]["best_kernels"] == {"trajectory": 1, "euclidean": 1}
