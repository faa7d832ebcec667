"""The SDK example of docs/client.md runs as written, against the session's service."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY

DOC = Path(__file__).resolve().parents[2] / "docs" / "client.md"
EXAMPLE = re.compile(
    r"<!-- client-doc-test: (?P<name>[\w-]+) -->\s*```python\n(?P<code>.*?)```", re.S
)


def test_the_sdk_example_runs(service: LocalService, tmp_path: Path) -> None:
    examples = {m["name"]: m["code"] for m in EXAMPLE.finditer(DOC.read_text())}
    script = tmp_path / "example.py"
    script.write_text(examples["sdk-example"])
    env = {**os.environ, "GMMBO_URL": service.url, "GMMBO_API_KEY": API_KEY}
    result = subprocess.run(
        [sys.executable, "-W", "error", str(script)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,
        env=env,
    )
    assert result.returncode == 0, result.stderr
    trial_lines = re.findall(r"^trial +(\d+) by \S+: cost [0-9.e-]+$", result.stdout, re.M)
    assert sorted(int(n) for n in trial_lines) == list(range(16))
    assert re.search(r"^best cost [0-9.e-]+ at trial \d+$", result.stdout, re.M)
    relevance = re.search(r"component relevance: \[(.*)\]", result.stdout)
    assert relevance is not None, result.stdout
    assert len(relevance.group(1).split(",")) == 3
