"""Acquisition effort against quality: what a cheaper search of LogEI gives up.

    python -m benchmarks.acquisition_effort                       # the full grid (~15 min)
    python -m benchmarks.acquisition_effort --settings it20=4,256,20 raw128=4,128,30
    python -m benchmarks.acquisition_effort --quick               # one small history (tests)

A cold ask's CPU is mostly its acquisition search (``suggest.AcquisitionSettings``: restarts,
raw samples, L-BFGS-B iterations). This benchmark measures what cheaper settings cost in
what the search is for, the acquisition value it reaches, on many study histories:

* **Histories.** For each task and number of completed trials ``n`` and seed: a quarter of
  the trials from the study's Sobol design, then each next trial with probability ½ a
  uniform point and otherwise one of the 5 best trials so far perturbed by N(0, 0.08²) in
  the unit cube (clipped): a crude stand-in for a BO history, clustered around its best
  region as those are. Tasks: ``T0-f2``, ``T1`` (diagonal covariances, d = 20) and ``T3``
  (full covariances, learned weights, d = 35) of ``gmmbo.simulator.suite``, and
  ``latency``, ``benchmarks.latency``'s space and synthetic cost (K = 4, D = 3, full, d = 39:
  the space the latency benchmarks ask on; uniform policies, as that benchmark's history).
* **Model.** ``ppk-smooth`` (what ``auto`` chooses on the latency history), fitted once per
  history (``fit_study_model``); every setting searches the same LogEI on it.
* **Per setting:** ``suggest``'s CPU seconds (``time.process_time``, one torch thread) and
  its L-BFGS-B evaluations, the suggestion, and log EI there (``CachedPosteriorLogEI``, the
  same model). A reference setting (16 restarts, 1,024 raw samples, 200 iterations) gives
  each history's near-optimum, so that both the baseline's and a candidate's gaps are known.
* **Reported:** per candidate, the distribution over histories of the loss against the
  baseline ``log EI(baseline) − log EI(candidate)`` (positive: the candidate found less;
  0.1 is 10 % less expected improvement), of both gaps to the reference, and the unit-cube
  max-norm distance between the candidate's and the baseline's suggestions, and the model's
  correlation ``k(x_candidate, x_baseline) / s²`` between them (1: the same policy to the GP).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.latency import benchmark_spec
from benchmarks.latency import make_history as latency_history
from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json
from gmmbo.client.schema import Goal
from gmmbo.service.bo.acquisition import CachedPosteriorLogEI
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import (
    AcquisitionSettings,
    StudyData,
    fit_study_model,
    suggest,
)
from gmmbo.simulator.suite import suite_task

#: The search as it was before this benchmark (session 9): the loss is measured against it.
BASELINE = AcquisitionSettings(
    num_restarts=4, raw_samples=256, max_iterations=30, mc_samples=128, fit_restarts=2
)
#: A search far beyond any setting's effort: each history's near-optimum.
REFERENCE = dataclasses.replace(BASELINE, num_restarts=16, raw_samples=1024, max_iterations=200)
DEFAULT_CANDIDATES = {
    "it20": dataclasses.replace(BASELINE, max_iterations=20),
    "it15": dataclasses.replace(BASELINE, max_iterations=15),
    "raw128": dataclasses.replace(BASELINE, raw_samples=128),
    "raw128-it20": dataclasses.replace(BASELINE, raw_samples=128, max_iterations=20),
    "raw128-it15": dataclasses.replace(BASELINE, raw_samples=128, max_iterations=15),
    "raw64-it20": dataclasses.replace(BASELINE, raw_samples=64, max_iterations=20),
}
TASKS = ("T0-f2", "T1", "T3", "latency")
LEVELS = (20, 50, 100, 200)
#: Of the history's trials after the Sobol design, the share drawn near the best ones.
LOCAL_SHARE = 0.5
LOCAL_SIGMA = 0.08


@dataclass
class History:
    task: str
    space: PolicySpace
    goal: Goal
    x: torch.Tensor
    y: torch.Tensor
    seed: int


def _suite_objective(task: str) -> tuple[PolicySpace, Goal, Callable[[torch.Tensor], list[float]]]:
    suite = suite_task(task)
    space = PolicySpace.from_spec(suite.space())

    def cost(u: torch.Tensor) -> list[float]:
        return [float(suite.evaluate(p)[suite.metric]) for p in space.to_policies(u)]

    return space, suite.goal, cost


def make_history(task: str, n: int, seed: int) -> History:
    """``n`` completed trials of ``task`` (see the module docstring)."""
    if task == "latency":
        space = PolicySpace.from_spec(benchmark_spec())
        past = latency_history(space, n, seed=1000 + seed)
        x = space.encode(past.policies)
        return History(task, space, "minimize", x, torch.tensor(past.values, dtype=DTYPE), seed)
    space, goal, cost = _suite_objective(task)
    sign = 1.0 if goal == "maximize" else -1.0
    rng = np.random.default_rng(seed)
    n_design = max(4, n // 4)
    x = space.sobol(n_design, seed=seed)
    y = cost(x)
    while x.shape[0] < n:
        if rng.random() < LOCAL_SHARE:
            best = np.argsort(-sign * np.asarray(y))[:5]
            centre = x[int(rng.choice(best))]
            step = torch.from_numpy(rng.normal(0.0, LOCAL_SIGMA, space.dim))
            point = (centre + step).clamp(0.0, 1.0).unsqueeze(0)
        else:
            point = torch.from_numpy(rng.random((1, space.dim)))
        x = torch.cat([x, point.to(DTYPE)])
        y += cost(point.to(DTYPE))
    return History(task, space, goal, x, torch.tensor(y, dtype=DTYPE), seed)


def study_of(history: History) -> StudyData:
    n = history.x.shape[0]
    return StudyData(
        space=history.space,
        kernel="ppk-smooth",
        goal=history.goal,
        n_initial=4,
        seed=history.seed,
        completed_x=history.x,
        completed_y=history.y,
        pending_x=history.x[:0],
        n_trials=n,
    )


def _counted_suggest(
    data: StudyData, model: Any, settings: AcquisitionSettings
) -> tuple[torch.Tensor, float, int]:
    """The suggestion, its CPU seconds and the L-BFGS-B evaluations (acquisition calls
    with a gradient) of ``suggest`` with ``settings``."""
    calls = 0
    forward = CachedPosteriorLogEI.forward

    def counting(self: Any, X: torch.Tensor) -> torch.Tensor:
        nonlocal calls
        calls += int(torch.is_grad_enabled())
        return forward(self, X)  # type: ignore[no-any-return]

    CachedPosteriorLogEI.forward = counting  # type: ignore[method-assign]
    try:
        start = time.process_time()
        x = suggest(data, model=model, settings=settings).x
        seconds = time.process_time() - start
    finally:
        CachedPosteriorLogEI.forward = forward  # type: ignore[method-assign]
    return x, seconds, calls


def measure(history: History, settings: dict[str, AcquisitionSettings]) -> dict[str, Any]:
    """Every setting's suggestion on one history, scored under one fitted model."""
    data = study_of(history)
    start = time.process_time()
    model = fit_study_model(data)
    fit_seconds = time.process_time() - start
    acquisition = CachedPosteriorLogEI(
        model.model,
        best_f=(data.sign * data.completed_y).max() * data.sign,
        maximize=history.goal == "maximize",
    )
    prepared = acquisition.prepared
    rows: dict[str, Any] = {}
    points = {}
    for name, setting in settings.items():
        x, seconds, calls = _counted_suggest(data, model, setting)
        with torch.no_grad():
            log_ei = float(acquisition(x.unsqueeze(-2)).reshape(()))
        points[name] = x
        rows[name] = {"cpu_s": seconds, "evaluations": calls, "log_ei": log_ei}
    base = points["baseline"]
    for name, x in points.items():
        with torch.no_grad():
            k = float(prepared.gp.covar_module(x, base).to_dense().reshape(()))
        rows[name]["distance"] = float((x - base).abs().max())
        rows[name]["correlation"] = k / float(prepared.outputscale)
    return {
        "task": history.task,
        "n": int(history.x.shape[0]),
        "seed": history.seed,
        "fit_s": fit_seconds,
        "settings": rows,
    }


def quantiles(values: Sequence[float]) -> str:
    """min / 10 % / 50 % / 90 % / max of ``values``."""
    q = np.quantile(np.asarray(values, dtype=float), [0.0, 0.1, 0.5, 0.9, 1.0])
    return " / ".join(f"{v:.3g}" for v in q)


def summary(results: Sequence[dict[str, Any]], names: Sequence[str]) -> str:
    """A Markdown table per candidate: losses, gaps, distances, CPU and evaluations."""
    lines = [
        f"{len(results)} histories; quantiles min / 10 % / 50 % / 90 % / max over them",
        "",
        "| setting | loss vs baseline (log EI) | share loss > 0.01 / > 0.1 | gap to reference"
        " | distance to baseline | correlation with baseline | CPU s p50 (vs baseline)"
        " | L-BFGS-B evaluations p50 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        loss = [
            r["settings"]["baseline"]["log_ei"] - r["settings"][name]["log_ei"] for r in results
        ]
        gap = [
            r["settings"]["reference"]["log_ei"] - r["settings"][name]["log_ei"] for r in results
        ]
        distance = [r["settings"][name]["distance"] for r in results]
        correlation = [r["settings"][name]["correlation"] for r in results]
        cpu = [r["settings"][name]["cpu_s"] for r in results]
        ratio = [r["settings"][name]["cpu_s"] / r["settings"]["baseline"]["cpu_s"] for r in results]
        evaluations = [r["settings"][name]["evaluations"] for r in results]
        share = f"{np.mean(np.asarray(loss) > 0.01):.0%} / {np.mean(np.asarray(loss) > 0.1):.0%}"
        lines.append(
            f"| {name} | {quantiles(loss)} | {share} | {quantiles(gap)} | "
            f"{quantiles(distance)} | {quantiles(correlation)} | "
            f"{statistics.median(cpu):.3f} ({statistics.median(ratio):.2f}x) | "
            f"{statistics.median(evaluations):.0f} |"
        )
    return "\n".join(lines)


def parse_setting(text: str) -> tuple[str, AcquisitionSettings]:
    """``name=restarts,raw,iterations``."""
    name, _, values = text.partition("=")
    restarts, raw, iterations = (int(v) for v in values.split(","))
    return name, dataclasses.replace(
        BASELINE, num_restarts=restarts, raw_samples=raw, max_iterations=iterations
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--tasks", nargs="+", default=list(TASKS))
    parser.add_argument("--levels", type=int, nargs="+", default=list(LEVELS))
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument(
        "--settings", nargs="+", type=parse_setting, help="name=restarts,raw,iterations"
    )
    parser.add_argument("--quick", action="store_true", help="one history of 12 (tests)")
    parser.add_argument("--out", type=Path, help="write every history's figures as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the server runs
    candidates = dict(args.settings) if args.settings else dict(DEFAULT_CANDIDATES)
    tasks, levels, seeds = args.tasks, args.levels, range(args.seeds)
    reference = REFERENCE
    if args.quick:
        tasks, levels, seeds = ["latency"], [12], range(1)
        reference = AcquisitionSettings(num_restarts=4, raw_samples=64, max_iterations=30)
        candidates = {"it5": AcquisitionSettings(num_restarts=2, raw_samples=32, max_iterations=5)}
    settings = {"baseline": BASELINE, **candidates, "reference": reference}
    results = []
    for task in tasks:
        for n in levels:
            for seed in seeds:
                row = measure(make_history(task, n, seed), settings)
                results.append(row)
                cells = ", ".join(
                    f"{name} {v['log_ei']:.3f} ({v['cpu_s']:.2f} s)"
                    for name, v in row["settings"].items()
                )
                print(f"{task} n={n} seed={seed} fit {row['fit_s']:.1f} s: {cells}", flush=True)
    print()
    print(summary(results, list(candidates)))
    for task in tasks:
        print(f"\n{task}:")
        print(summary([r for r in results if r["task"] == task], list(candidates)))
    if args.out:
        machine = describe(torch_threads=1, gmmbo_revision=git_revision())
        write_json(
            args.out,
            {
                "results": results,
                "settings": {k: dataclasses.asdict(v) for k, v in settings.items()},
                "machine_info": machine,
            },
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
