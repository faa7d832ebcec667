"""What a kernel can compute once per training set: explicit, immutable, owned by the caller.

A marginal-likelihood fit evaluates the training Gram matrix hundreds of times with new
hyperparameters, and an acquisition search compares hundreds of candidates with the same
training policies. The parts of that work that depend on the training inputs alone are
computed once into a :class:`TrainingTerms` object and handed to the kernel when the model is
built (``gmmbo.service.bo.model.make_kernel``); the kernel's ``forward`` stays a pure
function of its inputs and hyperparameters and uses the terms only where its inputs are
those training points (``covers``). Who builds the model owns the terms: a fit builds them
for its data, the service's model cache (``gmmbo.service.model_cache``) keeps them between
asks and extends them when trials are appended (:func:`updated_terms`), so the next ask's
model computes only the pairs with the new trials.

============================  =====================  ======================================
kernel                        terms                  what they hold
============================  =====================  ======================================
``gmm``, ``gmm-ard``          :class:`PPKTerms`      eq. 3/4's pair terms of every pair
                                                     i < j and of each policy with itself
``ppk-smooth``                :class:`DecodedTerms`  the decoded policies, and the sums
                                                     of means and covariances of every
                                                     pair i < j (Λ is added per step)
``trajectory``                :class:`FeatureTerms`  each policy's GMR reference channels
``euclidean``                 none
============================  =====================  ======================================
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from gmmbo.service.bo.kernels.ppk_math import (
    DistanceTerms,
    PairSums,
    PairTerms,
    concat_sums,
    distance_from_terms,
    pair_fields,
    pair_sums,
    pair_terms,
    reference_log_norm,
    take_points,
    upper_pairs,
)
from gmmbo.service.bo.kernels.trajectory_features import execution_of, reference_channels
from gmmbo.service.bo.space import GMMTensors, PolicySpace

if TYPE_CHECKING:
    from gmmbo.client.schema import FittedKernelName


@dataclass(frozen=True)
class TrainingTerms:
    """The training-input-only work of one kernel on one set of points (never mutated).

    Attributes:
        x: ``n x d`` unit-cube vectors (a detached copy) the terms were computed from.
    """

    x: Tensor

    @property
    def n(self) -> int:
        return int(self.x.shape[-2])

    def covers(self, x: Tensor) -> bool:
        """Whether ``x`` (``... x n x d``, any batch) is these points, without a gradient
        to flow back into it (the terms are constants)."""
        if x.requires_grad or x.dim() < 2 or x.shape[-2:] != self.x.shape:
            return False
        return x is self.x or bool(torch.equal(x, self.x.expand_as(x)))

    def extends(self, x: Tensor) -> bool:
        """Whether ``x`` (``n' x d``, ``n' > n``) is these points followed by new ones."""
        n = self.n
        return (
            x.dim() == 2
            and x.shape[-2] > n
            and x.shape[-1] == self.x.shape[-1]
            and bool(torch.equal(x[:n], self.x))
        )


@dataclass(frozen=True)
class PPKTerms(TrainingTerms):
    """Eq. 3/4's pair terms of a training set (the ``gmm`` and ``gmm-ard`` kernels).

    Attributes:
        decoded: the ``n`` policies as GMMs.
        gram: the Gram matrix's terms, pairs ``i < j`` ordered by ``j`` (``upper`` set) and
            each policy with itself (``self_a``, ``n x K x K``).
        plain_d2: ``n x n`` normalised eq. 2 distances (``gmm`` only: without ℓ_k, d²
            depends on the inputs alone).
    """

    decoded: GMMTensors
    gram: DistanceTerms
    plain_d2: Tensor | None = None

    @property
    def self_terms(self) -> PairTerms:
        return self.gram.self_a

    @classmethod
    def build(cls, space: PolicySpace, x: Tensor, *, plain: bool = False) -> PPKTerms:
        x = x.detach().clone()
        decoded = space.decode(x)
        rows, cols = upper_pairs(int(x.shape[-2]), device=x.device)
        cross = pair_terms(take_points(decoded, rows), take_points(decoded, cols))
        self_a = pair_terms(decoded, decoded)
        gram = DistanceTerms(cross, self_a, self_a, False, True, upper=(rows, cols))
        return cls._with(space, x, decoded, gram, plain)

    def extended(self, space: PolicySpace, x: Tensor) -> PPKTerms:
        """The terms of ``x`` (these points followed by new ones, :meth:`extends`), computing
        only the pairs that involve the new points."""
        m, n = self.n, int(x.shape[-2])
        x = x.detach().clone()
        new = space.decode(x[m:])
        decoded = concat_gmms(self.decoded, new)
        rows, cols = upper_pairs(n, start=m, device=x.device)
        new_cross = pair_terms(take_points(decoded, rows), take_points(decoded, cols))
        new_self = pair_terms(new, new)
        cross = _cat_terms(self.gram.cross, new_cross)
        self_a = _cat_terms(self.gram.self_a, new_self)
        assert self.gram.upper is not None  # built by ``distance_terms`` of a set with itself
        old_rows, old_cols = self.gram.upper
        upper = (torch.cat([old_rows, rows]), torch.cat([old_cols, cols]))
        gram = DistanceTerms(cross, self_a, self_a, False, True, upper=upper)
        return self._with(space, x, decoded, gram, self.plain_d2 is not None)

    @classmethod
    def _with(
        cls, space: PolicySpace, x: Tensor, decoded: GMMTensors, gram: DistanceTerms, plain: bool
    ) -> PPKTerms:
        log_norm = reference_log_norm(space)
        plain_d2 = distance_from_terms(gram, log_norm=log_norm) if plain else None
        return cls(x, decoded, gram, plain_d2)


@dataclass(frozen=True)
class DecodedTerms(TrainingTerms):
    """The ``ppk-smooth`` kernel's training terms: its pair products depend on the bandwidth
    Λ, so what is kept is everything before Λ is added.

    Attributes:
        decoded: the ``n`` policies.
        rows, cols: the pairs ``i < j`` (``P`` each), ordered by ``j``.
        pairs: :class:`~gmmbo.service.bo.kernels.ppk_math.PairSums` of the pairs
            (``P x K x K``), and ``selves`` those of each policy with itself (``n x K x K``).
    """

    decoded: GMMTensors
    rows: Tensor
    cols: Tensor
    pairs: PairSums
    selves: PairSums

    @classmethod
    def build(cls, space: PolicySpace, x: Tensor) -> DecodedTerms:
        x = x.detach().clone()
        with torch.no_grad():
            decoded = space.decode(x)
            rows, cols = upper_pairs(int(x.shape[-2]), device=x.device)
            pairs = pair_sums(take_points(decoded, rows), take_points(decoded, cols))
            return cls(x, decoded, rows, cols, pairs, pair_sums(decoded, decoded))

    def extended(self, space: PolicySpace, x: Tensor) -> DecodedTerms:
        m, n = self.n, int(x.shape[-2])
        x = x.detach().clone()
        with torch.no_grad():
            new = space.decode(x[m:])
            decoded = concat_gmms(self.decoded, new)
            rows, cols = upper_pairs(n, start=m, device=x.device)
            pairs = pair_sums(take_points(decoded, rows), take_points(decoded, cols))
            return DecodedTerms(
                x,
                decoded,
                torch.cat([self.rows, rows]),
                torch.cat([self.cols, cols]),
                concat_sums(self.pairs, pairs),
                concat_sums(self.selves, pair_sums(new, new)),
            )


@dataclass(frozen=True)
class FeatureTerms(TrainingTerms):
    """Each training policy's GMR reference channels (the ``trajectory`` kernel).

    Attributes:
        channels: ``n x P x C`` (``gmmbo.service.bo.kernels.trajectory.reference_channels``),
            before the kernel's centring and scaling.
    """

    channels: Tensor

    @classmethod
    def build(cls, space: PolicySpace, x: Tensor) -> FeatureTerms:
        x = x.detach().clone()
        with torch.no_grad():
            return cls(x, reference_channels(space, execution_of(space), x))

    def extended(self, space: PolicySpace, x: Tensor) -> FeatureTerms:
        x = x.detach().clone()
        with torch.no_grad():
            new = reference_channels(space, execution_of(space), x[self.n :])
        return FeatureTerms(x, torch.cat([self.channels, new], dim=0))


AnyTerms = PPKTerms | DecodedTerms | FeatureTerms


def training_terms(space: PolicySpace, kernel: FittedKernelName, x: Tensor) -> AnyTerms | None:
    """The terms ``kernel`` can use for training inputs ``x`` (``n x d``); ``None`` for a
    kernel that has none (``euclidean``)."""
    if kernel in ("gmm", "gmm-ard"):
        return PPKTerms.build(space, x, plain=kernel == "gmm")
    if kernel == "ppk-smooth":
        return DecodedTerms.build(space, x)
    if kernel == "trajectory":
        return FeatureTerms.build(space, x)
    return None


def terms_fit(terms: TrainingTerms | None, kernel: FittedKernelName) -> bool:
    """Whether ``terms`` are the kind ``kernel`` uses."""
    if kernel in ("gmm", "gmm-ard"):
        return isinstance(terms, PPKTerms) and (terms.plain_d2 is not None) == (kernel == "gmm")
    if kernel == "ppk-smooth":
        return isinstance(terms, DecodedTerms)
    if kernel == "trajectory":
        return isinstance(terms, FeatureTerms)
    return False


def updated_terms(
    previous: AnyTerms | None, space: PolicySpace, kernel: FittedKernelName, x: Tensor
) -> AnyTerms | None:
    """The terms of ``kernel`` for ``x``, from ``previous`` where they can be reused.

    ``previous`` itself when it already covers ``x``; extended by the new rows when ``x`` is
    ``previous``'s points followed by new ones (trials appended); computed afresh otherwise
    (another kernel, or an earlier trial completed after later ones, which reorders them).
    """
    if previous is not None and terms_fit(previous, kernel):
        if previous.covers(x):
            return previous
        if previous.extends(x):
            return previous.extended(space, x)
    return training_terms(space, kernel, x)


def _cat_terms(old: PairTerms, new: PairTerms) -> PairTerms:
    """Pair terms of more points: ``P x K x K`` and ``P' x K x K`` -> ``(P + P') x K x K``."""
    fields = zip(pair_fields(old), pair_fields(new), strict=True)
    return PairTerms(*(torch.cat([a, b], dim=-3) for a, b in fields))


def concat_gmms(a: GMMTensors, b: GMMTensors) -> GMMTensors:
    """Two batches of GMMs along their (only) point axis: ``n`` and ``m`` -> ``n + m``."""
    return GMMTensors(
        log_weights=torch.cat([a.log_weights, b.log_weights]),
        means=torch.cat([a.means, b.means]),
        stds=torch.cat([a.stds, b.stds]),
        corr_cholesky=(
            None
            if a.corr_cholesky is None or b.corr_cholesky is None
            else torch.cat([a.corr_cholesky, b.corr_cholesky])
        ),
    )
