"""Pick-freeze estimates of Sobol sensitivity indices, for groups of unit-cube coordinates.

The one implementation of the estimator: the simulator's rollout sensitivity
(:mod:`gmmbo.simulator.sensitivity`) and the service's component relevance
(``gmmbo.service.bo.relevance``) both call it. It needs numpy only (no pymunk, no torch),
so the service imports it without the simulator's extra.

With two independent ``N x P`` designs ``A`` and ``B`` of the cube and ``AB_k`` (``A`` with
group ``k``'s coordinates taken from ``B``), for a model ``f`` with variance ``Var f``:

* total effect (Jansen 1999): ``S_T,k = mean((f(A) - f(AB_k))²) / (2 Var f)``, the share
  of the variance that goes when group ``k`` alone is redrawn (its own effect plus its
  interactions); never negative;
* first order (Jansen): ``S_k = 1 - mean((f(B) - f(AB_k))²) / (2 Var f)``: ``AB_k`` shares
  only group ``k``'s coordinates with ``B``, so the mean square is twice the variance that
  remains when only that group is held fixed.

``Var f`` is the (biased) variance of ``f(A)`` and ``f(B)`` together.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

__all__ = ["frozen_designs", "jansen_indices"]


def frozen_designs(
    a: FloatArray, b: FloatArray, groups: npt.ArrayLike, n_groups: int
) -> FloatArray:
    """The designs ``AB_k``: ``a`` with the coordinates of group ``k`` taken from ``b``.

    Args:
        a, b: two ``N x P`` designs of the unit cube.
        groups: ``P`` integers, the group of each coordinate (``0 .. n_groups - 1``).
        n_groups: the number of groups ``K`` (a group may own no coordinate).

    Returns:
        A ``K x N x P`` array.
    """
    owner = np.asarray(groups)
    if owner.shape != (a.shape[-1],):
        raise ValueError(f"expected one group per coordinate ({a.shape[-1]}), got {owner.shape}")
    in_group = owner[None, :] == np.arange(n_groups)[:, None]  # K x P
    return np.where(in_group[:, None, :], b[None], a[None])


def jansen_indices(
    f_a: FloatArray, f_b: FloatArray, f_ab: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Total-effect and first-order indices of each group, for each output.

    Args:
        f_a, f_b: the model at ``A`` and ``B``, ``N`` or ``N x M`` (``M`` outputs).
        f_ab: the model at every ``AB_k``, ``K x N`` or ``K x N x M``.

    Returns:
        ``(total, first)``, each ``K`` or ``K x M``; NaN for an output without variance.
    """
    variance = np.var(np.concatenate([f_a, f_b]), axis=0)
    variance = np.where(variance > 0, variance, np.nan)
    total = np.mean((f_a[None] - f_ab) ** 2, axis=1) / (2 * variance)
    first = 1.0 - np.mean((f_b[None] - f_ab) ** 2, axis=1) / (2 * variance)
    return total, first
