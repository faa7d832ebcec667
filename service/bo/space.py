"""The policy space: GMM policies encoded as points of a unit cube.

A space has K components in D dimensions. The acquisition optimiser, the Sobol design and
the Euclidean baseline kernel all work on a flat vector ``u`` in ``[0, 1]^d`` that holds the
*free* parameters only, in four segments:

==============  =============  ==========================================================
segment         length         decodes to
==============  =============  ==========================================================
weight logits   free entries   softmax of ``[0, low + u (high − low), …]`` (``learned``
                               weights only; component 0's logit is held at 0 so the map is
                               one-to-one; by default ``[−b, b]``)
means           free entries   ``low + u (high − low)``; a dimension with low == high is
                               fixed and takes no coordinate
log stds        free entries   ``exp(log low + u (log high − log low))`` (log-uniform; the
                               bounds are per component and dimension, ``K x D``)
partial corrs   free entries   ``low + u (high − low)``, canonical partial correlations of a
                               C-vine (``full`` covariance only; by default ``[−r, r]``)
==============  =============  ==========================================================

Partial correlations in ``(−1, 1)`` map one-to-one onto correlation matrices (Lewandowski,
Kurowicka & Joe 2009), so every point of the box decodes to a positive-definite covariance:
bounded *pairwise* correlations would not (three pairwise correlations of 0.9, 0.9 and 0
are not a correlation matrix). ``Σ_k = diag(σ_k) R_k diag(σ_k)`` with ``R_k = C_k C_kᵀ``,
where ``C_k`` is built from the partial correlations by a cumulative product.

Everything is vectorised in torch over any batch shape and runs in float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import torch
from torch import Tensor

from gmmbo.client.schema import CovarianceKind, GMMPolicy, GMRSpec, SpaceSpec, WeightsKind
from gmmbo.service.bo.errors import InvalidPolicyError, InvalidSpaceError

DTYPE = torch.float64
#: Relative slack when checking a policy against the bounds (round-off of exp/log).
BOUND_TOLERANCE = 1e-9


@dataclass(frozen=True)
class GMMTensors:
    """A batch of GMMs as tensors.

    Attributes:
        log_weights: ``batch x K``.
        means: ``batch x K x D``.
        stds: ``batch x K x D``, the square roots of the covariances' diagonals.
        corr_cholesky: ``batch x K x D x D`` lower Cholesky factors of the correlation
            matrices, or ``None`` for diagonal covariances.
    """

    log_weights: Tensor
    means: Tensor
    stds: Tensor
    corr_cholesky: Tensor | None
    #: The covariances already computed (by :meth:`PolicySpace.decode`, with the decoder's
    #: gradient in closed form), or ``None`` to form them from the other fields.
    known_covariances: Tensor | None = field(default=None, repr=False, compare=False)

    @property
    def covariances(self) -> Tensor:
        """``batch x K x D x D``."""
        if self.known_covariances is not None:
            return self.known_covariances
        if self.corr_cholesky is None:
            return torch.diag_embed(self.stds**2)
        scaled = self.stds.unsqueeze(-1) * self.corr_cholesky
        return scaled @ scaled.transpose(-1, -2)


@dataclass(frozen=True)
class PolicySpace:
    """Bounds of a GMM policy space and the map between policies and unit-cube vectors.

    Attributes:
        mean_low, mean_high: ``K x D`` bounds of the component means.
        std_low, std_high: ``K x D`` bounds of the standard deviations.
        logit_low, logit_high: ``K − 1`` bounds of ``log(w_k / w_0)`` (learned weights).
        partial_low, partial_high: ``K x D(D−1)/2`` bounds of the partial correlations
            (full covariances).
    """

    n_components: int
    n_dims: int
    mean_low: Tensor
    mean_high: Tensor
    std_low: Tensor
    std_high: Tensor
    logit_low: Tensor
    logit_high: Tensor
    partial_low: Tensor
    partial_high: Tensor
    covariance: CovarianceKind = "diagonal"
    weights: WeightsKind = "equal"
    #: How policies are executed (GMR inputs and query points), if the study declared it.
    gmr: GMRSpec | None = None
    #: The policy the space was built around (``SpaceSpec.centre``): the study's first trial.
    centre: GMMPolicy | None = None

    # ---------------------------------------------------------------- construction

    @classmethod
    def from_spec(cls, spec: SpaceSpec) -> PolicySpace:
        """Build the space a study was created with (the wire format)."""
        boxes = spec.mean_bounds_per_component()
        if boxes is None:  # pragma: no cover - SpaceSpec's validator refuses this first
            raise InvalidSpaceError("mean_bounds: wrong layout", field="space.mean_bounds")
        K, P = spec.n_components, spec.n_dims * (spec.n_dims - 1) // 2
        means = torch.tensor(boxes, dtype=DTYPE)
        stds = torch.tensor(spec.std_bounds_per_component(), dtype=DTYPE)
        logits = torch.tensor(spec.weight_logit_bounds_per_component(), dtype=DTYPE).reshape(
            K - 1, 2
        )
        partials = torch.tensor(spec.correlation_bounds_per_component(), dtype=DTYPE).reshape(
            K, P, 2
        )
        return cls(
            n_components=K,
            n_dims=spec.n_dims,
            mean_low=means[..., 0],
            mean_high=means[..., 1],
            std_low=stds[..., 0],
            std_high=stds[..., 1],
            logit_low=logits[:, 0],
            logit_high=logits[:, 1],
            partial_low=partials[..., 0],
            partial_high=partials[..., 1],
            covariance=spec.covariance,
            weights=spec.weights,
            gmr=spec.gmr,
            centre=spec.centre,
        )

    def __post_init__(self) -> None:
        K, D = self.n_components, self.n_dims
        P = D * (D - 1) // 2
        for name, shape in (
            ("mean_low", (K, D)),
            ("mean_high", (K, D)),
            ("std_low", (K, D)),
            ("std_high", (K, D)),
            ("logit_low", (K - 1,)),
            ("logit_high", (K - 1,)),
            ("partial_low", (K, P)),
            ("partial_high", (K, P)),
        ):
            tensor = getattr(self, name)
            if tuple(tensor.shape) != shape:
                raise InvalidSpaceError(
                    f"{name}: expected shape {shape}, got {tuple(tensor.shape)}"
                )
            if not torch.isfinite(tensor).all():
                raise InvalidSpaceError(f"{name}: must be finite")
        if (self.mean_low > self.mean_high).any():
            raise InvalidSpaceError("mean_bounds: low greater than high", field="mean_bounds")
        if (self.std_low <= 0).any() or (self.std_low > self.std_high).any():
            raise InvalidSpaceError("std_bounds: need 0 < low <= high", field="std_bounds")
        if (self.logit_low > self.logit_high).any():
            raise InvalidSpaceError("weight_logit_bounds: low greater than high")
        if (
            (self.partial_low > self.partial_high).any()
            or (self.partial_low <= -1).any()
            or (self.partial_high >= 1).any()
        ):
            raise InvalidSpaceError("correlation_bounds: need -1 < low <= high < 1")

    # ---------------------------------------------------------------- layout

    @property
    def free_mean_mask(self) -> Tensor:
        """``K x D`` booleans: the mean entries that are optimised."""
        return self.mean_high > self.mean_low

    @property
    def free_std_mask(self) -> Tensor:
        """``K x D`` booleans: the standard deviations that are optimised."""
        return self.std_high > self.std_low

    @property
    def reference_log_std(self) -> Tensor:
        """``D``: the mean over components of the log geometric mean of each std's bounds."""
        return (0.5 * (self.std_low.log() + self.std_high.log())).mean(0)

    @property
    def free_logit_mask(self) -> Tensor:
        """``K − 1`` booleans: the weight logits that are optimised (learned weights)."""
        return self.logit_high > self.logit_low

    @property
    def free_partial_mask(self) -> Tensor:
        """``K x D(D−1)/2`` booleans: the partial correlations that are optimised (full)."""
        return self.partial_high > self.partial_low

    @property
    def n_weight_params(self) -> int:
        return int(self.free_logit_mask.sum()) if self.weights == "learned" else 0

    @property
    def n_mean_params(self) -> int:
        return int(self.free_mean_mask.sum())

    @property
    def n_std_params(self) -> int:
        return int(self.free_std_mask.sum())

    @property
    def n_corr_params(self) -> int:
        if self.covariance != "full":
            return 0
        return int(self.free_partial_mask.sum())

    @property
    def dim(self) -> int:
        """Length ``d`` of the encoded vector."""
        return self.n_weight_params + self.n_mean_params + self.n_std_params + self.n_corr_params

    @property
    def bounds(self) -> Tensor:
        """``2 x d``: the unit cube, as BoTorch's optimisers want it."""
        return torch.stack([torch.zeros(self.dim, dtype=DTYPE), torch.ones(self.dim, dtype=DTYPE)])

    def _segments(self) -> tuple[slice, slice, slice, slice]:
        a = self.n_weight_params
        b = a + self.n_mean_params
        c = b + self.n_std_params
        return slice(0, a), slice(a, b), slice(b, c), slice(c, self.dim)

    def coordinate_components(self) -> Tensor:
        """``d`` long tensor: the mixture component each coordinate belongs to."""
        K, D = self.n_components, self.n_dims
        weight = torch.arange(1, K)[self.free_logit_mask][: self.n_weight_params]
        mean = torch.arange(K).unsqueeze(-1).expand(K, D)[self.free_mean_mask]
        std = torch.arange(K).unsqueeze(-1).expand(K, D)[self.free_std_mask]
        P = D * (D - 1) // 2
        corr = torch.arange(K).unsqueeze(-1).expand(K, P)[self.free_partial_mask]
        corr = corr[: self.n_corr_params]
        return torch.cat([weight, mean, std, corr])

    def coordinate_names(self) -> list[str]:
        """A readable name for each of the ``d`` coordinates, e.g. ``means[2][1]``."""
        K, D = self.n_components, self.n_dims
        names = [f"weights[{k}]" for k in range(1, K) if self.free_logit_mask[k - 1]]
        names = names[: self.n_weight_params]
        names += [
            f"means[{k}][{j}]" for k in range(K) for j in range(D) if self.free_mean_mask[k, j]
        ]
        names += [f"stds[{k}][{j}]" for k in range(K) for j in range(D) if self.free_std_mask[k, j]]
        if self.covariance == "full":
            rows, cols = torch.tril_indices(D, D, offset=-1).tolist()
            names += [
                f"correlations[{k}][{i},{j}]"
                for k in range(K)
                for p, (i, j) in enumerate(zip(rows, cols, strict=True))
                if self.free_partial_mask[k, p]
            ]
        return names

    # ---------------------------------------------------------------- decode

    def decode(self, u: Tensor) -> GMMTensors:
        """Map unit-cube vectors to GMMs; differentiable in ``u``.

        Args:
            u: ``batch x d`` with entries in ``[0, 1]``.

        Returns:
            The decoded GMMs, every tensor with leading shape ``batch``.
        """
        layout = self._layout
        if u.shape[-1] != layout.dim:
            raise InvalidPolicyError(f"expected vectors of length {layout.dim}, got {u.shape[-1]}")
        return layout.decode(u)

    @cached_property
    def _layout(self) -> _DecodeLayout:
        # The space is immutable (frozen, its bounds never written): computed once.
        return _DecodeLayout.of(self)

    def to_policies(self, u: Tensor) -> list[GMMPolicy]:
        """Decode ``n x d`` vectors into wire-format policies."""
        gmm = self.decode(u.detach().to(DTYPE).reshape(-1, self.dim))
        weights = gmm.log_weights.exp()
        weights = weights / weights.sum(-1, keepdim=True)
        covariances = gmm.covariances
        # Exact symmetry on the wire: round-off in C Cᵀ can differ in the last bit.
        covariances = 0.5 * (covariances + covariances.transpose(-1, -2))
        return [
            GMMPolicy.model_construct(
                weights=weights[i].tolist(),
                means=gmm.means[i].tolist(),
                covariances=covariances[i].tolist(),
            )
            for i in range(weights.shape[0])
        ]

    # ---------------------------------------------------------------- encode

    def encode(self, policies: GMMPolicy | Sequence[GMMPolicy]) -> Tensor:
        """Map wire-format policies to unit-cube vectors, refusing any outside the space.

        Args:
            policies: one policy, or a sequence of ``n``.

        Returns:
            ``d`` (one policy) or ``n x d``.

        Raises:
            InvalidPolicyError: naming the field (e.g. ``means[1][0]``) and the reason.
        """
        if isinstance(policies, GMMPolicy):
            return self.encode([policies])[0]
        rows = [self._encode_one(p) for p in policies]
        if not rows:
            return torch.empty(0, self.dim, dtype=DTYPE)
        return torch.stack(rows)

    def _encode_one(self, policy: GMMPolicy) -> Tensor:
        K, D = self.n_components, self.n_dims
        try:
            policy.check_fits(_shape_only(K, D))
        except ValueError as exc:
            field = str(exc).split(":", 1)[0]
            raise InvalidPolicyError(str(exc), field=field) from None
        weights = torch.tensor(policy.weights, dtype=DTYPE)
        means = torch.tensor(policy.means, dtype=DTYPE)
        covariances = torch.tensor(policy.covariances, dtype=DTYPE)
        parts = [
            self._encode_weights(weights),
            self._encode_means(means),
        ]
        stds, corr_cholesky = self._split_covariances(covariances)
        parts.append(self._encode_stds(stds))
        if self.covariance == "full":
            assert corr_cholesky is not None
            parts.append(self._encode_correlations(corr_cholesky))
        return torch.cat(parts).clamp(0.0, 1.0)

    def _encode_weights(self, weights: Tensor) -> Tensor:
        K = self.n_components
        if self.weights == "equal":
            bad = (weights - 1.0 / K).abs() > 1e-6
            if bad.any():
                k = int(bad.nonzero()[0])
                raise InvalidPolicyError(
                    f"weights[{k}]: the space has equal weights 1/{K}, got {float(weights[k]):.6g}",
                    field=f"weights[{k}]",
                )
            return torch.empty(0, dtype=DTYPE)
        if (weights <= 0).any():
            k = int((weights <= 0).nonzero()[0])
            raise InvalidPolicyError(
                f"weights[{k}]: learned weights must be positive", field=f"weights[{k}]"
            )
        logits = (weights[1:] / weights[0]).log()
        unit = self._to_unit(
            logits, self.logit_low, self.logit_high, "weights", offset=1, what="log(w_k / w_0)"
        )
        return unit[self.free_logit_mask]

    def _encode_means(self, means: Tensor) -> Tensor:
        low, high = self.mean_low, self.mean_high
        scale = torch.maximum(high.abs(), low.abs()).clamp_min(1.0)
        slack = BOUND_TOLERANCE * scale
        bad = (means < low - slack) | (means > high + slack)
        if bad.any():
            k, j = (int(i) for i in bad.nonzero()[0])
            lo, hi = float(low[k, j]), float(high[k, j])
            what = f"is fixed at {lo:.6g}" if lo == hi else f"must lie in [{lo:.6g}, {hi:.6g}]"
            raise InvalidPolicyError(
                f"means[{k}][{j}]: {float(means[k, j]):.6g} is outside the space ({what})",
                field=f"means[{k}][{j}]",
            )
        mask = self.free_mean_mask
        return ((means - low)[mask] / (high - low)[mask]).clamp(0.0, 1.0)

    def _split_covariances(self, covariances: Tensor) -> tuple[Tensor, Tensor | None]:
        """``K x D x D`` -> stds ``K x D`` and correlation Cholesky ``K x D x D`` (or None)."""
        variances = torch.diagonal(covariances, dim1=-2, dim2=-1)
        stds = variances.sqrt()
        if self.covariance == "diagonal":
            off = covariances - torch.diag_embed(variances)
            bad = off.abs() > 1e-12 * variances.max()
            if bad.any():
                k, i, j = (int(x) for x in bad.nonzero()[0])
                raise InvalidPolicyError(
                    f"covariances[{k}]: the space has diagonal covariances, "
                    f"but entry [{i}][{j}] is {float(covariances[k, i, j]):.6g}",
                    field=f"covariances[{k}]",
                )
            return stds, None
        correlations = covariances / (stds.unsqueeze(-1) * stds.unsqueeze(-2))
        chol, info = torch.linalg.cholesky_ex(correlations)
        if (info != 0).any():  # pragma: no cover - GMMPolicy already refused non-PD matrices
            k = int((info != 0).nonzero()[0])
            raise InvalidPolicyError(
                f"covariances[{k}]: not positive definite", field=f"covariances[{k}]"
            )
        return stds, chol

    def _encode_stds(self, stds: Tensor) -> Tensor:
        low, high = self.std_low, self.std_high
        slack = BOUND_TOLERANCE * high
        bad = (stds < low - slack) | (stds > high + slack)
        if bad.any():
            k, j = (int(i) for i in bad.nonzero()[0])
            raise InvalidPolicyError(
                f"covariances[{k}][{j}][{j}]: standard deviation {float(stds[k, j]):.6g} "
                f"is outside [{float(low[k, j]):.6g}, {float(high[k, j]):.6g}]",
                field=f"covariances[{k}]",
            )
        mask = self.free_std_mask
        log_low, log_high = self.std_low[mask].log(), self.std_high[mask].log()
        u = (stds[mask].clamp_min(1e-300).log() - log_low) / (log_high - log_low)
        return u.clamp(0.0, 1.0)

    def _encode_correlations(self, corr_cholesky: Tensor) -> Tensor:
        D = self.n_dims
        partial = cholesky_to_partial_correlations(corr_cholesky)  # K x P
        low, high = self.partial_low, self.partial_high
        bad = (partial < low - 1e-9) | (partial > high + 1e-9)
        if bad.any():
            k, p = (int(i) for i in bad.nonzero()[0])
            i, j = (int(x) for x in torch.tril_indices(D, D, offset=-1)[:, p])
            lo, hi = float(low[k, p]), float(high[k, p])
            raise InvalidPolicyError(
                f"covariances[{k}]: partial correlation {float(partial[k, p]):.4g} of dimensions "
                f"{i} and {j} is outside [{lo:.4g}, {hi:.4g}] "
                f"(the space's correlation_bounds[{k}][{p}])",
                field=f"covariances[{k}]",
            )
        mask = self.free_partial_mask
        return ((partial - low)[mask] / (high - low)[mask]).clamp(0.0, 1.0)

    @staticmethod
    def _to_unit(
        values: Tensor, low: Tensor, high: Tensor, field: str, *, offset: int, what: str
    ) -> Tensor:
        bad = (values < low - 1e-9) | (values > high + 1e-9)
        if bad.any():
            i = int(bad.nonzero()[0])
            k = i + offset
            raise InvalidPolicyError(
                f"{field}[{k}]: {what} = {float(values[i]):.4g} is outside "
                f"[{float(low[i]):.4g}, {float(high[i]):.4g}] "
                f"(the space's weight_logit_bounds[{i}])",
                field=f"{field}[{k}]",
            )
        return ((values - low) / (high - low).clamp_min(1e-300)).clamp(0.0, 1.0)

    # ---------------------------------------------------------------- sampling

    def sample(self, n: int, *, seed: int | None = None) -> Tensor:
        """``n x d`` uniform random points of the unit cube."""
        generator = torch.Generator().manual_seed(seed) if seed is not None else None
        return torch.rand(n, self.dim, dtype=DTYPE, generator=generator)

    def sobol(self, n: int, *, seed: int | None = None, skip: int = 0) -> Tensor:
        """Points ``skip .. skip + n − 1`` of a scrambled Sobol sequence, ``n x d``."""
        engine = torch.quasirandom.SobolEngine(self.dim, scramble=True, seed=seed)
        if skip:
            engine.fast_forward(skip)
        return engine.draw(n, dtype=DTYPE)


@dataclass(frozen=True)
class _DecodeLayout:
    """:meth:`PolicySpace.decode` as one affine map and a few operations.

    Every segment of ``u`` decodes by ``low + u (high − low)`` (the weight logits, the means,
    the log stds and the partial correlations), so all of them are one product with a
    ``d x F`` matrix that holds each coordinate's span in the column of the entry it sets,
    plus an ``F`` offset that holds every entry's low bound (and the fixed ones'
    values): ``full = u M + offset``. Each column has at most one non-zero, so the product
    is the same ``u · span`` (no sum of several terms is rounded), and ``full`` holds the
    same values as the segment-by-segment assignment did, for about a fifth of the
    operations (an acquisition step decodes a few candidates hundreds of times, where
    per-operation overhead dominates).

    ``full`` is laid out as ``[logits (K, component 0's fixed at 0; learned weights
    only), means (K x D), log stds (K x D), partial correlations in the strictly lower
    triangle of a K x D x D block (full covariances only; 0 elsewhere)]``.
    """

    dim: int
    n_components: int
    n_dims: int
    learned: bool
    full_covariance: bool
    matrix: Tensor  # d x F
    offset: Tensor  # F
    log_weights: Tensor  # K, for equal weights
    eye: Tensor  # D x D

    @classmethod
    def of(cls, space: PolicySpace) -> _DecodeLayout:
        K, D = space.n_components, space.n_dims
        learned = space.weights == "learned"
        full_cov = space.covariance == "full"
        n_logits = K if learned else 0
        F = n_logits + 2 * K * D + (K * D * D if full_cov else 0)
        offset = torch.zeros(F, dtype=DTYPE)
        spans: list[Tensor] = []
        slots: list[Tensor] = []

        def segment(start: int, low: Tensor, span: Tensor, index: Tensor, mask: Tensor) -> None:
            """Entries ``index`` (of ``full``) get ``low``; the free ones (``mask``) a
            coordinate of ``u`` each, in order."""
            offset[start + index] = low
            spans.append(span[mask])
            slots.append(start + index[mask])

        if learned:
            # Component 0's logit stays 0 (no coordinate); the others are entries 1 .. K−1.
            mask = space.free_logit_mask
            span = space.logit_high - space.logit_low
            segment(0, space.logit_low, span, torch.arange(1, K), mask)
        means_at = n_logits
        flat = torch.arange(K * D)
        segment(
            means_at,
            space.mean_low.flatten(),
            (space.mean_high - space.mean_low).flatten(),
            flat,
            space.free_mean_mask.flatten(),
        )
        log_low = space.std_low.log()
        segment(
            means_at + K * D,
            log_low.flatten(),
            (space.std_high.log() - log_low).flatten(),
            flat,
            space.free_std_mask.flatten(),
        )
        if full_cov:
            rows, cols = torch.tril_indices(D, D, offset=-1)
            index = (torch.arange(K).unsqueeze(-1) * D * D + rows * D + cols).flatten()
            segment(
                means_at + 2 * K * D,
                space.partial_low.flatten(),
                (space.partial_high - space.partial_low).flatten(),
                index,
                space.free_partial_mask.flatten(),
            )
        span_all, slot_all = torch.cat(spans), torch.cat(slots)
        matrix = torch.zeros(span_all.numel(), F, dtype=DTYPE)
        matrix[torch.arange(span_all.numel()), slot_all] = span_all
        return cls(
            dim=space.dim,
            n_components=K,
            n_dims=D,
            learned=learned,
            full_covariance=full_cov,
            matrix=matrix,
            offset=offset,
            log_weights=torch.full((K,), -math.log(K), dtype=DTYPE),
            eye=torch.eye(D, dtype=DTYPE),
        )

    @property
    def segment_sizes(self) -> list[int]:
        """The lengths of ``full``'s segments (full covariances): logits (learned weights
        only), means, log stds, the partial correlations' ``K x D x D`` block."""
        K, D = self.n_components, self.n_dims
        return ([K] if self.learned else []) + [K * D, K * D, K * D * D]

    def decode(self, u: Tensor) -> GMMTensors:
        """``batch x d`` -> the GMMs (see :meth:`PolicySpace.decode`)."""
        K, D = self.n_components, self.n_dims
        batch = u.shape[:-1]
        matrix, offset = self.matrix, self.offset
        if u.dtype != matrix.dtype or u.device != matrix.device:
            matrix, offset = matrix.to(u), offset.to(u)
        if self.full_covariance and u.requires_grad and torch.is_grad_enabled():
            # An acquisition step: one autograd node with the gradient in closed form instead
            # of about 40 recorded operations and their backward (per-operation overhead
            # dominates at a few candidates).
            lw, means, stds, corr, cov = _DecodeFull.apply(u, self, matrix, offset)
            return GMMTensors(lw, means, stds, corr, known_covariances=cov)
        full = u @ matrix + offset  # batch x F
        at = 0
        if self.learned:
            log_weights = torch.log_softmax(full[..., :K], dim=-1)
            at = K
        else:
            log_weights = self.log_weights.to(u).expand(*batch, K)
        means = full[..., at : at + K * D].reshape(*batch, K, D)
        stds = full[..., at + K * D : at + 2 * K * D].reshape(*batch, K, D).exp()
        corr_cholesky = None
        if self.full_covariance:
            z = full[..., at + 2 * K * D :].reshape(*batch, K, D, D)
            corr_cholesky = _vine_cholesky(z)
        return GMMTensors(log_weights, means, stds, corr_cholesky)


class _DecodeFull(torch.autograd.Function):
    """:meth:`_DecodeLayout.decode` of a full-covariance space with the covariances, and the
    gradient of all five outputs with respect to ``u`` in closed form.

    The forward is the same operations as the plain decode (the same values, bitwise). The
    backward, for ``scaled = diag(σ) C`` and ``Σ = scaled scaledᵀ``: ``∂scaled = (G + Gᵀ)
    scaled``; ``C = (z + I) ⊙ p`` with ``p = exp(cumsum(ℓ) − ℓ)`` (an exclusive cumulative
    sum along each row), ``ℓ = ½ log(1 − z²)``, so ``∂ℓ_j = Σ_{i>j} ∂p_i p_i`` and
    ``dℓ/dz = −z / (1 − z²)``; the log-softmax's ``g − softmax · Σ g``; then ``u``'s gradient
    is that of ``full`` times the layout matrix transposed.

    Inputs: ``u`` (``batch x d``), the layout, its matrix and offset (in ``u``'s dtype).
    Returns: ``log_weights``, ``means``, ``stds``, ``corr_cholesky``, ``covariances``.
    """

    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any, u: Tensor, layout: _DecodeLayout, matrix: Tensor, offset: Tensor
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        K, D = layout.n_components, layout.n_dims
        batch = u.shape[:-1]
        full = u @ matrix + offset  # batch x F
        # The segments in one operation (the same views as slicing them one by one).
        segments = full.split(layout.segment_sizes, dim=-1)
        if layout.learned:
            logits, means, log_stds, z = segments
            log_weights = torch.log_softmax(logits, dim=-1)
        else:
            means, log_stds, z = segments
            log_weights = layout.log_weights.to(u).expand(*batch, K)
        means = means.reshape(*batch, K, D)
        stds = log_stds.reshape(*batch, K, D).exp()
        z = z.reshape(*batch, K, D, D)
        log_w = 0.5 * torch.log1p(-(z**2))
        prefix = torch.exp(torch.cumsum(log_w, dim=-1) - log_w)
        z_eye = z + layout.eye.to(z)
        corr = z_eye * prefix  # as _vine_cholesky
        scaled = stds.unsqueeze(-1) * corr
        cov = scaled @ scaled.transpose(-1, -2)
        ctx.save_for_backward(log_weights, stds, z, z_eye, prefix, corr, scaled, matrix)
        ctx.layout = layout
        if not layout.learned:
            ctx.mark_non_differentiable(log_weights)  # constant: 1/K each
        ctx.set_materialize_grads(False)
        return log_weights, means, stds, corr, cov

    @staticmethod
    def backward(  # type: ignore[override]
        ctx: Any,
        g_lw: Tensor | None,
        g_means: Tensor | None,
        g_stds: Tensor | None,
        g_corr: Tensor | None,
        g_cov: Tensor | None,
    ) -> tuple[Tensor | None, ...]:
        log_weights, stds, z, z_eye, prefix, corr, scaled, matrix = ctx.saved_tensors
        layout: _DecodeLayout = ctx.layout
        K, D = layout.n_components, layout.n_dims
        batch = stds.shape[:-2]
        if g_cov is not None:
            g_scaled = (g_cov + g_cov.transpose(-1, -2)) @ scaled
            g_from_cov = (g_scaled * corr).sum(-1)
            g_stds = g_from_cov if g_stds is None else g_stds + g_from_cov
            g_from_cov = g_scaled * stds.unsqueeze(-1)
            g_corr = g_from_cov if g_corr is None else g_corr + g_from_cov
        parts = []
        if layout.learned:
            if g_lw is None:
                parts.append(stds.new_zeros(*batch, K))
            else:
                parts.append(g_lw - log_weights.exp() * g_lw.sum(-1, keepdim=True))
        parts.append(
            stds.new_zeros(*batch, K * D) if g_means is None else g_means.reshape(*batch, K * D)
        )
        parts.append(
            stds.new_zeros(*batch, K * D)
            if g_stds is None
            else (g_stds * stds).reshape(*batch, K * D)
        )
        if g_corr is None:
            parts.append(stds.new_zeros(*batch, K * D * D))
        else:
            g_e = g_corr * z_eye * prefix  # ∂p ⊙ p
            # ∂ℓ_j = Σ_{i>j} (∂p ⊙ p)_i: the row's total less the inclusive cumulative sum.
            g_log_w = g_e.sum(-1, keepdim=True) - torch.cumsum(g_e, dim=-1)
            g_z = g_corr * prefix - g_log_w * z / (1.0 - z**2)
            parts.append(g_z.reshape(*batch, K * D * D))
        g_full = torch.cat(parts, dim=-1)
        return g_full @ matrix.transpose(-1, -2), None, None, None


def _shape_only(n_components: int, n_dims: int) -> SpaceSpec:
    return SpaceSpec.model_construct(n_components=n_components, n_dims=n_dims)


def partial_correlations_to_cholesky(partial: Tensor, n_dims: int) -> Tensor:
    """C-vine partial correlations to the Cholesky factor of a correlation matrix.

    Row ``i`` of the factor is ``L[i, j] = z[i, j] ∏_{m<j} √(1 − z[i, m]²)`` for ``j < i``
    and ``L[i, i] = ∏_{m<i} √(1 − z[i, m]²)``: a unit vector, so ``L Lᵀ`` has a unit diagonal,
    and positive definite whenever every ``|z| < 1``.

    The simulator's ``gmmbo.simulator.sampling.correlation_cholesky`` is the same map in numpy
    (the simulator installs without torch); this one stays in torch because the acquisition
    optimiser differentiates through :meth:`PolicySpace.decode`. ``tests/bo/test_space.py``
    checks that the two agree.

    Args:
        partial: ``batch x D(D−1)/2`` values in ``(−1, 1)``, row-major over the strictly lower
            triangle.
        n_dims: D.

    Returns:
        ``batch x D x D`` lower-triangular factors with positive diagonals.
    """
    D = n_dims
    rows, cols = torch.tril_indices(D, D, offset=-1, device=partial.device)
    z = partial.new_zeros(*partial.shape[:-1], D, D)
    z[..., rows, cols] = partial
    return _vine_cholesky(z)


def _vine_cholesky(z: Tensor) -> Tensor:
    """:func:`partial_correlations_to_cholesky` from the partial correlations placed in the
    strictly lower triangle of ``batch x D x D`` zeros."""
    D = z.shape[-1]
    # √(1 − z²) below the diagonal, 1 elsewhere; an exclusive cumulative product along a row,
    # as a sum of logs (|z| < 1): cumprod's backward is many times slower than cumsum's.
    log_w = 0.5 * torch.log1p(-(z**2))
    prefix = torch.exp(torch.cumsum(log_w, dim=-1) - log_w)
    eye = torch.eye(D, dtype=z.dtype, device=z.device)
    # z + eye: z below the diagonal, 1 on it (z is 0 there); the same values as
    # z · prefix + eye · prefix, one operation fewer.
    return (z + eye) * prefix


def cholesky_to_partial_correlations(cholesky: Tensor) -> Tensor:
    """Inverse of :func:`partial_correlations_to_cholesky`.

    Args:
        cholesky: ``batch x D x D`` Cholesky factors of correlation matrices.

    Returns:
        ``batch x D(D−1)/2`` partial correlations.
    """
    D = cholesky.shape[-1]
    squares = cholesky**2
    # 1 − Σ_{m<j} L[i, m]²: the squared norm of row i still to be placed at column j.
    remaining = 1.0 - (torch.cumsum(squares, dim=-1) - squares)
    z = cholesky / remaining.clamp_min(1e-300).sqrt()
    rows, cols = torch.tril_indices(D, D, offset=-1, device=cholesky.device)
    return z[..., rows, cols]
