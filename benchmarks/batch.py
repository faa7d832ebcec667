"""Several trials from one computation, in process: CPU and what each trial's acquisition got.

    python -m benchmarks.batch                          # gmm-ard, n = 40, 100; q = 8; 4 pending
    python -m benchmarks.batch --kernels ppk-smooth --levels 50 --trials 4 --repeats 3
    python -m benchmarks.batch --quick                  # n = 12, q = 3 (for the tests)

What the service computes when ``q`` asks wait on one study (or one ask wants ``q``
trials, or it prepares the next ``q`` asks): ``bo.batch.suggest_batch`` with
``pooled=False`` (each trial a full single-ask search with the earlier ones pending: the
service before the pool) against the default (one search, the rest greedy picks from its
pool). The history
is ``benchmarks.latency``'s (K = 4, D = 3, full covariances, learned weights; random
policies, synthetic cost), with ``--pending`` of its random policies pending. For each
kernel and number of completed trials the GP is fitted once, then, ``repeats`` times each:

* ``cpu_s``: CPU seconds (``time.process_time``, one torch thread) of the ``q`` trials;
* ``log_ei``: each trial's acquisition value as a single ask would score it after the
  earlier ones (the single-trial acquisition of ``suggest`` with the earlier trials of the
  same method pending; for the believer, log EI on the GP conditioned on them, with
  their believed values counted in the best): the objective the trials in turn maximise,
  trial by trial. The first is the same for both (the same search);
* ``first_equal``: whether the first trials are identical; ``min_distance``: the smallest
  max-norm distance between a trial and any other trial or known point (before session
  10 the believer's best was the observed one, and trials predicted better than it
  clustered: 0.005 apart in the unit cube at n = 40).

CPU, not wall time: on a shared machine wall time measures the load as much as the code.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks.cold_ask import history_study
from benchmarks.latency import benchmark_spec
from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json
from gmmbo.client.schema import KernelName
from gmmbo.service.bo.batch import suggest_batch
from gmmbo.service.bo.model import FittedModel
from gmmbo.service.bo.space import PolicySpace
from gmmbo.service.bo.suggest import (
    AcquisitionSettings,
    StudyData,
    acquisition_for_effort,
    fit_study_model,
    known_points,
    study_acquisition,
)

#: Each method's ``pooled``: in turn (a full search per trial) or from one search's pool.
METHODS = {"in_turn": False, "pool": True}


def greedy_log_ei(
    data: StudyData, model: FittedModel, x: torch.Tensor, settings: AcquisitionSettings
) -> list[float]:
    """Each row of ``x`` (``q x d``) scored by the single-trial acquisition with the rows
    before it pending: ``q`` values."""
    out = []
    for k in range(x.shape[0]):
        step = dataclasses.replace(
            data, pending_x=torch.cat([data.pending_x, x[:k]]), n_trials=data.n_trials + k
        )
        acquisition = study_acquisition(step, model, 1, settings)
        with torch.no_grad():
            out.append(float(acquisition(x[k].reshape(1, 1, -1))))
    return out


def measure(
    space: PolicySpace,
    kernel: KernelName,
    n: int,
    q: int,
    n_pending: int,
    repeats: int,
    settings: AcquisitionSettings,
) -> dict[str, Any]:
    data = history_study(space, kernel, n, n_pending)
    model = fit_study_model(data, settings=settings)
    row: dict[str, Any] = {"kernel": model.kernel, "n": n, "q": q, "pending": n_pending}
    trials: dict[str, torch.Tensor] = {}
    for name, pooled in METHODS.items():
        seconds = []
        for _ in range(repeats):
            start = time.process_time()
            suggestions = suggest_batch(
                data, [1] * q, model=model, settings=settings, pooled=pooled
            )
            seconds.append(time.process_time() - start)
        picked = torch.cat([s.x for s in suggestions])
        trials[name] = picked
        everything = torch.cat([known_points(data), picked])
        distances = torch.cdist(picked, everything, p=float("inf"))
        distances[torch.arange(q), known_points(data).shape[0] + torch.arange(q)] = float("inf")
        row[name] = {
            "cpu_s": seconds,
            "cpu_p50_s": statistics.median(seconds),
            "log_ei": greedy_log_ei(data, model, picked, settings),
            "min_distance": float(distances.min()),
        }
    row["first_equal"] = bool(torch.equal(trials["in_turn"][0], trials["pool"][0]))
    row["speedup"] = row["in_turn"]["cpu_p50_s"] / row["pool"]["cpu_p50_s"]
    return row


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--levels", type=int, nargs="+", default=[40, 100])
    parser.add_argument("--kernels", nargs="+", default=["gmm-ard"])
    parser.add_argument("--trials", type=int, default=8, help="q: trials computed together")
    parser.add_argument("--pending", type=int, default=4, help="trials pending before them")
    parser.add_argument("--repeats", type=int, default=2, help="calls per method and level")
    parser.add_argument("--effort", choices=["default", "fast"], default="default")
    parser.add_argument("--quick", action="store_true", help="n = 12, q = 3 (for the tests)")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the server runs
    levels, q, repeats, effort = args.levels, args.trials, args.repeats, args.effort
    if args.quick:
        levels, q, repeats, effort = [12], 3, 1, "fast"
    settings = acquisition_for_effort(effort)
    machine = describe(torch_threads=1, gmmbo_revision=git_revision())
    space = PolicySpace.from_spec(benchmark_spec())
    rows = []
    print(
        "| kernel | n | q | pending | in turn CPU s | pool CPU s | speed-up | first equal | "
        "log EI in turn (mean of 2..q) | log EI pool (mean of 2..q) | "
        "min distance in turn | min distance pool |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|---:|")
    for kernel in args.kernels:
        for n in levels:
            row = measure(space, kernel, n, q, args.pending, repeats, settings)
            rows.append(row)
            rest = {m: statistics.fmean(row[m]["log_ei"][1:]) for m in METHODS}
            print(
                f"| {row['kernel']} | {n} | {q} | {args.pending} | "
                f"{row['in_turn']['cpu_p50_s']:.2f} | {row['pool']['cpu_p50_s']:.2f} | "
                f"{row['speedup']:.1f}x | {row['first_equal']} | {rest['in_turn']:.2f} | "
                f"{rest['pool']:.2f} | {row['in_turn']['min_distance']:.3f} | "
                f"{row['pool']['min_distance']:.3f} |",
                flush=True,
            )
    if args.out:
        write_json(args.out, {"rows": rows, "effort": effort, "machine_info": machine})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
