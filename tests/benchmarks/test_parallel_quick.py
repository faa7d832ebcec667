"""``python -m benchmarks.parallel --quick``: two workers on one study with and without
prepared suggestions, every ask timed; the service without them serves none."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from benchmarks.parallel import rollouts_to_reach

ROOT = Path(__file__).resolve().parents[2]


def test_the_quick_run_records_every_ask_and_the_prepared_ones(tmp_path: Path) -> None:
    command = [sys.executable, "-m", "benchmarks.parallel", "--quick", "--out", str(tmp_path)]
    command += ["--target", "0.05"]
    result = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    report = json.loads((tmp_path / "parallel.json").read_text())
    runs = {run["lag"]: run for run in report["runs"]}
    assert sorted(runs) == [0, 2]
    for run in runs.values():
        assert len(run["values"]) == 12 and None not in run["values"]
        # One ask per trial at least (a worker's last ask may find the budget spent).
        assert run["asks"] >= 12 and len(run["ask_seconds"]) == run["asks"]
        assert run["final_best"] == min(run["values"])  # T0-f2 is minimised
        assert run["rollouts_to_target"] == rollouts_to_reach(run["values"], 0.05, "minimize")
    assert runs[0]["asks_prepared"] == 0  # GMMBO_PREPARED_MAX_LAG=0: nothing prepared
    table = (tmp_path / "parallel.md").read_text()
    assert "| 0 | 1 |" in table and "| 2 | 1 |" in table
    assert "rollouts to reach target" in table
    # Resumes: a second invocation finds both runs and computes nothing.
    again = subprocess.run(command, capture_output=True, text=True, timeout=900, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-4000:]
    assert json.loads((tmp_path / "parallel.json").read_text())["runs"] == report["runs"]


def test_rollouts_to_reach_counts_every_trial_asked_up_to_the_first_good_enough() -> None:
    values = [3.0, None, 2.0, 0.5, 0.1]
    assert rollouts_to_reach(values, 0.5, "minimize") == 4  # the failed one counts too
    assert rollouts_to_reach(values, 0.05, "minimize") is None
    assert rollouts_to_reach(values, 2.5, "maximize") == 1
    assert rollouts_to_reach([], 1.0, "minimize") is None
