"""Demonstrations: reading them, fitting a GMM policy by EM, `gmmbo fit-demos`'s output and
its one-line refusals of bad input (exit status 2)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from gmmbo.client.schema import GMMPolicy
from gmmbo.commands import cli
from gmmbo.simulator.demonstrations import (
    InvalidDemonstrationError,
    fit_policy,
    load_demonstrations,
    n_mixture_parameters,
)
from gmmbo.simulator.demonstrator import simulate_demonstrations
from gmmbo.simulator.gmr import regress
from gmmbo.simulator.kinematics import forward_kinematics
from gmmbo.simulator.task import default_task

TIMES = np.linspace(0.0, 2.0, 60)


def reach(t: np.ndarray) -> np.ndarray:
    """A curved reach in the plane: ``n x 2``."""
    s = t / 2.0
    return np.c_[0.6 - 0.3 * s + 0.05 * np.sin(3 * s), 0.1 + 0.4 * s**2]


def noisy_demos(n: int = 6, seed: int = 0, noise: float = 0.004) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.c_[TIMES, reach(TIMES) + rng.normal(0.0, noise, (TIMES.size, 2))] for _ in range(n)]


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = cli.main(["fit-demos", *argv])
    out, err = capsys.readouterr()
    return status, out, err


def test_the_fitted_reference_follows_the_demonstrations() -> None:
    fitted = fit_policy(noisy_demos(), 5)

    policy = fitted.policy
    assert (policy.n_components, policy.n_dims) == (5, 3)
    times = [mean[0] for mean in policy.means]
    assert times == sorted(times)
    reference = regress(policy.weights, policy.means, policy.covariances, [0], TIMES[:, None])
    # The demonstrations' noise is 4 mm; the reference is their smoothed mean.
    assert np.sqrt(np.mean((reference - reach(TIMES)) ** 2)) < 0.01
    assert fitted.n_parameters == n_mixture_parameters(5, 3, "full") == 4 + 5 * (3 + 6)


def test_a_seed_fixes_the_fit_and_diagonal_covariances_are_diagonal() -> None:
    demos = noisy_demos(seed=1)
    assert fit_policy(demos, 3, seed=4) == fit_policy(demos, 3, seed=4)

    diagonal = fit_policy(demos, 3, covariance="diagonal").policy
    for cov in np.array(diagonal.covariances):
        assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0


def test_every_file_format_gives_the_same_policy(tmp_path: Path) -> None:
    demos = noisy_demos(n=3, seed=2)
    csv_paths = []
    for i, demo in enumerate(demos):
        path = tmp_path / f"demo_{i}.csv"
        rows = "\n".join(",".join(repr(float(v)) for v in row) for row in demo)
        path.write_text(f"t,x,y\n# recorded by hand\n{rows}\n\n")
        csv_paths.append(path)
    (tmp_path / "all.json").write_text(json.dumps({"demonstrations": [d.tolist() for d in demos]}))
    (tmp_path / "one.json").write_text(json.dumps(demos[0].tolist()))
    np.save(tmp_path / "all.npy", np.stack(demos))

    by_csv = load_demonstrations(csv_paths)
    by_json = load_demonstrations([tmp_path / "all.json"])
    by_npy = load_demonstrations([tmp_path / "all.npy"])

    for loaded in (by_csv, by_json, by_npy):
        assert len(loaded) == 3
        np.testing.assert_array_equal(np.stack(loaded), np.stack(demos))
    np.testing.assert_array_equal(load_demonstrations([tmp_path / "one.json"])[0], demos[0])


def test_the_command_prints_a_policy_and_draws_a_picture(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    np.save(tmp_path / "demos.npy", np.stack(noisy_demos()))
    picture = tmp_path / "demos.png"

    status, out, err = run(
        capsys, str(tmp_path / "demos.npy"), "--components", "4", "--picture", str(picture)
    )

    assert status == 0, err
    policy = GMMPolicy.model_validate_json(out)
    assert policy == fit_policy(noisy_demos(), 4).policy
    assert "4 components fitted to 6 demonstrations (360 rows" in err
    with Image.open(picture) as image:
        assert image.format == "PNG" and min(image.size) > 200


@pytest.mark.parametrize(
    ("content", "suffix", "args", "message"),
    [
        ("t,x,y\n0,0.1,0.2\n1,0.2\n", ".csv", [], "line 3 has 2 values"),
        ("[[0, 0.1, 0.2], [1, 0.2]]", ".json", [], "ragged rows: row 0 has 3 values, row 1 has 2"),
        ("[[0, 0.1, NaN], [1, 0.2, 0.3]]", ".json", [], "row 0 holds a NaN"),
        ("[[0, 0.1, 0.2], [1, 0.2, 0.3]]", ".json", [], "fewer than the 39 parameters"),
        ("[[0, 0.1, 0.2], [1, 0.2, 0.3]]", ".json", ["--components", "0"], "n_components"),
        ("[[0], [1]]", ".json", [], "rows need a time and at least one output"),
        ("{}", ".json", [], '"demonstrations" list'),
        ("not json", ".json", [], "not valid json"),
        ("0,1\n", ".txt", [], "unknown file type '.txt'"),
    ],
)
def test_bad_demonstrations_exit_2_with_one_line(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    content: str,
    suffix: str,
    args: list[str],
    message: str,
) -> None:
    path = tmp_path / f"demo{suffix}"
    path.write_text(content)
    argv = [str(path), *(args or ["--components", "4"])]

    status, out, err = run(capsys, *argv)

    assert (status, out) == (2, "")
    assert err.count("\n") == 1 and err.startswith("gmmbo fit-demos: ")
    assert message in err, err


def test_demonstrations_of_different_widths_are_refused() -> None:
    with pytest.raises(InvalidDemonstrationError, match="demonstration 1 has 2 columns"):
        fit_policy([noisy_demos(n=1)[0], np.c_[TIMES, TIMES]], 2)


def test_simulated_demonstrations_reach_the_target_and_vary() -> None:
    config = default_task().config.rollout
    demos = simulate_demonstrations(config, 4, seed=3)

    assert [d.shape for d in demos] == [(50, 3)] * 4
    start = forward_kinematics(np.asarray(config.start), config.arm.lengths)
    for demo in demos:
        assert demo[0, 0] == 0.0 and demo[-1, 0] == config.horizon
        assert np.linalg.norm(demo[0, 1:] - start) < 0.01
        assert np.linalg.norm(demo[-1, 1:] - np.asarray(config.target)) < 0.01
    # The person varies: the reaches differ mid-way by centimetres, not by the sensor noise.
    assert np.ptp([d[25, 1] for d in demos]) > 0.02
    again = simulate_demonstrations(config, 4, seed=3)
    assert all(np.array_equal(a, b) for a, b in zip(demos, again, strict=True))


def test_the_policy_fitted_to_demonstrations_reaches_the_target_when_rolled_out() -> None:
    task = default_task()
    demos = simulate_demonstrations(task.config.rollout, 8, seed=0)

    result = task.rollout(fit_policy(demos, 4).policy)

    # The demonstrations end within ~2 mm of x_hat; so does their policy's rollout.
    assert result.f2 < 0.01
    assert result.diagnostics.unreachable_fraction == 0.0


def test_rollout_prints_demonstrations_that_fit_demos_reads(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    assert cli.main(["rollout", "--demonstrations", "3", "--seed", "5"]) == 0
    out, _ = capsys.readouterr()
    (tmp_path / "demos.json").write_text(out)

    loaded = load_demonstrations([tmp_path / "demos.json"])

    expected = simulate_demonstrations(default_task().config.rollout, 3, seed=5)
    assert len(loaded) == 3
    np.testing.assert_allclose(np.stack(loaded), np.stack(expected), atol=1e-6)
    assert cli.main(["rollout", "--demonstrations", "0"]) == 2
    assert "--demonstrations must be at least 1" in capsys.readouterr().err
