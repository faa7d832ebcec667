"""How much of each cost's variance each mixture component explains (pick-freeze Sobol).

Random policies are points ``u`` of the space's unit cube (see :mod:`gmmbo.simulator.sampling`),
whose coordinates come in one block per component. The estimator is
:mod:`gmmbo.simulator.pick_freeze`'s (Jansen's total-effect and first-order indices), the
one the service's component relevance uses too; this module draws uniform designs, rolls
the policies out and adds a bootstrap interval.

``N (K + 2)`` rollouts in all. Run ``python -m gmmbo.simulator.sensitivity`` for the default task.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import get_args

import numpy as np
import numpy.typing as npt

from gmmbo.client.schema import CovarianceKind, WeightsKind
from gmmbo.simulator.kinematics import FloatArray
from gmmbo.simulator.pick_freeze import frozen_designs, jansen_indices
from gmmbo.simulator.task import ReachingTask, default_task


@dataclass(frozen=True)
class Sensitivity:
    """Sobol indices of ``M`` outputs with respect to ``K`` groups of inputs.

    Attributes:
        total: a ``K x M`` array of total-effect indices.
        first: a ``K x M`` array of first-order indices.
        total_low, total_high: ``K x M`` arrays, a 90 % bootstrap interval of ``total``.
        n_base: the base sample size ``N``.
        n_evaluations: the number of model runs, ``N (K + 2)``.
    """

    total: FloatArray
    first: FloatArray
    total_low: FloatArray
    total_high: FloatArray
    n_base: int
    n_evaluations: int


def pick_freeze(
    model: Callable[[FloatArray], FloatArray],
    n_params: int,
    groups: Sequence[slice | npt.NDArray[np.intp]],
    n_base: int,
    rng: np.random.Generator,
    n_bootstrap: int = 500,
) -> Sensitivity:
    """Estimate Sobol indices of ``model`` on the unit cube by pick-freeze sampling.

    Args:
        model: maps a ``P`` array in ``[0, 1]`` to an ``M`` array of outputs.
        n_params: the cube's dimension ``P``.
        groups: ``K`` disjoint sets of coordinates, slices or index arrays (e.g. one per
            mixture component).
        n_base: the base sample size ``N``.
        rng: the generator of the samples and of the bootstrap.
        n_bootstrap: bootstrap resamples of the ``N`` rows for the interval.

    Returns:
        The :class:`Sensitivity`.
    """
    a = rng.random((n_base, n_params))
    b = rng.random((n_base, n_params))
    owner = np.full(n_params, -1)
    for k, block in enumerate(groups):
        owner[block] = k
    fa = np.array([model(u) for u in a], dtype=np.float64)
    fb = np.array([model(u) for u in b], dtype=np.float64)
    designs = frozen_designs(a, b, owner, len(groups))
    fab = np.array([[model(u) for u in ab] for ab in designs], dtype=np.float64)
    total, first = jansen_indices(fa, fb, fab)
    boot = []
    for _ in range(n_bootstrap):
        rows = rng.integers(0, n_base, n_base)
        boot.append(jansen_indices(fa[rows], fb[rows], fab[:, rows])[0])
    boot_arr = np.array(boot)
    return Sensitivity(
        total=total,
        first=first,
        total_low=np.nanpercentile(boot_arr, 5, axis=0),
        total_high=np.nanpercentile(boot_arr, 95, axis=0),
        n_base=n_base,
        n_evaluations=n_base * (len(groups) + 2),
    )


def task_costs(task: ReachingTask) -> Callable[[FloatArray], FloatArray]:
    """The model ``u -> (f1, f2)`` of a task's deterministic rollouts."""
    sampler = task.sampler

    def costs(u: FloatArray) -> FloatArray:
        result = task.rollout(sampler.decode_arrays(u).to_policy())
        return np.array([result.f1, result.f2])

    return costs


def component_sensitivity(task: ReachingTask, n_base: int = 256, seed: int = 0) -> Sensitivity:
    """Sobol indices of ``(f1, f2)`` with respect to each component's parameters."""
    sampler = task.sampler
    return pick_freeze(
        task_costs(task),
        sampler.n_params,
        sampler.component_slices(),
        n_base,
        np.random.default_rng(seed),
    )


def shares(sens: Sensitivity) -> FloatArray:
    """Total effects normalised to sum to one per output (``K x M``), as the service's
    ``component_relevance`` reports them."""
    return sens.total / np.sum(sens.total, axis=0, keepdims=True)


def format_table(sens: Sensitivity) -> str:
    """A Markdown table: one row per component; for each cost the total effect (90 %
    bootstrap interval), its share of the summed total effects, and the first order."""
    head = " | ".join(f"{f} total effect | {f} share | {f} first order" for f in ("f1", "f2"))
    lines = [f"| component | {head} |", "|---" * 7 + "|"]
    share = shares(sens)
    for k in range(sens.total.shape[0]):
        cells = []
        for m in range(2):
            cells.append(
                f"{sens.total[k, m]:.3f} [{sens.total_low[k, m]:.3f}, {sens.total_high[k, m]:.3f}]"
            )
            cells.append(f"{share[k, m]:.3f}")
            cells.append(f"{sens.first[k, m]:.3f}")
        lines.append(f"| {k + 1} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m gmmbo.simulator.sensitivity",
        description="Pick-freeze Sobol indices of f1 and f2 per component, default task.",
    )
    parser.add_argument("--n", type=int, default=256, help="base sample size N (default 256)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    parser.add_argument(
        "--covariance",
        choices=get_args(CovarianceKind),
        default=None,
        help="override the space's covariance kind (to compare designs)",
    )
    parser.add_argument(
        "--weights",
        choices=get_args(WeightsKind),
        default=None,
        help="override the space's weights kind (to compare designs)",
    )
    args = parser.parse_args(argv)
    task = default_task()
    overrides = {
        name: value
        for name, value in (("covariance", args.covariance), ("weights", args.weights))
        if value is not None
    }
    if overrides:
        task = ReachingTask(dataclasses.replace(task.config, **overrides))
    start = time.perf_counter()
    sens = component_sensitivity(task, n_base=args.n, seed=args.seed)
    elapsed = time.perf_counter() - start
    if args.json:
        body = {
            name: getattr(sens, name).tolist()
            for name in ("total", "first", "total_low", "total_high")
        }
        body["share"] = shares(sens).tolist()
        body.update(n_base=sens.n_base, n_evaluations=sens.n_evaluations, seconds=elapsed)
        print(json.dumps(body, indent=2))
    else:
        print(format_table(sens))
        print(f"\nN = {sens.n_base}, {sens.n_evaluations} rollouts, {elapsed:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
