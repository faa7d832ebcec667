"""Which kernel predicts a search's next rollouts, and which score picks it (issue 11).

    python -m benchmarks.prequential --search docs/search-suite/search.json --out DIR
    python -m benchmarks.prequential --search FILE --out DIR --tasks T2,T3 --checkpoints 15,30
    python -m benchmarks.prequential --search FILE --out DIR --quick     # the tests

``benchmarks.modelcheck`` scores the kernels on random policies, but ``auto`` chooses on the
data a search collects, which crowd around the incumbent: there a kernel that models the
whole space better need not predict the next rollouts better, and the choice between the
candidates is made by a score computed on those data. This check replays the searches of
``benchmarks.search`` (their policies ``u`` and costs, in the order they were rolled out):
at each checkpoint k it fits every candidate kernel of ``auto``
(``gmmbo.service.bo.selection.candidate_kernels``, by the service's ``fit_model``, fit seed
= the run's seed) on the first k completed rollouts, and scores it three ways:

* ``loo``: the mean closed-form leave-one-out log predictive density on those k (what
  ``auto`` compares by default);
* ``evidence``: the log marginal likelihood plus log priors per observation;
* ``next``: the mean log predictive density of the next ``horizon`` rollouts of the search,
  ``log N(y | m(x), s²(x) + σ²)`` with the GP's posterior mean, variance and noise, in the
  objective's units: a prequential score, how well the model predicts where the search went.

The report says, per task, how often each selection score picked the kernel with the best
``next`` score, and how many nats of ``next`` its pick lost against that best kernel on
average, beside two fixed rules (always ``euclidean``; always ``trajectory`` where the space
declares GMR). The next rollouts were chosen by the run's own model (``auto``'s choice at
the time, or the method's kernel), which favours that kernel a little; runs of several
methods can be replayed (``--methods``) to see how much.

Written to DIR: ``prequential.json`` (one record per run and checkpoint, rewritten after
each, resumed by key: task, method, seed, checkpoint) and ``prequential.md``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import traceback
from collections import Counter
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.console import Console

from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json, write_text
from benchmarks.search import TASK_ALIASES, TASKS, get_space, parse_list, parse_seeds
from gmmbo.service.bo.space import DTYPE, PolicySpace

SCHEMA_VERSION = 1
DEFAULT_CHECKPOINTS = (12, 20, 30, 40, 50)
DEFAULT_HORIZON = 5
#: Selection rules compared: the two scores, and the fixed choices.
RULES = ("loo", "evidence", "euclidean", "trajectory")


def run_points(run: dict[str, Any]) -> tuple[torch.Tensor, torch.Tensor]:
    """The completed rollouts of a search run, in order: ``m x d`` unit-cube points and ``m``
    costs (failed rollouts, without a value, dropped)."""
    rows = [
        (u, float(v))
        for u, v in zip(run["u"], run["values"], strict=True)
        if u is not None and v is not None and math.isfinite(float(v))
    ]
    x = torch.tensor([u for u, _ in rows], dtype=DTYPE)
    y = torch.tensor([v for _, v in rows], dtype=DTYPE)
    return x, y


def kernel_scores(
    space: PolicySpace,
    kernel: str,
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    next_x: torch.Tensor,
    next_y: torch.Tensor,
    seed: int,
) -> dict[str, Any]:
    """One kernel fitted on ``train_x`` (``k x d``), ``train_y`` (``k``): its ``loo``,
    ``evidence`` and ``next`` scores (per observation; higher is better)."""
    from gmmbo.service.bo.model import fit_model
    from gmmbo.service.bo.selection import loo_log_density

    start = time.perf_counter()
    try:
        fitted = fit_model(space, kernel, train_x, train_y.unsqueeze(-1), seed=seed)  # type: ignore[arg-type]
        mean, std = fitted.predict(next_x)
        # The fitted noise in the objective's units (the model's targets are standardised).
        noise = float(fitted.hyperparameters()["noise"])
        variance = std**2 + noise
        density = -0.5 * (math.log(2 * math.pi) + variance.log() + (next_y - mean) ** 2 / variance)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(3)}
    return {
        "loo": float(loo_log_density(fitted.model)),
        "evidence": float(fitted.log_marginal_likelihood),
        "next": float(density.mean()),
        "fit_seconds": round(time.perf_counter() - start, 3),
    }


def check_run(run: dict[str, Any], checkpoint: int, horizon: int) -> dict[str, Any] | None:
    """Every candidate kernel at one checkpoint of one run; ``None`` if the run has fewer
    than ``checkpoint + horizon`` completed rollouts."""
    from gmmbo.service.bo.selection import candidate_kernels

    x, y = run_points(run)
    if x.shape[0] < checkpoint + horizon:
        return None
    space = get_space(run["task"])
    kernels = {
        kernel: kernel_scores(
            space,
            kernel,
            x[:checkpoint],
            y[:checkpoint],
            x[checkpoint : checkpoint + horizon],
            y[checkpoint : checkpoint + horizon],
            int(run["seed"]),
        )
        for kernel in candidate_kernels(space)
    }
    return {
        "task": run["task"],
        "method": run["method"],
        "seed": run["seed"],
        "checkpoint": checkpoint,
        "horizon": horizon,
        "kernels": kernels,
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def record_key(record: dict[str, Any]) -> tuple[str, str, int, int]:
    return (record["task"], record["method"], int(record["seed"]), int(record["checkpoint"]))


def picks(record: dict[str, Any]) -> dict[str, str] | None:
    """Each rule's kernel, and ``best``: the kernel with the highest ``next`` score."""
    ok = {k: v for k, v in record["kernels"].items() if "error" not in v}
    if not ok:
        return None
    out = {"best": max(ok, key=lambda k: ok[k]["next"])}
    for score in ("loo", "evidence"):
        out[score] = max(ok, key=lambda k: ok[k][score])
    for fixed in ("euclidean", "trajectory"):
        if fixed in ok:
            out[fixed] = fixed
    return out


def summarise(records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per task (and ``all``): per rule, the share of checkpoints whose pick was the best
    kernel by ``next``, and the mean ``next`` nats lost against it."""
    cells = [(r, picked) for r in records if (picked := picks(r)) is not None]
    rows: dict[str, dict[str, Any]] = {}
    for task in [*sorted({r["task"] for r, _ in cells}), "all"]:
        chosen = [(r, picked) for r, picked in cells if task in ("all", r["task"])]
        if not chosen:
            continue
        row: dict[str, Any] = {"n_cells": len(chosen), "rules": {}}
        for rule in RULES:
            hits, losses = [], []
            for record, picked in chosen:
                if rule not in picked:
                    continue
                scores = record["kernels"]
                best = scores[picked["best"]]["next"]
                hits.append(picked[rule] == picked["best"])
                losses.append(best - scores[picked[rule]]["next"])
            if hits:
                row["rules"][rule] = {
                    "n": len(hits),
                    "best_share": float(np.mean(hits)),
                    "mean_loss": float(np.mean(losses)),
                    "median_loss": float(np.median(losses)),
                }
        row["best_kernels"] = dict(Counter(picked["best"] for _, picked in chosen))
        rows[task] = row
    return rows


def report(results: dict[str, Any]) -> str:
    stats = summarise(results["records"])
    lines = [
        "## Which kernel predicts a search's next rollouts, and which score picks it",
        "",
        f"Checkpoints {', '.join(map(str, results['settings']['checkpoints']))}, horizon "
        f"{results['settings']['horizon']}; runs of {', '.join(results['settings']['methods'])} "
        "from the search file. *picks best*: the share of checkpoints whose pick has the best "
        "`next` score (mean log predictive density of the next rollouts); *loss*: the mean "
        "(median) `next` nats per rollout that the pick lost against that best kernel.",
        "",
        "| task | cells | "
        + " | ".join(f"{rule}: picks best / loss" for rule in RULES)
        + " | best kernels |",
        "|---|---:|" + "---|" * len(RULES) + "---|",
    ]
    for task, row in stats.items():
        cells = []
        for rule in RULES:
            r = row["rules"].get(rule)
            cells.append(
                "n/a"
                if r is None
                else f"{r['best_share']:.0%} / {r['mean_loss']:.2f} ({r['median_loss']:.2f})"
            )
        best = ", ".join(f"{k} {n}" for k, n in sorted(row["best_kernels"].items()))
        label = f"**{task}**" if task == "all" else task
        lines.append(f"| {label} | {row['n_cells']} | " + " | ".join(cells) + f" | {best} |")
    return "\n".join(lines) + "\n"


def load(path: Path, settings: dict[str, Any], fresh: bool) -> dict[str, Any]:
    if path.exists() and not fresh:
        results: dict[str, Any] = json.loads(path.read_text())
        if results.get("schema_version") == SCHEMA_VERSION and results["settings"] == settings:
            return results
        raise SystemExit(
            f"{path} holds another version or other settings; use --fresh or another --out"
        )
    return {
        "schema_version": SCHEMA_VERSION,
        "settings": settings,
        "records": [],
        "invocations": [],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--search", type=Path, required=True, help="a benchmarks.search JSON")
    parser.add_argument("--out", type=Path, required=True, help="directory for the files")
    parser.add_argument(
        "--tasks",
        type=lambda s: parse_list(s, TASKS, "--tasks", TASK_ALIASES),
        default=None,
        help="e.g. T2,T3; default every task in the search file",
    )
    parser.add_argument("--methods", default="auto", help="comma-separated; default auto")
    parser.add_argument("--seeds", type=parse_seeds, default=None, help="e.g. 0-4")
    parser.add_argument("--checkpoints", default=None, help="e.g. 12,20,30")
    parser.add_argument("--horizon", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="checkpoint 4, horizon 1")
    parser.add_argument("--fresh", action="store_true", help="ignore an existing file")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    console = Console(stderr=True)
    checkpoints = (
        [int(c) for c in args.checkpoints.split(",")]
        if args.checkpoints
        else [4]
        if args.quick
        else list(DEFAULT_CHECKPOINTS)
    )
    horizon = args.horizon or (1 if args.quick else DEFAULT_HORIZON)
    methods = [m for m in args.methods.split(",") if m]
    settings = {"checkpoints": checkpoints, "horizon": horizon, "methods": methods}
    search = json.loads(args.search.read_text())
    runs = [
        r
        for r in search["runs"]
        if r["status"] == "ok"
        and r["method"] in methods
        and (args.tasks is None or r["task"] in args.tasks)
        and (args.seeds is None or r["seed"] in args.seeds)
    ]
    path = args.out / "prequential.json"
    results = load(path, settings, args.fresh)
    results["invocations"].append(
        {
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "argv": list(argv) if argv is not None else sys.argv[1:],
            "search": str(args.search),
            "machine": {**describe(), "gmmbo_revision": git_revision()},
        }
    )
    write_json(path, results)  # the invocation is recorded even if nothing is left to fit
    done = {record_key(r) for r in results["records"]}
    todo = [
        (run, c)
        for c in checkpoints
        for run in runs
        if (run["task"], run["method"], int(run["seed"]), c) not in done
    ]
    console.print(f"{len(todo)} checkpoints to fit ({len(done)} already in {path})")
    start = time.perf_counter()
    for i, (run, checkpoint) in enumerate(todo):
        record = check_run(run, checkpoint, horizon)
        if record is None:
            continue
        results["records"].append(record)
        write_json(path, results)
        picked = picks(record) or {}
        console.print(
            f"[{i + 1}/{len(todo)}] {run['task']} {run['method']} seed {run['seed']} "
            f"k={checkpoint}: best {picked.get('best')}, loo {picked.get('loo')}, evidence "
            f"{picked.get('evidence')}; {time.perf_counter() - start:.0f} s",
            soft_wrap=True,
        )
    body = report(results)
    write_text(args.out / "prequential.md", body)
    print(body, flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
