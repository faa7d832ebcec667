"""``python -m benchmarks.search --quick`` runs end to end: a real ``gmmbo serve`` with every
service kernel, Optuna, Ax, SAASBO, cma and random search on the suite's tasks, with
resuming, merging, the "Done when" check and a failed run that is recorded instead of
stopping the benchmark."""

from __future__ import annotations

import itertools
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import torch

from benchmarks import search
from gmmbo.client.schema import SpaceSpec

ROOT = Path(__file__).resolve().parents[2]
METHODS = search.METHODS
SERVICE = search.SERVICE_KERNELS
HEAVY_TASK = "T0-f1"  # maximised: the running best must go up
CHEAP = ("random", "cma-es")
BUDGET = 5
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
    """Every method on one task (the expensive part)."""
    out = tmp_path_factory.mktemp("search")
    result = run_search(out, "--tasks", HEAVY_TASK)
    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    return out, result.stdout


@pytest.fixture(scope="module")
def merged_run(quick_run: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The quick run's file, then two cheap methods on every task for seeds 0-1 merged in
    (``f1`` given by its old name)."""
    out = tmp_path_factory.mktemp("merged")
    shutil.copy(quick_run[0] / "search.json", out / "search.json")
    tasks = ",".join("f1" if t == "T0-f1" else t for t in search.TASKS)
    result = run_search(out, "--methods", ",".join(CHEAP), "--seeds", "0-1", "--tasks", tasks)
    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    assert f"{len(CHEAP)} runs already in" in result.stdout
    return out


def test_every_method_ran(quick_run: tuple[Path, str]) -> None:
    results = load(quick_run[0])
    keys = sorted((r["task"], r["method"], r["seed"]) for r in results["runs"])
    assert keys == sorted((HEAVY_TASK, m, 0) for m in METHODS)
    for run in results["runs"]:
        if run["method"] in search.CENTRE_METHODS:  # T0's space has no centre to bound
            assert run["status"] == "skipped" and "no centre" in run["error"]
            continue
        assert run["status"] == "ok", run["error"]
        assert (run["goal"], run["metric"]) == ("maximize", "f1")
        assert run["budget"] == BUDGET


def test_curves_are_the_running_best_in_the_goal_direction(merged_run: Path) -> None:
    runs = [r for r in load(merged_run)["runs"] if r["status"] != "skipped"]
    assert {r["goal"] for r in runs} == {"maximize", "minimize"}
    for run in runs:
        curve, values = run["best_so_far"], run["values"]
        assert len(curve) == len(values) == len(run["metrics"]) == BUDGET
        # Rollouts fail only on the tasks made to fail (F1's joint limit, A1F's contact).
        assert run["failed_rollouts"] == sum(v is None for v in values)
        if run["task"] not in (*search.FAILING_TASKS, "A1F"):
            assert run["failed_rollouts"] == 0 and None not in curve
        # The objective is the task's metric, as evaluated (with the others alongside).
        assert values == [None if m is None else m[run["metric"]] for m in run["metrics"]]
        # In the goal direction the curve never gets worse, and it is the running best of
        # the completed rollouts (None before the first).
        pick = max if run["goal"] == "maximize" else min
        told = [[v for v in values[: i + 1] if v is not None] for i in range(BUDGET)]
        assert curve == [pick(t) if t else None for t in told]
        sign = 1.0 if run["goal"] == "maximize" else -1.0
        known = [c for c in curve if c is not None]
        assert all(sign * b >= sign * a for a, b in itertools.pairwise(known))
        # Every method searched the task's unit cube.
        d = search.get_space(run["task"]).dim
        assert len(run["u"]) == BUDGET
        assert all(len(u) == d and all(0.0 <= x <= 1.0 for x in u) for u in run["u"])
        assert run["wall_time_s"] >= run["rollout_time_s"] > 0.0


def test_service_runs_went_through_the_service(quick_run: tuple[Path, str]) -> None:
    runs = [r for r in load(quick_run[0])["runs"] if r["method"] in SERVICE]
    assert len(runs) == len(SERVICE)
    assert len({r["extra"]["study_id"] for r in runs}) == len(SERVICE)
    for run in runs:
        assert run["extra"]["n_initial"] == 3  # the quick mode's small design
        assert run["extra"]["kernel"] == run["method"]
        model = run["extra"]["model"]
        assert model["n_observations"] == BUDGET
        if run["method"] == "auto":
            assert model["requested_kernel"] == "auto"
            assert model["kernel"] in search.SINGLE_KERNELS
        else:
            assert model["kernel"] == run["method"]
        # Which kernel suggested each rollout: none for the 3 Sobol ones, then the GP's
        # (auto: euclidean, below its 10 observations to choose from).
        fitted = "euclidean" if run["method"] == "auto" else run["method"]
        assert run["extra"]["suggested_kernels"] == [None] * 3 + [fitted] * (BUDGET - 3)
        # Settled pace (the default): the benchmark waited for the refit after each tell.
        assert run["extra"]["pace"] == "settled"
        assert run["extra"]["idle_wait_s"] > 0.0
        # The code it measured: that of its invocation (the checkout's revision).
        assert run["revision"] == load(quick_run[0])["invocations"][-1]["machine"]["gmmbo_revision"]
    # Same seed, same Sobol design: the kernels start from the same policies.
    starts = [r["u"][:3] for r in runs]
    assert all(s == starts[0] for s in starts)


def test_peers_record_how_they_ran(quick_run: tuple[Path, str]) -> None:
    results = load(quick_run[0])
    runs = {r["method"]: r for r in results["runs"]}
    machine = results["invocations"][0]["machine"]
    assert machine["cores"] >= 1 and machine["optuna"] and machine["cma"]
    # GPSampler's greenlet (batched L-BFGS-B) is recorded per run and per machine.
    assert runs["optuna-gp"]["extra"]["greenlet"] is machine["greenlet_importable"]
    # The GPSampler control starts at the middle of the box, as the service and Ax do.
    assert runs["optuna-gp-centre"]["u"][0] == [0.5] * len(runs["optuna-gp"]["u"][0])
    assert runs["optuna-gp-centre"]["extra"]["enqueued"] == "the middle of the box"
    assert runs["optuna-gp"]["u"][0] != runs["optuna-gp-centre"]["u"][0]
    # Ax: its centre and Sobol points first (initialization budget 3), then its model.
    ax = runs["ax"]["extra"]
    assert ax["initialization_budget"] == 3 and machine["ax_platform"] == ax["ax"]
    nodes = ax["generation_nodes"]
    assert len(nodes) == BUDGET and "MBM" not in nodes[:3] and set(nodes[3:]) == {"MBM"}
    # SAASBO: the first points are the seed's scrambled Sobol design, then one NUTS fit.
    saas = runs["saasbo"]
    n_initial = saas["extra"]["n_initial"]
    d = len(saas["u"][0])
    sobol = torch.quasirandom.SobolEngine(d, scramble=True, seed=0).draw(n_initial).tolist()
    for got, want in zip(saas["u"][:n_initial], sobol, strict=True):
        assert got == pytest.approx(want, abs=1e-5)
    assert len(saas["extra"]["fit_seconds"]) == BUDGET - n_initial
    assert saas["extra"]["fit_seconds_total"] > 0.0
    assert len(saas["extra"]["median_lengthscales"]) == d


def test_tables_and_pictures_are_written(quick_run: tuple[Path, str]) -> None:
    out, stdout = quick_run
    table = (out / "search.md").read_text()
    assert "## Done when (issue 11), per task" in table
    assert f"### {HEAVY_TASK}: f1, maximised" in table
    lines = table.splitlines()
    for method in METHODS:
        label = search.LABELS[method]
        rows = [row for row in lines if row.startswith((f"| {label} |", f"| {label} ("))]
        assert len(rows) == 1, method
    assert "(NUTS " in table  # SAASBO's cost per run
    revision = load(out)["invocations"][-1]["machine"]["gmmbo_revision"]
    assert f"- auto: `{revision}` ×1" in lines  # the service's runs by revision
    assert f"- {HEAVY_TASK} seed 0: sobol×3, euclidean×2" in lines  # auto's kernel per rollout
    done_row = next(line for line in table.splitlines() if line.startswith(f"| {HEAVY_TASK} |"))
    assert done_row.count("yes") + done_row.count("no") == 4  # all four checks computed
    assert "Done when" in stdout
    summary = load(out)["summary"]
    assert set(summary) == {HEAVY_TASK}
    done = summary[HEAVY_TASK]["done_when"]
    assert done["best_peer"] in search.DONE_PEERS
    assert done["best_kernel"] in search.SINGLE_KERNELS
    random_run = next(r for r in load(out)["runs"] if r["method"] == "random")
    assert summary[HEAVY_TASK]["random_final_median"] == random_run["best_so_far"][-1]
    for name in ("search.png", "search_final.png"):
        png = (out / name).read_bytes()
        assert png[:8] == PNG and len(png) > 10_000


def test_a_second_run_resumes_and_merges(quick_run: tuple[Path, str], merged_run: Path) -> None:
    before = {search.run_key(r): r for r in load(quick_run[0])["runs"]}
    results = load(merged_run)
    after = {search.run_key(r): r for r in results["runs"]}
    new = {(t, m, s) for t in search.TASKS for m in CHEAP for s in (0, 1)}
    assert set(after) == set(before) | new
    for key, run in before.items():  # kept as they were, not rerun
        assert after[key]["finished_at"] == run["finished_at"]
        assert after[key]["u"] == run["u"]
    assert len(results["invocations"]) == 2
    # One table per task, with its goal.
    table = (merged_run / "search.md").read_text()
    for task in search.TASKS:
        assert table.count(f"### {task}: ") == 1, task
    assert set(results["summary"]) == set(search.TASKS)
    # Two seeds: the IQR spans the two finals (linear interpolation of numpy).
    row = results["summary"]["T1"]["rows"]["random"]
    finals = sorted(after[("T1", "random", s)]["best_so_far"][-1] for s in (0, 1))
    assert row["final_q1"] == pytest.approx(finals[0] + 0.25 * (finals[1] - finals[0]))
    assert row["final_median"] == pytest.approx(sum(finals) / 2)


def test_other_settings_and_old_files_are_refused(merged_run: Path, tmp_path: Path) -> None:
    # Another budget is another benchmark: refused rather than mixed.
    mixed = run_search(merged_run, "--budget", "4", "--methods", "random", "--tasks", "T1")
    assert mixed.returncode != 0 and "--fresh" in mixed.stderr
    # A file of the first version (tasks f1/f2, before the suite) is refused too.
    old = {"schema_version": 1, "settings": {"budget": 6}, "runs": []}
    (tmp_path / "search.json").write_text(json.dumps(old))
    refused = run_search(tmp_path, "--methods", "random", "--tasks", "T1")
    assert refused.returncode != 0 and "version 1" in refused.stderr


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
    assert {r["task"] for r in runs.values()} == {"T0-f2"}
    assert runs["gmm"]["status"] == "failed"
    assert "did not start" in runs["gmm"]["error"]
    assert runs["random"]["status"] == "ok" and len(runs["random"]["best_so_far"]) == BUDGET
    table = (tmp_path / "search.md").read_text()
    assert "Failed runs:" in table and "T0-f2 gmm seed 0: LocalServiceError" in table
    assert "| gmmbo gmm | 0 (+1 failed) |" in table
    # auto did not run: the "Done when" checks say n/a rather than guess.
    assert load(tmp_path)["summary"]["T0-f2"]["done_when"]["as_good_as_best_peer"] is None


# --------------------------------------------------------------------------------------------
# The pieces, without a run
# --------------------------------------------------------------------------------------------


def block(goal: str, **finals: tuple[float, float, float]) -> dict[str, Any]:
    """A task's summary with (q1, median, q3) of the final best per method."""
    rows = {
        m: {"n_runs": 5, "final_q1": q1, "final_median": med, "final_q3": q3}
        for m, (q1, med, q3) in finals.items()
    }
    return {"goal": goal, "rows": rows}


def test_done_when_minimising() -> None:
    done = search.done_when(
        block(
            "minimize",
            auto=(0.8, 1.0, 1.2),
            **{"optuna-gp": (1.5, 2.0, 2.5)},
            ax=(0.9, 1.1, 1.3),  # auto's median is not beyond ax's IQR
            **{"optuna-tpe": (3.0, 4.0, 5.0), "cma-es": (0.5, 0.9, 1.05)},
            euclidean=(0.4, 0.6, 0.95),  # the best kernel; auto is outside its IQR
            **{"gmm-ard": (1.0, 2.0, 3.0)},
        )
    )
    assert done["best_peer"] == "cma-es"
    assert done["as_good_as_best_peer"] is True  # 1.0 is inside cma-es's IQR (0.5-1.05)
    assert done["better_than_optuna-gp"] is True and done["better_than_ax"] is False
    assert done["better_than_gp_peers"] is False
    assert done["best_kernel"] == "euclidean" and done["within_best_kernel"] is False


def test_done_when_maximising() -> None:
    done = search.done_when(
        block(
            "maximize",
            auto=(0.05, 0.06, 0.07),
            **{"optuna-gp": (0.01, 0.02, 0.03)},
            ax=(0.02, 0.03, 0.04),
            **{"optuna-tpe": (0.04, 0.055, 0.058)},  # best peer, worse than auto
            trajectory=(0.05, 0.055, 0.065),  # best kernel, worse than auto
        )
    )
    assert done["best_peer"] == "optuna-tpe" and done["as_good_as_best_peer"] is True
    assert done["better_than_gp_peers"] is True
    assert done["best_kernel"] == "trajectory" and done["within_best_kernel"] is True
    # Without ax the strict check cannot be made.
    partial = search.done_when(block("maximize", auto=(1, 2, 3), **{"optuna-gp": (0, 0, 0)}))
    assert partial["better_than_optuna-gp"] is True and partial["better_than_ax"] is None
    assert partial["better_than_gp_peers"] is None and partial["best_kernel"] is None


def test_a_run_without_its_revision_takes_that_of_the_invocation_that_ran_it() -> None:
    def invocation(started: str, revision: str | None, *argv: str) -> dict[str, Any]:
        return {"started": started, "argv": list(argv), "machine": {"gmmbo_revision": revision}}

    invocations = [
        invocation("2026-12-01T10:00:00+00:00", "aaa", "--methods", "auto"),
        invocation("2026-12-01T11:00:00+00:00", "bbb", "--methods", "optuna-gp"),
        invocation("2026-12-02T10:00:00+00:00", "ccc"),  # every method
        invocation("2026-12-03T10:00:00+00:00", None, "--methods", "auto"),
    ]

    def run(finished: str, method: str = "auto", **fields: Any) -> dict[str, Any]:
        return {"method": method, "finished_at": finished, **fields}

    assert search.run_revision(run("2026-12-01T12:00:00+00:00"), invocations) == "aaa"
    assert search.run_revision(run("2026-12-02T12:00:00+00:00"), invocations) == "ccc"
    # Its own record wins; an invocation that did not record its revision leaves it unknown,
    # rather than borrowing an older invocation's.
    assert (
        search.run_revision(run("2026-12-02T12:00:00+00:00", revision="own"), invocations) == "own"
    )
    assert search.run_revision(run("2026-12-03T12:00:00+00:00"), invocations) is None
    assert search.run_revision(run("2026-11-30T12:00:00+00:00"), invocations) is None


def test_trajectory_is_skipped_without_gmr() -> None:
    spec = search.get_task("T1").space()
    assert spec.gmr is not None and search.service_skip_reason("trajectory", spec) is None
    bare = SpaceSpec.model_validate({**spec.model_dump(), "gmr": None})
    assert "gmr" in (search.service_skip_reason("trajectory", bare) or "")
    assert search.service_skip_reason("euclidean", bare) is None


def run_record(task: str, method: str, seed: int, stamp: str) -> dict[str, Any]:
    return {"task": task, "method": method, "seed": seed, "finished_at": stamp}


def test_parallel_invocations_merge_into_one_file(tmp_path: Path) -> None:
    path = tmp_path / "search.json"
    settings = search.SearchSettings.quick()
    first = search.new_results(settings)
    first["runs"] = [run_record("T1", "random", 0, "a")]
    first["invocations"] = [{"id": "1", "started": "1"}]
    search.save_results(path, first, {("T1", "random", 0)})
    # A second invocation that started before the first saved knows nothing of its run.
    second = search.new_results(settings)
    second["runs"] = [run_record("T2", "ax", 0, "b"), run_record("T1", "random", 0, "old")]
    second["invocations"] = [{"id": "2", "started": "2"}]
    search.save_results(path, second, {("T2", "ax", 0)})
    merged = json.loads(path.read_text())
    runs = {search.run_key(r): r["finished_at"] for r in merged["runs"]}
    # Each invocation's own run wins; the other's is kept.
    assert runs == {("T1", "random", 0): "a", ("T2", "ax", 0): "b"}
    assert [i["id"] for i in merged["invocations"]] == ["1", "2"]
    assert second["runs"] == merged["runs"]  # the caller sees the merged content


def test_task_names_and_aliases() -> None:
    assert search.parse_list("f1,T3,f2", search.TASKS, "--tasks", search.TASK_ALIASES) == [
        "T0-f1",
        "T3",
        "T0-f2",
    ]
    with pytest.raises(Exception, match="T9"):
        search.parse_list("T9", search.TASKS, "--tasks", search.TASK_ALIASES)
    assert math.isclose(search.f1_bound(), 0.0625)


def test_each_evaluation_of_a_run_draws_its_own_noise(tmp_path: Path) -> None:
    """T4's rollouts are stochastic: the k-th evaluation of a run uses seed base + k, so the
    same policy evaluated twice in a run gets two draws (and every method the same draws)."""
    task = search.suite_task("T4")
    space = search.get_space("T4")
    log = search.RunLog(task="T4", metric=task.metric, goal=task.goal)
    rollouts = search.Rollouts(task, space, log, evaluation_seed=0)
    policy = task.centre_policy()
    first, second = rollouts(policy), rollouts(policy)
    assert first is not None and second is not None and first != second
    assert first == task.evaluate(policy, seed=0)[task.metric]
    assert second == task.evaluate(policy, seed=1)[task.metric]


def test_the_adaptation_task_starts_the_peers_at_the_demonstration(tmp_path: Path) -> None:
    result = run_search(
        tmp_path, "--tasks", "A1", "--methods", "optuna-tpe,cma-es,random", "--cma-sigma0", "0.1"
    )

    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    results = load(tmp_path)
    runs = {r["method"]: r for r in results["runs"]}
    assert {r["task"] for r in runs.values()} == {"A1"} and results["settings"]["cma_sigma0"] == 0.1
    # The space's centre is the demonstration: Optuna tries it first, CMA-ES starts there.
    assert runs["optuna-tpe"]["u"][0] == pytest.approx([0.5] * 11, abs=1e-6)
    assert runs["optuna-tpe"]["metrics"][0]["contact"] == 1.0  # the demonstration collides
    assert runs["cma-es"]["extra"]["x0"] == "the space's centre"
    to_success = results["summary"]["A1"]["rows"]["random"]["to_success"]
    assert to_success["n_seeds"] == 1
    assert "Rollouts to success (no contact, within 1 cm)" in (tmp_path / "search.md").read_text()
    # The suite's tasks stay the default; A1 runs only when named.
    assert "A1" in search.TASKS and "A1" not in search.SUITE


def test_auto_with_a_trust_region_runs_on_a1f_where_contact_fails_the_rollout(
    tmp_path: Path,
) -> None:
    """``auto-tr``: the service's default kernel in a study with ``trust_region: {}``; on A1F
    the demonstration (trial 0) is a failed rollout, told as failed and counted."""
    # Seed 1: its first Sobol points clear the obstacle (seed 0's first 7 all touch it).
    result = run_search(tmp_path, "--tasks", "A1F", "--methods", "auto-tr", "--seeds", "1")

    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    (run,) = load(tmp_path)["runs"]
    assert run["status"] == "ok", run["error"]
    assert run["method"] == "auto-tr" and run["extra"]["kernel"] == "auto"
    assert run["values"][0] is None and run["failed_rollouts"] >= 1
    assert "RolloutAbortedError" in run["rollout_errors"][0]
    model = run["extra"]["model"]
    assert model["trust_region"] is not None and model["trust_region"]["length"] > 0


def test_auto_with_and_without_the_failure_model_run_on_f1(tmp_path: Path) -> None:
    """``auto-nofail`` is ``auto`` in a study with ``learn_failures: false`` (the service
    before the failure model); on F1 the elbow limit fails rollouts, told failed and counted."""
    result = run_search(tmp_path, "--tasks", "F1", "--methods", "auto,auto-nofail", "--seeds", "0")

    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    runs = {run["method"]: run for run in load(tmp_path)["runs"]}
    assert set(runs) == {"auto", "auto-nofail"}
    for method, learns in (("auto", True), ("auto-nofail", False)):
        run = runs[method]
        assert run["status"] == "ok", run["error"]
        assert run["extra"]["learn_failures"] is learns
        assert run["failed_rollouts"] == sum(v is None for v in run["values"]) >= 1
        assert all("RolloutAbortedError" in e for e in run["rollout_errors"])


def test_redo_stale_reruns_the_runs_whose_measured_code_differs(
    quick_run: tuple[Path, str], tmp_path: Path
) -> None:
    results = load(quick_run[0])
    current = results["invocations"][-1]["machine"]["gmmbo_revision"]
    for run in results["runs"]:
        if run["method"] == "random":
            run["revision"] = "older"  # a revision this repository does not know: stale
    (tmp_path / "search.json").write_text(json.dumps(results))

    result = run_search(
        tmp_path, "--tasks", HEAVY_TASK, "--methods", "random,cma-es", "--redo-stale"
    )

    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    before = {search.run_key(r): r for r in results["runs"]}
    after = {search.run_key(r): r for r in load(tmp_path)["runs"]}
    assert set(after) == set(before)
    random_key, cma_key = (HEAVY_TASK, "random", 0), (HEAVY_TASK, "cma-es", 0)
    assert after[random_key]["revision"] == current
    if current.endswith("-dirty"):  # uncommitted code: no run can be known to measure it
        assert "runs already in" not in result.stdout
        assert after[cma_key]["finished_at"] >= before[cma_key]["finished_at"]
    else:  # cma-es ran at this checkout's revision: kept as it was
        assert "1 runs already in" in result.stdout
        assert after[cma_key] == before[cma_key]


def test_runs_at_revisions_with_the_same_measured_code_are_current() -> None:
    revision = search.git_revision()
    assert revision is not None
    head = revision.removesuffix("-dirty")
    measured = search.measured_code(head)
    assert measured is not None
    # The last commit at or before HEAD that changed the measured paths measures HEAD's code.
    assert search.measured_code(measured[:7]) == measured
    touched = subprocess.run(
        ["git", "show", "--name-only", "--format=", measured],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    assert any(p == m or p.startswith(m + "/") for p in touched for m in search.MEASURED_PATHS)
    assert search.measured_code(head + "-dirty") is None
