"""The stability benchmark's --quick mode runs and shows the paper's contrast (Fig. 2)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_stability_benchmark_quick(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "benchmarks.stability", "--quick", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=ROOT,
    )
    assert result.returncode == 0, result.stderr
    figures = json.loads((tmp_path / "stability.json").read_text())
    distances = figures["distances"]
    assert set(distances) == {"ppk", "kl-mc", "kl-variational", "jeffreys"}
    n_lengthscales = figures["config"]["n_lengthscales"]
    assert n_lengthscales == 7
    for curves in distances.values():
        for key in ("lengthscales", "median", "p10", "p90"):
            assert len(curves[key]) == n_lengthscales, key
    assert min(distances["ppk"]["median"]) >= -1e-9, distances["ppk"]["median"]
    assert any(
        min(distances[name]["median"]) < 0 or min(distances[name]["p10"]) < 0
        for name in ("kl-mc", "kl-variational", "jeffreys")
    )
    png = tmp_path / "stability.png"
    assert png.exists() and png.stat().st_size > 0
