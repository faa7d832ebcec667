"""Automatic relevance determination (the paper's Fig. 3): which component each cost needs.

    python -m benchmarks.relevance --out DIR          # 20 experiments; N = 100, sweep 15-300
    python -m benchmarks.relevance --out DIR --quick  # 2 experiments; N = 30, sweep 15/30

Experiment ``r`` (seed ``r``) draws random policies of the simulator's default task (means
uniform in their boxes, stds log-uniform: ``ReachingTask.sample_policy``), rolls each out
deterministically for f1 and f2, and fits the ``gmm-ard`` GP to each cost exactly as a
study of the service would: ``gmmbo.service.bo.suggest.fit_study_model`` on the raw values (the
service's only transform is the model's ``Standardize``; a study's goal, maximise f1 and
minimise f2 as ``gmmbo optimize`` sets them, only enters the acquisition), with the
service's default fit settings and the study seed ``r``. Per cost it records eq. 4's K
per-component lengthscales ℓ_k (what the paper plots) and the component relevance that
``GET /v1/studies/{id}/model`` reports (total-effect shares of the posterior mean,
``gmmbo.service.bo.relevance.component_relevance``).

The main sample size N goes to ``relevance.json`` as ``f1`` / ``f2`` (each ``lengthscales``
and ``relevance``, experiments x K); the sweep over N (the first N policies of the same
draws, so designs are nested) goes to ``by_n``. Ground truth: the simulator's own
pick-freeze total effects per component (``gmmbo.simulator.sensitivity``), under
``simulator_sensitivity``. Plots: ``relevance.png`` (main N: box plots of ℓ_k, log scale,
and of the relevance, for f1 and f2) and ``relevance_by_n.png`` (the same against N).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from torch import Tensor

from benchmarks.machine_info import describe
from benchmarks.results import write_json
from gmmbo.client.schema import GMMPolicy
from gmmbo.commands.optimize import OBJECTIVES, TaskName
from gmmbo.service.bo.kernels.ppk import component_lengthscale_reference
from gmmbo.service.bo.model import KernelName
from gmmbo.service.bo.relevance import component_relevance
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import AcquisitionSettings, StudyData, fit_study_model
from gmmbo.simulator.picture import component_colour
from gmmbo.simulator.sensitivity import component_sensitivity, shares
from gmmbo.simulator.task import ReachingTask, default_task

COSTS: tuple[TaskName, ...] = ("f1", "f2")
KERNEL: KernelName = "gmm-ard"
#: What each measure names as "the component the cost depends on".
MEASURES = ("smallest_lengthscale", "largest_lengthscale", "largest_relevance")
MEASURE_LABELS = {
    "smallest_lengthscale": "smallest ℓ_k (the paper's reading)",
    "largest_lengthscale": "largest ℓ_k",
    "largest_relevance": "largest relevance",
}


def draw_rollouts(
    task: ReachingTask, n: int, seed: int
) -> tuple[list[GMMPolicy], dict[TaskName, np.ndarray]]:
    """``n`` random policies (seed ``seed``) and their deterministic costs (``n`` arrays)."""
    rng = np.random.default_rng(seed)
    policies = [task.sample_policy(rng) for _ in range(n)]
    results = [task.rollout(policy) for policy in policies]
    costs = {name: np.array([getattr(r, name) for r in results]) for name in COSTS}
    return policies, costs


def mean_overlap(space: PolicySpace, x: Tensor, lengthscales: Tensor) -> list[float]:
    """Median over training pairs of each component's mean overlap under eq. 4.

    For component k of policies i and j (diagonal covariances),
    ``exp(−½ Σ_d (Δμ_d / ℓ_k)² / (σ²_ik,d + σ²_jk,d))``: the factor of the PPK cross term of
    component k that depends on its means. Near 0, component k's means are resolved only
    between (almost) identical policies: its part of d² is a constant (ℓ_k too small for the
    data); near 1, its means do not enter d² at all (ℓ_k too large). A GP can only follow a
    component's mean smoothly in between.

    Args:
        x: ``n x d`` unit-cube vectors.
        lengthscales: ``K`` fitted ℓ_k.

    Returns:
        ``K`` medians over the ``n (n − 1) / 2`` pairs.
    """
    gmm = space.decode(x)
    means, variances = gmm.means, gmm.stds**2  # n x K x D
    rows, cols = torch.triu_indices(x.shape[0], x.shape[0], offset=1)
    scaled = means / lengthscales.reshape(1, -1, 1)
    maha = ((scaled[rows] - scaled[cols]) ** 2 / (variances[rows] + variances[cols])).sum(-1)
    return torch.exp(-0.5 * maha).median(dim=0).values.tolist()


def fit_cost(
    space: PolicySpace, x: Tensor, y: np.ndarray, cost: TaskName, seed: int
) -> dict[str, Any]:
    """Fit the service's GP to one cost and read off ℓ_k and the component relevance."""
    data = StudyData(
        space=space,
        kernel=KERNEL,
        goal=OBJECTIVES[cost],
        n_initial=0,
        seed=seed,
        completed_x=x,
        completed_y=torch.tensor(y, dtype=DTYPE),
        pending_x=torch.empty(0, space.dim, dtype=DTYPE),
        n_trials=x.shape[0],
    )
    start = time.perf_counter()
    fitted = fit_study_model(data)
    fit_seconds = time.perf_counter() - start
    # What GET /v1/studies/{id}/model computes (service/operations.py, model_summary).
    relevance = component_relevance(fitted.predict_mean, space)
    relevance_seconds = time.perf_counter() - start - fit_seconds
    hyper = fitted.hyperparameters()
    lengthscales = hyper["component_lengthscales"]
    return {
        "lengthscales": lengthscales,
        "relevance": relevance.tolist(),
        "mean_overlap": mean_overlap(space, x, torch.tensor(lengthscales, dtype=DTYPE)),
        "distance_lengthscale": hyper["lengthscales"][0],
        "outputscale": hyper["outputscale"],
        "noise": hyper["noise"],
        "log_marginal_likelihood": fitted.log_marginal_likelihood,
        "fit_seconds": fit_seconds,
        "relevance_seconds": relevance_seconds,
    }


def named_components(lengthscales: list[float], relevance: list[float]) -> dict[str, int]:
    """The (0-based) component each measure names, for one fit."""
    return {
        "smallest_lengthscale": int(np.argmin(lengthscales)),
        "largest_lengthscale": int(np.argmax(lengthscales)),
        "largest_relevance": int(np.argmax(relevance)),
    }


def summarise(block: dict[str, Any], K: int) -> dict[str, dict[str, list[int]]]:
    """Per cost and measure: how many experiments named each component (``K`` counts)."""
    out: dict[str, dict[str, list[int]]] = {}
    for cost in COSTS:
        counts = {measure: [0] * K for measure in MEASURES}
        for ls, rel in zip(block[cost]["lengthscales"], block[cost]["relevance"], strict=True):
            for measure, k in named_components(ls, rel).items():
                counts[measure][k] += 1
        out[cost] = counts
    return out


def machine() -> dict[str, Any]:
    versions = {}
    for package in ("torch", "gpytorch", "botorch", "numpy", "pymunk"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[package] = metadata.version(package)
    return describe(torch_threads=torch.get_num_threads(), versions=versions)


@dataclass(frozen=True)
class Sizes:
    """How big a run is.

    Attributes:
        n_main: the N reported as ``f1`` / ``f2`` and in ``relevance.png``.
        sweep: every N fitted (``n_main`` is added if missing).
        n_experiments: independent experiments, seeds ``0 .. n_experiments − 1``.
        n_sensitivity: base sample of the simulator's pick-freeze indices (``(K + 2) x``
            as many rollouts).
    """

    n_main: int
    sweep: tuple[int, ...]
    n_experiments: int
    n_sensitivity: int


#: The paper gives no N. 100 is five points per free parameter (d = 20) and the scale of
#: a BO run's budget; the sweep shows how the answer changes with N.
FULL = Sizes(n_main=100, sweep=(15, 30, 100, 300), n_experiments=20, n_sensitivity=256)
QUICK = Sizes(n_main=30, sweep=(15, 30), n_experiments=2, n_sensitivity=32)


def run(sizes: Sizes, *, show_progress: bool = True) -> dict[str, Any]:
    """All experiments; the dictionary written to ``relevance.json``."""
    n_main, n_experiments = sizes.n_main, sizes.n_experiments
    torch.set_num_threads(1)
    started = datetime.now(UTC)
    wall_start = time.perf_counter()
    task = default_task()
    spec = task.space()
    space = PolicySpace.from_spec(spec)
    K = space.n_components
    n_values = sorted(set(sizes.sweep) | {n_main})
    seeds = list(range(n_experiments))

    start = time.perf_counter()
    sensitivity = component_sensitivity(task, n_base=sizes.n_sensitivity, seed=0)
    sensitivity_seconds = time.perf_counter() - start
    truth = shares(sensitivity)  # K x 2
    expected = {cost: int(np.argmax(truth[:, m])) for m, cost in enumerate(COSTS)}

    by_n: dict[str, Any] = {str(n): {cost: {"experiments": []} for cost in COSTS} for n in n_values}
    rollout_seconds = []
    columns = (
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
    )
    with Progress(*columns, disable=not show_progress) as progress:
        bar = progress.add_task("experiments", total=n_experiments * len(n_values) * len(COSTS))
        for seed in seeds:
            progress.update(bar, description=f"seed {seed}: {max(n_values)} rollouts")
            start = time.perf_counter()
            policies, costs = draw_rollouts(task, max(n_values), seed)
            rollout_seconds.append(time.perf_counter() - start)
            x_all = space.encode(policies)
            for n in n_values:
                for cost in COSTS:
                    progress.update(bar, description=f"seed {seed}: N = {n}, {cost}")
                    y = costs[cost][:n]
                    fit = fit_cost(space, x_all[:n], y, cost, seed)
                    fit["seed"] = seed
                    fit["cost_mean"], fit["cost_std"] = float(y.mean()), float(y.std())
                    by_n[str(n)][cost]["experiments"].append(fit)
                    progress.advance(bar)

    for block in by_n.values():
        for cost in COSTS:
            experiments = block[cost]["experiments"]
            for key in ("lengthscales", "relevance", "mean_overlap"):
                block[cost][key] = [e[key] for e in experiments]
        block["named_components"] = summarise(block, K)
        block["fit_seconds_total"] = sum(
            e["fit_seconds"] + e["relevance_seconds"]
            for cost in COSTS
            for e in block[cost]["experiments"]
        )

    reference = component_lengthscale_reference(space)
    settings = AcquisitionSettings()
    results: dict[str, Any] = {
        "n": n_main,
        "K": K,
        "seeds": seeds,
        "sweep": n_values,
        # experiments x K each; every fit's details are under by_n.
        **{cost: _measures(by_n[str(n_main)][cost]) for cost in COSTS},
        "named_components": by_n[str(n_main)]["named_components"],
        "expected_component": expected,
        "simulator_sensitivity": {
            "total": sensitivity.total.tolist(),
            "share": truth.tolist(),
            "n_base": sensitivity.n_base,
            "n_rollouts": sensitivity.n_evaluations,
            "columns": list(COSTS),
        },
        "by_n": by_n,
        "settings": {
            "task": "gmmbo.simulator.task.default_task(), deterministic rollouts",
            "space": spec.model_dump(),
            "kernel": KERNEL,
            "goals": {cost: OBJECTIVES[cost] for cost in COSTS},
            "fit": "gmmbo.service.bo.suggest.fit_study_model with the service's defaults "
            "(Standardize outcome, fit_model max_iterations 200)",
            "acquisition_settings": asdict(settings),
            "relevance": "gmmbo.service.bo.relevance.component_relevance, n_samples 256, seed 0",
            "component_lengthscale_reference": reference,
            "component_lengthscale_bounds": [reference / 100.0, reference * 100.0],
            # LogNormal(log ℓ_ref, 1): mode ℓ_ref / e, median ℓ_ref.
            "component_lengthscale_prior_mode": reference / math.e,
            "seeds": "experiment r samples its policies with numpy seed r and fits with "
            "study seed r; for every N it uses the first N policies of the same draw",
            "components": "0-based here; docs/simulator.md numbers them from 1",
        },
        "machine": machine(),
        "date": started.strftime("%Y-%m-%d %H:%M UTC"),
        "timings": {
            "total_seconds": time.perf_counter() - wall_start,
            "simulator_sensitivity_seconds": sensitivity_seconds,
            "rollout_seconds_per_experiment": rollout_seconds,
            "fit_and_relevance_seconds_by_n": {
                n: block["fit_seconds_total"] for n, block in by_n.items()
            },
        },
    }
    return results


def _measures(block: dict[str, Any]) -> dict[str, Any]:
    return {key: block[key] for key in ("lengthscales", "relevance", "mean_overlap")}


def _box_panel(
    ax: Any,
    groups: list[np.ndarray],
    K: int,
    labels: list[str],
    *,
    log: bool,
) -> None:
    """Box plots of ``len(labels)`` groups (each ``experiments x K``) side by side per
    component, filled in the component's colour, the later groups lighter-edged."""
    n_groups = len(groups)
    width = 0.8 / n_groups
    for g, values in enumerate(groups):
        positions = [k + (g - (n_groups - 1) / 2) * width for k in range(K)]
        boxes = ax.boxplot(
            [values[:, k] for k in range(K)],
            positions=positions,
            widths=width * 0.85,
            patch_artist=True,
            medianprops={"color": "black"},
            flierprops={"markersize": 3},
        )
        for k, patch in enumerate(boxes["boxes"]):
            patch.set_facecolor(component_colour(k))
            patch.set_alpha(0.85 if n_groups == 1 else 0.35 + 0.5 * g / max(1, n_groups - 1))
        if n_groups > 1:
            for k in range(K):
                ax.text(
                    positions[k],
                    0.0,
                    labels[g],
                    transform=ax.get_xaxis_transform(),
                    ha="center",
                    va="top",
                    fontsize=6,
                )
    ax.set_xticks(range(K), [f"{k + 1}" for k in range(K)])
    if n_groups > 1:  # room for the N labels under the boxes
        ax.tick_params(axis="x", pad=10, length=0)
    if log:
        ax.set_yscale("log")
    ax.grid(True, axis="y", lw=0.3, alpha=0.6)


def _panels(results: dict[str, Any], sizes: list[int], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = results["K"]
    low, high = results["settings"]["component_lengthscale_bounds"]
    prior_mode = results["settings"]["component_lengthscale_prior_mode"]
    fig, axes = plt.subplots(2, 2, figsize=(9.0 if len(sizes) == 1 else 11.0, 6.6))
    for row, cost in enumerate(COSTS):
        expected = results["expected_component"][cost]
        blocks = [results["by_n"][str(n)][cost] for n in sizes]
        labels = [f"{n}" for n in sizes]
        ax_len, ax_rel = axes[row]
        _box_panel(ax_len, [np.array(b["lengthscales"]) for b in blocks], K, labels, log=True)
        for bound in (low, high):
            ax_len.axhline(bound, color="0.4", ls=":", lw=0.8)
        # Where a fit ends when the data say nothing about ℓ_k: the LogNormal prior's mode.
        ax_len.axhline(prior_mode, color="0.4", ls="--", lw=0.8, label="prior mode")
        if row == 0:
            ax_len.legend(fontsize=7, loc="upper left")
        ax_len.set_ylabel("ℓ_k (eq. 4)")
        ax_len.set_title(f"{cost}: eq. 4 lengthscale of each component", fontsize=9)
        _box_panel(ax_rel, [np.array(b["relevance"]) for b in blocks], K, labels, log=False)
        ax_rel.set_ylim(-0.02, 1.02)
        ax_rel.set_ylabel("relevance (total-effect share)")
        ax_rel.set_title(
            f"{cost}: component relevance (simulator: component {expected + 1})", fontsize=9
        )
    for ax in axes[1]:
        ax.set_xlabel("component" + (" (N below each box)" if len(sizes) > 1 else ""))
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def plot(results: dict[str, Any], out: Path) -> list[Path]:
    """``relevance.png`` (main N) and ``relevance_by_n.png`` (every N); returns the paths."""
    n_exp = len(results["seeds"])
    main_png, sweep_png = out / "relevance.png", out / "relevance_by_n.png"
    _panels(
        results,
        [results["n"]],
        main_png,
        f"gmm-ard GP fitted to N = {results['n']} random policies of the default task, "
        f"{n_exp} experiments (dotted: the bounds of ℓ_k)",
    )
    _panels(
        results,
        results["sweep"],
        sweep_png,
        f"the same against N (nested designs), {n_exp} experiments per N",
    )
    return [main_png, sweep_png]


def report(results: dict[str, Any]) -> str:
    """One line per N, cost and measure: how often it named the simulator's component."""
    lines = []
    n_exp = len(results["seeds"])
    for n in results["sweep"]:
        block = results["by_n"][str(n)]
        for cost in COSTS:
            expected = results["expected_component"][cost]
            counts = block["named_components"][cost]
            cells = ", ".join(
                f"{measure} {counts[measure][expected]}/{n_exp}" for measure in MEASURES
            )
            lines.append(f"N = {n:4d} {cost} (component {expected + 1}): {cells}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="directory for JSON and PNGs")
    parser.add_argument("--quick", action="store_true", help="small sizes (for the tests)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    results = run(QUICK if args.quick else FULL, show_progress=not args.no_progress)
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "relevance.json", results, indent=1, allow_nan=False)
    plot(results, args.out)
    print(report(results))
    took = results["timings"]["total_seconds"]
    print(f"{results['machine']['cpu_model']}, {results['date']}; took {took:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
