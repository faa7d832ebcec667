"""Names defined once: the wire schema's Literals are the kernels and goals everywhere.

The other halves of "one source of truth" (issue 12): one C-vine (``tests/bo/test_space.py``:
the simulator's numpy map agrees with the service's torch one) and one pick-freeze estimator
(``tests/simulator/test_pick_freeze.py``).
"""

from __future__ import annotations

import importlib.util
from typing import get_args

import benchmarks.stability
from benchmarks import divergence
from gmmbo.client import schema
from gmmbo.commands import optimize
from gmmbo.service.bo import model, space, suggest


def test_kernel_names_come_from_the_wire_schema() -> None:
    fitted = get_args(schema.FittedKernelName)
    assert get_args(schema.KernelName) == ("auto", *fitted)
    assert fitted == model.KERNEL_NAMES
    assert get_args(schema.KernelName) == optimize.KERNELS


def test_goals_and_space_kinds_come_from_the_wire_schema() -> None:
    assert suggest.Goal is schema.Goal
    hints = space.PolicySpace.__annotations__
    assert (hints["covariance"], hints["weights"]) == ("CovarianceKind", "WeightsKind")
    assert space.CovarianceKind is schema.CovarianceKind
    assert space.WeightsKind is schema.WeightsKind


def test_the_kl_divergences_live_with_the_benchmark_that_uses_them() -> None:
    assert importlib.util.find_spec("gmmbo.service.bo.kernels.divergence") is None
    assert benchmarks.stability.divergence_matrix is divergence.divergence_matrix
