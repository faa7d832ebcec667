"""``python -m benchmarks.modelcheck --quick``: every kernel fitted by the service's own
``fit_model``, ``auto`` by ``fit_gp``, scored on held-out policies; resuming; skipped kernels
noted instead of crashing."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from benchmarks import modelcheck
from gmmbo.service.bo.model import KERNEL_NAMES
from gmmbo.service.bo.selection import SelectionSettings, candidate_kernels

ROOT = Path(__file__).resolve().parents[2]
TASK = modelcheck.QUICK_TASKS[0]
SIZES = modelcheck.QUICK_TRAIN
PNG = b"\x89PNG\r\n\x1a\n"


def run_check(out: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "benchmarks.modelcheck", "--quick", "--out", str(out), *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )


def load(out: Path) -> dict[str, Any]:
    results: dict[str, Any] = json.loads((out / "modelcheck.json").read_text())
    return results


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("modelcheck")
    result = run_check(out)
    assert result.returncode == 0, result.stderr[-4000:] + result.stdout[-4000:]
    return out, result.stdout


def test_every_kernel_is_scored_on_held_out_policies(quick_run: tuple[Path, str]) -> None:
    results = load(quick_run[0])
    records = {(r["task"], r["n_train"]): r for r in results["records"]}
    assert set(records) == {(TASK, n) for n in SIZES}
    space = modelcheck.get_space(TASK)
    expected = [k for k in modelcheck.KERNELS if k in KERNEL_NAMES]
    assert space.gmr is not None and "trajectory" in expected
    for record in records.values():
        assert "error" not in record
        assert list(record["kernels"]) == expected
        for row in record["kernels"].values():
            assert "error" not in row, row
            assert row["r2"] <= 1.0 and -1.0 <= row["spearman"] <= 1.0
            assert math.isfinite(row["loo_log_density"]) and math.isfinite(row["log_evidence"])
    # The evaluated objective is cached with the file: train pool + test + spare policies.
    data = results["data"][f"{TASK}/0"]
    assert len(data["values"]) == max(SIZES) + modelcheck.QUICK_TEST + modelcheck.SPARE


def test_auto_is_the_services_choice(quick_run: tuple[Path, str]) -> None:
    results = load(quick_run[0])
    space = modelcheck.get_space(TASK)
    minimum = SelectionSettings().min_observations
    for record in results["records"]:
        auto = record["auto"]
        if record["n_train"] < minimum:
            # Too few observations to compare: the service's default kernel, both criteria.
            assert not auto["compared"] and auto["chosen"] == "euclidean"
            assert modelcheck.decisions(record) is None
            continue
        assert auto["compared"]
        assert [c["kernel"] for c in auto["candidates"]] == list(candidate_kernels(space))
        assert auto["picks"][auto["criterion"]] == auto["chosen"]
        # fit_gp fits each candidate as fit_model does: the same scores and the same model.
        for candidate in auto["candidates"]:
            row = record["kernels"][candidate["kernel"]]
            assert candidate["loo_log_density"] == pytest.approx(row["loo_log_density"], abs=1e-6)
            assert candidate["log_evidence"] == pytest.approx(row["log_evidence"], abs=1e-6)
        assert auto["r2"] == pytest.approx(record["kernels"][auto["chosen"]]["r2"], abs=1e-6)
        decision = modelcheck.decisions(record)
        assert decision is not None
        best = max(auto["candidates"], key=lambda c: record["kernels"][c["kernel"]]["r2"])
        assert decision["best"] == best["kernel"]
        for name in modelcheck.CRITERIA:
            assert decision[name]["is_best"] == (decision[name]["pick"] == best["kernel"])
            assert decision[name]["r2_lost"] >= 0.0


def test_tables_and_picture(quick_run: tuple[Path, str]) -> None:
    out, stdout = quick_run
    text = (out / "modelcheck.md").read_text()
    assert "| task | n | seeds | trajectory | euclidean | ppk-smooth | gmm-ard | gmm |" in text
    for n in SIZES:
        assert text.count(f"| {TASK} | {n} |") == 2  # the R² row and the decision row
    assert "below min_observations" in text
    assert "**Verdict: " in text and "Verdict" in stdout
    summary = load(out)["summary"]
    assert summary["totals"]["loo"]["cases"] == summary["totals"]["evidence"]["cases"] == 1
    assert summary["verdict"] in ("loo", "evidence", "tie")
    png = (out / "modelcheck.png").read_bytes()
    assert png[:8] == PNG and len(png) > 10_000


def test_a_rerun_keeps_finished_records(quick_run: tuple[Path, str], tmp_path: Path) -> None:
    shutil.copy(quick_run[0] / "modelcheck.json", tmp_path / "modelcheck.json")
    before = {r["n_train"]: r for r in load(tmp_path)["records"]}
    again = run_check(tmp_path)
    assert again.returncode == 0, again.stderr[-4000:]
    assert f"{len(SIZES)} records already in" in again.stdout
    assert {r["n_train"]: r["finished_at"] for r in load(tmp_path)["records"]} == {
        n: r["finished_at"] for n, r in before.items()
    }
    # A record that is gone (or lacks a kernel) is redone; the others and the data are kept.
    results = load(tmp_path)
    results["records"] = [r for r in results["records"] if r["n_train"] != SIZES[0]]
    data = results["data"][f"{TASK}/0"]
    (tmp_path / "modelcheck.json").write_text(json.dumps(results))
    redo = run_check(tmp_path)
    assert redo.returncode == 0, redo.stderr[-4000:]
    after = {r["n_train"]: r for r in load(tmp_path)["records"]}
    assert set(after) == set(SIZES)
    assert after[SIZES[1]]["finished_at"] == before[SIZES[1]]["finished_at"]
    assert after[SIZES[0]]["kernels"]["euclidean"]["r2"] == pytest.approx(
        before[SIZES[0]]["kernels"]["euclidean"]["r2"]
    )
    assert load(tmp_path)["data"][f"{TASK}/0"] == data  # not evaluated again
    # Other settings are another check: refused rather than mixed.
    other = subprocess.run(
        [sys.executable, "-m", "benchmarks.modelcheck", "--out", str(tmp_path), "--tasks", TASK],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert other.returncode != 0 and "--fresh" in other.stderr


def test_unsupported_kernels_are_skipped_with_a_note(monkeypatch: pytest.MonkeyPatch) -> None:
    from gmmbo.client.schema import SpaceSpec
    from gmmbo.service.bo.space import PolicySpace

    spec = modelcheck.get_task(TASK).space()
    bare = PolicySpace.from_spec(SpaceSpec.model_validate({**spec.model_dump(), "gmr": None}))
    kernels, skipped = modelcheck.kernel_plan(bare)
    assert "trajectory" not in kernels and "gmr" in skipped["trajectory"]
    # A service that cannot fit ppk-smooth yet, and has no auto.
    monkeypatch.setattr(
        modelcheck, "supported_kernels", lambda: tuple(k for k in KERNEL_NAMES if k != "ppk-smooth")
    )
    monkeypatch.setattr(modelcheck, "auto_available", lambda: False)
    kernels, skipped = modelcheck.kernel_plan(modelcheck.get_space(TASK))
    assert "ppk-smooth" not in kernels and "KERNEL_NAMES" in skipped["ppk-smooth"]
    assert "auto" in skipped
    record = {
        "task": TASK,
        "seed": 0,
        "n_train": 10,
        "kernels": {k: {"r2": 0.5, "spearman": 0.7, "fit_seconds": 1.0} for k in kernels},
        "skipped": skipped,
    }
    results = {"settings": {"n_test": 40}, "records": [record], "data": {}}
    text = modelcheck.markdown(results, modelcheck.summarise(results))
    assert "skipped" in text and "ppk-smooth: not in gmmbo.service.bo.model.KERNEL_NAMES" in text
    assert "auto: gmmbo.service.bo.selection" in text
    assert "Verdict: none yet" in text
    # A record made without ppk-smooth is redone once the service can fit it.
    monkeypatch.undo()
    assert not modelcheck.cell_complete(record)
