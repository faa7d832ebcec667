"""Model check: how well each kernel's GP predicts each suite task, and what ``auto`` picks.

    python -m benchmarks.modelcheck --out DIR            # every task, n = 10/20/40, seeds 0-2
    python -m benchmarks.modelcheck --out DIR --quick    # one task, n = 6/10, seed 0 (tests)
    python -m benchmarks.modelcheck --out DIR --tasks T1,T3 --seeds 0-1

For every task of ``gmmbo.simulator.suite`` and every kernel of the service
(``trajectory`` where the space declares ``gmr``, ``euclidean``, ``ppk-smooth``, ``gmm-ard``,
``gmm``: what
``gmmbo.service.bo.model.KERNEL_NAMES`` lists), the GP is fitted by the service's own
``gmmbo.service.bo.model.fit_model`` (its priors, restarts and screening; fit seed = the seed) on
n random policies of the task's space (uniform points of the service's unit cube, n = 10, 20
and 40, nested: the first n of one draw per seed) and scored on 300 other random policies:
the held-out R² of its posterior mean, 1 − Σ(m − y)² / Σ(y − ȳ)², and the Spearman rank
correlation. Medians over seeds 0, 1, 2. Every policy is evaluated deterministically with
``task.evaluate(policy, seed=0)``; a failed evaluation (the physics diverged) is dropped and
counted.

``auto`` is what the service does for a study with ``kernel: "auto"``:
``gmmbo.service.bo.selection.fit_gp(space, "auto", ...)`` on the same data and seed. It fits its
candidates and scores each by the closed-form leave-one-out log predictive density
(``loo``) and by the log evidence (marginal likelihood plus log priors per observation,
``evidence``); the check records the kernel it chose under its default criterion, the R² of
the model it returned, and which candidate each criterion would pick. The decision table then
says, per task and n, whether each criterion's pick was the candidate with the best held-out
R² (and how much R² a wrong pick lost): this decides which score ``auto`` should use by
default. Below the service's ``min_observations`` auto does not compare (it uses
``euclidean``); those cells do not count for either criterion.

A kernel the service cannot fit yet (not in ``KERNEL_NAMES``), or ``auto`` without
``gmmbo.service.bo.selection``, is skipped with a note in the outputs, and computed by a later
invocation.

Written to DIR: ``modelcheck.json`` (settings, machine, the evaluated objective values per
task and seed, and one record per (task, seed, n) with every kernel's scores, fit seconds and
auto's choice), rewritten after each record; ``modelcheck.md`` (the R² table and the decision
table); ``modelcheck.png`` (R² against n, one panel per task). Resume: records already in the
file with the same settings are kept (a record missing a kernel that is now supported is
redone); ``--fresh`` starts again. On a default-task (T0) space it also measures how far the
normalised PPK distance moves when only some coordinates are redrawn (which coordinates the
density geometry weighs).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import math
import sys
import time
import traceback
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

from benchmarks.results import write_json, write_text
from benchmarks.search import (
    TASK_ALIASES,
    TASKS,
    get_space,
    get_task,
    locked,
    machine,
    parse_list,
    parse_seeds,
    strict_json,
)
from gmmbo.service.bo.space import DTYPE, PolicySpace

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "modelcheck"
SCHEMA_VERSION = 1

#: Every kernel the check knows of, in the order of the tables.
KERNELS: tuple[str, ...] = ("trajectory", "euclidean", "ppk-smooth", "gmm-ard", "gmm")
Criterion = Literal["loo", "evidence"]
CRITERIA: tuple[Criterion, ...] = ("loo", "evidence")
COLOURS = {
    "trajectory": "#27ae60",
    "euclidean": "#8e44ad",
    "ppk-smooth": "#d4ac0d",
    "gmm-ard": "#c0392b",
    "gmm": "#e67e22",
    "auto": "#000000",
}
FULL_TRAIN = (10, 20, 40)
FULL_TEST = 300
FULL_SEEDS = (0, 1, 2)
QUICK_TASKS = ("T1",)
QUICK_TRAIN = (6, 10)
QUICK_TEST = 40
QUICK_SEEDS = (0,)
#: Policies drawn beyond those needed, so that a few failed evaluations do not matter.
SPARE = 16
#: The seed of a task's random policies is this plus the seed.
DATA_SEED = 10_000


@dataclass(frozen=True)
class CheckSettings:
    """What every record of a model-check file shares."""

    train_sizes: tuple[int, ...] = FULL_TRAIN
    n_test: int = FULL_TEST
    evaluation_seed: int = 0

    @classmethod
    def quick(cls) -> CheckSettings:
        return cls(train_sizes=QUICK_TRAIN, n_test=QUICK_TEST)

    def as_json(self) -> dict[str, Any]:
        out = asdict(self)
        out["train_sizes"] = list(self.train_sizes)
        return out


# --------------------------------------------------------------------------------------------
# What the service offers (it may be ahead of or behind this file)
# --------------------------------------------------------------------------------------------


def supported_kernels() -> tuple[str, ...]:
    from gmmbo.service.bo import model

    return tuple(getattr(model, "KERNEL_NAMES", ()))


def auto_available() -> bool:
    return importlib.util.find_spec("gmmbo.service.bo.selection") is not None


def kernel_plan(space: PolicySpace) -> tuple[list[str], dict[str, str]]:
    """The kernels to fit on ``space`` and, for the others, why not."""
    names = supported_kernels()
    todo: list[str] = []
    skipped: dict[str, str] = {}
    for kernel in KERNELS:
        if kernel == "trajectory" and space.gmr is None:
            skipped[kernel] = "the space declares no gmr"
        elif kernel not in names:
            skipped[kernel] = (
                f"not in gmmbo.service.bo.model.KERNEL_NAMES ({', '.join(names) or 'none'}): "
                "this service cannot fit it yet"
            )
        else:
            todo.append(kernel)
    if not auto_available():
        skipped["auto"] = "gmmbo.service.bo.selection (kernel 'auto') is not in this service yet"
    return todo, skipped


# --------------------------------------------------------------------------------------------
# Data and scores
# --------------------------------------------------------------------------------------------


def draw_points(space: PolicySpace, seed: int, settings: CheckSettings) -> torch.Tensor:
    n = max(settings.train_sizes) + settings.n_test + SPARE
    return space.sample(n, seed=DATA_SEED + seed)


def evaluate_data(task_name: str, seed: int, settings: CheckSettings) -> dict[str, Any]:
    """The objective at every drawn policy (``None`` where the evaluation failed)."""
    task = get_task(task_name)
    space = get_space(task_name)
    x = draw_points(space, seed, settings)
    values: list[float | None] = []
    errors: list[str] = []
    start = time.perf_counter()
    for policy in space.to_policies(x):
        try:
            value = float(task.evaluate(policy, seed=settings.evaluation_seed)[task.metric])
            if not math.isfinite(value):
                raise ValueError(f"{task.metric} = {value}")
        except Exception as exc:
            values.append(None)
            errors.append(f"{type(exc).__name__}: {exc}")
            continue
        values.append(value)
    return {
        "values": values,
        "failed": len(errors),
        "errors": errors[:5],
        "evaluate_seconds": round(time.perf_counter() - start, 2),
    }


def split(
    space: PolicySpace, seed: int, data: dict[str, Any], settings: CheckSettings
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Training pool (the first max(n) valid points) and test set (the next n_test)."""
    x = draw_points(space, seed, settings)
    valid = [i for i, v in enumerate(data["values"]) if v is not None]
    pool = max(settings.train_sizes)
    if len(valid) < pool + settings.n_test:
        raise RuntimeError(
            f"only {len(valid)} of {len(data['values'])} evaluations succeeded; need "
            f"{pool + settings.n_test}"
        )
    y = torch.tensor([data["values"][i] for i in valid], dtype=DTYPE)
    xv = x[valid]
    return (
        xv[:pool],
        y[:pool],
        xv[pool : pool + settings.n_test],
        y[pool : pool + settings.n_test],
    )


def scores(mean: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    from scipy.stats import spearmanr

    residual = float(((mean - truth) ** 2).sum())
    total = float(((truth - truth.mean()) ** 2).sum())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a constant prediction has no rank correlation
        rho = float(spearmanr(mean.numpy(), truth.numpy()).statistic)
    return {"r2": 1.0 - residual / total if total > 0 else math.nan, "spearman": rho}


def fit_kernel(
    space: PolicySpace,
    kernel: str,
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    test_x: torch.Tensor,
    test_y: torch.Tensor,
    seed: int,
) -> dict[str, Any]:
    """One kernel's fit by the service's ``fit_model`` and its scores."""
    from gmmbo.service.bo.model import fit_model

    start = time.perf_counter()
    try:
        fitted = fit_model(space, kernel, train_x, train_y.unsqueeze(-1), seed=seed)  # type: ignore[arg-type]
        mean, _ = fitted.predict(test_x)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(3)}
    out: dict[str, Any] = {
        **scores(mean, test_y),
        "log_evidence": float(fitted.log_marginal_likelihood),
        "fit_seconds": round(time.perf_counter() - start, 3),
    }
    with contextlib.suppress(Exception):
        from gmmbo.service.bo.selection import loo_log_density

        out["loo_log_density"] = float(loo_log_density(fitted.model))
    return out


def fit_auto(
    space: PolicySpace,
    train_x: torch.Tensor,
    train_y: torch.Tensor,
    test_x: torch.Tensor,
    test_y: torch.Tensor,
    seed: int,
) -> dict[str, Any]:
    """What a study with ``kernel: "auto"`` fits on these data, and what each criterion picks."""
    from gmmbo.service.bo.selection import fit_gp

    start = time.perf_counter()
    try:
        fitted = fit_gp(space, "auto", train_x, train_y.unsqueeze(-1), seed=seed)
        mean, _ = fitted.predict(test_x)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc(3)}
    selection = fitted.selection
    candidates = []
    picks: dict[str, str | None] = dict.fromkeys(CRITERIA)
    criterion = None
    if selection is not None:
        criterion = selection.criterion
        for c in selection.candidates:
            candidates.append(
                {
                    "kernel": c.kernel,
                    "n_observations": c.n_observations,
                    "loo_log_density": c.loo_log_density,
                    "log_evidence": c.log_evidence,
                }
            )
        compared = len(selection.candidates) > 1
        for name in CRITERIA:
            if compared:
                picks[name] = max(selection.candidates, key=lambda c: c.score(name)).kernel
            else:  # below min_observations: a default, not a choice
                picks[name] = selection.chosen
    return {
        **scores(mean, test_y),
        "chosen": fitted.kernel,
        "criterion": criterion,
        "compared": len(candidates) > 1,
        "candidates": candidates,
        "picks": picks,
        "fit_seconds": round(time.perf_counter() - start, 3),
    }


def check_cell(
    task_name: str, seed: int, n: int, data: dict[str, Any], settings: CheckSettings
) -> dict[str, Any]:
    """Every kernel (and auto) on the first ``n`` training policies of (task, seed)."""
    space = get_space(task_name)
    pool_x, pool_y, test_x, test_y = split(space, seed, data, settings)
    train_x, train_y = pool_x[:n], pool_y[:n]
    kernels, skipped = kernel_plan(space)
    record: dict[str, Any] = {
        "task": task_name,
        "seed": seed,
        "n_train": n,
        "kernels": {},
        "skipped": skipped,
    }
    for kernel in kernels:
        record["kernels"][kernel] = fit_kernel(
            space, kernel, train_x, train_y, test_x, test_y, seed
        )
    if "auto" not in skipped:
        record["auto"] = fit_auto(space, train_x, train_y, test_x, test_y, seed)
    record["finished_at"] = datetime.now(UTC).isoformat(timespec="seconds")
    return record


def cell_key(record: dict[str, Any]) -> tuple[str, int, int]:
    return (record["task"], int(record["seed"]), int(record["n_train"]))


def cell_complete(record: dict[str, Any]) -> bool:
    """Whether a stored record has every kernel the service supports now, without errors."""
    space = get_space(record["task"])
    kernels, skipped = kernel_plan(space)
    for kernel in kernels:
        row = record["kernels"].get(kernel)
        if row is None or "error" in row:
            return False
    auto = record.get("auto")
    return "auto" in skipped or (auto is not None and "error" not in auto)


# --------------------------------------------------------------------------------------------
# The results file
# --------------------------------------------------------------------------------------------


def new_file(settings: CheckSettings) -> dict[str, Any]:
    return {
        "schema_version": SCHEMA_VERSION,
        "settings": settings.as_json(),
        "data": {},
        "records": [],
        "invocations": [],
    }


def load_file(path: Path, settings: CheckSettings, fresh: bool) -> dict[str, Any]:
    if not path.exists() or fresh:
        return new_file(settings)
    results: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    if results.get("schema_version") != SCHEMA_VERSION or results.get("settings") != (
        settings.as_json()
    ):
        raise SystemExit(
            f"{path} holds records with settings {results.get('settings')}, not "
            f"{settings.as_json()}: use another --out or --fresh"
        )
    return results


def save_file(
    path: Path, results: dict[str, Any], mine: set[tuple[str, int, int]] | None = None
) -> None:
    """Merge ``results`` into the file and write it atomically; call under :func:`locked`.

    Records and data of the file that this invocation did not produce (``mine``: their keys)
    are kept, so that invocations on different tasks can share DIR; ``results`` is updated in
    place to the merged content.
    """
    mine = mine or set()
    if path.exists():
        with contextlib.suppress(json.JSONDecodeError, OSError):
            on_disk = json.loads(path.read_text(encoding="utf-8"))
            if (
                on_disk.get("schema_version") == SCHEMA_VERSION
                and on_disk.get("settings") == results["settings"]
            ):
                records = {cell_key(r): r for r in on_disk.get("records", [])}
                for record in results["records"]:
                    if cell_key(record) in mine or cell_key(record) not in records:
                        records[cell_key(record)] = record
                results["records"] = list(records.values())
                results["data"] = {**on_disk.get("data", {}), **results["data"]}
                started = {i.get("started") for i in results["invocations"]}
                results["invocations"] = [
                    *(i for i in on_disk.get("invocations", []) if i.get("started") not in started),
                    *results["invocations"],
                ]
                for key in ("distance_moves",):
                    if key in on_disk and key not in results:
                        results[key] = on_disk[key]
    results["records"].sort(
        key=lambda r: (
            TASKS.index(r["task"]) if r["task"] in TASKS else 99,
            r["seed"],
            r["n_train"],
        )
    )
    write_json(path, strict_json(results), indent=1)


# --------------------------------------------------------------------------------------------
# Running
# --------------------------------------------------------------------------------------------


def run_all(
    out: Path,
    settings: CheckSettings,
    tasks: Sequence[str],
    seeds: Sequence[int],
    fresh: bool,
    console: Console,
) -> dict[str, Any]:
    path = out / "modelcheck.json"
    with locked(path):
        results = load_file(path, settings, fresh)
    done = {cell_key(r) for r in results["records"] if cell_complete(r)}
    todo = [
        (t, s, n)
        for t in tasks
        for s in seeds
        for n in settings.train_sizes
        if (t, s, n) not in done
    ]
    kept = len(tasks) * len(seeds) * len(settings.train_sizes) - len(todo)
    if kept:
        console.print(f"{kept} records already in {path}: kept", soft_wrap=True)
    results["invocations"].append(
        {
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "argv": sys.argv[1:],
            "machine": machine(),
        }
    )
    invocation = results["invocations"][-1]
    mine: set[tuple[str, int, int]] = set()
    if fresh:
        with locked(path):
            path.unlink(missing_ok=True)
    start = time.perf_counter()
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with locked(path):
        save_file(path, results)
    with Progress(*columns, console=console) as bar:
        bar_id = bar.add_task("model check", total=len(todo))
        for i, (task_name, seed, n) in enumerate(todo):
            data_key = f"{task_name}/{seed}"
            if data_key not in results["data"]:
                bar.update(bar_id, description=f"{task_name} seed {seed}: evaluating")
                results["data"][data_key] = evaluate_data(task_name, seed, settings)
            bar.update(bar_id, description=f"{task_name} seed {seed} n = {n}: fitting")
            try:
                record = check_cell(task_name, seed, n, results["data"][data_key], settings)
            except Exception as exc:  # the task's data are unusable: say so, go on
                record = {
                    "task": task_name,
                    "seed": seed,
                    "n_train": n,
                    "kernels": {},
                    "skipped": {},
                    "error": f"{type(exc).__name__}: {exc}",
                }
            results["records"] = [r for r in results["records"] if cell_key(r) != cell_key(record)]
            results["records"].append(record)
            mine.add(cell_key(record))
            invocation["seconds"] = round(time.perf_counter() - start, 1)
            with locked(path):
                save_file(path, results, mine)
            bar.advance(bar_id)
            bar.console.print(
                f"[{i + 1}/{len(todo)}] {task_name} seed {seed} n = {n}: {cell_line(record)}",
                soft_wrap=True,
            )
    return results


def cell_line(record: dict[str, Any]) -> str:
    if "error" in record:
        return f"[red]FAILED[/red] {record['error']}"
    parts = [
        f"{k} {_r2(v)}" + (f" ({v['fit_seconds']:.1f} s)" if "fit_seconds" in v else "")
        for k, v in record["kernels"].items()
    ]
    auto = record.get("auto")
    if auto is not None and "error" not in auto:
        parts.append(f"auto → {auto['chosen']} {_r2(auto)}")
    elif auto is not None:
        parts.append(f"auto [red]failed[/red]: {auto['error']}")
    return ", ".join(parts)


def _r2(row: dict[str, Any]) -> str:
    if "error" in row:
        return "[red]failed[/red]"
    return f"R² {row['r2']:.2f}" if math.isfinite(row.get("r2", math.nan)) else "R² —"


# --------------------------------------------------------------------------------------------
# Summary, tables and plot
# --------------------------------------------------------------------------------------------


def _median(values: Sequence[float]) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return float(np.median(finite)) if finite else math.nan


def decisions(record: dict[str, Any]) -> dict[str, Any] | None:
    """For one record: the best-R² candidate of auto and, per criterion, its pick, whether
    that was the best and the R² it lost. ``None`` if auto did not compare (or did not run)."""
    auto = record.get("auto")
    if auto is None or "error" in auto or not auto.get("compared"):
        return None
    r2 = {
        c["kernel"]: record["kernels"].get(c["kernel"], {}).get("r2", math.nan)
        for c in auto["candidates"]
    }
    r2 = {k: v for k, v in r2.items() if v is not None and math.isfinite(v)}
    if not r2:
        return None
    best = max(r2, key=lambda k: r2[k])
    out: dict[str, Any] = {"best": best, "best_r2": r2[best]}
    everything = {
        k: v["r2"]
        for k, v in record["kernels"].items()
        if "r2" in v and v["r2"] is not None and math.isfinite(v["r2"])
    }
    out["best_overall"] = max(everything, key=lambda k: everything[k]) if everything else None
    for name in CRITERIA:
        pick = auto["picks"].get(name)
        lost = r2[best] - r2.get(pick, math.nan) if pick is not None else math.nan
        out[name] = {"pick": pick, "is_best": pick == best, "r2_lost": lost}
    return out


def summarise(results: dict[str, Any]) -> dict[str, Any]:
    """Medians per (task, n, kernel), auto's choices, and the criterion verdict."""
    records = [r for r in results["records"] if "error" not in r]
    tasks = [t for t in TASKS if any(r["task"] == t for r in records)]
    sizes = sorted({int(r["n_train"]) for r in records})
    table: dict[str, Any] = {}
    cases = dict.fromkeys(CRITERIA, 0)
    hits = dict.fromkeys(CRITERIA, 0)
    losses: dict[str, list[float]] = {name: [] for name in CRITERIA}
    for task in tasks:
        table[task] = {}
        for n in sizes:
            cell = [r for r in records if r["task"] == task and r["n_train"] == n]
            if not cell:
                continue
            row: dict[str, Any] = {"n_seeds": len(cell), "kernels": {}, "skipped": {}}
            for kernel in KERNELS:
                values = [r["kernels"][kernel] for r in cell if kernel in r["kernels"]]
                ok = [v for v in values if "error" not in v]
                if ok:
                    row["kernels"][kernel] = {
                        "r2_median": _median([v["r2"] for v in ok]),
                        "spearman_median": _median([v["spearman"] for v in ok]),
                        "fit_seconds_median": _median([v["fit_seconds"] for v in ok]),
                        "n": len(ok),
                        "n_failed": len(values) - len(ok),
                    }
                reasons = {r["skipped"][kernel] for r in cell if kernel in r.get("skipped", {})}
                if reasons:
                    row["skipped"][kernel] = sorted(reasons)
            autos = [r["auto"] for r in cell if "auto" in r and "error" not in r["auto"]]
            if autos:
                chosen: dict[str, int] = {}
                for a in autos:
                    chosen[a["chosen"]] = chosen.get(a["chosen"], 0) + 1
                row["auto"] = {
                    "r2_median": _median([a["r2"] for a in autos]),
                    "chosen": chosen,
                    "criterion": sorted({str(a["criterion"]) for a in autos}),
                    "compared": sum(bool(a["compared"]) for a in autos),
                    "fit_seconds_median": _median([a["fit_seconds"] for a in autos]),
                }
            reasons = {r["skipped"]["auto"] for r in cell if "auto" in r.get("skipped", {})}
            if reasons:
                row["skipped"]["auto"] = sorted(reasons)
            made = [d for d in (decisions(r) for r in cell) if d is not None]
            row["decisions"] = made
            for d in made:
                for name in CRITERIA:
                    cases[name] += 1
                    hits[name] += int(d[name]["is_best"])
                    losses[name].append(d[name]["r2_lost"])
            table[task][n] = row
    verdict = None
    summary_totals: dict[str, dict[str, Any]] = {}
    for name in CRITERIA:
        lost = [v for v in losses[name] if math.isfinite(v)]
        summary_totals[name] = {
            "cases": cases[name],
            "best": hits[name],
            "r2_lost_mean": float(np.mean(lost)) if lost else math.nan,
            "r2_lost_median": float(np.median(lost)) if lost else math.nan,
        }
    if all(summary_totals[c]["cases"] for c in CRITERIA):
        loo, evidence = summary_totals["loo"], summary_totals["evidence"]
        if loo["best"] != evidence["best"]:
            verdict = "loo" if loo["best"] > evidence["best"] else "evidence"
        elif loo["r2_lost_mean"] != evidence["r2_lost_mean"]:
            verdict = "loo" if loo["r2_lost_mean"] < evidence["r2_lost_mean"] else "evidence"
        else:
            verdict = "tie"
    return {"table": table, "totals": summary_totals, "verdict": verdict}


def _fmt(value: float, digits: int = 2) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.{digits}f}"


def _counts(counts: dict[str, int]) -> str:
    return ", ".join(f"{k} ×{v}" for k, v in sorted(counts.items(), key=lambda kv: -kv[1]))


def markdown(results: dict[str, Any], stats: dict[str, Any]) -> str:
    settings = results["settings"]
    table = stats["table"]
    lines = [
        f"## Held-out R² (median over seeds; {settings['n_test']} random test policies)",
        "",
        "| task | n | seeds | " + " | ".join(KERNELS) + " | auto: R² (kernels chosen) |",
        "|---|---:|---:|" + "---:|" * len(KERNELS) + "---|",
    ]
    notes: set[str] = set()
    for task, by_n in table.items():
        for n, row in by_n.items():
            cells = []
            for kernel in KERNELS:
                if kernel in row["kernels"]:
                    k = row["kernels"][kernel]
                    text = _fmt(k["r2_median"])
                    if k["n_failed"]:
                        text += f" ({k['n_failed']} failed)"
                    cells.append(text)
                elif kernel in row["skipped"]:
                    cells.append("skipped")
                    notes.update(f"{kernel}: {why}" for why in row["skipped"][kernel])
                else:
                    cells.append("—")
            if "auto" in row:
                a = row["auto"]
                auto_text = f"{_fmt(a['r2_median'])} ({_counts(a['chosen'])})"
            elif "auto" in row["skipped"]:
                auto_text = "skipped"
                notes.update(f"auto: {why}" for why in row["skipped"]["auto"])
            else:
                auto_text = "—"
            lines.append(
                f"| {task} | {n} | {row['n_seeds']} | " + " | ".join(cells) + f" | {auto_text} |"
            )
    lines += [
        "",
        "## Which score should auto choose by? (loo against evidence)",
        "",
        "Per task and n: the candidate of auto with the best held-out R² on each seed, the "
        "kernel each criterion picks, and how often that pick was the best (with the mean R² "
        "a wrong pick lost).",
        "",
        "| task | n | best R² candidate (per seed) | loo picks | evidence picks "
        "| loo = best | evidence = best |",
        "|---|---:|---|---|---|:---:|:---:|",
    ]
    for task, by_n in table.items():
        for n, row in by_n.items():
            made = row["decisions"]
            if not made:
                reason = "auto did not compare (below min_observations)" if "auto" in row else ""
                lines.append(f"| {task} | {n} | {reason or '—'} | — | — | — | — |")
                continue
            best = ", ".join(d["best"] for d in made)
            picks = {name: ", ".join(str(d[name]["pick"]) for d in made) for name in CRITERIA}
            hits = {
                name: f"{sum(d[name]['is_best'] for d in made)}/{len(made)}" for name in CRITERIA
            }
            lines.append(
                f"| {task} | {n} | {best} | {picks['loo']} | {picks['evidence']} | "
                f"{hits['loo']} | {hits['evidence']} |"
            )
    totals = stats["totals"]
    lines.append(
        "| **all** | | | | | "
        + " | ".join(
            f"**{totals[c]['best']}/{totals[c]['cases']}** (R² lost "
            f"{_fmt(totals[c]['r2_lost_mean'], 3)})"
            for c in CRITERIA
        )
        + " |"
    )
    verdict = stats["verdict"]
    current = sorted(
        {
            c
            for by_n in table.values()
            for row in by_n.values()
            for c in row.get("auto", {}).get("criterion", [])
        }
    )
    lines += [""]
    if verdict in CRITERIA:
        other = next(c for c in CRITERIA if c != verdict)
        lines.append(
            f"**Verdict: auto should choose by `{verdict}` by default**: its pick was the "
            f"best-R² candidate in {totals[verdict]['best']} of {totals[verdict]['cases']} "
            f"comparisons, against {totals[other]['best']} for `{other}` (the service's "
            f"criterion in this run: {', '.join(current) or 'unknown'})."
        )
    elif verdict == "tie":
        lines.append("**Verdict: a tie** between loo and evidence on these data.")
    else:
        lines.append("**Verdict: none yet** (no record where auto compared its candidates).")
    if notes:
        lines += ["", "Skipped:", *(f"- {note}" for note in sorted(notes))]
    failed = [r for r in results["records"] if "error" in r]
    if failed:
        lines += ["", "Failed records:"]
        lines += [
            f"- {r['task']} seed {r['seed']} n = {r['n_train']}: {r['error']}" for r in failed
        ]
    dropped = {k: v["failed"] for k, v in results["data"].items() if v["failed"]}
    if dropped:
        lines += [
            "",
            "Failed evaluations (dropped): " + ", ".join(f"{k}: {v}" for k, v in dropped.items()),
        ]
    if "distance_moves" in results:
        lines += [
            "",
            "## PPK distance on the default task's space (T0)",
            "",
            "| coordinates redrawn | PPK d² median | p90 |",
            "|---|---:|---:|",
            *(
                f"| {label} | {v['median']:.3f} | {v['p90']:.3f} |"
                for label, v in results["distance_moves"].items()
            ),
        ]
    return "\n".join(lines) + "\n"


def plot(results: dict[str, Any], stats: dict[str, Any], path: Path) -> None:
    """R² against n, one panel per task: each kernel's median (band: min–max over seeds) and
    auto's (black)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter

    records = [r for r in results["records"] if "error" not in r]
    tasks = list(stats["table"])
    columns = min(4, max(len(tasks), 1))
    rows = math.ceil(max(len(tasks), 1) / columns)
    fig = Figure(figsize=(4.2 * columns, 3.4 * rows + 0.5), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, columns, squeeze=False).reshape(-1)
    for ax in axes[len(tasks) :]:
        ax.set_axis_off()
    handles: dict[str, Any] = {}
    for ax, task in zip(axes, tasks, strict=False):
        sizes = sorted(stats["table"][task])
        for name in (*KERNELS, "auto"):
            meds, lows, highs, xs = [], [], [], []
            for n in sizes:
                cell = [r for r in records if r["task"] == task and r["n_train"] == n]
                if name == "auto":
                    values = [r["auto"]["r2"] for r in cell if "r2" in r.get("auto", {})]
                else:
                    values = [
                        r["kernels"][name]["r2"] for r in cell if "r2" in r["kernels"].get(name, {})
                    ]
                values = [v for v in values if v is not None and math.isfinite(v)]
                if values:
                    xs.append(n)
                    meds.append(float(np.median(values)))
                    lows.append(min(values))
                    highs.append(max(values))
            if not xs:
                continue
            (line,) = ax.plot(
                xs,
                meds,
                marker="o",
                ms=3.5,
                color=COLOURS[name],
                lw=2.2 if name == "auto" else 1.4,
                ls="--" if name == "auto" else "-",
                label=name,
            )
            handles[name] = line
            ax.fill_between(xs, lows, highs, color=COLOURS[name], alpha=0.08, lw=0)
        ax.set_ylim(-0.5, 1.0)
        ax.axhline(0.0, color="gray", lw=0.8)
        ax.set_xscale("log")
        ax.set_xticks(sizes, [str(n) for n in sizes])
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("training policies n")
        ax.set_ylabel("held-out R² (clipped at −0.5)", fontsize=8)
        ax.set_title(task, fontsize=10)
        ax.grid(True, alpha=0.25)
    if handles:
        fig.legend(
            list(handles.values()),
            list(handles),
            loc="outside lower center",
            ncol=max(2, min(len(handles), int(4.2 * columns / 1.3))),
            fontsize=8,
        )
    fig.suptitle("held-out R² of the GP posterior mean, fitted on n random policies", fontsize=10)
    fig.savefig(path)


def distance_moves(space: PolicySpace, n: int, seed: int) -> dict[str, dict[str, float]]:
    """How far the (normalised, squared) PPK distance of eq. 2 moves when only some
    coordinates of a random policy of the default task's space are redrawn: median and 90th
    percentile over ``n`` policies. The x/y standard deviations do not change a
    deterministic rollout at all."""
    from gmmbo.service.bo.kernels.ppk import squared_ppk_distance

    names = space.coordinate_names()
    xy_stds = [i for i, name in enumerate(names) if name.startswith("stds") and name[-3:] != "[0]"]
    groups = {
        "component 4 mean x, y (all f2 depends on)": ["means[3][1]", "means[3][2]"],
        "component 2 mean x (most of f1)": ["means[1][1]"],
        "component 4 x, y stds (no effect on a rollout)": ["stds[3][1]", "stds[3][2]"],
        "all 8 x, y stds (no effect on a rollout)": [names[i] for i in xy_stds],
        "all 8 means": [name for name in names if name.startswith("means")],
    }
    x = space.sample(n, seed=seed)
    generator = torch.Generator().manual_seed(seed + 1)
    moves = {}
    with torch.no_grad():
        for label, group in groups.items():
            columns = [names.index(name) for name in group]
            y = x.clone()
            y[:, columns] = torch.rand(n, len(columns), generator=generator, dtype=DTYPE)
            d2 = torch.stack(
                [squared_ppk_distance(space, x[i : i + 1], y[i : i + 1])[0, 0] for i in range(n)]
            )
            moves[label] = {"median": float(d2.median()), "p90": float(d2.quantile(0.9))}
    return moves


def report(results: dict[str, Any], out: Path) -> str:
    stats = summarise(results)
    text = markdown(results, stats)
    results["summary"] = stats
    write_text(out / "modelcheck.md", text)
    plot(results, stats, out / "modelcheck.png")
    print(text, flush=True)
    return text


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.modelcheck",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory for the files")
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"tasks {','.join(QUICK_TASKS)}, n = {QUICK_TRAIN}, {QUICK_TEST} test policies, "
        "seed 0 (the tests)",
    )
    parser.add_argument(
        "--tasks",
        type=lambda s: parse_list(s, TASKS, "--tasks", TASK_ALIASES),
        default=None,
        help=f"comma-separated, default all: {','.join(TASKS)}",
    )
    parser.add_argument("--seeds", type=parse_seeds, default=None, help="e.g. 0-2")
    parser.add_argument(
        "--fresh", action="store_true", help="discard the records already in the file"
    )
    parser.add_argument(
        "--report-only", action="store_true", help="only redraw the tables and the plot"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    settings = CheckSettings.quick() if args.quick else CheckSettings()
    tasks = args.tasks or list(QUICK_TASKS if args.quick else TASKS)
    seeds = args.seeds or list(QUICK_SEEDS if args.quick else FULL_SEEDS)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    path = out / "modelcheck.json"
    console = Console(stderr=False)
    if args.report_only:
        results = load_file(path, settings, fresh=False)
    else:
        results = run_all(out, settings, tasks, seeds, args.fresh, console)
        t0 = [t for t in tasks if t.startswith("T0")]
        if t0 and "distance_moves" not in results:
            results["distance_moves"] = distance_moves(get_space(t0[0]), settings.n_test, seed=0)
    if results["records"]:
        report(results, out)
    with locked(path):
        save_file(path, results)
    console.print(f"wrote {out}/modelcheck.json, modelcheck.md, modelcheck.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
