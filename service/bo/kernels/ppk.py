"""The probability product kernel between GMM policies (the paper's eqs. 1–4).

For GMMs ``θ = {π_k, μ_k, Σ_k}`` the L2 inner product of the densities has the closed form
(eq. 3)::

    ⟨θ, θ'⟩ = Σ_k Σ_k' π_k π'_k' N(μ_k | μ'_k', Σ_k + Σ'_k')

and the squared distance it induces (eq. 2) is ``d² = ⟨θ,θ⟩ + ⟨θ',θ'⟩ − 2⟨θ,θ'⟩``. The kernel
is an RBF on that distance, ``k = exp(−d² / (2λ²))``: positive definite for every λ, since d
is a Hilbert-space distance (Schoenberg), unlike RBFs on KL-based divergences.

The ARD variant (eq. 4) divides each component's mean by its own lengthscale ``ℓ_k`` before
the product: ``N(μ_k/ℓ_k | μ'_k'/ℓ_k', Σ_k + Σ'_k')``. This is the plain kernel applied to
transformed GMMs, so it stays positive definite for every ``ℓ``.

Numerics: every Gaussian density is evaluated as a log density through a Cholesky factor
and a triangular solve, the double sum is a logsumexp, d² is clamped at 0 and set to exactly
0 on the diagonal, and its square root is never taken (its gradient is infinite at 0).

Scale: ``N(μ | μ, 2Σ)`` grows like ``σ^−D``, so raw d² ranges over orders of magnitude with the
space's standard-deviation bounds. We divide d² by ``c = N(0 | 0, 2 Σ_ref)`` with
``Σ_ref = diag(σ_ref²)``, ``σ_ref`` the geometric mean of each dimension's std bounds: a single
component of reference width then has ``⟨θ,θ⟩ = 1`` and two disjoint GMMs have d² ≈ 2, so
the distance lengthscale λ means the same thing in every space and a LogNormal(0, 1) prior on
it (median 1) is sensible everywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from gpytorch.constraints import GreaterThan, Interval
from gpytorch.kernels import Kernel
from gpytorch.priors import LogNormalPrior, Prior
from torch import Tensor

from gmmbo.service.bo.space import GMMTensors, PolicySpace

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class PairTerms:
    """What eq. 4 needs of every pair of components, independent of the lengthscales.

    With ``S = Σ_k + Σ'_k' = L Lᵀ``, ``z = L⁻¹ μ_k`` and ``z' = L⁻¹ μ'_k'``, the exponent of
    ``N(μ_k/ℓ_k | μ'_k'/ℓ_k', S)`` is ``−½ |z/ℓ_k − z'/ℓ_k'|²``, which expands into
    ``aa/ℓ_k² + bb/ℓ_k'² − 2 ab/(ℓ_k ℓ_k')``. Computing ``aa, bb, ab`` once per data set
    makes each marginal-likelihood step a handful of elementwise operations, whatever D is.

    Attributes (all ``... x K x K'``):
        log_const: ``log π_k + log π'_k' − ½ (D log 2π + log |S|)``.
        aa, bb, ab: ``zᵀz``, ``z'ᵀz'`` and ``zᵀz'``.
    """

    log_const: Tensor
    aa: Tensor
    bb: Tensor
    ab: Tensor


def solve_pair_covariances(
    cov_a: Tensor, cov_b: Tensor, mu_a: Tensor, mu_b: Tensor
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Cholesky of ``S = cov_a + cov_b`` and triangular solves, unrolled over the (small) D.

    Batched ``torch.linalg.cholesky`` on millions of 3 x 3 matrices costs a LAPACK call
    each, and materialising ``S`` for every pair costs D² times the memory of the result;
    here each entry ``S[i, j]`` is formed once, by broadcasting, and every step is one
    vectorised operation over all pairs.

    Args:
        cov_a, cov_b: ``... x D x D`` covariances whose batch shapes broadcast.
        mu_a, mu_b: ``... x D`` right-hand sides (broadcastable likewise).

    Returns:
        ``log |S|``, ``|L⁻¹ mu_a|²``, ``|L⁻¹ mu_b|²``, ``(L⁻¹ mu_a)ᵀ (L⁻¹ mu_b)``, each of the
        broadcast batch shape.
    """
    D = cov_a.shape[-1]
    lower: list[list[Tensor]] = [[] for _ in range(D)]
    log_det: Tensor | float = 0.0
    for j in range(D):
        pivot = cov_a[..., j, j] + cov_b[..., j, j]
        for m in range(j):
            pivot = pivot - lower[j][m] ** 2
        diag = pivot.clamp_min(1e-300).sqrt()
        log_det = log_det + 2.0 * diag.log()
        lower[j].append(diag)
        for i in range(j + 1, D):
            entry = cov_a[..., i, j] + cov_b[..., i, j]
            for m in range(j):
                entry = entry - lower[i][m] * lower[j][m]
            lower[i].append(entry / diag)
    aa: Tensor | float = 0.0
    bb: Tensor | float = 0.0
    ab: Tensor | float = 0.0
    za: list[Tensor] = []
    zb: list[Tensor] = []
    for i in range(D):
        ya, yb = mu_a[..., i], mu_b[..., i]
        for m in range(i):
            ya = ya - lower[i][m] * za[m]
            yb = yb - lower[i][m] * zb[m]
        ya, yb = ya / lower[i][i], yb / lower[i][i]
        za.append(ya)
        zb.append(yb)
        aa, bb, ab = aa + ya**2, bb + yb**2, ab + ya * yb
    return log_det, aa, bb, ab  # type: ignore[return-value]


def pair_terms(a: GMMTensors, b: GMMTensors) -> PairTerms:
    """:class:`PairTerms` of every component of ``a`` with every component of ``b``.

    Args:
        a, b: GMMs whose batch shapes broadcast against each other (e.g. ``n x 1`` and
            ``1 x m`` for a Gram matrix).

    Returns:
        Terms of shape ``broadcast batch x K x K'``.
    """
    mu_a = a.means.unsqueeze(-2)  # ... x K x 1 x D
    mu_b = b.means.unsqueeze(-3)  # ... x 1 x K' x D
    D = a.means.shape[-1]
    if a.corr_cholesky is None and b.corr_cholesky is None:
        var = (a.stds**2).unsqueeze(-2) + (b.stds**2).unsqueeze(-3)  # ... x K x K' x D
        log_det = var.log().sum(-1)
        aa = (mu_a**2 / var).sum(-1)
        bb = (mu_b**2 / var).sum(-1)
        ab = (mu_a * mu_b / var).sum(-1)
    else:
        cov_a = a.covariances.unsqueeze(-3)  # ... x K x 1 x D x D
        cov_b = b.covariances.unsqueeze(-4)  # ... x 1 x K' x D x D
        log_det, aa, bb, ab = solve_pair_covariances(cov_a, cov_b, mu_a, mu_b)
    log_w = a.log_weights.unsqueeze(-1) + b.log_weights.unsqueeze(-2)
    return PairTerms(log_w - 0.5 * (D * LOG_2PI + log_det), aa, bb, ab)


def log_inner_from_terms(
    terms: PairTerms, scale_a: Tensor | None = None, scale_b: Tensor | None = None
) -> Tensor:
    """``log ⟨a, b⟩`` from precomputed terms (eq. 3, or eq. 4 with scales ``1/ℓ``).

    Args:
        terms: ``... x K x K'``.
        scale_a, scale_b: ``... x K`` and ``... x K'`` factors ``1/ℓ_k``, or ``None``.

    Returns:
        ``...``.
    """
    if scale_a is None or scale_b is None:
        maha = terms.aa + terms.bb - 2.0 * terms.ab
    else:
        sa, sb = scale_a.unsqueeze(-1), scale_b.unsqueeze(-2)
        maha = terms.aa * sa**2 + terms.bb * sb**2 - 2.0 * terms.ab * (sa * sb)
    # |z/ℓ − z'/ℓ'|² ≥ 0; the expansion can dip below by round-off.
    log_n = terms.log_const - 0.5 * maha.clamp_min(0.0)
    return torch.logsumexp(log_n.flatten(-2), dim=-1)


def log_inner_product(
    a: GMMTensors,
    b: GMMTensors,
    mean_scale: Tensor | None = None,
) -> Tensor:
    """``log ⟨a, b⟩`` (eq. 3, or eq. 4 with ``mean_scale``), for broadcastable batches.

    Args:
        a, b: GMMs whose batch shapes broadcast against each other.
        mean_scale: ``K`` (or broadcastable ``... x K``) factors ``1/ℓ_k`` applied to the
            component means, or ``None`` for the plain kernel.

    Returns:
        The broadcast batch shape.
    """
    return log_inner_from_terms(pair_terms(a, b), mean_scale, mean_scale)


def reference_log_norm(space: PolicySpace) -> float:
    """``log N(0 | 0, 2 Σ_ref)``, the log of the constant d² is divided by (see module doc)."""
    log_sigma_ref = 0.5 * (space.std_low.log() + space.std_high.log())
    return float(-0.5 * space.n_dims * math.log(4.0 * math.pi) - log_sigma_ref.sum())


def expand_pairs(gmm: GMMTensors, axis: int) -> GMMTensors:
    """Insert a broadcast axis next to the point axis: ``... x n`` -> ``... x n x 1`` (axis=-1)
    or ``... x 1 x n`` (axis=-2)."""

    def expand(t: Tensor | None, tail: int) -> Tensor | None:
        if t is None:
            return None
        dim = t.dim() - tail - (0 if axis == -1 else 1)
        return t.unsqueeze(dim)

    return GMMTensors(
        log_weights=expand(gmm.log_weights, 1),  # type: ignore[arg-type]
        means=expand(gmm.means, 2),  # type: ignore[arg-type]
        stds=expand(gmm.stds, 2),  # type: ignore[arg-type]
        corr_cholesky=expand(gmm.corr_cholesky, 3),
    )


@dataclass(frozen=True)
class DistanceTerms:
    """Everything d² needs of two sets of policies except the lengthscales.

    Attributes:
        cross: pair terms of ``x1[i]`` with ``x2[j]``, ``batch x n x m x K x K``
            (``batch x n x K x K`` in diag mode).
        self_a, self_b: each policy with itself, ``batch x n x K x K`` and ``batch x m x K x K``.
        same_points: ``x1`` and ``x2`` are the same points (d² is then 0 on the diagonal).
        upper: for a Gram matrix of one set with itself, the ``(rows, cols)`` indices of the
            pairs ``i < j`` that ``cross`` holds (``batch x P x K x K``): d² is symmetric, so
            only half of it is computed and stored.
    """

    cross: PairTerms
    self_a: PairTerms
    self_b: PairTerms
    diag: bool
    same_points: bool
    upper: tuple[Tensor, Tensor] | None = None


#: Up to this many points, :func:`distance_terms` compares new points with known ones and
#: with themselves in one pass (cheaper while per-operation overhead dominates); above it,
#: the ``n x n`` block the pass would compute costs more than a second pass (raw samples).
ONE_PASS_MAX_POINTS = 16


def distance_terms(
    space: PolicySpace,
    x1: Tensor,
    x2: Tensor,
    *,
    diag: bool = False,
    known_b: tuple[GMMTensors, PairTerms] | None = None,
) -> DistanceTerms:
    """Decode ``batch x n x d`` and ``batch x m x d`` vectors into :class:`DistanceTerms`.

    Args:
        known_b: ``x2`` already decoded, with its self terms (the training points, while an
            acquisition function is optimised); their batch shape may be just ``m``.
    """
    a = space.decode(x1)
    same = x1.shape == x2.shape and bool(torch.equal(x1, x2))
    if known_b is not None and not diag and x1.shape[-2] <= ONE_PASS_MAX_POINTS:
        # One pass for the cross terms and a's own: compare a with [b; a] and read a's self
        # terms off the diagonal of the last block. Per-operation overhead, not arithmetic,
        # dominates at acquisition sizes, so one pass instead of two halves the cost.
        b, self_b = known_b
        n_b = b.means.shape[-3]
        both = pair_terms(expand_pairs(a, -1), expand_pairs(_concat_points(b, a), -2))
        cross = _slice_points(both, slice(0, n_b))
        block = _slice_points(both, slice(n_b, None))  # ... x n_a x n_a x K x K
        self_a = PairTerms(*(_point_diagonal(t) for t in _fields(block)))
        return DistanceTerms(cross, self_a, self_b, diag, same)
    if same and not diag and x1.shape[-2] > 1:
        rows, cols = upper_pairs(x1.shape[-2], device=x1.device)
        cross = pair_terms(take_points(a, rows), take_points(a, cols))
        self_a = pair_terms(a, a)
        return DistanceTerms(cross, self_a, self_a, diag, same, upper=(rows, cols))
    b = space.decode(x2) if known_b is None else known_b[0]
    cross = pair_terms(a, b) if diag else pair_terms(expand_pairs(a, -1), expand_pairs(b, -2))
    self_a = pair_terms(a, a)
    if known_b is None:
        return DistanceTerms(cross, self_a, self_a if same else pair_terms(b, b), diag, same)
    return DistanceTerms(cross, self_a, known_b[1], diag, same)


def upper_pairs(
    n: int, start: int = 0, device: torch.device | None = None
) -> tuple[Tensor, Tensor]:
    """Indices ``(i, j)`` of the pairs ``i < j < n`` with ``j ≥ start``, ordered by ``j``.

    Ordered by the later point, the pairs of ``n`` points are those of their first ``m``
    followed by the pairs that involve the new points: a Gram matrix's terms grow by
    appending when trials are added (:func:`extend_gram_terms`).
    """
    later, earlier = torch.tril_indices(n, n, offset=-1, device=device)  # row-major: by later
    first = start * (start - 1) // 2 if start > 1 else 0
    return earlier[first:], later[first:]


def extend_gram_terms(
    space: PolicySpace, previous: DistanceTerms, x_previous: Tensor, x: Tensor
) -> DistanceTerms | None:
    """The Gram-matrix terms of ``x`` from those of its first rows, or ``None``.

    Args:
        previous: :func:`distance_terms` of ``x_previous`` with itself (``upper`` set).
        x_previous: ``batch x m x d``.
        x: ``batch x n x d``, ``n > m``, whose first ``m`` rows are ``x_previous``.

    Returns:
        Terms equal to ``distance_terms(space, x, x)`` computed with only the pairs that
        involve the ``n − m`` new points; ``None`` if ``x`` does not extend ``x_previous``.
    """
    m, n = x_previous.shape[-2], x.shape[-2]
    if (
        previous.upper is None
        or previous.diag
        or not previous.same_points
        or n <= m
        or x.shape[:-2] != x_previous.shape[:-2]
        or x.shape[-1] != x_previous.shape[-1]
        or not torch.equal(x[..., :m, :], x_previous)
    ):
        return None
    a = space.decode(x)
    rows, cols = upper_pairs(n, start=m, device=x.device)
    new_cross = pair_terms(take_points(a, rows), take_points(a, cols))
    new_self = pair_terms(
        take_points(a, torch.arange(m, n, device=x.device)),
        take_points(a, torch.arange(m, n, device=x.device)),
    )
    cross = PairTerms(
        *(
            torch.cat([old, new], dim=-3)
            for old, new in zip(_fields(previous.cross), _fields(new_cross), strict=True)
        )
    )
    self_a = PairTerms(
        *(
            torch.cat([old, new], dim=-3)
            for old, new in zip(_fields(previous.self_a), _fields(new_self), strict=True)
        )
    )
    old_rows, old_cols = previous.upper
    upper = (torch.cat([old_rows, rows]), torch.cat([old_cols, cols]))
    return DistanceTerms(cross, self_a, self_a, False, True, upper=upper)


def take_points(gmm: GMMTensors, index: Tensor) -> GMMTensors:
    """The GMMs at ``index`` along the point axis: ``... x n`` -> ``... x len(index)``."""
    return GMMTensors(
        log_weights=gmm.log_weights[..., index, :],
        means=gmm.means[..., index, :, :],
        stds=gmm.stds[..., index, :, :],
        corr_cholesky=None if gmm.corr_cholesky is None else gmm.corr_cholesky[..., index, :, :, :],
    )


def _fields(terms: PairTerms) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return terms.log_const, terms.aa, terms.bb, terms.ab


def _slice_points(terms: PairTerms, points: slice) -> PairTerms:
    """Select along the second point axis of ``... x n x m x K x K`` terms."""
    return PairTerms(*(t[..., points, :, :] for t in _fields(terms)))


def _point_diagonal(t: Tensor) -> Tensor:
    """``... x n x n x K x K`` -> ``... x n x K x K``: each point with itself."""
    return torch.diagonal(t, dim1=-4, dim2=-3).movedim(-1, -3)


def _concat_points(b: GMMTensors, a: GMMTensors) -> GMMTensors:
    """``b``'s points, broadcast to ``a``'s batch, followed by ``a``'s: ``... x (m + n)``."""
    batch = a.means.shape[:-3]

    def cat(tb: Tensor | None, ta: Tensor | None, tail: int) -> Tensor | None:
        if tb is None or ta is None:
            return None
        tb = tb.expand(*batch, *tb.shape[-(tail + 1) :])
        return torch.cat([tb, ta], dim=-(tail + 1))

    return GMMTensors(
        log_weights=cat(b.log_weights, a.log_weights, 1),  # type: ignore[arg-type]
        means=cat(b.means, a.means, 2),  # type: ignore[arg-type]
        stds=cat(b.stds, a.stds, 2),  # type: ignore[arg-type]
        corr_cholesky=cat(b.corr_cholesky, a.corr_cholesky, 3),
    )


def distance_from_terms(
    terms: DistanceTerms, *, log_norm: float, mean_scale: Tensor | None = None
) -> Tensor:
    """Squared PPK distances (eq. 2), normalised by ``exp(log_norm)``.

    Args:
        terms: from :func:`distance_terms`.
        log_norm: log of the constant d² is divided by (:func:`reference_log_norm`, or 0).
        mean_scale: ``batch_shape x K`` (or ``K``) factors ``1/ℓ_k`` for eq. 4; ``None`` for
            eq. 3.

    Returns:
        ``batch x n x m`` (``batch x n`` in diag mode), clamped at 0, and exactly 0 on the
        diagonal when the two sets are the same points.
    """
    point_scale = None if mean_scale is None else mean_scale.unsqueeze(-2)  # ... x 1 x K
    self_a = (log_inner_from_terms(terms.self_a, point_scale, point_scale) - log_norm).exp()
    self_b = (log_inner_from_terms(terms.self_b, point_scale, point_scale) - log_norm).exp()
    if terms.diag:
        cross = log_inner_from_terms(terms.cross, point_scale, point_scale) - log_norm
        d2 = (self_a + self_b - 2.0 * cross.exp()).clamp_min(0.0)
        return (
            d2.masked_fill(torch.ones_like(d2, dtype=torch.bool), 0.0) if terms.same_points else d2
        )
    if terms.upper is not None:
        rows, cols = terms.upper
        cross = log_inner_from_terms(terms.cross, point_scale, point_scale) - log_norm
        upper = (self_a[..., rows] + self_a[..., cols] - 2.0 * cross.exp()).clamp_min(0.0)
        n = self_a.shape[-1]
        flat = upper.new_zeros(*upper.shape[:-1], n * n)
        flat = flat.index_copy(-1, rows * n + cols, upper).index_copy(-1, cols * n + rows, upper)
        return flat.reshape(*upper.shape[:-1], n, n)
    pair_scale = None if point_scale is None else point_scale.unsqueeze(-2)  # ... x 1 x 1 x K
    cross = log_inner_from_terms(terms.cross, pair_scale, pair_scale) - log_norm
    d2 = (self_a.unsqueeze(-1) + self_b.unsqueeze(-2) - 2.0 * cross.exp()).clamp_min(0.0)
    if terms.same_points:
        eye = torch.eye(d2.shape[-1], dtype=torch.bool, device=d2.device)
        d2 = d2.masked_fill(eye, 0.0)
    return d2


def squared_ppk_distance(
    space: PolicySpace,
    x1: Tensor,
    x2: Tensor,
    *,
    mean_scale: Tensor | None = None,
    diag: bool = False,
    normalise: bool = True,
) -> Tensor:
    """Squared PPK distances (eq. 2) between encoded policies.

    Args:
        space: the space the vectors belong to.
        x1: ``batch x n x d`` unit-cube vectors.
        x2: ``batch x m x d``.
        mean_scale: ``batch x K`` (or ``K``) factors ``1/ℓ_k`` for eq. 4; ``None`` for eq. 3.
        diag: return only ``d²(x1[i], x2[i])``, shape ``batch x n``.
        normalise: divide by the reference constant ``c`` (module doc).

    Returns:
        ``batch x n x m`` (or ``batch x n`` with ``diag``), clamped at 0, and exactly 0 on
        the diagonal when ``x1`` and ``x2`` are the same points.
    """
    terms = distance_terms(space, x1, x2, diag=diag)
    log_norm = reference_log_norm(space) if normalise else 0.0
    return distance_from_terms(terms, log_norm=log_norm, mean_scale=mean_scale)


@dataclass
class _CacheEntry:
    """The kernel's last inputs (detached copies) and what was computed from them."""

    x1: Tensor
    x2: Tensor
    terms: DistanceTerms
    plain_d2: Tensor | None = None


class ProbabilityProductKernel(Kernel):
    r"""RBF on the probability-product distance between GMM policies (eqs. 2–4).

    ``k(θ, θ') = exp(−d²(θ, θ') / (2λ²))`` with d² normalised as the module docstring says.
    Wrap it in a ``ScaleKernel`` for an output scale. Inputs are the unit-cube vectors of a
    :class:`~gmmbo.service.bo.space.PolicySpace`, so it drops into BoTorch's ``SingleTaskGP``::

        space = PolicySpace.from_spec(spec)
        covar = ScaleKernel(ProbabilityProductKernel(space, ard=True))
        gp = SingleTaskGP(train_X, train_Y, covar_module=covar)

    Hyperparameters:
        ``lengthscale`` (λ, shape ``batch_shape x 1 x 1``): the distance lengthscale; prior
        LogNormal(0, 1).
        ``component_lengthscale`` (ℓ_k, shape ``batch_shape x K``, ``ard=True`` only): eq. 4's
        per-component lengthscales. ℓ_k = 1 is the plain kernel. They do **not** read like
        ordinary ARD lengthscales: a component's mean stops mattering both as ℓ_k → ∞ (its
        means collapse together) and as ℓ_k → 0 (its overlaps vanish and its share of d²
        becomes a constant, like a nugget). Report which component matters with
        :func:`gmmbo.service.bo.relevance.component_relevance`, not with these. The prior is
        LogNormal(log ℓ_ref, 1) with ``ℓ_ref = median(mean range) / (2√2 σ_ref)``: the
        lengthscale at which a component's own overlap spans about half its mean box, where
        the kernel is neither saturated nor flat in that component. A constraint keeps ℓ_k
        within ``[ℓ_ref / 100, 100 ℓ_ref]``, away from the two degenerate extremes.

    Reference: the paper in ``shared/paper`` (eqs. 1–4); Jebara, Kondor & Howard, "Probability
    product kernels", JMLR 2004.
    """

    has_lengthscale = True

    def __init__(
        self,
        space: PolicySpace,
        *,
        ard: bool = False,
        lengthscale_prior: Prior | None = None,
        component_lengthscale_prior: Prior | None = None,
        **kwargs: Any,
    ) -> None:
        if lengthscale_prior is None:
            lengthscale_prior = LogNormalPrior(loc=0.0, scale=1.0)
        super().__init__(
            lengthscale_prior=lengthscale_prior,
            lengthscale_constraint=GreaterThan(1e-4, transform=None, initial_value=1.0),
            **kwargs,
        )
        self.space = space
        self.ard = ard
        self._log_norm = reference_log_norm(space)
        # The last inputs' DistanceTerms: a fit calls forward on the same training inputs
        # hundreds of times, and only the lengthscales change between calls.
        self._cached: _CacheEntry | None = None
        self._cached_cross: _CacheEntry | None = None
        self._side: tuple[Tensor, GMMTensors, PairTerms] | None = None
        if ard:
            reference = component_lengthscale_reference(space)
            if component_lengthscale_prior is None:
                component_lengthscale_prior = LogNormalPrior(loc=math.log(reference), scale=1.0)
            self.register_parameter(
                "raw_component_lengthscale",
                torch.nn.Parameter(torch.zeros(*self.batch_shape, space.n_components)),
            )
            self.register_constraint(
                "raw_component_lengthscale",
                Interval(reference / 100.0, reference * 100.0, initial_value=reference),
            )
            self.register_prior(
                "component_lengthscale_prior",
                component_lengthscale_prior,
                lambda m: m.component_lengthscale,
                lambda m, v: m._set_component_lengthscale(v),
            )
            self._set_component_lengthscale(reference)

    @property
    def component_lengthscale(self) -> Tensor:
        """``batch_shape x K``: eq. 4's ℓ_k."""
        return self.raw_component_lengthscale_constraint.transform(self.raw_component_lengthscale)

    @component_lengthscale.setter
    def component_lengthscale(self, value: Tensor | float) -> None:
        self._set_component_lengthscale(value)

    def _set_component_lengthscale(self, value: Tensor | float) -> None:
        value = (
            torch.as_tensor(value)
            .to(self.raw_component_lengthscale)
            .expand_as(self.raw_component_lengthscale)
        )
        self.initialize(
            raw_component_lengthscale=self.raw_component_lengthscale_constraint.inverse_transform(
                value
            )
        )

    def adopt_gram_terms(self, other: ProbabilityProductKernel) -> None:
        """Start from ``other``'s cached training Gram terms (same space), so that a model
        on the same trials plus new ones computes only the new pairs."""
        if other.space is self.space or _same_space(other.space, self.space):
            self._cached = other._cached

    def _known_side(self, x2: Tensor) -> tuple[GMMTensors, PairTerms] | None:
        """``x2`` decoded with its self terms, if ``x2`` is (a broadcast of) the training set.

        While an acquisition function is optimised, every call compares new candidates with
        the same training points; decoding them and their self products once saves a third
        of each call.
        """
        if x2.requires_grad or x2.dim() < 2:
            return None
        side = self._side
        rows = x2.shape[-2:]
        if side is None or side[0].shape != rows or not torch.equal(side[0].expand_as(x2), x2):
            flat = x2.reshape(-1, *rows)
            if not torch.equal(flat[:1].expand_as(flat), flat):
                return None  # a genuine batch of different point sets
            points = flat[0].detach().clone()
            decoded = self.space.decode(points)
            side = (points, decoded, pair_terms(decoded, decoded))
            self._side = side
        return side[1], side[2]

    def _distance_terms(self, x1: Tensor, x2: Tensor, diag: bool) -> _CacheEntry:
        if x1.requires_grad or x2.requires_grad:  # acquisition optimisation: new points each call
            known = None if diag else self._known_side(x2)
            return _CacheEntry(x1, x2, distance_terms(self.space, x1, x2, diag=diag, known_b=known))
        same = x1.shape == x2.shape and bool(torch.equal(x1, x2))
        # Two slots: the training Gram (refitting, posteriors, the next ask's model) and the
        # last other matrix (raw acquisition samples, test points), so that one does not
        # evict the other. Each slot is read once: predictions may run on other threads.
        gram, other = self._cached, self._cached_cross
        for cached in (gram, other):
            if (
                cached is not None
                and cached.terms.diag == diag
                and cached.x1.shape == x1.shape
                and cached.x2.shape == x2.shape
                and torch.equal(cached.x1, x1)
                and torch.equal(cached.x2, x2)
            ):
                return cached
        terms = None
        if same and not diag and gram is not None and not gram.terms.diag:
            # One or more trials more than the last Gram (the next ask, a believer model):
            # compute only the pairs with the new points.
            terms = extend_gram_terms(self.space, gram.terms, gram.x1, x1)
        if terms is None:
            known = None if same or diag else self._known_side(x2)
            terms = distance_terms(self.space, x1, x2, diag=diag, known_b=known)
        entry = _CacheEntry(x1.detach().clone(), x2.detach().clone(), terms)
        # The training set only grows: a smaller same-points matrix (a posterior's test
        # block) goes to the other slot.
        if same and not diag and (gram is None or x1.shape[-2] >= gram.x1.shape[-2]):
            self._cached = entry
        else:
            self._cached_cross = entry
        return entry

    def forward(
        self,
        x1: Tensor,
        x2: Tensor,
        diag: bool = False,
        last_dim_is_batch: bool = False,
        **params: Any,
    ) -> Tensor:
        if last_dim_is_batch:
            raise NotImplementedError("ProbabilityProductKernel has no last_dim_is_batch mode")
        if x1.shape[-2] == 1 and x1.shape == x2.shape and torch.equal(x1, x2):
            # One policy with itself (a posterior variance at a candidate): d² is 0 by
            # definition, so k = 1; skipping the terms saves a third of each acquisition
            # step. The zero term keeps the result in the graph (its gradient is 0).
            ones = 1.0 + 0.0 * x1[..., :1].sum(-1, keepdim=True)  # batch x 1 x 1
            return ones.squeeze(-1) if diag else ones
        entry = self._distance_terms(x1, x2, diag)
        if self.ard:
            mean_scale = 1.0 / self.component_lengthscale
            d2 = distance_from_terms(entry.terms, log_norm=self._log_norm, mean_scale=mean_scale)
        else:  # without ℓ_k, d² depends on the inputs only: compute it once per input set
            if entry.plain_d2 is None:
                entry.plain_d2 = distance_from_terms(entry.terms, log_norm=self._log_norm)
            d2 = entry.plain_d2
        lengthscale = self.lengthscale  # batch_shape x 1 x 1
        if diag:
            lengthscale = lengthscale.squeeze(-1)
        return torch.exp(-0.5 * d2 / lengthscale**2)


def _same_space(a: PolicySpace, b: PolicySpace) -> bool:
    return (
        (a.n_components, a.n_dims, a.covariance, a.weights, a.correlation_bound)
        == (b.n_components, b.n_dims, b.covariance, b.weights, b.correlation_bound)
        and a.weight_logit_bound == b.weight_logit_bound
        and all(
            torch.equal(getattr(a, name), getattr(b, name))
            for name in ("mean_low", "mean_high", "std_low", "std_high")
        )
    )


def component_lengthscale_reference(space: PolicySpace) -> float:
    """``ℓ_ref = median(free mean range) / (2√2 σ_ref)``, at least 1e-2 (see the kernel doc)."""
    span = space.mean_high - space.mean_low
    free = span[span > 0]
    if free.numel() == 0:
        return 1.0
    sigma_ref = torch.exp(0.5 * (space.std_low.log() + space.std_high.log())).mean()
    return max(float(free.median() / (2.0 * math.sqrt(2.0) * sigma_ref)), 1e-2)
