"""Known noise: a fixed-noise likelihood where standard errors are given, learned elsewhere."""

from __future__ import annotations

import pytest
import torch

from gmmbo.service.bo.acquisition import PreparedGP
from gmmbo.service.bo.model import learned_noise, noise_variances
from gmmbo.service.bo.selection import fit_gp
from tests.bo.conftest import make_space


def data(n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x = space.sobol(n, seed=1, skip=0)
    y = ((x[:, 0] - 0.3) ** 2).unsqueeze(-1)
    yvar = torch.zeros(n, 1, dtype=torch.float64)
    yvar[::2] = 0.02**2  # every other trial told with a standard error of 0.02
    return x, y, yvar


@pytest.mark.parametrize("kernel", ["euclidean", "gmm-ard", "auto"])
def test_the_gp_adds_the_known_noise_to_the_learned_one(kernel: str) -> None:
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x, y, yvar = data(12)
    fitted = fit_gp(space, kernel, x, y, n_restarts=1, train_yvar=yvar)  # type: ignore[arg-type]
    if kernel == "auto":  # 12 observations: auto compared its candidates, with the noise
        assert fitted.selection is not None and len(fitted.selection.candidates) > 1
    stdv = float(y.std())
    variances = (noise_variances(fitted.model).detach() * stdv**2).tolist()  # objective units
    learned = float(learned_noise(fitted.model).detach()) * stdv**2
    # Known noise 0 is floored at 1e-6 (standardised), as GPyTorch floors fixed noise.
    assert variances[1::2] == pytest.approx([learned] * 6, abs=2e-6 * stdv**2)
    assert variances[::2] == pytest.approx([0.02**2 + learned] * 6, rel=1e-3)
    assert fitted.hyperparameters()["noise"] == pytest.approx(learned)


def test_a_point_with_large_known_noise_moves_the_posterior_less() -> None:
    space = make_space(n_components=1, n_dims=2, covariance="diagonal", gmr=False)
    x, y, _ = data(12)
    y_lucky = y.clone()
    y_lucky[4] -= 0.5  # one lucky rollout
    quiet = torch.full_like(y, 1e-4)
    noisy = quiet.clone()
    noisy[4] = 0.5**2
    means = []
    for yvar in (quiet, noisy):
        fitted = fit_gp(space, "euclidean", x, y_lucky, n_restarts=1, train_yvar=yvar)
        means.append(float(fitted.predict_mean(x[4:5])))
        # The single-trial acquisition's prepared solve uses the same per-point noise.
        prepared_mean, _ = PreparedGP(fitted.model).moments(x[4:5])
        transform = fitted.model.outcome_transform
        untransformed = prepared_mean * transform.stdvs.squeeze() + transform.means.squeeze()  # type: ignore[operator, union-attr]
        assert float(untransformed.detach()) == pytest.approx(means[-1], rel=1e-6)
    told = float(y_lucky[4])
    assert abs(means[0] - told) < 0.05  # believed when told precise
    assert means[1] - told > 0.25  # mostly discounted when told noisy
