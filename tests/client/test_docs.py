"""The SDK example of docs/client.md runs as written, against the session's service."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from gmmbo.client import Client, GMMPolicy
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY

DOC = Path(__file__).resolve().parents[2] / "docs" / "client.md"
EXAMPLE = re.compile(
    r"<!-- client-doc-test: (?P<name>[\w-]+) -->\s*```python\n(?P<code>.*?)```", re.S
)


def run_example(
    name: str, service: LocalService, directory: Path, timeout: float
) -> subprocess.CompletedProcess[str]:
    """Run docs/client.md's example ``name`` as ``directory/example.py`` against ``service``."""
    examples = {m["name"]: m["code"] for m in EXAMPLE.finditer(DOC.read_text())}
    (directory / "example.py").write_text(examples[name])
    return subprocess.run(
        [sys.executable, "-W", "error", "example.py"],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=directory,
        env={**os.environ, "GMMBO_URL": service.url, "GMMBO_API_KEY": API_KEY},
    )


def test_the_sdk_example_runs(service: LocalService, tmp_path: Path) -> None:
    result = run_example("sdk-example", service, tmp_path, timeout=300)
    assert result.returncode == 0, result.stderr
    trial_lines = re.findall(r"^trial +(\d+) by \S+: cost [0-9.e-]+$", result.stdout, re.M)
    assert sorted(int(n) for n in trial_lines) == list(range(16))
    assert re.search(r"^best cost [0-9.e-]+ at trial \d+$", result.stdout, re.M)
    relevance = re.search(r"component relevance: \[(.*)\]", result.stdout)
    assert relevance is not None, result.stdout
    assert len(relevance.group(1).split(",")) == 3


def test_the_demonstration_example_runs_from_the_commands_to_the_study(
    service: LocalService, tmp_path: Path
) -> None:
    """`gmmbo rollout --demonstrations` → `gmmbo fit-demos` → SpaceSpec.around → optimize."""
    gmmbo = [sys.executable, "-m", "gmmbo.commands.cli"]
    with (tmp_path / "demos.json").open("w") as out:
        subprocess.run([*gmmbo, "rollout", "--demonstrations", "8"], stdout=out, check=True)
    with (tmp_path / "policy.json").open("w") as out:
        subprocess.run(
            [*gmmbo, "fit-demos", "demos.json", "--components", "4"],
            stdout=out,
            check=True,
            cwd=tmp_path,
        )

    result = run_example("demonstration-example", service, tmp_path, timeout=600)

    assert result.returncode == 0, result.stderr
    demo = re.search(r"^demonstration: cost ([0-9.]+), contact 1$", result.stdout, re.M)
    best = re.search(r"^best: cost ([0-9.]+), contact \d, [0-9.]+ cm", result.stdout, re.M)
    assert demo is not None and best is not None, result.stdout
    # The demonstration hits the obstacle (a cost above the 0.5 penalty); the search is no worse.
    assert float(demo.group(1)) > 0.5 and float(best.group(1)) <= float(demo.group(1))
    demonstration = GMMPolicy.model_validate_json((tmp_path / "policy.json").read_text())
    with Client(service.url, api_key=API_KEY) as client:
        (study,) = client.list_studies(name="adapt")
        trials = sorted(client.trials(study.id), key=lambda t: t.number)
    assert [t.status for t in trials] == ["completed"] * 10
    np.testing.assert_allclose(trials[0].policy.means, demonstration.means, atol=1e-9)
    np.testing.assert_allclose(trials[0].policy.weights, demonstration.weights, atol=1e-9)


def test_the_outcomes_example_runs(service: LocalService, tmp_path: Path) -> None:
    """docs/client.md's constrained (min f2 s.t. f1 >= 0.02) and two-objective studies."""
    result = run_example("outcomes-example", service, tmp_path, timeout=600)
    assert result.returncode == 0, result.stderr
    feasible = re.search(r"^(\d+) of 12 trials feasible$", result.stdout, re.M)
    best = re.search(r"^best f2 ([0-9.]+) m with f1 ([0-9.]+)$", result.stdout, re.M)
    assert feasible is not None and best is not None, result.stdout
    assert int(feasible.group(1)) >= 1 and float(best.group(2)) >= 0.02
    with Client(service.url, api_key=API_KEY) as client:
        (safe,) = client.list_studies(name="safe-reach")
        trials = client.trials(safe.id)
        (front_study,) = client.list_studies(name="reach-front")
        both = [t for t in client.trials(front_study.id) if t.values is not None]
    kept = [t for t in trials if t.values is not None and t.values["f1"] >= 0.02]
    assert len(kept) == int(feasible.group(1))
    assert float(best.group(1)) == pytest.approx(min(t.values["f2"] for t in kept), abs=1e-4)  # type: ignore[index]
    front = re.findall(r"^front: trial (\d+): f1 ([0-9.]+), f2 ([0-9.]+) m$", result.stdout, re.M)
    assert front
    values = {t.number: t.values for t in both}
    for number, _, _ in front:  # no trial of the study dominates a trial of the front
        v = values[int(number)]
        assert v is not None
        assert not any(
            o is not None and o["f1"] >= v["f1"] and o["f2"] <= v["f2"] and o != v
            for o in values.values()
        )
