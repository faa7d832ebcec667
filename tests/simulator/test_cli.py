"""`gmmbo rollout`: JSON on stdout, pictures, and one-line errors with exit status 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gmmbo.client.schema import GMMPolicy, SpaceSpec
from gmmbo.commands import cli as client_cli


def run_cli(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = client_cli.main(["rollout", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def write_example(capsys: pytest.CaptureFixture[str], path: Path, seed: int = 3) -> Path:
    status, out, _ = run_cli(capsys, "--example", "--seed", str(seed))
    assert status == 0
    path.write_text(out)
    return path


def test_example_and_policy_space_print_valid_json(capsys: pytest.CaptureFixture[str]):
    status, out, _ = run_cli(capsys, "--example", "--seed", "3")
    assert status == 0
    policy = GMMPolicy.model_validate_json(out)
    status, out, _ = run_cli(capsys, "--policy-space")
    assert status == 0
    space = SpaceSpec.model_validate_json(out)
    policy.check_fits(space)
    _, again, _ = run_cli(capsys, "--example", "--seed", "4")
    assert GMMPolicy.model_validate_json(again) != policy


def test_rollout_prints_json_with_f1_f2(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    path = write_example(capsys, tmp_path / "policy.json")
    status, out, err = run_cli(capsys, str(path))
    assert status == 0 and err == ""
    body = json.loads(out)
    assert 0.0 <= body["f1"] <= 0.0625 and body["f2"] >= 0.0
    assert body["stochastic"] is False and body["policy_space"] == "task"
    assert {"tracking_rms", "tracking_max", "saturated_fraction"} <= set(body["diagnostics"])
    assert "q" not in body
    # the same numbers as the API
    from gmmbo.simulator.task import default_task

    result = default_task().rollout(GMMPolicy.model_validate_json(path.read_text()))
    assert (body["f1"], body["f2"]) == (result.f1, result.f2)


def test_stochastic_rollouts_repeat_with_a_seed(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    path = write_example(capsys, tmp_path / "policy.json")
    runs = [json.loads(run_cli(capsys, str(path), "--stochastic", "--seed", s)[1]) for s in "115"]
    assert runs[0] == runs[1]
    assert runs[0]["f2"] != runs[2]["f2"]
    assert runs[0]["seed"] == 1 and runs[0]["stochastic"] is True


def test_trajectory_and_wrapped_policy(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    path = write_example(capsys, tmp_path / "policy.json")
    trial = tmp_path / "trial.json"
    trial.write_text(json.dumps({"id": "t1", "policy": json.loads(path.read_text())}))
    status, out, _ = run_cli(capsys, str(trial), "--trajectory")
    body = json.loads(out)
    assert status == 0
    assert np.array(body["q"]).shape == (201, 2)
    assert np.array(body["torques"]).shape == (200, 2)


def test_picture_writes_a_png(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    path = write_example(capsys, tmp_path / "policy.json")
    picture = tmp_path / "rollout.png"
    status, out, err = run_cli(capsys, str(path), "--picture", str(picture), "--samples", "2")
    assert status == 0, err
    assert "f1" in json.loads(out)
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(picture) as image:
        assert image.width > 300 and image.height > 300
        colours = image.convert("RGB").getcolors(maxcolors=1_000_000)
        assert colours is not None and len(colours) > 50  # not a blank canvas


def _bad(tmp_path: Path, name: str, text: str) -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


EYE3 = "[[1, 0, 0], [0, 1, 0], [0, 0, 1]]"
NOT_PD = "[[1, 2, 0], [2, 1, 0], [0, 0, 1]]"
BAD_FILES = {
    "a.json": "{not json",
    "b.json": f'{{"weights": [1.0], "means": [[0, 0, NaN]], "covariances": [{EYE3}]}}',
    "c.json": f'{{"weights": [1.0], "means": [[0, 0, 0]], "covariances": [{NOT_PD}]}}',
    "d.json": f'{{"weights": [0.5, 0.5], "means": [[0, 0, 0]], "covariances": [{EYE3}]}}',
    "e.json": '{"weights": [1.0], "means": [[0, 0]], "covariances": [[[1, 0], [0, 1]]]}',
    "f.json": "[1, 2]",
}


@pytest.mark.parametrize(
    ("name", "needle"),
    [
        ("missing.json", "cannot read"),
        ("a.json", "not valid JSON"),
        ("b.json", "means[0][2]"),
        ("c.json", "not positive definite"),
        ("d.json", "means: expected 2 components"),
        ("e.json", "3-dimensional"),
        ("f.json", "expected a JSON object"),
    ],
)
def test_bad_policies_exit_2_with_one_line(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, name: str, needle: str
):
    path = _bad(tmp_path, name, BAD_FILES[name]) if name in BAD_FILES else str(tmp_path / name)
    status, out, err = run_cli(capsys, path)
    assert status == 2
    assert out == ""
    assert needle in err
    assert err.startswith("gmmbo rollout: ") and err.count("\n") == 1


def test_missing_policy_and_bad_picture_directory_exit_2(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
):
    status, _, err = run_cli(capsys)
    assert status == 2 and "POLICY" in err
    path = write_example(capsys, tmp_path / "policy.json")
    status, _, err = run_cli(
        capsys, str(path), "--picture", str(tmp_path / "no" / "such" / "x.png")
    )
    assert status == 2 and "--picture" in err


def test_help_has_an_example(capsys: pytest.CaptureFixture[str]):
    with pytest.raises(SystemExit) as info:
        client_cli.main(["rollout", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "gmmbo rollout policy.json" in out and "--picture" in out and "--stochastic" in out


def test_console_command_runs_in_a_fresh_process(tmp_path: Path):
    example = subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "rollout", "--example"],
        capture_output=True,
        text=True,
        check=True,
    )
    path = tmp_path / "p.json"
    path.write_text(example.stdout)
    done = subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "rollout", str(path)],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    assert set(json.loads(done.stdout)) >= {"f1", "f2", "diagnostics"}
    bad = subprocess.run(
        [sys.executable, "-m", "gmmbo.commands.cli", "rollout", str(tmp_path / "nope.json")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1


def test_list_tasks_names_every_suite_task(capsys: pytest.CaptureFixture[str]):
    from gmmbo.simulator.suite import FAILING_TASKS, SUITE

    status, out, _ = run_cli(capsys, "--list-tasks")
    assert status == 0
    assert [line.split()[0] for line in out.splitlines()] == [*SUITE, *FAILING_TASKS]


def test_task_adds_its_metrics(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    from gmmbo.simulator.suite import suite_task

    status, out, _ = run_cli(capsys, "--task", "T2", "--policy-space")
    assert status == 0
    space = SpaceSpec.model_validate_json(out)
    assert space.n_components == 6 and space.gmr is not None
    status, out, _ = run_cli(capsys, "--task", "T2", "--example", "--seed", "1")
    assert status == 0
    path = tmp_path / "t2.json"
    path.write_text(out)
    GMMPolicy.model_validate_json(out).check_fits(space)
    status, out, err = run_cli(capsys, "--task", "T2", str(path))
    assert status == 0 and err == ""
    body = json.loads(out)
    expected = suite_task("T2").evaluate(GMMPolicy.model_validate_json(path.read_text()))
    assert (body["task"], body["metric"], body["goal"]) == ("T2", "cost", "minimize")
    assert body["metrics"] == expected and body["cost"] == expected["cost"]
    assert body["f2"] == expected["f2"] and "diagnostics" in body


def test_stochastic_task_uses_the_seed_as_evaluation_seed(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
):
    path = write_example(capsys, tmp_path / "policy.json")
    costs = [json.loads(run_cli(capsys, "--task", "T4", str(path), "--seed", s)[1]) for s in "002"]
    assert costs[0]["metrics"] == costs[1]["metrics"]
    assert costs[0]["cost"] != costs[2]["cost"]


def test_default_output_is_unchanged_without_task(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
):
    path = write_example(capsys, tmp_path / "policy.json")
    body = json.loads(run_cli(capsys, str(path))[1])
    assert "task" not in body and "metrics" not in body
    with_task = json.loads(run_cli(capsys, "--task", "T0-f2", str(path))[1])
    assert {k: with_task[k] for k in body} == body


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--task", "T9", "--policy-space"], "the tasks are T0-f1, T0-f2, T1"),
        (["--task", "T1", "--joint-space", "--policy-space"], "--joint-space"),
    ],
)
def test_bad_task_options_exit_2_with_one_line(
    capsys: pytest.CaptureFixture[str], argv: list[str], needle: str
):
    status, out, err = run_cli(capsys, *argv)
    assert status == 2 and out == ""
    assert needle in err and err.startswith("gmmbo rollout: ") and err.count("\n") == 1


def test_task_picture_writes_a_png(capsys: pytest.CaptureFixture[str], tmp_path: Path):
    status, out, _ = run_cli(capsys, "--task", "T1", "--example")
    path = tmp_path / "p.json"
    path.write_text(out)
    picture = tmp_path / "t1.png"
    status, _, err = run_cli(capsys, "--task", "T1", str(path), "--picture", str(picture))
    assert status == 0, err
    assert picture.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_rollout_the_task_aborts_is_reported_failed(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
):
    status, out, _ = run_cli(capsys, "--task", "F1", "--example", "--seed", "0")
    assert status == 0
    path = tmp_path / "policy.json"
    path.write_text(out)  # seed 0's random policy straightens the elbow
    status, out, err = run_cli(capsys, "--task", "F1", str(path))
    assert status == 1 and "rollout failed" in err and "joint limit" in err
    body = json.loads(out)
    assert (body["task"], body["failed"]) == ("F1", True) and "metrics" not in body
    assert "joint limit" in body["failure"]
