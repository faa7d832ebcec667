"""The suggestion policy: Sobol design, GP suggestions, pending-aware batches."""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import pytest
import torch
from botorch.acquisition import LogExpectedImprovement
from botorch.generation import gen as botorch_gen
from botorch.generation.gen import gen_candidates_scipy

from gmmbo.service.bo.acquisition import CachedPosteriorLogEI, PreparedGP, _LogEIOfMoments
from gmmbo.service.bo.kernels.ppk_smooth import SmoothedProbabilityProductKernel
from gmmbo.service.bo.model import KERNEL_NAMES, fit_model, posterior_mean
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import FAST_ACQUISITION as FAST
from gmmbo.service.bo.suggest import (
    AcquisitionSettings,
    StudyData,
    _gen_candidates,
    study_acquisition,
    suggest,
)
from tests.bo.conftest import make_space


def objective(space: PolicySpace, x: torch.Tensor) -> torch.Tensor:
    means = space.decode(x).means
    return ((means[..., 1, :] - 0.3) ** 2).sum(-1)


def study_data(space: PolicySpace, n_completed: int, n_pending: int = 0, **kw: object) -> StudyData:
    x = space.sample(n_completed + n_pending, seed=11)
    base = {
        "space": space,
        "kernel": "gmm-ard",
        "goal": "minimize",
        "n_initial": 4,
        "seed": 3,
        "completed_x": x[:n_completed],
        "completed_y": objective(space, x[:n_completed]),
        "pending_x": x[n_completed:],
        "n_trials": n_completed + n_pending,
    }
    base.update(kw)
    return StudyData(**base)  # type: ignore[arg-type]


def test_initial_trials_follow_the_study_sobol_sequence() -> None:
    space = make_space(n_components=2, n_dims=2)
    first = suggest(study_data(space, 0, n_trials=0), 2, settings=FAST)
    again = suggest(study_data(space, 0, n_trials=1), 1, settings=FAST)
    assert first.source == again.source == "sobol"
    assert torch.equal(first.x[1], again.x[0])  # trial 1 gets point 1 whatever the asks
    assert not torch.equal(first.x[0], first.x[1])


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_cached_posterior_log_ei_equals_botorch_log_ei(kernel: str) -> None:
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(20, seed=0)
    y = objective(space, x).unsqueeze(-1)
    model = fit_model(space, kernel, x, y, n_restarts=1).model  # type: ignore[arg-type]
    candidates = space.sample(6, seed=1).unsqueeze(-2)
    for maximize in (True, False):
        expected = LogExpectedImprovement(model, best_f=y.min(), maximize=maximize)(candidates)
        actual = CachedPosteriorLogEI(model, best_f=y.min(), maximize=maximize)(candidates)
        assert torch.allclose(actual, expected, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_the_acquisition_fast_path_has_botorchs_gradient(kernel: str) -> None:
    """The prepared training side (``prepared_cross``) is differentiable in the candidates
    like the kernel itself: the gradient the L-BFGS-B search follows is BoTorch's."""
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(12, seed=0)
    y = objective(space, x).unsqueeze(-1)
    model = fit_model(space, kernel, x, y, n_restarts=1, max_iterations=20).model  # type: ignore[arg-type]
    start = space.sample(3, seed=1).unsqueeze(-2)
    grads = []
    for acquisition in (
        LogExpectedImprovement(model, best_f=y.min(), maximize=False),
        CachedPosteriorLogEI(model, best_f=y.min(), maximize=False),
    ):
        point = start.clone().requires_grad_(True)
        acquisition(point).sum().backward()
        grads.append(point.grad)
    assert torch.allclose(grads[1], grads[0], rtol=1e-8, atol=1e-10)  # type: ignore[arg-type]


@pytest.mark.parametrize("n", [4, 30])
@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_the_fused_acquisition_node_is_botorchs_log_ei(kernel: str, n: int) -> None:
    """``CachedPosteriorLogEI``'s one node from the cross kernel to log EI (and the decoder's
    closed-form node before it) against BoTorch's ``LogExpectedImprovement`` through
    autograd: values and gradients over batch shapes, both directions, and candidates from
    a training point (the variance at its floor) to far ones (u well below −1, where the
    ratio form or both branches are taken)."""
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(n, seed=2)
    y = objective(space, x).unsqueeze(-1)
    model = fit_model(space, kernel, x, y, n_restarts=1, max_iterations=20).model  # type: ignore[arg-type]
    points = torch.cat([x[:1], space.sample(10, seed=3), x[1:2] + 1e-9])
    for shape in ((12, 1), (2, 6, 1), (3, 4, 1)):
        candidates = points.reshape(*shape, -1)
        for maximize in (True, False):
            best_f = y.max() if maximize else y.min()
            results = []
            for acquisition in (
                LogExpectedImprovement(model, best_f=best_f, maximize=maximize),
                CachedPosteriorLogEI(model, best_f=best_f, maximize=maximize),
            ):
                point = candidates.clone().requires_grad_(True)
                value = acquisition(point)
                value.sum().backward()
                assert point.grad is not None
                results.append((value.detach(), point.grad))
            # And the composition the node replaced: autograd through the moments, then
            # ``_LogEIOfMoments`` (closely: the same closed-form log EI on the same moments).
            fused = CachedPosteriorLogEI(model, best_f=best_f, maximize=maximize)
            point = candidates.clone().requires_grad_(True)
            mean, sigma = fused._mean_and_sigma(point)
            value = _LogEIOfMoments.apply(mean, sigma, fused.best_f, maximize).squeeze(-1)
            value.sum().backward()
            assert point.grad is not None
            results.append((value.detach(), point.grad))
            (v_ref, g_ref), (v_new, g_new), (v_old, g_old) = results
            assert v_new.shape == v_ref.shape == shape[:-1]
            torch.testing.assert_close(v_new, v_ref, rtol=1e-9, atol=1e-9)
            scale = float(g_ref.abs().max())
            torch.testing.assert_close(g_new, g_ref, rtol=1e-7, atol=1e-9 * scale)
            torch.testing.assert_close(v_new, v_old, rtol=1e-11, atol=1e-11)
            torch.testing.assert_close(g_new, g_old, rtol=1e-9, atol=1e-11 * scale)


@pytest.mark.parametrize("kernel", KERNEL_NAMES)
def test_the_prepared_posterior_at_the_training_points_is_the_gps(kernel: str) -> None:
    """What ``sample_around_best`` reads (the posterior at the training inputs) comes from
    the ask's Gram and solve: the GP's own posterior, to float noise."""
    space = make_space(n_components=3, n_dims=3, covariance="full", weights="learned")
    x = space.sample(20, seed=0)
    y = objective(space, x).unsqueeze(-1)
    model = fit_model(space, kernel, x, y, n_restarts=1).model  # type: ignore[arg-type]
    prepared = PreparedGP(model)
    with torch.no_grad():
        expected = model.posterior(x)
        actual = prepared.posterior(x.clone())  # equal values, not the same tensor
        elsewhere = space.sample(4, seed=2)
        other, other_expected = prepared.posterior(elsewhere), model.posterior(elsewhere)
    assert torch.allclose(actual.mean, expected.mean, rtol=0.0, atol=1e-9)
    assert torch.allclose(actual.variance, expected.variance, rtol=0.0, atol=1e-9)
    assert torch.allclose(other.mean, other_expected.mean, rtol=0.0, atol=1e-12)


def test_an_ask_computes_the_training_gram_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """``ppk-smooth``'s Gram depends on its bandwidth, so it cannot come from the training
    terms: one ask computes it once (the acquisition's solve), not once more for each
    block of GPyTorch's joint posterior at the training points (four in all before)."""
    space = make_space(n_components=2, n_dims=3, covariance="full", weights="learned")
    data = study_data(space, 12, kernel="ppk-smooth")
    model = fit_model(
        space, "ppk-smooth", data.completed_x, data.completed_y.unsqueeze(-1), n_restarts=1
    )
    n = data.completed_x.shape[0]
    grams = []
    forward = SmoothedProbabilityProductKernel.forward

    def counting(self: Any, x1: torch.Tensor, x2: torch.Tensor, *args: Any, **kw: Any) -> Any:
        if x1.shape[-2] == n and x2.shape[-2] == n:
            grams.append(x1.shape)
        return forward(self, x1, x2, *args, **kw)

    monkeypatch.setattr(SmoothedProbabilityProductKernel, "forward", counting)
    suggestion = suggest(data, 1, model=model, settings=FAST)
    assert suggestion.source == "gp"
    assert len(grams) == 1


def test_the_candidate_search_is_botorchs_without_rebuilding_its_inputs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """``optimize_acqf`` passes "no fixed features" as ``{}``, for which BoTorch rebuilds
    every evaluation's input column by column; ``_gen_candidates`` passes ``None``: from the
    same starts, the same candidates and values (bitwise), without those copies."""
    space = make_space(n_components=2, n_dims=2, covariance="full", weights="learned")
    data = study_data(space, 10, kernel="ppk-smooth")
    model = fit_model(
        space, "ppk-smooth", data.completed_x, data.completed_y.unsqueeze(-1), n_restarts=1
    )
    acquisition = CachedPosteriorLogEI(model.model, best_f=data.completed_y.min(), maximize=False)
    starts = space.sample(3, seed=4).unsqueeze(-2)
    kwargs: dict[str, Any] = {
        "lower_bounds": space.bounds[0],
        "upper_bounds": space.bounds[1],
        "options": {"maxiter": 10},
        "fixed_features": {},
    }
    expected = gen_candidates_scipy(starts, acquisition, **kwargs)
    rebuilt = []
    fix_features = botorch_gen.fix_features

    def counting(X: torch.Tensor, fixed_features: Any = None, **kw: Any) -> torch.Tensor:
        if fixed_features is not None:
            rebuilt.append(X.shape)
        return fix_features(X, fixed_features=fixed_features, **kw)

    monkeypatch.setattr(botorch_gen, "fix_features", counting)
    candidates, values = _gen_candidates(starts, acquisition, **kwargs)
    assert torch.equal(candidates, expected[0]) and torch.equal(values, expected[1])
    assert not torch.equal(candidates, starts)  # it searched
    assert rebuilt == []


def test_gp_suggestions_stay_in_the_box_and_avoid_known_points() -> None:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    data = study_data(space, 10)
    suggestion = suggest(data, 1, settings=FAST)
    assert suggestion.source == "gp" and suggestion.model is not None
    assert suggestion.x.shape == (1, space.dim)
    assert ((suggestion.x >= 0) & (suggestion.x <= 1)).all()
    assert (suggestion.x - data.completed_x).abs().amax(-1).min() > 1e-6


def test_a_batch_with_pending_trials_gives_distinct_new_policies() -> None:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    data = study_data(space, 10, n_pending=3)
    suggestion = suggest(data, 4, settings=FAST)
    x = suggestion.x
    assert x.shape == (4, space.dim)
    known = torch.cat([data.completed_x, data.pending_x])
    gaps = torch.cdist(x, torch.cat([known, x]), p=float("inf"))
    gaps[:, known.shape[0] :].fill_diagonal_(float("inf"))
    assert gaps.min() > 1e-6


@pytest.mark.parametrize("strategy", ["believer", "qlognei"])
def test_a_single_ask_with_pending_trials_avoids_them(strategy: str) -> None:
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    first = suggest(study_data(space, 10), 1, settings=FAST)
    # The same data with that suggestion pending: the next single ask must go elsewhere.
    data = study_data(space, 10)
    pending = StudyData(**{**data.__dict__, "pending_x": first.x, "n_trials": 11})
    settings = AcquisitionSettings(**{**FAST.__dict__, "pending_strategy": strategy})
    second = suggest(pending, 1, settings=settings)
    assert (second.x - first.x).abs().amax() > 1e-3


def test_the_believers_best_counts_a_pending_trial_predicted_better_than_every_observation() -> (
    None
):
    """Kriging believer: the pending trials' believed values are data, in the best value
    too, so the next ask gets no expected improvement for merely being near a pending trial
    the GP predicts to improve (with the observed best, parallel workers clustered)."""
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    data = study_data(space, 10)
    model = suggest(data, 1, settings=FAST).model
    assert model is not None
    # Near the best trial the GP predicts values below every observation.
    best = data.completed_x[int(data.completed_y.argmin())]
    noise = torch.randn(2048, space.dim, generator=torch.Generator().manual_seed(0), dtype=DTYPE)
    candidates = (best + 0.03 * noise).clamp(0.0, 1.0)
    means = posterior_mean(model.model, candidates)
    pending = candidates[int(means.argmin())].unsqueeze(0)
    assert float(means.min()) < float(data.completed_y.min())  # predicted to improve
    step = dataclasses.replace(data, pending_x=pending, n_trials=11)
    acquisition = study_acquisition(step, model, 1, FAST)
    assert isinstance(acquisition, CachedPosteriorLogEI)
    assert float(torch.as_tensor(acquisition.best_f)) == pytest.approx(
        float(means.min()), rel=1e-9, abs=1e-12
    )
    alone = study_acquisition(data, model, 1, FAST)  # nothing pending: the observed best
    assert isinstance(alone, CachedPosteriorLogEI)
    assert float(torch.as_tensor(alone.best_f)) == float(data.completed_y.min())


def test_seeded_studies_asked_at_once_get_what_each_gets_alone() -> None:
    """The acquisition's raw samples come from torch's global generator, seeded per study:
    two studies optimising on two threads at once must not reseed it under each other."""
    space = make_space(n_components=2, n_dims=2, covariance="diagonal", weights="equal")
    studies = [study_data(space, 10, seed=3), study_data(space, 12, seed=8)]
    alone = [suggest(data, 1, settings=FAST) for data in studies]
    models = [suggestion.model for suggestion in alone]
    outside = torch.random.get_rng_state()
    barrier = threading.Barrier(len(studies))

    def ask(i: int) -> list[torch.Tensor]:
        xs = []
        for _ in range(3):
            barrier.wait()
            xs.append(suggest(studies[i], 1, model=models[i], settings=FAST).x)
        return xs

    with ThreadPoolExecutor(len(studies)) as pool:
        together = list(pool.map(ask, range(len(studies))))
    for i, suggestion in enumerate(alone):
        for x in together[i]:
            assert torch.equal(x, suggestion.x), f"study {i} got another suggestion"
    assert torch.equal(torch.random.get_rng_state(), outside)  # restored for everyone else
