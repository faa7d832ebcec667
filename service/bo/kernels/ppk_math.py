"""The closed forms behind the PPK kernels (the paper's eqs. 1–4): pure functions of GMMs.

For GMMs ``θ = {π_k, μ_k, Σ_k}`` the L2 inner product of the densities has the closed form
(eq. 3)::

    ⟨θ, θ'⟩ = Σ_k Σ_k' π_k π'_k' N(μ_k | μ'_k', Σ_k + Σ'_k')

and the squared distance it induces (eq. 2) is ``d² = ⟨θ,θ⟩ + ⟨θ',θ'⟩ − 2⟨θ,θ'⟩``. The ARD
variant (eq. 4) divides each component's mean by its own lengthscale ``ℓ_k`` before the
product: ``N(μ_k/ℓ_k | μ'_k'/ℓ_k', Σ_k + Σ'_k')``. The smoothed variant (``ppk-smooth``) adds
a bandwidth ``Λ`` to every ``Σ_k + Σ'_k'``.

Numerics: every Gaussian density is evaluated as a log density through a Cholesky factor
and a triangular solve, the double sum is a logsumexp, d² is clamped at 0 and set to exactly
0 on the diagonal, and its square root is never taken (its gradient is infinite at 0).

Scale: ``N(μ | μ, 2Σ)`` grows like ``σ^−D``, so raw d² ranges over orders of magnitude with the
space's standard-deviation bounds. We divide d² by ``c = N(0 | 0, 2 Σ_ref)`` with
``Σ_ref = diag(σ_ref²)``, ``σ_ref`` the geometric mean of each dimension's std bounds: a single
component of reference width then has ``⟨θ,θ⟩ = 1`` and two disjoint GMMs have d² ≈ 2.

Nothing here keeps state: what can be reused between calls (the terms of a training set) is
``gmmbo.service.bo.kernels.terms``' business, the kernels are in ``ppk`` and ``ppk_smooth``.

Glossary: ``n``, ``m`` points (policies) of two sets; ``K`` components; ``D`` dimensions;
``P`` pairs ``i < j`` of a set with itself.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache, cached_property, partial
from typing import Any

import torch
from torch import Tensor

from gmmbo.service.bo.space import DTYPE, GMMTensors, PolicySpace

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


def unrolled_cholesky(
    entry: Callable[[int, int], Tensor], D: int
) -> tuple[list[list[Tensor]], Tensor]:
    """The lower Cholesky factor of a batch of ``D x D`` matrices given entry by entry
    (``entry(i, j)``, ``i ≥ j``, each a batch of values), unrolled over D, and ``log |S|``.

    Returns:
        ``lower[i][j]`` (``j ≤ i``) and ``log |S|``, of the entries' batch shape.
    """
    lower: list[list[Tensor]] = [[] for _ in range(D)]
    log_det: Tensor | float = 0.0
    for j in range(D):
        pivot = entry(j, j)
        for m in range(j):
            pivot = pivot - lower[j][m] ** 2
        diag = pivot.clamp_min(1e-300).sqrt()
        log_det = log_det + 2.0 * diag.log()
        lower[j].append(diag)
        for i in range(j + 1, D):
            value = entry(i, j)
            for m in range(j):
                value = value - lower[i][m] * lower[j][m]
            lower[i].append(value / diag)
    return lower, torch.as_tensor(log_det)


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
    lower, log_det = unrolled_cholesky(lambda i, j: cov_a[..., i, j] + cov_b[..., i, j], D)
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


def _squared_solve(lower: list[list[Tensor]], rhs: Callable[[int], Tensor], D: int) -> Tensor:
    """``|L⁻¹ r|²`` for the unrolled factor ``lower`` (:func:`unrolled_cholesky`) and the
    right-hand side given coordinate by coordinate (``rhs(i)``, broadcastable)."""
    total: Tensor | float = 0.0
    z: list[Tensor] = []
    for i in range(D):
        y = rhs(i)
        for m in range(i):
            y = y - lower[i][m] * z[m]
        y = y / lower[i][i]
        z.append(y)
        total = total + y**2
    return torch.as_tensor(total)


@dataclass(frozen=True)
class PairSums:
    """What ``N(μ_k | μ'_k', Σ_k + Σ'_k' + Λ)`` needs of two components, before Λ: for the
    smoothed kernel's Gram matrix, whose bandwidth changes at every marginal-likelihood step.

    Attributes (batch ``... x K x K'``):
        log_weights: ``log π_k + log π'_k'``.
        diff: ``μ_k − μ'_k'``, ``... x D``.
        cov: the entries ``(i, j)``, ``i ≥ j``, of ``Σ_k + Σ'_k'`` in row order (``D`` of
            them, the variances, for diagonal covariances).
        diagonal: whether the covariances are diagonal.
    """

    log_weights: Tensor
    diff: Tensor
    cov: tuple[Tensor, ...]
    diagonal: bool


def pair_sums(a: GMMTensors, b: GMMTensors) -> PairSums:
    """:class:`PairSums` of every component of ``a`` with every component of ``b`` (batch
    shapes that broadcast)."""
    log_w = a.log_weights.unsqueeze(-1) + b.log_weights.unsqueeze(-2)
    diff = a.means.unsqueeze(-2) - b.means.unsqueeze(-3)  # ... x K x K' x D
    D = a.means.shape[-1]
    if a.corr_cholesky is None and b.corr_cholesky is None:
        var = (a.stds**2).unsqueeze(-2) + (b.stds**2).unsqueeze(-3)
        return PairSums(log_w, diff, tuple(var[..., i] for i in range(D)), True)
    cov_a, cov_b = a.covariances.unsqueeze(-3), b.covariances.unsqueeze(-4)
    entries = tuple(cov_a[..., i, j] + cov_b[..., i, j] for i in range(D) for j in range(i + 1))
    return PairSums(log_w, diff, entries, False)


def log_inner_from_sums(sums: PairSums, smoothing: Tensor) -> Tensor:
    """``log ⟨a, b⟩_Λ`` from :class:`PairSums` and diag(Λ) = ``smoothing`` (``D``): the
    broadcast batch shape."""
    D = sums.diff.shape[-1]
    if sums.diagonal:
        var = torch.stack(sums.cov, dim=-1) + smoothing
        log_det = var.log().sum(-1)
        maha = (sums.diff**2 / var).sum(-1)
    else:
        # ``sums.cov`` holds the entries i >= j row by row: (i, j) is at i (i + 1) / 2 + j.
        def entry(i: int, j: int) -> Tensor:
            value = sums.cov[i * (i + 1) // 2 + j]
            return value + smoothing[j] if i == j else value

        lower, log_det = unrolled_cholesky(entry, D)
        maha = _squared_solve(lower, lambda i: sums.diff[..., i], D)
    log_n = sums.log_weights - 0.5 * (D * LOG_2PI + log_det + maha)
    return torch.logsumexp(log_n.flatten(-2), dim=-1)


def concat_sums(a: PairSums, b: PairSums) -> PairSums:
    """The sums of more pairs: along the leading (pair) axis."""
    return PairSums(
        torch.cat([a.log_weights, b.log_weights]),
        torch.cat([a.diff, b.diff]),
        tuple(torch.cat([x, y]) for x, y in zip(a.cov, b.cov, strict=True)),
        a.diagonal,
    )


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
    log_sigma_ref = space.reference_log_std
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
        both = pair_terms(expand_pairs(a, -1), expand_pairs(concat_points(b, a), -2))
        cross = slice_points(both, slice(0, n_b))
        block = slice_points(both, slice(n_b, None))  # ... x n_a x n_a x K x K
        self_a = PairTerms(*(point_diagonal(t) for t in pair_fields(block)))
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
    appending when trials are added (``terms.PPKTerms.extended``).
    """
    later, earlier = torch.tril_indices(n, n, offset=-1, device=device)  # row-major: by later
    first = start * (start - 1) // 2 if start > 1 else 0
    return earlier[first:], later[first:]


def take_points(gmm: GMMTensors, index: Tensor) -> GMMTensors:
    """The GMMs at ``index`` along the point axis: ``... x n`` -> ``... x len(index)``."""
    return GMMTensors(
        log_weights=gmm.log_weights[..., index, :],
        means=gmm.means[..., index, :, :],
        stds=gmm.stds[..., index, :, :],
        corr_cholesky=None if gmm.corr_cholesky is None else gmm.corr_cholesky[..., index, :, :, :],
    )


def pair_fields(terms: PairTerms) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    return terms.log_const, terms.aa, terms.bb, terms.ab


def slice_points(terms: PairTerms, points: slice) -> PairTerms:
    """Select along the second point axis of ``... x n x m x K x K`` terms."""
    return PairTerms(*(t[..., points, :, :] for t in pair_fields(terms)))


def point_diagonal(t: Tensor) -> Tensor:
    """``... x n x n x K x K`` -> ``... x n x K x K``: each point with itself."""
    return torch.diagonal(t, dim1=-4, dim2=-3).movedim(-1, -3)


def concat_points(b: GMMTensors, a: GMMTensors) -> GMMTensors:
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
    terms: DistanceTerms,
    *,
    log_norm: float,
    mean_scale: Tensor | None = None,
    self_b: Tensor | None = None,
) -> Tensor:
    """Squared PPK distances (eq. 2), normalised by ``exp(log_norm)``.

    Args:
        terms: from :func:`distance_terms`.
        log_norm: log of the constant d² is divided by (:func:`reference_log_norm`, or 0).
        mean_scale: ``batch_shape x K`` (or ``K``) factors ``1/ℓ_k`` for eq. 4; ``None`` for
            eq. 3.
        self_b: ``⟨b, b⟩ / exp(log_norm)`` of the second set (``m``), if already known at
            these ``mean_scale`` (an acquisition search's training side); else from ``terms``.

    Returns:
        ``batch x n x m`` (``batch x n`` in diag mode), clamped at 0, and exactly 0 on the
        diagonal when the two sets are the same points.
    """
    point_scale = None if mean_scale is None else mean_scale.unsqueeze(-2)  # ... x 1 x K
    self_a = (log_inner_from_terms(terms.self_a, point_scale, point_scale) - log_norm).exp()
    if self_b is None:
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


@dataclass(frozen=True)
class SmoothedSide:
    """GMMs as ``ppk-smooth``'s inner product reads them on its second side: with the
    bandwidth added to every covariance (``Σ + Λ``, or ``σ² + Λ`` for diagonal ones).

    Attributes:
        log_weights: ``batch x K``.
        means: ``batch x K x D``.
        covariances: ``batch x K x D x D`` (full) or variances ``batch x K x D`` (diagonal).
        diagonal: which of the two.
    """

    log_weights: Tensor
    means: Tensor
    covariances: Tensor
    diagonal: bool


def smoothed_side(b: GMMTensors, smoothing: Tensor) -> SmoothedSide:
    """``b`` with diag(Λ) = ``smoothing`` (``D``) added to its covariances."""
    if b.corr_cholesky is None:
        return SmoothedSide(b.log_weights, b.means, b.stds**2 + smoothing, True)
    D = b.means.shape[-1]
    smoothed = b.covariances + torch.diag_embed(smoothing.expand(D))
    return SmoothedSide(b.log_weights, b.means, smoothed, False)


def smoothed_log_inner(a: GMMTensors, b: GMMTensors, smoothing: Tensor) -> Tensor:
    """``log ⟨a, b⟩_Λ`` for GMMs whose batch shapes broadcast; ``smoothing`` is diag(Λ), ``D``.

    Returns:
        The broadcast batch shape.
    """
    return smoothed_log_inner_side(a, smoothed_side(b, smoothing))


def smoothed_log_inner_side(a: GMMTensors, b: SmoothedSide) -> Tensor:
    """``log ⟨a, b⟩_Λ`` with ``b``'s bandwidth already added (:func:`smoothed_side`)."""
    mu_a = a.means.unsqueeze(-2)  # ... x K x 1 x D
    mu_b = b.means.unsqueeze(-3)  # ... x 1 x K' x D
    D = a.means.shape[-1]
    if b.diagonal:
        var = (a.stds**2).unsqueeze(-2) + b.covariances.unsqueeze(-3)
        log_det = var.log().sum(-1)
        maha = ((mu_a - mu_b) ** 2 / var).sum(-1)
    else:
        cov_a = a.covariances.unsqueeze(-3)  # ... x K x 1 x D x D
        cov_b = b.covariances.unsqueeze(-4)
        lower, log_det = unrolled_cholesky(lambda i, j: cov_a[..., i, j] + cov_b[..., i, j], D)
        # One solve of the difference of the means, not ``aa + bb − 2 ab`` from two (what
        # eq. 4's per-component lengthscales need, this kernel does not): about a third
        # fewer operations on the m x n x K x K' tensors of an acquisition step, and no
        # cancellation.
        maha = _squared_solve(lower, lambda i: mu_a[..., i] - mu_b[..., i], D)
    log_w = a.log_weights.unsqueeze(-1) + b.log_weights.unsqueeze(-2)
    log_n = log_w - 0.5 * (D * LOG_2PI + log_det + maha)
    return torch.logsumexp(log_n.flatten(-2), dim=-1)


def concat_sides(b: SmoothedSide, a: SmoothedSide) -> SmoothedSide:
    """``b``'s points (``m``, broadcast to ``a``'s batch) followed by ``a``'s (``... x n``):
    ``... x (m + n)``."""
    batch = a.means.shape[:-3]
    tail = 2 if b.diagonal else 3

    def cat(tb: Tensor, ta: Tensor, dims: int) -> Tensor:
        tb = tb.expand(*batch, *tb.shape[-(dims + 1) :])
        return torch.cat([tb, ta], dim=-(dims + 1))

    return SmoothedSide(
        cat(b.log_weights, a.log_weights, 1),
        cat(b.means, a.means, 2),
        cat(b.covariances, a.covariances, tail),
        b.diagonal,
    )


def side_points(side: SmoothedSide, axis: int) -> SmoothedSide:
    """:func:`expand_pairs` for a :class:`SmoothedSide`."""
    tail = 2 if side.diagonal else 3

    def expand(t: Tensor, dims: int) -> Tensor:
        return t.unsqueeze(t.dim() - dims - (0 if axis == -1 else 1))

    return SmoothedSide(
        expand(side.log_weights, 1),
        expand(side.means, 2),
        expand(side.covariances, tail),
        side.diagonal,
    )


# ------------------------------------------------------------------------------------------
# ppk-smooth's cross kernel with its gradient in closed form (the acquisition search's step)
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SmoothedCrossSide:
    """The training side of ``k(x, X)`` for :class:`SmoothedCrossKernel`: constants of an
    acquisition search (``n`` training points, bandwidth and hyperparameters fixed).

    Attributes:
        log_weights: ``n x K``.
        means: ``D x n x K``: the coordinate axis first, so that each coordinate's slice of
            a pair tensor is contiguous.
        covariances: ``P x n x K``, the entries ``(i, j)``, ``i ≥ j``, of ``Σ + Λ`` in row
            order (:func:`lower_entries`; full covariances only).
        self_products: ``n``, ``⟨b, b⟩_Λ`` (unnormalised).
        smoothing: ``P``, diag(Λ) at the diagonal entries of that order, 0 elsewhere.
        norm: the normalising constant ``N(0 | 0, 2 Σ_ref + Λ)`` d² is divided by.
        lengthscale: λ.
    """

    log_weights: Tensor
    means: Tensor
    covariances: Tensor
    self_products: Tensor
    smoothing: Tensor
    norm: float
    lengthscale: float
    #: The ``ScaleKernel``'s output scale (``()``) to multiply ``k`` by, if any.
    outputscale: Tensor | None = None

    @cached_property
    def smoothing_column(self) -> Tensor:
        """``P x 1 x 1``: :attr:`smoothing` against a ``P x m x K`` block."""
        return self.smoothing.view(-1, 1, 1)

    @cached_property
    def pair_layout(self) -> tuple[Tensor, Tensor, Tensor]:
        """The means (``D x 1 x 1 x K' x n``), covariances (``P x 1 x 1 x K' x n``) and log
        weights (``1 x 1 x K' x n``) as :class:`SmoothedCrossKernel`'s pair tensors read
        them (the points innermost, contiguous): formed once per acquisition search rather
        than at every step."""
        D, n, K = self.means.shape
        P = self.covariances.shape[0]
        return (
            self.means.transpose(1, 2).contiguous().view(D, 1, 1, K, n),
            self.covariances.transpose(1, 2).contiguous().view(P, 1, 1, K, n),
            self.log_weights.T.contiguous().view(1, 1, K, n),
        )


def lower_entries(D: int) -> tuple[Tensor, Tensor]:
    """The rows and columns of a ``D x D`` matrix's entries ``i ≥ j`` in row order (``P``
    each, ``P = D (D + 1) / 2``): ``(0, 0), (1, 0), (1, 1), (2, 0), …``."""
    tables = _entry_tables(D)
    return tables.rows, tables.cols


@dataclass(frozen=True)
class _EntryTables:
    """Index tables of a symmetric ``D x D`` matrix kept as its ``P`` entries ``i ≥ j`` in
    row order (built once per D: an acquisition step is per-call overhead).

    Attributes:
        rows, cols: ``P``, each entry's row and column.
        twice: ``P``, 1 on the diagonal and 2 off it (``xᵀ S x`` over the entries).
        full: ``D²``, for each entry of the full matrix in row-major order, its position.
    """

    rows: Tensor
    cols: Tensor
    twice: Tensor
    full: Tensor


@cache
def _entry_tables(D: int) -> _EntryTables:
    rows, cols = torch.tril_indices(D, D)
    full = [max(i, j) * (max(i, j) + 1) // 2 + min(i, j) for i in range(D) for j in range(D)]
    return _EntryTables(
        rows,
        cols,
        torch.where(rows == cols, 1.0, 2.0).to(DTYPE),
        torch.tensor(full),
    )


def smoothed_cross_side(
    b: SmoothedSide,
    self_products: Tensor,
    smoothing: Tensor,
    norm: float,
    lengthscale: float,
    outputscale: Tensor | None = None,
) -> SmoothedCrossSide:
    """:class:`SmoothedCrossSide` of a smoothed training side (``n`` points, full
    covariances); ``smoothing`` is diag(Λ), ``D``; ``outputscale`` (``()``) scales ``k``."""
    D = b.means.shape[-1]
    rows, cols = lower_entries(D)
    packed_smoothing = torch.where(rows == cols, smoothing[rows], 0.0)
    return SmoothedCrossSide(
        b.log_weights,
        b.means.permute(2, 0, 1).contiguous(),
        b.covariances[..., rows, cols].permute(2, 0, 1).contiguous(),
        self_products,
        packed_smoothing,
        norm,
        lengthscale,
        outputscale,
    )


#: Up to this D, :class:`SmoothedCrossKernel` inverts each ``S = Σ_a + Σ_b + Λ`` by its
#: adjugate (closed form); above it, by the unrolled Cholesky factor.
CLOSED_FORM_MAX_DIMS = 3

#: The adjugate of a symmetric 3 x 3 matrix from its entries ``s`` in row order
#: (``s00 s10 s11 s20 s21 s22``), in the same order: ``adj[p] = s[A] s[B] − s[C] s[D]``
#: with ``A, B, C, D`` the rows of this table (flattened) at column p.
_ADJUGATE_3 = torch.tensor(
    [[2, 3, 0, 1, 1, 0], [5, 4, 5, 4, 3, 2], [4, 1, 3, 2, 0, 1], [4, 5, 3, 3, 4, 1]]
).flatten()
#: The entries (i, 0) of a 3 x 3 matrix in that order: the determinant's expansion.
_FIRST_COLUMN_3 = torch.tensor([0, 1, 3])


def _packed_adjugate(s: Tensor, D: int) -> tuple[Tensor, Tensor]:
    """The adjugate and determinant of symmetric ``D x D`` matrices, ``D ≤ 3``, given by
    their entries ``i ≥ j`` in row order (``s``, ``P x ...``): a few operations on the
    stacked entries (the 3 x 3 minors' factors gathered at once).

    Returns:
        The adjugate in the same order (``P x ...``) and the determinant (``...``), the
        expansion along the first column.
    """
    if D == 1:
        return torch.ones_like(s), s[0]
    if D == 2:
        a, b, c = s.unbind(0)
        return torch.stack([c, -b, a]), a * c - b * b
    if D != 3:  # pragma: no cover - callers check CLOSED_FORM_MAX_DIMS
        raise ValueError(f"no closed form for D = {D}")
    factors = s.index_select(0, _ADJUGATE_3).reshape(4, 6, *s.shape[1:])
    adj = factors[0] * factors[1] - factors[2] * factors[3]
    first = s.index_select(0, _FIRST_COLUMN_3)
    return adj, torch.linalg.vecdot(first, adj.index_select(0, _FIRST_COLUMN_3), dim=0)


@dataclass
class _Gaussians:
    """What :func:`_log_gaussians` keeps of a block of pairs for the gradient: the adjugate
    (``P x ...``), determinant and difference of means (``D x ...``) in closed form, or the
    unrolled Cholesky factor and ``L⁻¹ diff``."""

    diff: Tensor
    adjugate: Tensor | None = None
    det: Tensor | None = None
    adj_diff: Tensor | None = None  # adj(S) diff, D x ... (closed form)
    lower: list[list[Tensor]] | None = None
    solved: list[Tensor] | None = None


def _log_gaussians(
    cov_a: Tensor, cov_b: Tensor, diff: Tensor, log_weights: Tensor, *, small: bool
) -> tuple[Tensor, _Gaussians]:
    """``log π π' N(diff | 0, S)`` of every pair, ``S = cov_a + cov_b``, with what the
    gradient needs (the arithmetic of :func:`smoothed_log_inner_side`).

    Args:
        cov_a, cov_b: the entries ``i ≥ j`` of the two covariances in row order, ``P x ...``
            (broadcasting); diff: ``D x ...``; log_weights: ``...``.
        small: an acquisition step's pair tensors (per-operation overhead dominates): ``S``
            formed in one operation, and for ``D ≤ CLOSED_FORM_MAX_DIMS`` inverted by its
            adjugate with the entries stacked (about half the operations of the unrolled
            Cholesky). Otherwise (the raw samples' large blocks, memory-bound) the unrolled
            Cholesky factor, each entry of ``S`` formed as it is read, so that the pair
            tensors stay in cache (the stacked closed form was measured slower there).
    """
    D = diff.shape[0]
    if small and D <= CLOSED_FORM_MAX_DIMS:
        # S is positive definite (Λ > 0): det > 0.
        adj, det = _packed_adjugate(cov_a + cov_b, D)
        # δᵀ adj δ through adj δ, which the gradient needs too (S⁻¹ δ = adj δ / |S|).
        full = adj.index_select(0, _entry_tables(D).full).reshape(D, D, *adj.shape[1:])
        adj_diff = (full * diff.unsqueeze(0)).sum(1)  # D x ...
        quadratic = torch.linalg.vecdot(diff, adj_diff, dim=0)
        exponent = det.log() + quadratic / det
        log_n = log_weights - 0.5 * (D * LOG_2PI + exponent)
        return log_n, _Gaussians(diff, adjugate=adj, det=det, adj_diff=adj_diff)
    entry: Callable[[int, int], Tensor] = (
        partial(_packed_entry, cov_a + cov_b) if small else partial(_packed_sum, cov_a, cov_b)
    )
    log_n, lower, solved = _pair_gaussians(entry, diff, log_weights)
    return log_n, _Gaussians(diff, lower=lower, solved=solved)


def _packed_entry(cov: Tensor, i: int, j: int) -> Tensor:
    return cov[i * (i + 1) // 2 + j]


def _packed_sum(a: Tensor, b: Tensor, i: int, j: int) -> Tensor:
    p = i * (i + 1) // 2 + j
    return a[p] + b[p]


def _pair_gaussians(
    cov: Callable[[int, int], Tensor], diff: Tensor, log_weights: Tensor
) -> tuple[Tensor, list[list[Tensor]], list[Tensor]]:
    """``log π π' N(diff | 0, S)`` of every pair through the unrolled Cholesky factor, with
    the factor and ``L⁻¹ diff`` that the gradient needs.

    Args:
        cov: ``S[i, j]`` (``i ≥ j``) of the pairs, formed when asked for; diff: ``D x ...``;
            log_weights: ``...``.
    """
    D = diff.shape[0]
    lower, log_det = unrolled_cholesky(cov, D)
    solved: list[Tensor] = []
    maha: Tensor | float = 0.0
    for i in range(D):
        y = diff[i]
        for m in range(i):
            y = y - lower[i][m] * solved[m]
        y = y / lower[i][i]
        solved.append(y)
        maha = maha + y**2
    log_n = log_weights - 0.5 * (D * LOG_2PI + log_det + maha)
    return log_n, lower, solved


def _gaussian_gradients(
    kept: _Gaussians, weight: Tensor, dims: tuple[int, ...]
) -> tuple[Tensor, Tensor]:
    """The gradients of ``Σ_pairs weight · log N(diff | 0, S)`` with respect to ``diff``
    and to ``S`` (symmetric: ``−½ (S⁻¹ − z zᵀ)`` with ``z = S⁻¹ diff``), summed over the
    pair tensors' ``dims``.

    Returns:
        ``D x rest`` and ``D x D x rest``, ``rest`` the pair shape without ``dims``.
    """
    if kept.adjugate is None:
        assert kept.lower is not None and kept.solved is not None
        return _pair_gradients(kept.lower, kept.solved, weight, dims)
    assert kept.det is not None
    diff, adj = kept.diff, kept.adjugate
    D = diff.shape[0]
    tables = _entry_tables(D)
    inv_det = 1.0 / kept.det
    # z = S⁻¹ diff = adj diff / det (adj diff from the forward, or the adjugate in full).
    adj_diff = kept.adj_diff
    if adj_diff is None:
        full = adj.index_select(0, tables.full).reshape(D, D, *adj.shape[1:])
        adj_diff = (full * diff.unsqueeze(0)).sum(1)
    z = adj_diff * inv_det
    shifted = tuple(d + 1 for d in dims)
    grad_diff = -(weight * z).sum(shifted)
    s_inv = adj * inv_det
    zz = z.index_select(0, tables.rows) * z.index_select(0, tables.cols)
    lower_grad = -0.5 * (weight * (s_inv - zz)).sum(shifted)
    grad_cov = lower_grad.index_select(0, tables.full).reshape(D, D, *lower_grad.shape[1:])
    return grad_diff, grad_cov


def _pair_gradients(
    lower: list[list[Tensor]], solved: list[Tensor], weight: Tensor, dims: tuple[int, ...]
) -> tuple[Tensor, Tensor]:
    """:func:`_gaussian_gradients` from the unrolled Cholesky factor ``lower`` and
    ``L⁻¹ diff`` (``solved``)."""
    D = len(solved)
    # L⁻¹, unrolled (lower triangular): row i, column j ≤ i.
    inv: list[list[Tensor]] = [[] for _ in range(D)]
    for i in range(D):
        for j in range(i):
            acc = lower[i][j] * inv[j][j]
            for m in range(j + 1, i):
                acc = acc + lower[i][m] * inv[m][j]
            inv[i].append(-acc / lower[i][i])
        inv[i].append(1.0 / lower[i][i])
    # z = S⁻¹ diff = L⁻ᵀ (L⁻¹ diff).
    z = []
    for i in range(D):
        acc = inv[i][i] * solved[i]
        for m in range(i + 1, D):
            acc = acc + inv[m][i] * solved[m]
        z.append(acc)
    # Stacked (entry axis first), so that the weighting and the sums over pairs are one
    # operation each, not one per entry.
    shifted = tuple(d + 1 for d in dims)
    grad_diff = -(weight * torch.stack(z)).sum(shifted)
    s_inv, zz = [], []
    for i in range(D):
        for j in range(i + 1):
            entry = inv[i][j] * inv[i][i]
            for m in range(i + 1, D):
                entry = entry + inv[m][i] * inv[m][j]
            s_inv.append(entry)
            zz.append(z[i] * z[j])
    lower_grad = -0.5 * (weight * (torch.stack(s_inv) - torch.stack(zz))).sum(shifted)
    grad_cov = lower_grad[_entry_tables(D).full].reshape(D, D, *lower_grad.shape[1:])
    return grad_diff, grad_cov


class SmoothedCrossKernel(torch.autograd.Function):
    """``k(x, X) = exp(−d²_Λ(x, X) / (2 λ²))`` of ``ppk-smooth`` (full covariances) for new
    points given decoded, against a fixed training side, with its gradient in closed form.

    What it computes is :func:`smoothed_log_inner_side` and the kernel's d² and RBF, pair
    by pair; in an acquisition step (up to ``ONE_PASS_MAX_POINTS`` new points) with
    ``D ≤ CLOSED_FORM_MAX_DIMS``, each ``N(δ | 0, S)`` through the adjugate of ``S``
    (``log |S|`` and ``δᵀ S⁻¹ δ = δᵀ adj(S) δ / |S|``: the same values to round-off, in
    about half the operations), otherwise through the unrolled Cholesky factor. What it saves is
    the autograd graph of those unrolled operations per Gaussian product and their
    backward: the gradient of ``log N(μ_a − μ_b | 0, S)`` is ``−S⁻¹ δ`` in ``μ_a`` and
    ``−½ (S⁻¹ − S⁻¹ δ δᵀ S⁻¹)`` in ``Σ_a``, weighted by each product's share of its
    logsumexp. A new point's self product ``⟨a, a⟩_Λ`` is computed in the same pass (its
    own smoothed copy appended to the training side); it is symmetric in the two
    components, so its gradient is twice the first slot's.

    Inputs: ``log_weights`` ``m x K``, ``means`` ``m x K x D``, ``covariances``
    ``m x K x D x D`` (unsmoothed; only the entries ``i ≥ j`` are read), ``side`` a
    :class:`SmoothedCrossSide`. Returns ``m x n``.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, log_weights: Tensor, means: Tensor, covariances: Tensor, side: SmoothedCrossSide
    ) -> Tensor:
        m, K, D = means.shape
        n = side.self_products.shape[0]
        rows, cols = lower_entries(D)
        packed = covariances[..., rows, cols].permute(2, 0, 1)  # P x m x K
        P = packed.shape[0]
        # The coordinate (or entry) axis first, then m x K x K' x (points) for the pairs:
        # the points innermost, so that the sums of a new point's terms (broadcast) and the
        # other side's run over long contiguous rows (with K' innermost they ran 4 elements
        # at a time, ~10x slower per element: 0.3 ms for one such sum at n = 200).
        # Views of one operation each: per-operation overhead dominates at small n.
        mu = means.permute(2, 0, 1)  # D x m x K
        mu_a = mu.view(D, m, K, 1, 1)
        cov_a = packed.view(P, m, K, 1, 1)
        lw_a = log_weights.view(m, K, 1, 1)
        own = packed + side.smoothing_column  # P x m x K: ⟨a, a⟩_Λ's side
        own_mu = mu.view(D, m, 1, K, 1)  # K' = K
        own_cov = own.view(P, m, 1, K, 1)
        own_lw = log_weights.view(m, 1, K, 1)
        train_mu, train_cov, train_lw = side.pair_layout  # D, P x 1 x 1 x K' x n; 1 x 1 x K' x n
        together = m <= ONE_PASS_MAX_POINTS
        if together:
            # One pass: each new point against the training side and itself (per-operation
            # overhead, not arithmetic, dominates at an acquisition step's size).
            other_mu = torch.cat([train_mu.expand(D, m, 1, K, n), own_mu], -1)
            other_cov = torch.cat([train_cov.expand(P, m, 1, K, n), own_cov], -1)
            other_lw = torch.cat([train_lw.expand(m, 1, K, n), own_lw], -1)
            blocks = [(other_mu, other_cov, other_lw)]
        else:
            blocks = [(train_mu, train_cov, train_lw), (own_mu, own_cov, own_lw)]
        saved = []
        lse_parts = []
        for o_mu, o_cov, o_lw in blocks:
            log_n, kept = _log_gaussians(cov_a, o_cov, mu_a - o_mu, lw_a + o_lw, small=together)
            lse = torch.logsumexp(log_n, dim=(1, 2))  # m x (points)
            saved.append((log_n, lse, kept))
            lse_parts.append(lse)
        products = (lse_parts[0] if len(lse_parts) == 1 else torch.cat(lse_parts, -1)).exp()
        raw = (products[:, n:] + side.self_products - 2.0 * products[:, :n]) / side.norm
        k = torch.exp(-0.5 * raw.clamp_min(0.0) / side.lengthscale**2)
        if ctx.needs_input_grad[0] or ctx.needs_input_grad[1] or ctx.needs_input_grad[2]:
            ctx.save_for_backward(products, raw, k)
            ctx.blocks = saved
        ctx.side = side
        # The ScaleKernel's output scale (the same product its wrapper would form).
        return k if side.outputscale is None else k * side.outputscale

    @staticmethod
    def backward(ctx: Any, grad_k: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        products, raw, k = ctx.saved_tensors
        side: SmoothedCrossSide = ctx.side
        if side.outputscale is not None:
            grad_k = grad_k * side.outputscale
        grad_d2 = (grad_k * k * (-0.5 / side.lengthscale**2)).masked_fill(raw < 0.0, 0.0)
        grad_d2 = grad_d2 / side.norm
        # d² = (⟨a,a⟩ + ⟨b,b⟩ − 2 ⟨a,b⟩) / c, and d⟨·,·⟩ / d log⟨·,·⟩ = ⟨·,·⟩; the self
        # product's gradient is doubled (both of its slots are the new point).
        grad_lse = torch.cat([-2.0 * grad_d2, 2.0 * grad_d2.sum(-1, keepdim=True)], -1) * products
        grad_lw: Tensor | float = 0.0
        grad_mu: Tensor | float = 0.0
        grad_cov: Tensor | float = 0.0
        start = 0
        for log_n, lse, kept in ctx.blocks:
            points = lse.shape[-1]
            m = lse.shape[0]
            share = (log_n - lse.view(m, 1, 1, points)).exp()  # m x K x K' x points
            weight = grad_lse[:, start : start + points].reshape(m, 1, 1, points) * share
            start += points
            g_diff, g_cov = _gaussian_gradients(kept, weight, (2, 3))  # ... x m x K
            grad_lw = grad_lw + weight.sum((2, 3))
            grad_mu = grad_mu + g_diff
            grad_cov = grad_cov + g_cov
        assert isinstance(grad_mu, Tensor) and isinstance(grad_cov, Tensor)
        return grad_lw, grad_mu.permute(1, 2, 0), grad_cov.permute(2, 3, 0, 1), None  # type: ignore[return-value]


#: :func:`smoothed_cross_kernel` evaluates this many new points at a time: the pair tensors
#: of 256 raw samples against 200 trials (about 8 MB each, ~40 of them) leave the cache at
#: every operation; in chunks of 32 they stay in it. Measured (K = 4, D = 3, 300 points, one
#: thread, loaded machine): 170-207 ms at once against 92-97 ms in chunks at n = 200, 53
#: against 33 ms at n = 50. The values are the same (each point's row is computed alone).
CROSS_CHUNK_POINTS = 32


def smoothed_cross_kernel(a: GMMTensors, side: SmoothedCrossSide) -> Tensor:
    """``k(a, X)`` (``m x n``) of new points ``a`` (batch ``m``, full covariances) against a
    training side: :class:`SmoothedCrossKernel`, ``CROSS_CHUNK_POINTS`` points at a time."""
    covariances = a.covariances
    m = a.means.shape[0]
    if m <= CROSS_CHUNK_POINTS:
        return SmoothedCrossKernel.apply(a.log_weights, a.means, covariances, side)  # type: ignore[no-any-return]
    chunks = zip(
        a.log_weights.split(CROSS_CHUNK_POINTS),
        a.means.split(CROSS_CHUNK_POINTS),
        covariances.split(CROSS_CHUNK_POINTS),
        strict=True,
    )
    return torch.cat([SmoothedCrossKernel.apply(lw, mu, cov, side) for lw, mu, cov in chunks])
