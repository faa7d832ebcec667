"""The local subset against the exact GP on a search task (issue 13 part 3).

    python -m benchmarks.local_subset --out DIR        # T0-f2, budget 120, subset 40, seeds 0-4
    python -m benchmarks.local_subset --quick --out DIR   # budget 14, subset 10, seed 0 (tests)

Past ``gmmbo.service.bo.subset.MAX_EXACT`` completed trials the service fits and asks its GP
on the trials nearest to the best one and searches the acquisition in their bounding box.
Whether that costs quality is measured where both run: the same search (the suggestion
policy ``gmmbo.service.bo.suggest.suggest`` in-process, its default acquisition effort, one
trial at a time, each fit warm-started from the last as the service does) once with the
exact GP and once with the subset limit lowered to ``--subset``, so that most of the run
(trials ``subset + 1`` to the budget) is past it. The kernel is ``euclidean`` (the subset
does not depend on the kernel, and its fits are cheap enough for a budget of 120 on a loaded
machine). Each run records its best value after every trial and its CPU seconds per step.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from benchmarks.machine_info import describe, git_revision, load_average
from benchmarks.results import write_json
from benchmarks.search import get_space, get_task
from gmmbo.client.schema import KernelName
from gmmbo.service.bo.selection import model_state
from gmmbo.service.bo.space import DTYPE
from gmmbo.service.bo.suggest import FAST_ACQUISITION, AcquisitionSettings, StudyData, suggest

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "local_subset"
TASK = "T0-f2"
KERNEL: KernelName = "euclidean"
N_INITIAL = 8


def run_one(
    seed: int, budget: int, max_exact: int | None, settings: AcquisitionSettings
) -> dict[str, Any]:
    """One search of ``budget`` trials; ``max_exact`` ``None``: the exact GP throughout."""
    task = get_task(TASK)
    space = get_space(TASK)
    sign = 1.0 if task.goal == "maximize" else -1.0
    xs: list[torch.Tensor] = []
    ys: list[float] = []
    best: list[float] = []
    cpu: list[float] = []
    state = None
    for k in range(budget):
        data = StudyData(
            space=space,
            kernel=KERNEL,
            goal=task.goal,
            n_initial=N_INITIAL,
            seed=seed,
            completed_x=torch.stack(xs) if xs else torch.empty(0, space.dim, dtype=DTYPE),
            completed_y=torch.tensor(ys, dtype=DTYPE),
            pending_x=torch.empty(0, space.dim, dtype=DTYPE),
            n_trials=k,
            max_exact=max_exact,
        )
        start = time.process_time()
        suggestion = suggest(data, warm_start=state, settings=settings)
        cpu.append(time.process_time() - start)
        if suggestion.model is not None:
            state = model_state(suggestion.model)
        x = suggestion.x[0]
        value = float(task.evaluate(space.to_policies(x.unsqueeze(0))[0], seed=k)[task.metric])
        xs.append(x)
        ys.append(value)
        best.append(value if not best else (max if sign > 0 else min)(best[-1], value))
    return {"seed": seed, "max_exact": max_exact, "best": best, "cpu_s": cpu}


def summarise(runs: list[dict[str, Any]], budget: int) -> dict[str, Any]:
    """Median (and quartiles) of the best value at a few points of the budget, and the CPU
    seconds per step past the first ``N_INITIAL`` trials."""
    curves = np.asarray([r["best"] for r in runs])
    marks = sorted({budget // 2, (3 * budget) // 4, budget})
    out: dict[str, Any] = {
        f"best_at_{m}": {
            "median": float(np.median(curves[:, m - 1])),
            "q25": float(np.percentile(curves[:, m - 1], 25)),
            "q75": float(np.percentile(curves[:, m - 1], 75)),
        }
        for m in marks
    }
    steps = np.concatenate([np.asarray(r["cpu_s"][N_INITIAL:]) for r in runs])
    out["cpu_per_step_median_s"] = float(np.median(steps)) if steps.size else None
    out["cpu_last_step_median_s"] = float(np.median([r["cpu_s"][-1] for r in runs]))
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="budget 14, subset 10, seed 0")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--budget", type=int, default=120)
    parser.add_argument("--subset", type=int, default=40, help="the lowered subset limit")
    parser.add_argument("--seeds", type=int, default=5, help="seeds 0 .. SEEDS-1")
    parser.add_argument(
        "--effort",
        choices=["default", "fast"],
        default="default",
        help="both arms' acquisition effort (fast: GMMBO_ACQUISITION_EFFORT=fast's)",
    )
    args = parser.parse_args(argv)
    budget, subset, seeds = (14, 10, 1) if args.quick else (args.budget, args.subset, args.seeds)
    if not N_INITIAL < subset < budget:
        parser.error(f"need {N_INITIAL} < --subset < --budget")
    fast = args.quick or args.effort == "fast"
    settings = FAST_ACQUISITION if fast else AcquisitionSettings()
    torch.set_num_threads(1)
    started = time.time()
    report: dict[str, Any] = {
        "machine": describe(gmmbo_revision=git_revision()),
        "config": {
            "task": TASK,
            "kernel": KERNEL,
            "budget": budget,
            "subset": subset,
            "seeds": list(range(seeds)),
            "n_initial": N_INITIAL,
            "effort": "fast" if fast else "default",
        },
        "runs": {"exact": [], "subset": []},
    }
    for seed in range(seeds):
        for arm, limit in (("exact", None), ("subset", subset)):
            run = run_one(seed, budget, limit, settings)
            report["runs"][arm].append(run)
            print(
                f"seed {seed} {arm:<6} best {run['best'][-1]:.5f}  "
                f"last step {run['cpu_s'][-1]:.2f} s CPU",
                file=sys.stderr,
                flush=True,
            )
    report["summary"] = {arm: summarise(runs, budget) for arm, runs in report["runs"].items()}
    report["machine"]["load_average_at_end"] = load_average()
    report["duration_s"] = time.time() - started
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "local_subset.json", report)
    for arm, summary in report["summary"].items():
        marks = ", ".join(
            f"{key[8:]}: {v['median']:.5f} ({v['q25']:.5f}-{v['q75']:.5f})"
            for key, v in summary.items()
            if key.startswith("best_at_")
        )
        cpu = summary["cpu_per_step_median_s"]
        print(f"{arm:<6} median best after {marks}; CPU per step {cpu}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
