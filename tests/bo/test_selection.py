"""``kernel: "auto"``: leave-one-out scores, the choice, hysteresis, and the stored state."""

from __future__ import annotations

import math

import pytest
import torch

from gmmbo.service.bo.model import fit_model
from gmmbo.service.bo.selection import (
    ModelState,
    SelectionSettings,
    candidate_kernels,
    clear_gain,
    comparison_due,
    fit_gp,
    loo_log_density,
    model_from_state,
    model_state,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace
from tests.bo.conftest import make_space


def _time_indexed_space() -> PolicySpace:
    return make_space(
        n_components=3,
        n_dims=3,
        covariance="diagonal",
        weights="equal",
        time_indexed=True,
        std_bounds=[0.05, 0.2],
    )


def _end_point(space: PolicySpace, x: torch.Tensor) -> torch.Tensor:
    """A cost of the motion: the reference's distance from a target at the last time."""
    means = space.decode(x).means[:, -1, 1:]  # the last component owns the end of the motion
    return ((means - torch.tensor([0.3, -0.2], dtype=DTYPE)) ** 2).sum(-1, keepdim=True)


def test_closed_form_loo_equals_predicting_each_point_from_the_others() -> None:
    space = _time_indexed_space()
    x = space.sample(12, seed=0)
    fitted = fit_model(space, "euclidean", x, _end_point(space, x), n_restarts=1)
    closed = loo_log_density(fitted.model)
    # Brute force with the same hyperparameters: condition on n − 1 points, predict the one
    # left out (standardised targets, fitted noise), one solve per point.
    model = fitted.model
    y = model.train_targets.detach()
    with torch.no_grad():
        gram = model.covar_module(x).to_dense()
        noise = float(model.likelihood.noise.detach().squeeze())
        mean = model.mean_module(x).detach()
    densities = []
    for i in range(12):
        keep = torch.arange(12) != i
        k_rest = gram[keep][:, keep] + noise * torch.eye(11, dtype=DTYPE)
        k_i = gram[keep, i]
        weights = torch.linalg.solve(k_rest, k_i)
        mu = float(mean[i] + weights @ (y[keep] - mean[keep]))
        var = float(gram[i, i] + noise - k_i @ weights)
        densities.append(-0.5 * math.log(2 * math.pi * var) - 0.5 * (float(y[i]) - mu) ** 2 / var)
    assert closed == pytest.approx(sum(densities) / 12, rel=1e-6)


def test_candidates_include_trajectory_only_where_gmr_is_declared() -> None:
    assert "trajectory" in candidate_kernels(make_space())
    assert "trajectory" not in candidate_kernels(make_space(gmr=False))
    assert candidate_kernels(make_space())[0] == "euclidean"


def test_auto_uses_euclidean_until_there_are_enough_observations() -> None:
    space = _time_indexed_space()
    x = space.sample(6, seed=1)
    fitted = fit_gp(space, "auto", x, _end_point(space, x), n_restarts=1)
    assert fitted.kernel == "euclidean"
    assert fitted.selection is not None
    assert [c.kernel for c in fitted.selection.candidates] == ["euclidean"]


NO_HYSTERESIS = SelectionSettings(margin=0.0, significance=0.0)


def test_auto_compares_every_candidate_and_keeps_the_best_loo() -> None:
    space = _time_indexed_space()
    x = space.sample(16, seed=2)
    y = _end_point(space, x)
    fitted = fit_gp(space, "auto", x, y, n_restarts=1, settings=NO_HYSTERESIS)
    selection = fitted.selection
    assert selection is not None
    assert {c.kernel for c in selection.candidates} == set(candidate_kernels(space))
    best = max(selection.candidates, key=lambda c: c.loo_log_density)
    assert fitted.kernel == best.kernel == selection.chosen != "euclidean"
    assert all(c.n_observations == 16 for c in selection.candidates)
    # The first choice has euclidean (the early default) in use: a challenger must beat it
    # by the margin and by ``significance`` standard errors; one that cannot keeps it.
    strict = SelectionSettings(significance=1e6)
    kept = fit_gp(space, "auto", x, y, n_restarts=1, settings=strict)
    assert kept.kernel == "euclidean" and kept.selection is not None
    assert kept.selection.candidates == selection.candidates  # same fits, other choice


def test_a_gain_within_its_standard_error_does_not_switch() -> None:
    settings = SelectionSettings(margin=0.05, significance=2.0)
    held = torch.zeros(16, dtype=DTYPE)
    noisy = held + 0.1 + torch.tensor([1.0, -1.0] * 8, dtype=DTYPE)  # gain 0.1, SE 0.26
    steady = held + 0.1 + torch.tensor([0.01, -0.01] * 8, dtype=DTYPE)  # gain 0.1, SE 0.003
    assert not clear_gain(0.1, noisy, held, "loo", settings)
    assert clear_gain(0.1, steady, held, "loo", settings)
    assert not clear_gain(0.04, steady - 0.06, held, "loo", settings)  # below the margin
    assert clear_gain(0.1, noisy, held, "evidence", settings)  # no pointwise test there


def test_evidence_criterion_picks_by_log_evidence() -> None:
    space = _time_indexed_space()
    x = space.sample(16, seed=2)
    fitted = fit_gp(
        space,
        "auto",
        x,
        _end_point(space, x),
        n_restarts=1,
        settings=SelectionSettings(criterion="evidence"),
    )
    assert fitted.selection is not None
    best = max(fitted.selection.candidates, key=lambda c: c.log_evidence)
    assert fitted.kernel == best.kernel


def test_a_challenger_must_win_by_the_margin_to_switch() -> None:
    space = _time_indexed_space()
    x = space.sample(16, seed=3)
    y = _end_point(space, x)
    free = fit_gp(space, "auto", x, y, n_restarts=1)
    assert free.selection is not None
    losers = [c for c in free.selection.candidates if c.kernel != free.kernel]
    worst = min(losers, key=lambda c: c.loo_log_density)
    # Pretend the worst candidate was in use since an earlier choice at n = 12: with a huge
    # margin, the comparison at n = 16 keeps it.
    previous = ModelState(
        worst.kernel,
        worst.state,
        type(free.selection)("loo", worst.kernel, 12, free.selection.candidates),
    )
    kept = fit_gp(
        space,
        "auto",
        x,
        y,
        warm_start=previous,
        n_restarts=1,
        settings=SelectionSettings(margin=1e6, regrowth=0.2),
    )
    assert kept.kernel == worst.kernel
    switched = fit_gp(
        space,
        "auto",
        x,
        y,
        warm_start=previous,
        n_restarts=1,
        settings=NO_HYSTERESIS,
    )
    assert switched.kernel != worst.kernel


def test_between_comparisons_only_the_chosen_kernel_is_refitted() -> None:
    space = _time_indexed_space()
    x = space.sample(13, seed=4)
    y = _end_point(space, x)
    first = fit_gp(space, "auto", x[:12], y[:12], n_restarts=1)
    assert first.selection is not None and first.selection.chosen_at == 12
    # 13 < ceil(12 * 1.2) = 15: no new comparison.
    second = fit_gp(space, "auto", x, y, warm_start=model_state(first), n_restarts=1)
    assert second.selection is not None
    assert second.kernel == first.kernel
    assert second.selection.chosen_at == 12
    counts = {c.kernel: c.n_observations for c in second.selection.candidates}
    assert counts[first.kernel] == 13
    assert all(n == 12 for k, n in counts.items() if k != first.kernel)


def test_model_state_round_trips_through_json_and_rebuilds_the_chosen_kernel() -> None:
    space = _time_indexed_space()
    x = space.sample(14, seed=5)
    y = _end_point(space, x)
    fitted = fit_gp(space, "auto", x, y, n_restarts=1)
    state = ModelState.from_json(model_state(fitted).to_json(), "auto")
    assert state is not None
    assert state == model_state(fitted)
    rebuilt = model_from_state(space, x, y, state)
    assert rebuilt is not None and rebuilt.kernel == fitted.kernel
    mean, _ = rebuilt.predict(x[:3])
    expected, _ = fitted.predict(x[:3])
    assert torch.allclose(mean, expected, rtol=1e-8, atol=1e-10)


def test_a_flat_state_from_before_auto_is_read_as_the_kernels_params() -> None:
    space = make_space()
    x = space.sample(5, seed=0)
    fitted = fit_model(space, "gmm-ard", x, x[:, :1], n_restarts=1)
    legacy = fitted.state  # what the database held before ``auto``
    state = ModelState.from_json(legacy, "gmm-ard")
    assert state is not None and state.kernel == "gmm-ard" and state.params == legacy
    assert ModelState.from_json(legacy, "auto") is None  # no kernel to rebuild
    assert ModelState.from_json({"format": 2, "kernel": "nope", "params": {}}, "auto") is None
    assert ModelState.from_json("garbage", "auto") is None


def test_a_fit_that_may_not_compare_refits_the_kernel_in_use_only() -> None:
    """What an ask waiting for a fit gets: the kernel in use refitted, the comparison left
    for the background fit (which ``comparison_due`` tells it to run)."""
    space = _time_indexed_space()
    x = space.sample(16, seed=6)
    y = _end_point(space, x)
    first = fit_gp(space, "auto", x[:12], y[:12], n_restarts=1)
    assert first.selection is not None
    assert not comparison_due(first.selection, 14)
    assert comparison_due(first.selection, 15)  # ceil(12 * 1.2)
    quick = fit_gp(space, "auto", x, y, warm_start=model_state(first), n_restarts=1, compare=False)
    assert quick.selection is not None
    assert quick.kernel == first.kernel and quick.selection.chosen_at == 12
    assert comparison_due(quick.selection, 16)
    full = fit_gp(space, "auto", x, y, warm_start=model_state(quick), n_restarts=1)
    assert full.selection is not None and full.selection.chosen_at == 16
    assert {c.n_observations for c in full.selection.candidates} == {16}
    assert not comparison_due(None, 100)  # not an auto model
