"""``python -m benchmarks.search --quick`` runs end to end: a real ``gmmbo serve``, Optuna,
cma and random search on both tasks of the simulator, with resuming, merging and a failed
run that is recorded instead of stopping the benchmark."""

from __future__ import annotations

import itertools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]
METHODS = ("gmm-ard", "gmm", "euclidean", "optuna-gp", "optuna-tpe", "cma-es", "random")
GOALS = {"f1": "maximize", "f2": "minimize"}
BUDGET = 6
PNG = b"\x89PNG\r\n\x1a\n"


def run_search(
    out: Path, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.search", "--quick", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )


def load(out: Path) -> dict[str, Any]:
    results: dict[str, Any] = json.loads((out / "search.json").read_text())
    return results


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("search")
    result = run_search(out)
    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    return out, result.stdout


def test_every_method_ran_on_both_tasks(quick_run: tuple[Path, str]) -> None:
    results = load(quick_run[0])
    keys = sorted((r["task"], r["method"], r["seed"]) for r in results["runs"])
    assert keys == sorted((t, m, 0) for t in GOALS for m in METHODS)
    for run in results["runs"]:
        assert run["status"] == "ok", run["error"]
        assert run["goal"] == GOALS[run["task"]]
        assert run["budget"] == BUDGET


def test_curves_are_the_running_best_of_the_rollouts(quick_run: tuple[Path, str]) -> None:
    for run in load(quick_run[0])["runs"]:
        curve, values = run["best_so_far"], run["values"]
        assert len(curve) == len(values) == len(run["f1"]) == len(run["f2"]) == BUDGET
        assert run["failed_rollouts"] == 0 and None not in curve
        # The objective is the task's cost, as rolled out.
        assert values == run[run["task"]]
        # As a cost (f1 is maximised), the curve never goes up, and it is the running best.
        sign = -1.0 if run["goal"] == "maximize" else 1.0
        costs = [sign * v for v in curve]
        assert all(b <= a for a, b in itertools.pairwise(costs))
        assert costs == [min(sign * v for v in values[: i + 1]) for i in range(BUDGET)]
        assert all(v >= 0.0 for v in run["f1"] + run["f2"])
        # Every method searched the same 20-dimensional unit cube.
        assert len(run["u"]) == BUDGET
        assert all(len(u) == 20 and all(0.0 <= x <= 1.0 for x in u) for u in run["u"])
        assert run["wall_time_s"] >= run["rollout_time_s"] > 0.0


def test_service_runs_went_through_the_service(quick_run: tuple[Path, str]) -> None:
    runs = [r for r in load(quick_run[0])["runs"] if r["method"] in ("gmm-ard", "gmm", "euclidean")]
    assert len(runs) == 6
    assert len({r["extra"]["study_id"] for r in runs}) == 6
    for run in runs:
        assert run["extra"]["n_initial"] == 3  # the quick mode's small design
        model = run["extra"]["model"]
        assert model["kernel"] == run["method"]
        assert model["n_observations"] == BUDGET
    # Same seed, same Sobol design: the three kernels start from the same policies.
    for task in GOALS:
        starts = [r["u"][:3] for r in runs if r["task"] == task]
        assert starts[0] == starts[1] == starts[2]


def test_table_and_pictures_are_written(quick_run: tuple[Path, str]) -> None:
    out, stdout = quick_run
    table = (out / "search.md").read_text()
    assert "| task | method | runs | final best, median (IQR) |" in table
    for label in ("gmmbo gmm-ard", "Optuna GPSampler", "Optuna TPE", "CMA-ES", "random search"):
        assert table.count(f"| {label}") == 2, label  # one row per task
        assert label in stdout
    summary = load(out)["summary"]
    assert set(summary) == set(GOALS)
    for task, block in summary.items():
        # Random search reaches its own final median within the budget, by definition.
        reach = block["rows"]["random"]["to_random_median"]
        assert reach["n_seeds"] == reach["n_reached"] == 1
        assert reach["median_curve"] == reach["per_seed"][0] <= BUDGET
        random_run = next(
            r for r in load(out)["runs"] if r["task"] == task and r["method"] == "random"
        )
        assert block["random_final_median"] == random_run["best_so_far"][-1]
    machine = load(out)["invocations"][0]["machine"]
    assert machine["cores"] >= 1 and machine["optuna"] and machine["cma"]
    for name in ("search.png", "search_final.png"):
        png = (out / name).read_bytes()
        assert png[:8] == PNG and len(png) > 10_000


def test_a_second_run_resumes_and_merges(quick_run: tuple[Path, str], tmp_path: Path) -> None:
    out = tmp_path / "copy"
    out.mkdir()
    (out / "search.json").write_text((quick_run[0] / "search.json").read_text())
    before = {(r["task"], r["method"], r["seed"]): r for r in load(out)["runs"]}
    result = run_search(out, "--methods", "random,cma-es", "--seeds", "0-1")
    assert result.returncode == 0, result.stderr[-4000:]
    after = {(r["task"], r["method"], r["seed"]): r for r in load(out)["runs"]}
    # Seed 0 was kept as it was (not rerun); seed 1 was added for the two methods.
    assert set(after) == set(before) | {(t, m, 1) for t in GOALS for m in ("random", "cma-es")}
    for key, run in before.items():
        assert after[key]["finished_at"] == run["finished_at"]
        assert after[key]["u"] == run["u"]
    assert "4 runs already in" in result.stdout
    assert len(load(out)["invocations"]) == 2
    # Another budget is another benchmark: refused rather than mixed.
    mixed = run_search(out, "--budget", "5", "--methods", "random")
    assert mixed.returncode != 0
    assert "--fresh" in mixed.stderr


def test_a_failed_run_is_recorded_and_the_others_go_on(tmp_path: Path) -> None:
    # A setting the service refuses at start-up: `gmmbo serve` exits, the run fails.
    result = run_search(
        tmp_path,
        "--methods",
        "gmm,random",
        "--tasks",
        "f2",
        env={"GMMBO_GP_FIT_MODE": "no-such-mode"},
    )
    assert result.returncode == 0, result.stderr[-4000:]
    runs = {r["method"]: r for r in load(tmp_path)["runs"]}
    assert runs["gmm"]["status"] == "failed"
    assert "did not start" in runs["gmm"]["error"]
    assert runs["random"]["status"] == "ok" and len(runs["random"]["best_so_far"]) == BUDGET
    table = (tmp_path / "search.md").read_text()
    assert "Failed runs:" in table and "f2 gmm seed 0: LocalServiceError" in table
    assert "| f2 (min) | gmmbo gmm | 0 (+1 failed) |" in table


def test_model_check_scores_every_kernel_on_both_tasks(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.search", "--model-check", "--quick", "--out", tmp_path],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    report = json.loads((tmp_path / "search_model_check.json").read_text())
    rows = report["rows"]
    assert sorted((r["task"], r["kernel"]) for r in rows) == sorted(
        (t, k) for t in GOALS for k in ("gmm-ard", "gmm", "euclidean")
    )
    for row in rows:
        assert row["n_train"] == 10
        assert -1.0 <= row["spearman"] <= 1.0 and row["r2"] <= 1.0
    moves = report["distance_moves"]
    assert len(moves) == 5 and all(v["p90"] >= v["median"] >= 0.0 for v in moves.values())
    assert "| f2 | euclidean | 10 |" in result.stdout
