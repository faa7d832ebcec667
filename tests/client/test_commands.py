"""``gmmbo optimize`` and ``gmmbo demo`` end to end, as subprocesses, and every command's help.

``optimize`` runs against the session's service (``--server``, the key from
``GMMBO_API_KEY``); ``demo`` and the interrupted run start their own local service, and the
tests check that it is gone afterwards.
"""

from __future__ import annotations

import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from gmmbo.client import Client
from gmmbo.client.schema import ModelSummary, StudyPublic, TrialPublic
from gmmbo.commands.cli import SUBCOMMANDS, main
from gmmbo.commands.local_service import LocalService
from tests.client.conftest import API_KEY

ROOT = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
#: How long an interrupted ``gmmbo optimize`` may take to stop its service and write files.
STOP_TIMEOUT_SECONDS = 300


def gmmbo(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
        env={**os.environ, **(env or {})},
    )


def check_results(out: Path, *, n_trials: int, metric: str, goal: str) -> list[TrialPublic]:
    """The files of a finished search: they parse and agree with each other."""
    body = json.loads((out / "trials.json").read_text())
    study = StudyPublic.model_validate(body["study"])
    assert (study.objective.metric, study.objective.goal) == (metric, goal)
    assert study.space.n_components == 4
    trials = [TrialPublic.model_validate(t) for t in body["trials"]]
    assert [t.number for t in trials] == list(range(n_trials))
    for trial in trials:
        assert trial.status == "completed"
        assert trial.values is not None
        assert set(trial.values) == {"f1", "f2"}  # both costs are reported

    with (out / "trials.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert len(rows) == n_trials
    assert [int(r["number"]) for r in rows] == list(range(n_trials))
    assert [float(r[metric]) for r in rows] == [t.values[metric] for t in trials if t.values]
    best_so_far = [float(r[f"{metric}_best_so_far"]) for r in rows]
    expected = sorted(best_so_far, reverse=goal == "minimize")
    assert best_so_far == expected  # monotone in the right direction
    pick = min if goal == "minimize" else max
    assert best_so_far[-1] == pick(float(r[metric]) for r in rows)
    assert body["best_trial"] == [float(r[metric]) for r in rows].index(best_so_far[-1])

    for name in ("best_so_far.png", "best_rollout.png", "relevance.png"):
        data = (out / name).read_bytes()
        assert data.startswith(PNG_MAGIC), name
        assert len(data) > 5000, name
    model = ModelSummary.model_validate_json((out / "model.json").read_text())
    assert len(model.component_relevance) == 4
    assert sum(model.component_relevance) == pytest.approx(1.0, abs=1e-6)
    return trials


def test_optimize_f2_end_to_end(service: LocalService, tmp_path: Path) -> None:
    out = tmp_path / "f2"
    result = gmmbo(
        "optimize", "--task", "f2", "--budget", "6", "--n-initial", "3", "--workers", "2",
        "--seed", "1", "--server", service.url, "--out", str(out), "--name", "cli-f2",
        "--no-start-at-centre", env={"GMMBO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    trials = check_results(out, n_trials=6, metric="f2", goal="minimize")
    assert re.search(r"best f2 = [0-9.e-]+ m \(trial \d of 6\)", result.stdout), result.stdout
    assert len({t.worker_id for t in trials}) <= 2
    with Client(service.url, api_key=API_KEY) as client:
        (study,) = [s for s in client.list_studies() if s.name == "cli-f2"]
        assert (study.kernel, study.n_initial, study.seed) == ("auto", 3, 1)
        assert study.start_at_centre is False  # --no-start-at-centre: Sobol points only
        assert study.n_completed == 6
        model = ModelSummary.model_validate_json((out / "model.json").read_text())
        # auto with 6 observations: euclidean until there are enough to choose.
        assert (model.requested_kernel, model.kernel) == ("auto", "euclidean")


def test_optimize_f1_is_maximised(service: LocalService, tmp_path: Path) -> None:
    out = tmp_path / "f1"
    result = gmmbo(
        "optimize", "--task", "f1", "--budget", "3", "--kernel", "euclidean",
        "--server", service.url, "--out", str(out),
        env={"GMMBO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    check_results(out, n_trials=3, metric="f1", goal="maximize")
    model = json.loads((out / "model.json").read_text())
    assert model["kernel"] == "euclidean"
    assert model["component_lengthscales"] is None


def test_optimize_without_the_key_fails_with_the_services_message(
    service: LocalService, tmp_path: Path
) -> None:
    env = {k: v for k, v in os.environ.items() if k != "GMMBO_API_KEY"}
    result = subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "optimize", "--budget", "2",
         "--server", service.url, "--out", str(tmp_path / "x")],
        capture_output=True, text=True, timeout=120, cwd=ROOT, env=env,
    )  # fmt: skip
    assert result.returncode == 1
    assert "401 unauthorized" in result.stderr


def test_demo_runs_on_a_local_service_and_stops_it(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    result = gmmbo("demo", "--budget", "4", "--out", str(out))
    assert result.returncode == 0, result.stderr
    check_results(out, n_trials=4, metric="f2", goal="minimize")
    assert "pictures:" in result.stdout
    for name in ("best_so_far.png", "best_rollout.png", "relevance.png"):
        assert str(out / name) in result.stdout
    url = re.search(r"local service at (http://127\.0\.0\.1:\d+)", result.stderr)
    assert url is not None, result.stderr
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{url.group(1)}/healthz", timeout=5.0)


def _default_sigint() -> None:
    signal.signal(signal.SIGINT, signal.SIG_DFL)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_an_interrupted_search_stops_its_service_and_keeps_its_trials(
    tmp_path: Path, sig: signal.Signals
) -> None:
    out = tmp_path / "interrupted"
    process = subprocess.Popen(
        [sys.executable, "-m", "gmmbo.commands.cli", "optimize", "--budget", "1000", "--n-initial",
         "1000", "--out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        # As in a terminal: a suite started in the background by a non-interactive shell
        # inherits SIGINT ignored, and Python then never raises KeyboardInterrupt.
        preexec_fn=_default_sigint,
    )  # fmt: skip
    try:
        assert process.stderr is not None
        url = None
        for line in process.stderr:
            match = re.search(r"local service at (http://127\.0\.0\.1:\d+)", line)
            if match:
                url = match.group(1)
                break
        assert url is not None
        deadline = time.monotonic() + 120
        with Client(url) as client:
            while time.monotonic() < deadline:
                studies = client.list_studies()
                if studies and studies[0].n_completed >= 3:
                    break
                time.sleep(0.2)
        process.send_signal(sig)
        # Stopping the service and writing the files: seconds, but minutes on a loaded
        # machine (120 s was once not enough on 2 busy cores).
        _, stderr = process.communicate(timeout=STOP_TIMEOUT_SECONDS)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 130, stderr
    assert "interrupted" in stderr
    with (out / "trials.csv").open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    assert 3 <= len(rows) < 1000
    assert json.loads((out / "trials.json").read_text())["trials"]
    with pytest.raises(httpx.ConnectError):
        httpx.get(f"{url}/healthz", timeout=5.0)


@pytest.mark.parametrize("command", sorted(SUBCOMMANDS))
def test_every_command_says_what_it_does_with_an_example(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main([command, "--help"])
    assert exit_info.value.code == 0
    text = capsys.readouterr().out
    assert f"gmmbo {command}" in text
    assert "example" in text
    assert re.search(rf"^\s+gmmbo {command}\b", text, re.M), text  # an example line


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--budget", "0"], "--budget"),
        (["--workers", "0"], "--workers"),
        (["--n-initial", "0"], "--n-initial"),
    ],
)
def test_bad_options_are_refused_before_anything_starts(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = main(["optimize", *args, "--out", str(tmp_path / "never")])
    assert status == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_optimize_two_objectives_writes_the_front(service: LocalService, tmp_path: Path) -> None:
    out = tmp_path / "front"
    result = gmmbo(
        "optimize", "--objectives", "f1:max,f2:min", "--budget", "5", "--n-initial", "3",
        "--seed", "2", "--server", service.url, "--out", str(out), "--name", "cli-front",
        env={"GMMBO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    body = json.loads((out / "trials.json").read_text())
    study = StudyPublic.model_validate(body["study"])
    assert [(o.metric, o.goal) for o in study.objectives] == [
        ("f1", "maximize"),
        ("f2", "minimize"),
    ]
    values = {t["number"]: t["values"] for t in body["trials"]}
    assert len(values) == 5

    def dominated(v: dict[str, float]) -> bool:
        return any(o["f1"] >= v["f1"] and o["f2"] <= v["f2"] and o != v for o in values.values())

    front = [n for n, v in values.items() if not dominated(v)]
    assert body["pareto_front"] == front and front
    data = (out / "pareto_front.png").read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 5000
    assert not (out / "best_rollout.png").exists()  # a front has no single best
    assert f"Pareto front (f1 (maximize), f2 (minimize)): {len(front)} of 5 trials" in (
        result.stdout
    )
    assert len(re.findall(r"^  trial \d+: f1 = ", result.stdout, re.M)) == len(front)
    shown = gmmbo(
        "studies", "show", "cli-front", "--url", service.url, env={"GMMBO_API_KEY": API_KEY}
    )
    assert shown.returncode == 0, shown.stderr
    assert "objective  maximize f1, minimize f2" in shown.stdout
    assert f"front      {len(front)} trials" in shown.stdout

    key = {"GMMBO_API_KEY": API_KEY}
    modelled = gmmbo("studies", "model", "cli-front", "--metric", "f2", "--json",
                     "--url", service.url, env=key)  # fmt: skip
    assert modelled.returncode == 0, modelled.stderr
    of_f2 = ModelSummary.model_validate_json(modelled.stdout)
    assert of_f2.metric == "f2" and of_f2.n_observations == 5
    text = gmmbo("studies", "model", "cli-front", "--metric", "f2", "--url", service.url, env=key)
    assert text.returncode == 0, text.stderr
    assert "GP of      f2" in text.stdout
    bars = re.findall(r"^    component (\d+) +([\d.]+) %", text.stdout, re.M)
    assert [float(share) for _, share in bars] == pytest.approx(
        [100 * share for share in of_f2.component_relevance], abs=0.051
    )
    unmodelled = gmmbo("studies", "model", "cli-front", "--metric", "f9", "--url", service.url,
                       env=key)  # fmt: skip
    assert unmodelled.returncode == 1 and "metric" in unmodelled.stderr


def test_optimize_with_a_constraint_reports_the_best_feasible_trial(
    service: LocalService, tmp_path: Path
) -> None:
    out = tmp_path / "safe"
    result = gmmbo(
        "optimize", "--task", "f2", "--constraint", "f1>=0.02", "--budget", "5",
        "--n-initial", "3", "--seed", "0", "--server", service.url, "--out", str(out),
        env={"GMMBO_API_KEY": API_KEY},
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    body = json.loads((out / "trials.json").read_text())
    study = StudyPublic.model_validate(body["study"])
    assert [(c.metric, c.op, c.bound) for c in study.constraints] == [("f1", ">=", 0.02)]
    feasible = [t for t in body["trials"] if t["values"]["f1"] >= 0.02]
    if not feasible:  # seed 0's Sobol design has feasible trials: else the test is void
        pytest.fail("no feasible trial in 5")
    best = min(feasible, key=lambda t: (t["values"]["f2"], t["number"]))
    assert body["best_trial"] == best["number"]
    assert f"best f2 = {best['values']['f2']:.4g} m (trial {best['number']} of 5)" in (
        result.stdout
    )


@pytest.mark.parametrize(
    "args",
    [
        ["--objectives", "f1:up"],
        ["--objectives", "f3:max"],
        ["--constraint", "f1=0.02"],
        ["--constraint", "f1>=x"],
    ],
)
def test_bad_outcome_options_are_usage_errors(
    args: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as exited:
        main(["optimize", *args, "--out", str(tmp_path / "never")])
    assert exited.value.code == 2
    assert args[0] in capsys.readouterr().err
    assert not (tmp_path / "never").exists()


def test_a_constraint_on_an_objective_is_refused_before_anything_starts(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["--objectives", "f1:max,f2:min", "--constraint", "f2<=0.1"]
    status = main(["optimize", *args, "--out", str(tmp_path / "never")])
    assert status == 2
    assert "--constraint: f2 is an objective" in capsys.readouterr().err
    assert not (tmp_path / "never").exists()
