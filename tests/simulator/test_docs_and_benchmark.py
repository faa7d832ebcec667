"""docs/simulator.md's Python example runs as written; the rollout benchmark's --quick runs."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_the_docs_python_example_runs(tmp_path: Path):
    text = (ROOT / "docs" / "simulator.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "docs/simulator.md lost its Python example"
    script = tmp_path / "example.py"
    script.write_text(blocks[0] + "\nprint(result.f1, result.f2)\n")
    done = subprocess.run(
        [sys.executable, str(script)], capture_output=True, text=True, cwd=tmp_path, timeout=300
    )
    assert done.returncode == 0, done.stderr
    f1, f2 = map(float, done.stdout.split())
    assert 0.0 <= f1 <= 0.0625 and f2 >= 0.0
    assert (tmp_path / "rollout.png").stat().st_size > 10_000


def test_rollout_benchmark_quick(tmp_path: Path):
    out = tmp_path / "rollout.json"
    done = subprocess.run(
        [sys.executable, "-m", "benchmarks.rollout", "--quick", "--out", str(out)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    report = json.loads(out.read_text())
    assert report["rollouts_per_second"] > 0 and report["servo_steps"] == 800
    assert "rollouts/s on one core" in done.stdout
