"""Numerical stability (the paper's Fig. 2): the smallest eigenvalue of RBF Gram matrices.

    python -m benchmarks.stability --out DIR            # 20 repetitions of 20 GMMs, 25 lengthscales
    python -m benchmarks.stability --out DIR --quick    # 3 repetitions of 8 GMMs (the tests)

Each repetition draws new random 3-dimensional GMMs (K = 3, full covariances, learned
weights, seeded by the repetition) and builds, for every lengthscale λ, the Gram matrix
``exp(−D / (2λ²))`` with ``D`` the normalised squared PPK distance or one of the KL-based
divergences (Monte Carlo KL, variational KL, Jeffreys). The smallest eigenvalue's median and
10th/90th percentiles over the repetitions go to DIR/stability.json, the plot to
DIR/stability.png.
"""

from __future__ import annotations

import argparse
import platform
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import torch

from benchmarks.divergence import DIVERGENCES, divergence_gram, divergence_matrix
from benchmarks.results import write_json
from gmmbo.client.schema import SpaceSpec
from gmmbo.service.bo.kernels.ppk import squared_ppk_distance
from gmmbo.service.bo.space import DTYPE, PolicySpace

DISTANCES = ("ppk", *DIVERGENCES)
LABELS = {
    "ppk": "PPK (ours)",
    "kl-mc": "KL (Monte Carlo)",
    "kl-variational": "KL (variational)",
    "jeffreys": "Jeffreys",
}
SPACE = {
    "n_components": 3,
    "n_dims": 3,
    "mean_bounds": [[-1.0, 1.0]] * 3,
    "std_bounds": [0.1, 1.0],
    "covariance": "full",
    "weights": "learned",
}


def stability_space() -> PolicySpace:
    return PolicySpace.from_spec(SpaceSpec(**SPACE))  # type: ignore[arg-type]


def min_eigenvalues(
    space: PolicySpace, n_gmms: int, lengthscales: list[float], n_mc_samples: int, seed: int
) -> dict[str, list[float]]:
    """One repetition: the smallest Gram eigenvalue per distance and lengthscale."""
    x = space.sample(n_gmms, seed=seed)
    gmms = space.decode(x)
    with torch.no_grad():
        d2_ppk = squared_ppk_distance(space, x, x)
        grams = {"ppk": [torch.exp(-0.5 * d2_ppk / ls**2) for ls in lengthscales]}
        for name in DIVERGENCES:
            divergence = divergence_matrix(name, gmms, n_samples=n_mc_samples, seed=seed)
            grams[name] = [divergence_gram(divergence, ls) for ls in lengthscales]
        result = {
            name: [torch.linalg.eigvalsh(g.to(DTYPE)).min().item() for g in matrices]
            for name, matrices in grams.items()
        }
    return result


def run(n_repetitions: int, n_gmms: int, n_lengthscales: int, n_mc_samples: int) -> dict[str, Any]:
    torch.set_num_threads(1)
    space = stability_space()
    lengthscales = torch.logspace(-2, 2, n_lengthscales, dtype=DTYPE).tolist()
    per_rep = [
        min_eigenvalues(space, n_gmms, lengthscales, n_mc_samples, seed=rep)
        for rep in range(n_repetitions)
    ]
    distances: dict[str, Any] = {}
    for name in DISTANCES:
        values = torch.tensor([rep[name] for rep in per_rep], dtype=DTYPE)  # reps x lengthscales
        quantiles = torch.quantile(values, torch.tensor([0.1, 0.5, 0.9], dtype=DTYPE), dim=0)
        distances[name] = {
            "lengthscales": lengthscales,
            "median": quantiles[1].tolist(),
            "p10": quantiles[0].tolist(),
            "p90": quantiles[2].tolist(),
        }
    return {
        "config": {
            "space": SpaceSpec(**SPACE).model_dump(),  # type: ignore[arg-type]
            "n_repetitions": n_repetitions,
            "n_gmms": n_gmms,
            "n_lengthscales": n_lengthscales,
            "lengthscale_range": [1e-2, 1e2],
            "n_mc_samples": n_mc_samples,
            "seeds": "repetition r draws its GMMs (and MC samples) with seed r",
            "ppk_distance": "normalised squared PPK distance (eq. 2), kernel exp(-d2/(2 l^2))",
            "kl_kernels": "exp(-D/(2 l^2)), symmetrised (G + G^T)/2 for asymmetric D",
        },
        "machine": f"{platform.machine()}, {platform.python_version()}, "
        f"{torch.get_num_threads()} torch thread(s), torch {torch.__version__}, "
        f"{datetime.now(UTC).strftime('%Y-%m-%d %H:%M UTC')}",
        "distances": distances,
    }


def plot(results: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for name, curves in results["distances"].items():
        (line,) = ax.plot(curves["lengthscales"], curves["median"], label=LABELS[name], lw=1.8)
        ax.fill_between(
            curves["lengthscales"], curves["p10"], curves["p90"], color=line.get_color(), alpha=0.2
        )
    ax.axhline(0.0, color="black", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=1e-6, linscale=0.5)
    ax.set_xlabel("lengthscale λ")
    ax.set_ylabel("min. eigenvalue of the Gram matrix")
    config = results["config"]
    ax.set_title(
        f"{config['n_gmms']} random 3-dim. GMMs, median and 10–90% over "
        f"{config['n_repetitions']} runs",
        fontsize=9,
    )
    ax.grid(True, which="major", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="small sizes (for the tests)")
    parser.add_argument("--out", type=Path, required=True, help="directory for JSON and PNG")
    args = parser.parse_args(argv)
    start = time.perf_counter()
    if args.quick:
        results = run(n_repetitions=3, n_gmms=8, n_lengthscales=7, n_mc_samples=100)
    else:
        results = run(n_repetitions=20, n_gmms=20, n_lengthscales=25, n_mc_samples=500)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "stability.json", results)
    plot(results, args.out / "stability.png")
    for name, curves in results["distances"].items():
        lowest = min(range(len(curves["median"])), key=curves["median"].__getitem__)
        print(
            f"{name:<15} lowest median {curves['median'][lowest]: .3e} "
            f"at λ = {curves['lengthscales'][lowest]:.3g}, lowest p10 {min(curves['p10']): .3e}"
        )
    print(f"{results['machine']}; took {time.perf_counter() - start:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
