"""Kernel speed: the PPK Gram matrix, its gradient, and a marginal-likelihood fit.

    python -m benchmarks.kernels            # K = 4, D = 3, full covariances, n = 500 / 200
    python -m benchmarks.kernels --quick    # small sizes, for the test suite

Reports medians over repeats of CPU seconds (the process's, on one torch thread, as the server
runs): on a shared machine wall time measures the load as much as the code.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json
from gmmbo.client.schema import SpaceSpec
from gmmbo.service.bo.kernels.ppk import ProbabilityProductKernel
from gmmbo.service.bo.kernels.terms import training_terms
from gmmbo.service.bo.model import fit_model
from gmmbo.service.bo.space import DTYPE, PolicySpace


def benchmark_space(n_components: int, n_dims: int) -> PolicySpace:
    spec = SpaceSpec(
        n_components=n_components,
        n_dims=n_dims,
        mean_bounds=[[-1.0, 1.0]] * n_dims,
        std_bounds=[0.05, 0.5],
        covariance="full",
        weights="learned",
    )
    return PolicySpace.from_spec(spec)


def timed(function: Callable[[], object], repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        start = time.process_time()
        function()
        times.append(time.process_time() - start)
    return times


def run(n_gram: int, n_fit: int, n_components: int, n_dims: int, repeats: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    space = benchmark_space(n_components, n_dims)
    results: dict[str, Any] = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} torch thread(s), "
        f"torch {torch.__version__}",
        "K": n_components,
        "D": n_dims,
        "d": space.dim,
    }
    x = space.sample(n_gram, seed=0)
    for ard in (False, True):
        name = "gmm-ard" if ard else "gmm"
        # Without terms the kernel computes everything at every call (the from-scratch
        # figures); with the training set's terms, a step only applies new hyperparameters.
        scratch = ProbabilityProductKernel(space, ard=ard).to(DTYPE)
        kernel = ProbabilityProductKernel(
            space,
            ard=ard,
            terms=training_terms(space, name, x),  # type: ignore[arg-type]
        ).to(DTYPE)

        def gram(kernel: ProbabilityProductKernel = scratch) -> None:
            with torch.no_grad():
                kernel(x).to_dense()

        def gram_and_gradient(kernel: ProbabilityProductKernel = scratch) -> None:
            inputs = x.clone().requires_grad_(True)
            kernel(inputs).to_dense().sum().backward()

        def cached_step(kernel: ProbabilityProductKernel = kernel) -> None:
            # One marginal-likelihood step's kernel work: the terms are given, λ and ℓ change.
            kernel.zero_grad()
            kernel(x).to_dense().sum().backward()

        results[f"{name}_gram_{n_gram}_s"] = statistics.median(timed(gram, repeats))
        results[f"{name}_gram_grad_inputs_{n_gram}_s"] = statistics.median(
            timed(gram_and_gradient, repeats)
        )
        results[f"{name}_cached_step_{n_gram}_s"] = statistics.median(timed(cached_step, repeats))

    train_x = space.sample(n_fit, seed=1)
    means = space.decode(train_x).means
    train_y = (means[:, 1, 0] - 0.3).abs().unsqueeze(-1) + 0.1 * means[:, -1, -1:] ** 2
    for name in ("gmm-ard", "gmm", "ppk-smooth", "euclidean"):
        fit_times = timed(
            lambda name=name: fit_model(space, name, train_x, train_y, n_restarts=1),  # type: ignore[misc]
            max(1, repeats // 2),
        )
        results[f"{name}_fit_{n_fit}_s"] = statistics.median(fit_times)
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small sizes (for the tests)")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    machine = describe(torch_threads=1, gmmbo_revision=git_revision())
    if args.quick:
        results = run(n_gram=40, n_fit=20, n_components=2, n_dims=2, repeats=2)
    else:
        results = run(n_gram=500, n_fit=200, n_components=4, n_dims=3, repeats=5)
    width = max(len(k) for k in results)
    for key, value in results.items():
        shown = f"{value * 1000:9.1f} ms" if key.endswith("_s") else str(value)
        print(f"{key:<{width}}  {shown}")
    if args.out:
        write_json(args.out, results | {"machine_info": machine})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
