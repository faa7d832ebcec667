"""``python -m benchmarks.latency --quick`` runs end to end against a real ``gmmbo serve``."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[2]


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


def test_both_systems_have_positive_figures_at_every_level(quick_run: tuple[Path, str]) -> None:
    report = report_of(quick_run)
    levels = report["config"]["levels"]
    assert levels == [10, 20]
    assert [g["level"] for g in report["gmmbo"]["levels"]] == levels
    assert [o["level"] for o in report["optuna"]["levels"]] == levels
    for gmmbo, optuna in zip(report["gmmbo"]["levels"], report["optuna"]["levels"], strict=True):
        for pace in ("settled", "back-to-back"):
            assert gmmbo[pace]["ask"]["n"] == 2
            assert all(v > 0 for v in gmmbo[pace]["ask_s"] + gmmbo[pace]["tell_s"])
            assert gmmbo[pace]["ask"]["p50"] > 0 and gmmbo[pace]["ask"]["p95"] > 0
            # Every measured ask came from the GP, not from the initial Sobol design.
            assert gmmbo[pace]["source"] == ["gp", "gp"]
        assert gmmbo["tell"]["n"] == 4
        assert 0 < gmmbo["tell"]["p50"] <= gmmbo["tell"]["p95"] <= gmmbo["tell"]["p99"]
        assert optuna["ask"]["n"] == 4
        assert all(v > 0 for v in optuna["ask_s"])
        # Both systems asked with the same number of completed trials.
        completed = gmmbo["settled"]["completed_before_ask"]
        completed = completed + gmmbo["back-to-back"]["completed_before_ask"]
        assert optuna["completed_before_ask"] == completed
        assert completed[0] == gmmbo["level"]


def test_table_ratios_and_machine_are_reported(quick_run: tuple[Path, str]) -> None:
    stdout = quick_run[1]
    report = report_of(quick_run)
    assert [row["trials"] for row in report["table"]] == [10, 20]
    for row in report["table"]:
        expected = row["settled"]["p50"] / row["optuna_ask"]["p50"]
        assert row["ratio_settled"] == pytest.approx(expected)
    machine = report["machine"]
    assert machine["cpu_model"] and machine["cores"] >= 1
    assert len(machine["load_average_at_start"]) == 3
    assert report["config"]["d"] == 39  # K = 4, D = 3, full covariances, learned weights
    assert "| trials | gmmbo ask p50 / p95, settled (s) |" in stdout
    assert stdout.count("\n| 10 |") == 1 and stdout.count("\n| 20 |") == 1


def test_the_plot_is_a_png(quick_run: tuple[Path, str]) -> None:
    png = quick_run[0] / "latency.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 5000
