"""RBF kernels on KL-based divergences between GMMs, for the stability experiment only.

``benchmarks.stability`` contrasts them with the PPK distance; the service never uses them,
so they live with the benchmarks, not in ``gmmbo.service.bo.kernels``.

The KL divergence between GMMs has no closed form. The paper's Fig. 2 compares its PPK
kernel with RBF kernels on two standard approximations (Hershey & Olsen, "Approximating the
Kullback Leibler divergence between Gaussian mixture models", ICASSP 2007) and on the
symmetrised (Jeffreys) divergence (Moreno, Ho & Vasconcelos, NIPS 2003):

* ``kl-mc``: Monte Carlo, ``KL(p‖q) ≈ 1/N Σ_i log p(x_i) − log q(x_i)`` with ``x_i ~ p``;
* ``kl-variational``: ``Σ_a π_a log(Σ_a' π_a' e^{−KL(p_a‖p_a')} / Σ_b ω_b e^{−KL(p_a‖q_b)})``;
* ``jeffreys``: ``KL(p‖q) + KL(q‖p)``, each by the variational approximation.

The kernel is ``exp(−D(p, q) / (2λ²))``, the Gram matrix of an asymmetric divergence is
symmetrised as ``(G + Gᵀ)/2``. None of these is positive definite in general: that is the
point of the experiment.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import Tensor

from gmmbo.service.bo.space import GMMTensors

DivergenceName = Literal["kl-mc", "kl-variational", "jeffreys"]
DIVERGENCES: tuple[DivergenceName, ...] = ("kl-mc", "kl-variational", "jeffreys")


def _gaussian_kl(mu_p: Tensor, cov_p: Tensor, mu_q: Tensor, cov_q: Tensor) -> Tensor:
    """Closed-form ``KL(N(mu_p, cov_p) ‖ N(mu_q, cov_q))`` over broadcast batches.

    Args:
        mu_p, mu_q: ``batch x D``.
        cov_p, cov_q: ``batch x D x D``.
    """
    D = mu_p.shape[-1]
    chol_q = torch.linalg.cholesky(cov_q)
    chol_p = torch.linalg.cholesky(cov_p)
    batch = torch.broadcast_shapes(chol_q.shape, chol_p.shape)
    chol_q, chol_p = chol_q.expand(batch), chol_p.expand(batch)
    solved = torch.linalg.solve_triangular(chol_q, chol_p, upper=False)
    trace = (solved**2).sum((-1, -2))
    diff = (mu_q - mu_p).expand(batch[:-1]).unsqueeze(-1)
    maha = (torch.linalg.solve_triangular(chol_q, diff, upper=False) ** 2).sum((-1, -2))
    log_det_q = 2.0 * torch.diagonal(chol_q, dim1=-2, dim2=-1).log().sum(-1)
    log_det_p = 2.0 * torch.diagonal(chol_p, dim1=-2, dim2=-1).log().sum(-1)
    return 0.5 * (trace + maha - D + log_det_q - log_det_p)


def _pairwise_component_kl(p: GMMTensors, q: GMMTensors) -> Tensor:
    """``n x m x K_p x K_q`` Gaussian KLs between the components of ``n`` and ``m`` GMMs."""
    mu_p = p.means[:, None, :, None, :]
    mu_q = q.means[None, :, None, :, :]
    cov_p = p.covariances[:, None, :, None]
    cov_q = q.covariances[None, :, None, :]
    return _gaussian_kl(mu_p, cov_p, mu_q, cov_q)


def variational_kl(p: GMMTensors, q: GMMTensors) -> Tensor:
    """Hershey–Olsen variational approximation of ``KL(p_i ‖ q_j)``, ``n x m``."""
    kl_pp = _pairwise_component_kl(p, p).diagonal(dim1=0, dim2=1).movedim(-1, 0)  # n x K x K
    kl_pq = _pairwise_component_kl(p, q)  # n x m x K x K'
    log_num = torch.logsumexp(p.log_weights[:, None, :] - kl_pp, dim=-1)  # n x K
    log_den = torch.logsumexp(q.log_weights[None, :, None, :] - kl_pq, dim=-1)  # n x m x K
    weights = p.log_weights.exp()[:, None, :]
    return (weights * (log_num[:, None, :] - log_den)).sum(-1)


def gmm_log_density(gmm: GMMTensors, x: Tensor) -> Tensor:
    """``log p_j(x_i)`` for every GMM ``j`` and point ``x_i``.

    Args:
        gmm: ``m`` GMMs.
        x: ``... x D`` points.

    Returns:
        ``... x m``.
    """
    cov = gmm.covariances  # m x K x D x D
    chol = torch.linalg.cholesky(cov)
    diff = x[..., None, None, :] - gmm.means  # ... x m x K x D
    solved = torch.linalg.solve_triangular(
        chol.expand(*diff.shape, diff.shape[-1]), diff.unsqueeze(-1), upper=False
    ).squeeze(-1)
    D = x.shape[-1]
    log_det = 2.0 * torch.diagonal(chol, dim1=-2, dim2=-1).log().sum(-1)
    log_n = -0.5 * (D * math.log(2 * math.pi) + log_det + (solved**2).sum(-1))
    return torch.logsumexp(gmm.log_weights + log_n, dim=-1)


def sample_gmm(gmm: GMMTensors, n_samples: int, generator: torch.Generator) -> Tensor:
    """``n x n_samples x D`` draws from each of ``n`` GMMs."""
    n, _, D = gmm.means.shape
    probs = gmm.log_weights.exp()
    comp = torch.multinomial(probs, n_samples, replacement=True, generator=generator)  # n x S
    chol = torch.linalg.cholesky(gmm.covariances)  # n x K x D x D
    idx = torch.arange(n)[:, None]
    noise = torch.randn(n, n_samples, D, dtype=gmm.means.dtype, generator=generator)
    return gmm.means[idx, comp] + (chol[idx, comp] @ noise.unsqueeze(-1)).squeeze(-1)


def monte_carlo_kl(p: GMMTensors, q: GMMTensors, *, n_samples: int = 1000, seed: int = 0) -> Tensor:
    """Monte Carlo estimate of ``KL(p_i ‖ q_j)``, ``n x m``."""
    generator = torch.Generator().manual_seed(seed)
    x = sample_gmm(p, n_samples, generator)  # n x S x D
    log_p = gmm_log_density(p, x)  # n x S x n
    own = log_p.diagonal(dim1=0, dim2=2).T  # n x S: log p_i(x_i,s)
    log_q = gmm_log_density(q, x)  # n x S x m
    return (own[:, :, None] - log_q).mean(1)


def divergence_matrix(
    name: DivergenceName, gmms: GMMTensors, *, n_samples: int = 1000, seed: int = 0
) -> Tensor:
    """``n x n`` divergences between the GMMs of one batch."""
    if name == "kl-mc":
        return monte_carlo_kl(gmms, gmms, n_samples=n_samples, seed=seed)
    kl = variational_kl(gmms, gmms)
    if name == "kl-variational":
        return kl
    if name == "jeffreys":
        return kl + kl.T
    raise ValueError(f"unknown divergence {name!r}; expected one of {DIVERGENCES}")


def divergence_gram(divergence: Tensor, lengthscale: float) -> Tensor:
    """``exp(−D / (2λ²))``, symmetrised: the Gram matrix of an RBF on a divergence."""
    gram = torch.exp(-0.5 * divergence.clamp_min(0.0) / lengthscale**2)
    return 0.5 * (gram + gram.T)
