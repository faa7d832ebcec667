"""A cold ask in process: the CPU of ``suggest`` on a fitted model, and of one acquisition step.

    python -m benchmarks.cold_ask                          # ppk-smooth, n = 50, 100, 200
    python -m benchmarks.cold_ask --kernels ppk-smooth gmm-ard --repeats 5
    python -m benchmarks.cold_ask --quick                  # n = 12, for the tests
    python -m benchmarks.cold_ask --gpsampler              # and GPSampler's ask, same run

The history is ``benchmarks.latency``'s (its space: K = 4, D = 3, full covariances, learned
weights; its random policies and synthetic cost), so the numbers compare with that
benchmark's server-side CPU per ask without HTTP, storage or the fit. For each kernel and
number of completed trials the GP is fitted once (``fit_study_model``), then:

* ``suggest_s``: CPU seconds (``time.process_time``, one torch thread) of ``suggest`` with
  that model, nothing pending, ``repeats`` times: the raw samples, the L-BFGS-B search and
  the duplicate check, what a cold ask computes after its fit;
* ``pass_ms``: the median CPU of one forward and backward pass of the acquisition function
  (LogEI on ``PreparedGP``) at 4 candidates, what each L-BFGS-B evaluation of the 4 batched
  restarts costs, over ``passes`` passes (and its minimum, the figure least disturbed by a
  loaded machine);
* ``ops``: the aten operations of that pass called from Python or autograd (nested calls
  inside an operation not counted), from ``torch.profiler``.

With ``--gpsampler``, Optuna's GPSampler then asks ``repeats`` times at each level on the
same history (``benchmarks.latency.measure_optuna``: its whole ask, its own GP fit included,
as that benchmark compares it with a server's cold ask, whose fit ran after the last tell),
and the table gains its CPU and the in-process ratio. Over HTTP a cold ask also pays for
the request, the snapshot and the model's rebuild: ``benchmarks.latency`` is the real
comparison.

CPU, not wall time: on a shared machine wall time measures the load as much as the code.
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path
from typing import Any

import torch
import torch.profiler

from benchmarks.latency import HISTORY_SEED, N_INITIAL, benchmark_spec, make_history, measure_optuna
from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json
from gmmbo.client.schema import KernelName
from gmmbo.service.bo.acquisition import CachedPosteriorLogEI
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.suggest import StudyData, fit_study_model, suggest


def top_level_ops(function: Any) -> int:
    """aten operations of one call of ``function`` not nested in another aten operation."""
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        function()
    return sum(
        1
        for e in prof.events()
        if e.name.startswith("aten::")
        and (e.cpu_parent is None or not e.cpu_parent.name.startswith("aten::"))
    )


def history_study(space: PolicySpace, kernel: KernelName, n: int, n_pending: int = 0) -> StudyData:
    """``benchmarks.latency``'s history as a study: its first ``n`` policies completed, the
    next ``n_pending`` pending."""
    history = make_history(space, n + n_pending)
    x = space.encode(history.policies)
    y = torch.tensor(history.values, dtype=DTYPE)
    return StudyData(
        space=space,
        kernel=kernel,
        goal="minimize",
        n_initial=N_INITIAL,
        seed=0,
        completed_x=x[:n],
        completed_y=y[:n],
        pending_x=x[n:],
        n_trials=n + n_pending,
    )


def measure(
    space: PolicySpace, kernel: KernelName, n: int, repeats: int, passes: int
) -> dict[str, Any]:
    data = history_study(space, kernel, n)
    model = fit_study_model(data)
    acquisition = CachedPosteriorLogEI(model.model, best_f=data.completed_y.min(), maximize=False)
    candidates = space.sample(4, seed=5).unsqueeze(-2)

    def one_pass() -> None:
        point = candidates.clone().requires_grad_(True)
        acquisition(point).sum().backward()

    for _ in range(10):
        one_pass()
    pass_seconds = []
    for _ in range(passes):
        start = time.process_time()
        one_pass()
        pass_seconds.append(time.process_time() - start)
    suggest_seconds = []
    for _ in range(repeats):
        start = time.process_time()
        suggest(data, model=model)
        suggest_seconds.append(time.process_time() - start)
    return {
        "kernel": model.kernel,
        "n": n,
        "suggest_s": suggest_seconds,
        "suggest_p50_s": statistics.median(suggest_seconds),
        "pass_ms": 1e3 * statistics.median(pass_seconds),
        "pass_min_ms": 1e3 * min(pass_seconds),
        "ops": top_level_ops(one_pass),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--levels", type=int, nargs="+", default=[50, 100, 200])
    parser.add_argument("--kernels", nargs="+", default=["ppk-smooth"])
    parser.add_argument("--repeats", type=int, default=3, help="suggest calls per level")
    parser.add_argument("--passes", type=int, default=300, help="acquisition passes per level")
    parser.add_argument("--quick", action="store_true", help="n = 12, 1 repeat (for the tests)")
    parser.add_argument(
        "--gpsampler", action="store_true", help="also GPSampler's in-process ask per level"
    )
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)  # as the server runs
    levels, repeats, passes = args.levels, args.repeats, args.passes
    if args.quick:
        levels, repeats, passes = [12], 1, 5
    space = PolicySpace.from_spec(benchmark_spec())
    rows = []
    print("| kernel | trials | suggest CPU s p50 (all) | pass ms p50 (min) | ops per pass |")
    print("|---|---|---|---|---|")
    for kernel in args.kernels:
        for n in levels:
            row = measure(space, kernel, n, repeats, passes)
            rows.append(row)
            every = ", ".join(f"{s:.3f}" for s in row["suggest_s"])
            print(
                f"| {row['kernel']} | {n} | {row['suggest_p50_s']:.3f} ({every}) | "
                f"{row['pass_ms']:.2f} ({row['pass_min_ms']:.2f}) | {row['ops']} |",
                flush=True,
            )
    gpsampler: dict[int, float] = {}
    if args.gpsampler:
        history = make_history(space, max(levels) + repeats, seed=HISTORY_SEED)
        report = measure_optuna(levels, repeats, history, space)
        gpsampler = {r["level"]: r["ask_cpu"]["p50"] for r in report["levels"]}
        print("\n| kernel | trials | suggest CPU s p50 | GPSampler ask CPU s p50 | ratio |")
        print("|---|---|---|---|---|")
        for row in rows:
            optuna_s = gpsampler[row["n"]]
            row["gpsampler_cpu_p50_s"] = optuna_s
            print(
                f"| {row['kernel']} | {row['n']} | {row['suggest_p50_s']:.3f} | {optuna_s:.3f} |"
                f" {row['suggest_p50_s'] / optuna_s:.2f}x |"
            )
    if args.out:
        machine = describe(torch_threads=1, gmmbo_revision=git_revision())
        write_json(args.out, {"rows": rows, "machine_info": machine})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
