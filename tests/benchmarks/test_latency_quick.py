"""``python -m benchmarks.latency --quick`` runs end to end against a real ``gmmbo serve``:
the default kernels (``auto`` and ``gmm-ard``) side by side with Optuna's GPSampler."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from typing import Any, get_args

import pytest

from benchmarks import latency
from gmmbo.client.schema import FittedKernelName

ROOT = Path(__file__).resolve().parents[2]
KERNELS = ["auto", "gmm-ard"]
LEVEL = 12
ASKS = 1  # per pace


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("latency")
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.latency", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr[-4000:]
    return out, result.stdout


def report_of(quick_run: tuple[Path, str]) -> dict[str, Any]:
    report: dict[str, Any] = json.loads((quick_run[0] / "latency.json").read_text())
    return report


def test_every_kernel_and_gpsampler_have_figures_at_every_level(
    quick_run: tuple[Path, str],
) -> None:
    report = report_of(quick_run)
    assert report["config"]["kernels"] == KERNELS
    levels = report["config"]["levels"]
    assert levels == [LEVEL]
    assert [o["level"] for o in report["optuna"]["levels"]] == levels
    studies = report["gmmbo"]["kernels"]
    assert list(studies) == KERNELS
    assert len({studies[k]["study_id"] for k in KERNELS}) == len(KERNELS)  # one study each
    for kernel in KERNELS:
        rows = studies[kernel]["levels"]
        assert [g["level"] for g in rows] == levels
        for gmmbo, optuna in zip(rows, report["optuna"]["levels"], strict=True):
            for pace in ("settled", "back-to-back"):
                assert gmmbo[pace]["ask"]["n"] == ASKS
                assert all(v > 0 for v in gmmbo[pace]["ask_s"] + gmmbo[pace]["tell_s"])
                assert all(c is not None and c >= 0 for c in gmmbo[pace]["ask_cpu_s"])
                # Every measured ask came from the GP, not from the initial Sobol design.
                assert gmmbo[pace]["source"] == ["gp"] * ASKS
            assert gmmbo["tell"]["n"] == 2 * ASKS
            assert 0 < gmmbo["tell"]["p50"] <= gmmbo["tell"]["p95"] <= gmmbo["tell"]["p99"]
            assert optuna["ask"]["n"] == 2 * ASKS
            assert all(v > 0 for v in optuna["ask_s"])
            # Every kernel's study and GPSampler asked with the same number of completed trials.
            completed = gmmbo["settled"]["completed_before_ask"]
            completed = completed + gmmbo["back-to-back"]["completed_before_ask"]
            assert optuna["completed_before_ask"] == completed
            assert completed == list(range(LEVEL, LEVEL + 2 * ASKS))


def test_settled_asks_record_the_kernel_their_model_had(quick_run: tuple[Path, str]) -> None:
    studies = report_of(quick_run)["gmmbo"]["kernels"]
    fitted = set(get_args(FittedKernelName))
    for kernel in KERNELS:
        row = studies[kernel]["levels"][0]
        settled = row["settled"]
        # GET /model between ask and tell: a model on every completed trial (the settled
        # pace waited for the refit), and no GET /model at the back-to-back pace.
        assert settled["model_n_observations"] == settled["completed_before_ask"]
        assert row["back-to-back"]["model_kernel"] == [None] * ASKS
        model = row["model_at_last_settled_ask"]
        assert model["requested_kernel"] == kernel
        assert model["kernel"] == settled["model_kernel"][-1]
        if kernel == "auto":
            assert set(settled["model_kernel"]) <= fitted
            assert model["selection"] in ("loo", "evidence")
            candidates = {c["kernel"] for c in model["candidates"]}
            # The space declares GMR, so auto weighs the trajectory kernel too.
            assert {"trajectory", "gmm-ard"} <= candidates <= fitted
        else:
            assert settled["model_kernel"] == [kernel] * ASKS
            assert model["candidates"] == [] and model["selection"] is None


def test_the_space_declares_gmr_and_greenlet_is_recorded(quick_run: tuple[Path, str]) -> None:
    report = report_of(quick_run)
    config = report["config"]
    assert config["d"] == 39  # K = 4, D = 3, full covariances, learned weights
    assert (config["K"], config["D"], config["covariance"], config["weights"]) == (
        4,
        3,
        "full",
        "learned",
    )
    assert config["gmr"]["inputs"] == [0]
    assert config["gmr"]["grid"] == {"low": -1.0, "high": 1.0, "n": 41}
    greenlet = report["machine"]["greenlet"]
    # The benchmark ran on this interpreter: it saw greenlet exactly when we can import it.
    importable = importlib.util.find_spec("greenlet") is not None
    assert greenlet["importable"] is importable
    assert greenlet["used_by_optuna"] is importable


def test_table_ratios_and_machine_are_reported(quick_run: tuple[Path, str]) -> None:
    stdout = quick_run[1]
    report = report_of(quick_run)
    rows = report["table"]
    assert [(row["trials"], row["kernel"]) for row in rows] == [(LEVEL, k) for k in KERNELS]
    by_kernel = {row["kernel"]: row for row in rows}
    for row in rows:
        expected = row["settled"]["p50"] / row["optuna_ask"]["p50"]
        assert row["ratio_settled"] == pytest.approx(expected)
        assert row["ratio_cpu"] == pytest.approx(
            row["cpu_settled"]["p50"] / row["optuna_cpu"]["p50"]
        )
        assert sum(row["settled_ran_on"].values()) == ASKS
    auto, ard = by_kernel["auto"], by_kernel["gmm-ard"]
    assert auto["auto_over_gmm_ard_cpu"] == pytest.approx(
        auto["cpu_settled"]["p50"] / ard["cpu_settled"]["p50"]
    )
    assert "auto_over_gmm_ard_cpu" not in ard
    assert ard["settled_ran_on"] == {"gmm-ard": ASKS}
    machine = report["machine"]
    assert machine["cpu_model"] and machine["cores"] >= 1
    assert len(machine["load_average_at_start"]) == 3
    assert len(machine["load_average_at_end"]) == 3
    assert "| trials | kernel | ask p50 / p95, settled (s) |" in stdout
    assert "| auto CPU / gmm-ard CPU |" in stdout
    for kernel in KERNELS:
        assert stdout.count(f"\n| {LEVEL} | {kernel} |") == 1


def test_the_plot_is_a_png(quick_run: tuple[Path, str]) -> None:
    png = quick_run[0] / "latency.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 5000


def test_kernels_option_takes_known_names_once() -> None:
    assert latency.parse_kernels("auto,gmm-ard") == ("auto", "gmm-ard")
    assert latency.parse_kernels("trajectory, euclidean") == ("trajectory", "euclidean")
    for bad in ("auto,bogus", "auto,auto", ""):
        with pytest.raises(SystemExit) as error:
            latency.main(["--kernels", bad, "--out", "/nonexistent"])
        assert error.value.code == 2


def test_the_growth_exponent_of_a_power_law() -> None:
    levels = [50, 100, 200, 500]
    assert latency.growth_exponent(levels, [3e-4 * n**1.5 for n in levels]) == pytest.approx(1.5)
    assert latency.growth_exponent([50], [1.0]) is None


def test_the_quick_run_reports_growth_per_system(quick_run: tuple[Path, str]) -> None:
    report = report_of(quick_run)
    systems = [entry["system"] for entry in report["growth"]]
    assert systems == [f"gmmbo {k}" for k in KERNELS] + ["GPSampler"]
    for entry in report["growth"]:
        assert entry["levels_exact"] == [LEVEL]  # one level: nothing to fit
        assert entry["wall_exponent_exact"] is None
    assert "exponent, wall" in quick_run[1]
