"""The benchmarks' --quick modes run, so the scripts don't rot."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def run_benchmark(module: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )


def test_kernel_benchmark_quick(tmp_path: Path) -> None:
    out = tmp_path / "kernels.json"
    result = run_benchmark("benchmarks.kernels", "--quick", "--out", str(out))
    assert result.returncode == 0, result.stderr
    figures = json.loads(out.read_text())
    timings = {k: v for k, v in figures.items() if k.endswith("_s")}
    assert {"gmm-ard_fit_20_s", "gmm_gram_40_s", "euclidean_fit_20_s"} <= set(timings)
    assert all(v > 0 for v in timings.values())
    assert "gmm-ard_gram_40_s" in result.stdout
    # The machine, as every benchmark records it (benchmarks.machine_info).
    recorded = figures["machine_info"]
    assert {"cpu_model", "cores", "load_average_at_start", "gmmbo_revision"} <= set(recorded)


def test_dashboard_benchmark_quick(tmp_path: Path) -> None:
    result = run_benchmark(
        "benchmarks.dashboard",
        "--quick",
        "--trials",
        "40",
        "--run-trials",
        "3",
        "--kernel",
        "euclidean",
        "--out",
        str(tmp_path),
    )
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "dashboard.json").read_text())
    assert report["settings"] == {"trials": 40, "run_trials": 3, "kernel": "euclidean", "loads": 1}
    assert set(report["page_load_median_seconds"]) == {"studies", "study_10k", "study_run", "trial"}
    assert all(seconds > 0 for seconds in report["page_load_median_seconds"].values())
    assert report["api_seconds"]["history_bytes"] > 40 * 20  # 40 trials' columns
    assert "| study_10k |" in (tmp_path / "dashboard.md").read_text()


def test_local_subset_benchmark_quick(tmp_path: Path) -> None:
    result = run_benchmark("benchmarks.local_subset", "--quick", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    report = json.loads((tmp_path / "local_subset.json").read_text())
    assert report["config"]["budget"] == 14 and report["config"]["subset"] == 10
    for arm in ("exact", "subset"):
        (run,) = report["runs"][arm]
        assert len(run["best"]) == 14 and len(run["cpu_s"]) == 14
        # The running best never gets worse (T0-f2 is minimised).
        assert all(b <= a for a, b in zip(run["best"], run["best"][1:], strict=False))
    assert report["runs"]["subset"][0]["max_exact"] == 10
    assert report["runs"]["exact"][0]["max_exact"] is None
    assert "median best after" in result.stdout


def test_cold_ask_benchmark_quick(tmp_path: Path) -> None:
    out = tmp_path / "cold_ask.json"
    result = run_benchmark("benchmarks.cold_ask", "--quick", "--gpsampler", "--out", str(out))
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["kernel"] == "ppk-smooth" and row["n"] == 12
    assert row["suggest_p50_s"] > 0 and row["pass_ms"] > 0 and row["ops"] > 50
    assert row["gpsampler_cpu_p50_s"] > 0
    assert "| ppk-smooth | 12 |" in result.stdout
    assert "GPSampler ask CPU s p50" in result.stdout


def test_acquisition_effort_benchmark_quick(tmp_path: Path) -> None:
    out = tmp_path / "effort.json"
    result = run_benchmark("benchmarks.acquisition_effort", "--quick", "--out", str(out))
    assert result.returncode == 0, result.stderr
    report = json.loads(out.read_text())
    (row,) = report["results"]
    assert row["task"] == "latency" and row["n"] == 12
    assert set(row["settings"]) == {"baseline", "it5", "reference"}
    baseline = row["settings"]["baseline"]
    # The baseline's suggestion is itself: distance 0, the model's correlation 1.
    assert baseline["distance"] == 0.0 and abs(baseline["correlation"] - 1.0) < 1e-9
    # Five iterations of two restarts do fewer evaluations than thirty of four.
    assert row["settings"]["it5"]["evaluations"] < baseline["evaluations"]
    assert report["settings"]["baseline"]["max_iterations"] == 30
    assert "| it5 |" in result.stdout


def test_batch_benchmark_quick(tmp_path: Path) -> None:
    out = tmp_path / "batch.json"
    result = run_benchmark("benchmarks.batch", "--quick", "--out", str(out))
    assert result.returncode == 0, result.stderr
    (row,) = json.loads(out.read_text())["rows"]
    assert row["n"] == 12 and row["q"] == 3 and row["first_equal"]
    for method in ("in_turn", "pool"):
        assert row[method]["cpu_p50_s"] > 0 and len(row[method]["log_ei"]) == 3
        assert row[method]["min_distance"] > 1e-6
    assert "| gmm-ard | 12 | 3 |" in result.stdout
