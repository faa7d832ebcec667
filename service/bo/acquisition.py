"""Acquisition functions with a leaner posterior for the single-trial ask.

BoTorch's ``LogExpectedImprovement`` asks GPyTorch for the posterior at each candidate;
GPyTorch forms the joint train/test kernel matrix and a predictive strategy on every call.
For one candidate at a time against a fixed training set, the moments need only the cross
kernel ``k(x, X)`` and the training solve, which we cache once per acquisition::

    mean(x) = m + k(x, X) α,        α = (K + σ²I)⁻¹ (y − m)
    var(x)  = s² − |L⁻¹ k(X, x)|²,   L Lᵀ = K + σ²I,  s² = k(x, x) (the output scale)

Measured on a study with 50 trials (K = 4, D = 3, full covariances): about half the time
per acquisition step. The LogEI formula itself is BoTorch's.

The hyperparameters do not change during an acquisition search either, so where the base
kernel offers ``prepared_cross(train_x)`` (every kernel of ``gmmbo.service.bo.kernels``
but the Euclidean one), ``k(x, X)`` comes from it: the training side's share of the kernel
(decoded policies, their self products, their features at the current lengthscales) is then
computed once per acquisition instead of at every step.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from botorch.acquisition import LogExpectedImprovement
from botorch.models import SingleTaskGP
from gpytorch.kernels import ScaleKernel
from torch import Tensor


class CachedPosteriorLogEI(LogExpectedImprovement):
    """``LogExpectedImprovement`` with moments from a cached training solve.

    Only for a ``SingleTaskGP`` whose covariance is a ``ScaleKernel`` around a stationary
    kernel (``k(x, x)`` equals the output scale): every kernel of ``gmmbo.service.bo`` is one.

    Args:
        model: a fitted single-output ``SingleTaskGP`` with a ``Standardize`` transform.
        best_f: the best observed value, in the objective's units.
        maximize: whether larger is better.
    """

    def __init__(self, model: SingleTaskGP, best_f: float | Tensor, maximize: bool = True):
        super().__init__(model=model, best_f=best_f, maximize=maximize)
        covar = model.covar_module
        if not isinstance(covar, ScaleKernel):
            raise TypeError("CachedPosteriorLogEI needs a ScaleKernel covariance")
        model.eval()
        with torch.no_grad():
            train_x = model.train_inputs[0]
            train_y = model.train_targets  # standardised
            noise = model.likelihood.noise.reshape(-1)[0]
            gram = covar(train_x).to_dense()
            gram = gram + noise * torch.eye(gram.shape[-1], dtype=gram.dtype)
            chol = torch.linalg.cholesky(gram)
            constant = model.mean_module.constant.reshape(())
            alpha = torch.cholesky_solve((train_y - constant).unsqueeze(-1), chol).squeeze(-1)
        transform = model.outcome_transform
        self._cross = _prepared_cross(covar, train_x)
        self._train_x = train_x
        self._chol = chol
        self._alpha = alpha
        self._constant = constant
        self._y_mean = transform.means.reshape(())  # type: ignore[union-attr, operator]
        self._y_std = transform.stdvs.reshape(())  # type: ignore[union-attr, operator]

    def _mean_and_sigma(
        self, X: Tensor, compute_sigma: bool = True, min_var: float = 1e-12
    ) -> tuple[Tensor, Tensor | None]:
        """Moments at ``(b1 x ... bk) x 1 x d`` candidates: two ``(b1 x ... bk) x 1`` tensors."""
        batch = X.shape[:-2]
        x = X.reshape(-1, X.shape[-1])
        covar: ScaleKernel = self.model.covar_module  # type: ignore[assignment]
        cross = self._cross(x)  # b x n
        mean = (self._constant + cross @ self._alpha) * self._y_std + self._y_mean
        mean = mean.reshape(*batch, 1)
        if not compute_sigma:
            return mean, None
        solved = torch.linalg.solve_triangular(self._chol, cross.T, upper=False)  # n x b
        prior = covar.outputscale.reshape(())
        variance = (prior - (solved**2).sum(0)).clamp_min(min_var)
        sigma = variance.sqrt() * self._y_std
        return mean, sigma.reshape(*batch, 1)


def _prepared_cross(covar: ScaleKernel, train_x: Tensor) -> Callable[[Tensor], Tensor]:
    """``x -> k(x, X)`` (``b x d`` -> ``b x n``), the output scale included."""
    prepare = getattr(covar.base_kernel, "prepared_cross", None)
    if prepare is None:
        return lambda x: covar(x, train_x).to_dense()
    base = prepare(train_x)
    outputscale = covar.outputscale.detach().clone().reshape(())
    return lambda x: outputscale * base(x)
