"""Policy search on the simulator's default task: best cost against rollouts, per method.

    python -m benchmarks.search --out DIR             # budget 60, seeds 0-9, every method
    python -m benchmarks.search --out DIR --quick     # budget 6, seed 0 (the tests)
    python -m benchmarks.search --out DIR --methods gmm-ard,random --tasks f2 --seeds 0-2

The issue's third experiment, the paper's "future research": does the GMM kernel make
Bayesian optimisation of a GMM policy more sample-efficient? Two tasks on
``simulator.default_task()`` (K = 4 components over (t, x, y), diagonal covariances, equal
weights, d = 20 free parameters), deterministic rollouts:

* ``f1`` = min_t det(JᵀJ), **maximised** (how far the arm stays from a singular pose; its
  upper bound is (l1 l2)² = 0.0625);
* ``f2`` = ‖x_T − x̂‖ in metres, **minimised** (the hand's distance from the target at the end).

Methods, each with its own documented defaults (no tuning for this benchmark):

* ``gmm-ard``, ``gmm``, ``euclidean``: the gmmbo service (a real ``gmmbo serve`` on
  loopback with a temporary SQLite file, ``client.local_service.LocalService``) through the
  HTTP API and the SDK (``Study.create`` + ``Study.optimize``, one worker); the service's
  defaults: ``n_initial`` = 8 Sobol trials, the default acquisition settings, background fits.
* ``optuna-tpe``, ``optuna-gp``: Optuna's ``TPESampler`` and ``GPSampler`` with their defaults
  (10 random startup trials), ask/tell in-process.
* ``cma-es``: ``cma.CMAEvolutionStrategy`` from the centre of the box, σ0 = 0.3 (of the unit
  box width), bounds [0, 1]^d (its default ``BoundTransform``), its default population size
  4 + ⌊3 ln d⌋ = 12 for d = 20 (five generations in 60 rollouts).
* ``random``: uniform random points of the box.

Every method searches the same box: the service's own unit-cube encoding of the policy space
(``service.bo.space.PolicySpace``); the library baselines get its d coordinates as floats in
[0, 1] and every point is decoded to a ``GMMPolicy`` with ``PolicySpace.to_policies``, the
same map the service uses. The budget is counted in rollouts; a rollout that fails (the
physics diverged) counts and improves nothing.

Seeds: seed ``s`` is the service study's ``seed`` (it drives the scrambled Sobol design, the
fit restarts and the acquisition's raw samples; without a seed the service would derive one
from the study id, so it is always given here); Optuna's sampler ``seed``; ``cma``'s seed
``s + 1`` (``cma`` reads 0 as "seed from the clock"); ``random``'s torch generator. The
three service kernels therefore share their first 8 (Sobol) policies for each seed.

The service is not bit-for-bit reproducible: after a tell it refits in the background, and an
ask that comes before the refit is done reuses the previous hyperparameters once a study has
10 or more observations (``service.operations.MAX_FIT_LAG``); with 4 ms rollouts that depends
on the machine's load. This is the service as it runs.

Written to DIR: ``search.json`` (settings, machine and every run: its best-so-far curve,
per-rollout f1 and f2, its unit-cube points, wall and rollout time, or why it failed),
rewritten after every run; ``search.md`` (the table); ``search.png`` (median and
interquartile band of the best so far against rollouts, one panel per task);
``search_final.png`` (every seed's final best). Runs already in DIR/search.json with the same
settings are kept and skipped (resume; a failed run is retried), and runs of other
methods, tasks or seeds are merged into the same file: the table and plots always show every
finished run in the file. ``--fresh`` starts the file again.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import FrameType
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

from benchmarks.machine_info import cpu_model, git_revision, load_average
from client.local_service import LocalService
from client.schema import GMMPolicy, Goal, KernelName
from client.study import Study
from client.sync import Client
from service.bo.space import DTYPE, PolicySpace
from simulator import ReachingTask, default_task

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "search"
SCHEMA_VERSION = 1

TaskName = Literal["f1", "f2"]
TASKS: tuple[TaskName, ...] = ("f1", "f2")
GOALS: dict[TaskName, Goal] = {"f1": "maximize", "f2": "minimize"}
SERVICE_KERNELS: tuple[KernelName, ...] = ("gmm-ard", "gmm", "euclidean")
METHODS: tuple[str, ...] = (*SERVICE_KERNELS, "optuna-gp", "optuna-tpe", "cma-es", "random")
LABELS = {
    "gmm-ard": "gmmbo gmm-ard",
    "gmm": "gmmbo gmm",
    "euclidean": "gmmbo euclidean",
    "optuna-gp": "Optuna GPSampler",
    "optuna-tpe": "Optuna TPE",
    "cma-es": "CMA-ES (cma)",
    "random": "random search",
}
COLOURS = {
    "gmm-ard": "#c0392b",
    "gmm": "#e67e22",
    "euclidean": "#8e44ad",
    "optuna-gp": "#2471a3",
    "optuna-tpe": "#17a589",
    "cma-es": "#7d6608",
    "random": "#555555",
}

FULL_BUDGET = 60
FULL_SEEDS = tuple(range(10))
QUICK_BUDGET = 6
QUICK_SEEDS = (0,)
#: Quick mode only: small designs so that every model-based method gets to its model.
QUICK_N_INITIAL = 3
QUICK_CMA_POPSIZE = 3
CMA_SIGMA0 = 0.3


# --------------------------------------------------------------------------------------------
# Settings and the machine
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SearchSettings:
    """What every run of a benchmark shares. ``None`` means the method's own default.

    Attributes:
        budget: rollouts per run.
        service_n_initial: Sobol trials of a service study (default 8).
        optuna_n_startup_trials: random trials before TPE / the GP (Optuna's default 10).
        cma_popsize: CMA-ES population (cma's default 4 + ⌊3 ln d⌋).
        cma_sigma0: CMA-ES initial step, in units of the unit box.
    """

    budget: int = FULL_BUDGET
    service_n_initial: int | None = None
    optuna_n_startup_trials: int | None = None
    cma_popsize: int | None = None
    cma_sigma0: float = CMA_SIGMA0

    @classmethod
    def quick(cls) -> SearchSettings:
        return cls(
            budget=QUICK_BUDGET,
            service_n_initial=QUICK_N_INITIAL,
            optuna_n_startup_trials=QUICK_N_INITIAL,
            cma_popsize=QUICK_CMA_POPSIZE,
        )


def machine() -> dict[str, Any]:
    import cma
    import optuna

    load = load_average()
    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "load_average_at_start": load,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "optuna": optuna.__version__,
        "cma": cma.__version__,
        "gmmbo_revision": git_revision(),
    }


# --------------------------------------------------------------------------------------------
# One run: rollouts and their record
# --------------------------------------------------------------------------------------------


@dataclass
class RunLog:
    """What one run did, rollout by rollout (in the order of evaluation)."""

    task: TaskName
    goal: Goal
    values: list[float | None] = field(default_factory=list)  # the objective; None: failed
    f1: list[float | None] = field(default_factory=list)
    f2: list[float | None] = field(default_factory=list)
    u: list[list[float] | None] = field(default_factory=list)  # unit-cube points (d each)
    rollout_seconds: float = 0.0
    errors: list[str] = field(default_factory=list)

    def best_so_far(self) -> list[float | None]:
        best: float | None = None
        out: list[float | None] = []
        for value in self.values:
            if value is not None and (best is None or better(value, best, self.goal)):
                best = value
            out.append(best)
        return out


def better(a: float, b: float, goal: Goal) -> bool:
    """Whether ``a`` is strictly better than ``b``."""
    return a < b if goal == "minimize" else a > b


class Rollouts:
    """Deterministic rollouts of the default task that log into a :class:`RunLog`.

    ``__call__`` returns the objective, or ``None`` when the rollout failed (the physics
    diverged, or the policy was refused); ``on_rollout`` is called after each rollout.
    """

    def __init__(
        self,
        task: ReachingTask,
        space: PolicySpace,
        log: RunLog,
        on_rollout: Callable[[], None] | None = None,
    ) -> None:
        self.task = task
        self.space = space
        self.log = log
        self.on_rollout = on_rollout

    def __call__(self, policy: GMMPolicy, u: Sequence[float] | None = None) -> float | None:
        start = time.perf_counter()
        try:
            result = self.task.rollout(policy)
            f1, f2 = float(result.f1), float(result.f2)
        except Exception as exc:  # a failed rollout is a rollout: it counts, gives nothing
            self.log.rollout_seconds += time.perf_counter() - start
            self._append(None, None, u, policy)
            self.log.errors.append(f"rollout {len(self.log.values)}: {type(exc).__name__}: {exc}")
            return None
        self.log.rollout_seconds += time.perf_counter() - start
        self._append(f1, f2, u, policy)
        return self.log.values[-1]

    def _append(
        self, f1: float | None, f2: float | None, u: Sequence[float] | None, policy: GMMPolicy
    ) -> None:
        self.log.f1.append(f1)
        self.log.f2.append(f2)
        self.log.values.append(f1 if self.log.task == "f1" else f2)
        if u is None:
            try:
                u = self.space.encode(policy).reshape(-1).tolist()
            except Exception:  # a service policy outside the space would be a bug: keep going
                u = None
        self.log.u.append(None if u is None else [round(float(v), 6) for v in u])
        if self.on_rollout is not None:
            self.on_rollout()


def unit_policy(space: PolicySpace, u: Sequence[float]) -> GMMPolicy:
    """The policy of one unit-cube point (``d`` floats)."""
    return space.to_policies(torch.tensor([list(u)], dtype=DTYPE))[0]


# --------------------------------------------------------------------------------------------
# The methods
# --------------------------------------------------------------------------------------------


class ServiceRunner:
    """One ``gmmbo serve`` for every service run, restarted if it died."""

    def __init__(self) -> None:
        self.service: LocalService | None = None
        self.client: Client | None = None

    def ensure(self) -> Client:
        process = self.service.process if self.service is not None else None
        if process is None or process.poll() is not None or self.client is None:
            self.close()
            self.service = LocalService(log_level="warning")
            self.service.start()
            self.client = Client(self.service.url)
        return self.client

    def log_tail(self) -> str:
        return self.service.log_tail(2000) if self.service is not None else ""

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.service is not None:
            self.service.stop()
            self.service = None


def run_service(
    kernel: KernelName,
    seed: int,
    rollouts: Rollouts,
    settings: SearchSettings,
    runner: ServiceRunner,
    extra: dict[str, Any],
) -> None:
    client = runner.ensure()
    task = rollouts.log.task
    kwargs: dict[str, Any] = {}
    if settings.service_n_initial is not None:
        kwargs["n_initial"] = settings.service_n_initial
    study = Study.create(
        client,
        f"search-{task}-{kernel}-seed{seed}",
        rollouts.task.space(),
        metric=task,
        goal=GOALS[task],
        kernel=kernel,
        seed=seed,
        **kwargs,
    )
    extra["study_id"] = study.id
    extra["n_initial"] = study.info.n_initial

    def evaluate(policy: GMMPolicy) -> dict[str, float]:
        if rollouts(policy) is None:
            raise RuntimeError(rollouts.log.errors[-1])  # told as a failed trial
        f1, f2 = rollouts.log.f1[-1], rollouts.log.f2[-1]
        assert f1 is not None and f2 is not None
        return {"f1": f1, "f2": f2}

    study.optimize(evaluate, settings.budget, n_workers=1)
    told = [study.objective_of(t) for t in study.trials()]
    if told != rollouts.log.values:  # the service's record must be what we evaluated
        raise RuntimeError(f"the study's trials {told} differ from the rollouts")


def run_optuna(
    method: str, seed: int, rollouts: Rollouts, settings: SearchSettings, extra: dict[str, Any]
) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    kwargs: dict[str, Any] = {"seed": seed}
    if settings.optuna_n_startup_trials is not None:
        kwargs["n_startup_trials"] = settings.optuna_n_startup_trials
    sampler: optuna.samplers.BaseSampler
    if method == "optuna-gp":
        sampler = optuna.samplers.GPSampler(**kwargs)
    else:
        sampler = optuna.samplers.TPESampler(**kwargs)
    extra["sampler"] = type(sampler).__name__
    extra["n_startup_trials"] = kwargs.get("n_startup_trials", 10)
    study = optuna.create_study(direction=GOALS[rollouts.log.task], sampler=sampler)
    d = rollouts.space.dim
    for _ in range(settings.budget):
        trial = study.ask()
        u = [trial.suggest_float(f"u{i:02d}", 0.0, 1.0) for i in range(d)]
        value = rollouts(unit_policy(rollouts.space, u), u)
        if value is None:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        else:
            study.tell(trial, value)


def run_cma(seed: int, rollouts: Rollouts, settings: SearchSettings, extra: dict[str, Any]) -> None:
    import cma

    d = rollouts.space.dim
    options: dict[str, Any] = {
        "bounds": [0.0, 1.0],
        "seed": seed + 1,  # cma takes 0 as "seed from the clock"
        "verbose": -9,
        "verb_log": 0,
        "verb_disp": 0,
    }
    if settings.cma_popsize is not None:
        options["popsize"] = settings.cma_popsize
    es = cma.CMAEvolutionStrategy(np.full(d, 0.5), settings.cma_sigma0, options)
    extra.update(popsize=int(es.popsize), sigma0=settings.cma_sigma0, x0="box centre")
    sign = -1.0 if GOALS[rollouts.log.task] == "maximize" else 1.0  # cma minimises
    worst: float | None = None
    while len(rollouts.log.values) < settings.budget:
        candidates = es.ask()
        costs: list[float | None] = []
        for x in candidates[: settings.budget - len(rollouts.log.values)]:
            u = np.clip(np.asarray(x, dtype=float), 0.0, 1.0).tolist()
            value = rollouts(unit_policy(rollouts.space, u), u)
            cost = None if value is None else sign * value
            if cost is not None:
                worst = cost if worst is None else max(worst, cost)
            costs.append(cost)
        if len(costs) < len(candidates):
            break  # the budget ends inside a generation: nothing left to tell
        # A failed rollout ranks with the worst cost of the run so far.
        filled = [c if c is not None else (worst if worst is not None else 1.0) for c in costs]
        es.tell(candidates, filled)


def run_random(seed: int, rollouts: Rollouts, settings: SearchSettings) -> None:
    points = rollouts.space.sample(settings.budget, seed=seed)
    for u in points.tolist():
        rollouts(unit_policy(rollouts.space, u), u)


# --------------------------------------------------------------------------------------------
# The results file
# --------------------------------------------------------------------------------------------


def run_key(run: dict[str, Any]) -> tuple[str, str, int]:
    return (run["task"], run["method"], int(run["seed"]))


def load_results(path: Path, settings: SearchSettings, fresh: bool) -> dict[str, Any]:
    """The results file's runs if it exists with the same settings, else a new one.

    Raises:
        SystemExit: the file exists with other settings (and ``fresh`` is not set).
    """
    if path.exists() and not fresh:
        results: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
        if results.get("settings") != asdict(settings):
            raise SystemExit(
                f"{path} holds runs with settings {results.get('settings')}, not "
                f"{asdict(settings)}: use another --out or --fresh"
            )
        return results
    return {"schema_version": SCHEMA_VERSION, "settings": asdict(settings), "runs": []}


def strict_json(value: Any) -> Any:
    """``value`` with NaN and infinities as None: the file stays standard JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def save_results(path: Path, results: dict[str, Any]) -> None:
    """Write atomically (a crash mid-write leaves the previous file)."""
    results["runs"].sort(key=lambda r: (r["task"], METHODS.index(r["method"]), r["seed"]))
    tmp = path.with_suffix(".json.tmp")
    text = json.dumps(strict_json(results), indent=1, allow_nan=False)
    tmp.write_text(text + "\n", encoding="utf-8")
    os.replace(tmp, path)


# --------------------------------------------------------------------------------------------
# Running them all
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """A terminated benchmark still stops its service and keeps its file."""

    def interrupt(signum: int, frame: FrameType | None) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def one_run(
    task_name: TaskName,
    method: str,
    seed: int,
    settings: SearchSettings,
    task: ReachingTask,
    space: PolicySpace,
    runner: ServiceRunner,
    on_rollout: Callable[[], None],
) -> dict[str, Any]:
    """Run one (task, method, seed) and return its record; a failure is recorded, not raised."""
    log = RunLog(task=task_name, goal=GOALS[task_name])
    rollouts = Rollouts(task, space, log, on_rollout)
    extra: dict[str, Any] = {}
    error: str | None = None
    start = time.perf_counter()
    try:
        if method in SERVICE_KERNELS:
            runner.ensure()  # a (re)start of the service is not the run's time
            start = time.perf_counter()
            run_service(method, seed, rollouts, settings, runner, extra)  # type: ignore[arg-type]
        elif method.startswith("optuna-"):
            run_optuna(method, seed, rollouts, settings, extra)
        elif method == "cma-es":
            run_cma(seed, rollouts, settings, extra)
        elif method == "random":
            run_random(seed, rollouts, settings)
        else:  # pragma: no cover - the parser refuses it
            raise ValueError(f"unknown method {method!r}")
        if len(log.values) != settings.budget:
            raise RuntimeError(f"{len(log.values)} rollouts instead of {settings.budget}")
    except KeyboardInterrupt:
        raise
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
        if method in SERVICE_KERNELS:
            error += f"\nservice log:\n{runner.log_tail()}"
    wall = time.perf_counter() - start
    if method in SERVICE_KERNELS and error is None and "study_id" in extra:
        # After the clock: what the final GP says (which component matters).
        with contextlib.suppress(Exception):
            assert runner.client is not None
            model = runner.client.model(extra["study_id"])
            extra["model"] = model.model_dump(mode="json")
    return {
        "task": task_name,
        "goal": log.goal,
        "method": method,
        "seed": seed,
        "status": "ok" if error is None else "failed",
        "error": error,
        "budget": settings.budget,
        "best_so_far": log.best_so_far(),
        "values": log.values,
        "f1": log.f1,
        "f2": log.f2,
        "failed_rollouts": sum(v is None for v in log.values),
        "rollout_errors": log.errors[:10],
        "wall_time_s": round(wall, 4),
        "rollout_time_s": round(log.rollout_seconds, 4),
        "u": log.u,
        "extra": extra,
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


def run_all(
    out: Path,
    settings: SearchSettings,
    tasks: Sequence[TaskName],
    methods: Sequence[str],
    seeds: Sequence[int],
    fresh: bool,
    console: Console,
) -> dict[str, Any]:
    path = out / "search.json"
    results = load_results(path, settings, fresh)
    done = {run_key(r) for r in results["runs"] if r["status"] == "ok"}
    # Seed-major: a partial benchmark has every method on its first seeds.
    todo = [(t, m, s) for s in seeds for t in tasks for m in methods if (t, m, s) not in done]
    skipped = len(tasks) * len(methods) * len(seeds) - len(todo)
    if skipped:
        console.print(f"{skipped} runs already in {path}: kept", soft_wrap=True)
    results.setdefault("invocations", []).append(
        {
            "started": datetime.now(UTC).isoformat(timespec="seconds"),
            "argv": sys.argv[1:],
            "machine": machine(),
        }
    )
    save_results(path, results)
    task = default_task()
    space = PolicySpace.from_spec(task.space())
    runner = ServiceRunner()
    seconds: dict[str, list[float]] = {}
    start = time.perf_counter()
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    try:
        with Progress(*columns, console=console) as bar:
            bar_id = bar.add_task("rollouts", total=len(todo) * settings.budget)
            for i, (task_name, method, seed) in enumerate(todo):
                bar.update(bar_id, description=f"{task_name} {method} seed {seed}")
                run = one_run(
                    task_name,
                    method,
                    seed,
                    settings,
                    task,
                    space,
                    runner,
                    lambda: bar.advance(bar_id),
                )
                bar.update(bar_id, completed=(i + 1) * settings.budget)
                results["runs"] = [r for r in results["runs"] if run_key(r) != run_key(run)]
                results["runs"].append(run)
                save_results(path, results)
                seconds.setdefault(method, []).append(run["wall_time_s"])
                final = run["best_so_far"][-1] if run["best_so_far"] else None
                status = (
                    f"best {task_name} {final:.4g}" if final is not None else "no completed rollout"
                )
                if run["status"] != "ok":
                    status = f"[red]FAILED[/red] {run['error'].splitlines()[0]}"
                remaining = eta(todo[i + 1 :], seconds)
                bar.console.print(
                    f"[{i + 1}/{len(todo)}] {task_name} {method:<10} seed {seed}: {status}, "
                    f"{run['wall_time_s']:.1f} s (rollouts {run['rollout_time_s']:.2f} s); "
                    f"elapsed {time.perf_counter() - start:.0f} s, "
                    f"estimated remaining {remaining:.0f} s",
                    soft_wrap=True,
                )
    finally:
        runner.close()
    return results


def eta(todo: Sequence[tuple[str, str, int]], seconds: dict[str, list[float]]) -> float:
    """Seconds left: each method's mean run time so far (the overall mean for the others)."""
    if not seconds:
        return math.nan
    overall = float(np.mean([s for values in seconds.values() for s in values]))
    return sum(float(np.mean(seconds[m])) if m in seconds else overall for _, m, _ in todo)


# --------------------------------------------------------------------------------------------
# Table and plots
# --------------------------------------------------------------------------------------------


def curves_of(results: dict[str, Any], task: str, method: str) -> np.ndarray:
    """``seeds x budget`` best-so-far curves of the finished runs (NaN before a first value)."""
    rows = [
        [math.nan if v is None else v for v in r["best_so_far"]]
        for r in results["runs"]
        if r["task"] == task and r["method"] == method and r["status"] == "ok"
    ]
    if not rows:
        return np.empty((0, 0))
    return np.asarray(rows, dtype=float)


def reached(curve: np.ndarray, target: float, goal: Goal) -> np.ndarray:
    """Booleans: where ``curve`` is at least as good as ``target`` (NaN never is)."""
    return curve <= target if goal == "minimize" else curve >= target


def first_reach(curve: np.ndarray, target: float, goal: Goal) -> int | None:
    """The first rollout count (1-based) at which ``curve`` reaches ``target``, else None."""
    hits = np.flatnonzero(reached(curve, target, goal))
    return int(hits[0]) + 1 if hits.size else None


def rollouts_to_reach(curves: np.ndarray, target: float, goal: Goal) -> dict[str, Any]:
    """How fast ``seeds x budget`` curves reach ``target``.

    ``median_curve``: the first rollout count at which the median over seeds of the best so
    far reaches it (None if it never does): when half the runs have got there. (The median of
    the per-seed counts would call random search's own final median unreached whenever the
    number of seeds is even, since exactly half its runs end beyond it.) ``per_seed``: each
    seed's first rollout count; ``n_reached``: how many seeds get there within the budget.
    """
    if not curves.size or not math.isfinite(target):
        return {"median_curve": None, "per_seed": [], "n_reached": 0, "n_seeds": 0}
    with np.errstate(all="ignore"):
        median = np.nanmedian(curves, axis=0)
    per_seed = [first_reach(curve, target, goal) for curve in curves]
    return {
        "median_curve": first_reach(median, target, goal),
        "per_seed": per_seed,
        "n_reached": sum(c is not None for c in per_seed),
        "n_seeds": len(per_seed),
    }


def summary(results: dict[str, Any]) -> dict[str, Any]:
    """Per task and method: final median and quartiles, rollouts to reach random search's
    final median, wall and rollout time (medians over seeds), runs finished and failed."""
    budget = results["settings"]["budget"]
    out: dict[str, Any] = {}
    for task in TASKS:
        goal = GOALS[task]
        present = [
            m
            for m in METHODS
            if any(r["task"] == task and r["method"] == m for r in results["runs"])
        ]
        if not present:
            continue
        random_curves = curves_of(results, task, "random")
        target = float(np.median(random_curves[:, -1])) if random_curves.size else math.nan
        rows = {}
        for method in present:
            runs = [r for r in results["runs"] if r["task"] == task and r["method"] == method]
            ok = [r for r in runs if r["status"] == "ok"]
            curves = curves_of(results, task, method)
            final = curves[:, -1] if curves.size else np.array([])
            q1, med, q3 = (
                np.percentile(final, [25, 50, 75]).tolist() if final.size else [math.nan] * 3
            )
            rows[method] = {
                "n_runs": len(ok),
                "n_failed_runs": len(runs) - len(ok),
                "failed_runs": [
                    {"seed": r["seed"], "error": (r["error"] or "").splitlines()[0]}
                    for r in runs
                    if r["status"] != "ok"
                ],
                "failed_rollouts": int(sum(r["failed_rollouts"] for r in ok)),
                "final_median": med,
                "final_q1": q1,
                "final_q3": q3,
                "to_random_median": rollouts_to_reach(curves, target, goal),
                "wall_time_s_median": float(np.median([r["wall_time_s"] for r in ok]))
                if ok
                else math.nan,
                "rollout_time_s_median": float(np.median([r["rollout_time_s"] for r in ok]))
                if ok
                else math.nan,
            }
        out[task] = {"goal": goal, "random_final_median": target, "budget": budget, "rows": rows}
    return out


def _number(value: float, digits: int = 4) -> str:
    return "—" if not math.isfinite(value) else f"{value:.{digits}g}"


def table(stats: dict[str, Any]) -> str:
    """The markdown table: one block of rows per task."""
    lines = [
        "| task | method | runs | final best, median (IQR) | rollouts to random's final median "
        "| wall time per run (s) | of which rollouts (s) |",
        "|---|---|---:|---|---:|---:|---:|",
    ]
    for task, block in stats.items():
        unit = " m" if task == "f2" else ""
        direction = "max" if block["goal"] == "maximize" else "min"
        for method, row in block["rows"].items():
            reach = row["to_random_median"]
            if not reach["n_seeds"]:
                reach_text = "—"
            elif reach["median_curve"] is None:
                reach_text = f">{block['budget']}"
            else:
                reach_text = f"{reach['median_curve']}"
            if reach["n_seeds"]:
                reach_text += f" ({reach['n_reached']}/{reach['n_seeds']})"
            runs = f"{row['n_runs']}"
            if row["n_failed_runs"]:
                runs += f" (+{row['n_failed_runs']} failed)"
            lines.append(
                f"| {task} ({direction}) | {LABELS[method]} | {runs} | "
                f"{_number(row['final_median'])}{unit} ({_number(row['final_q1'])}–"
                f"{_number(row['final_q3'])}) | {reach_text} | "
                f"{_number(row['wall_time_s_median'], 3)} | "
                f"{_number(row['rollout_time_s_median'], 2)} |"
            )
    return "\n".join(lines)


def f1_bound(task: ReachingTask) -> float:
    """(l1 l2)², the largest det(JᵀJ) of the arm: f1 can never exceed it."""
    l1, l2 = task.config.rollout.arm.lengths
    return (l1 * l2) ** 2


def plot_curves(results: dict[str, Any], path: Path, bound: float) -> None:
    """Median and interquartile band of the best so far, per method; one panel per task.
    f1 is shown as the gap to its bound (l1 l2)² − best f1, so that both panels go down and
    both can be on a log scale."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tasks = [t for t in TASKS if any(r["task"] == t for r in results["runs"])]
    fig = Figure(figsize=(5.2 * max(len(tasks), 1), 4.2), dpi=130, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, max(len(tasks), 1), squeeze=False)[0]
    for ax, task in zip(axes, tasks, strict=False):
        n_seeds = 0
        for method in METHODS:
            curves = curves_of(results, task, method)
            if not curves.size:
                continue
            if task == "f1":
                curves = bound - curves
            n_seeds = max(n_seeds, curves.shape[0])
            x = np.arange(1, curves.shape[1] + 1)
            q1, med, q3 = np.nanpercentile(curves, [25, 50, 75], axis=0)
            service = method in SERVICE_KERNELS
            ax.plot(
                x,
                med,
                color=COLOURS[method],
                lw=2.0 if service else 1.4,
                ls="-" if service or method == "random" else "--",
                label=LABELS[method],
            )
            ax.fill_between(x, q1, q3, color=COLOURS[method], alpha=0.12, lw=0)
        ax.set_yscale("log")
        ax.set_xlabel("rollouts")
        if task == "f1":
            ax.set_ylabel(f"(l1 l2)² − best f1   [(l1 l2)² = {bound:.4g}]")
            ax.set_title(f"f1 = min_t det(JᵀJ), maximised ({n_seeds} seeds)", fontsize=10)
        else:
            ax.set_ylabel("best f2 so far (m)")
            ax.set_title(f"f2 = ‖x_T − x̂‖, minimised ({n_seeds} seeds)", fontsize=10)
        ax.grid(True, which="both", alpha=0.25)
        ax.set_xlim(1, results["settings"]["budget"])
    if tasks:
        axes[0].legend(fontsize=7.5, loc="upper right")
    fig.suptitle("best so far: median and interquartile band over seeds", fontsize=10)
    fig.savefig(path)


def plot_finals(results: dict[str, Any], path: Path, bound: float) -> None:
    """Every seed's final best, per method (dots) with the median (bar)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tasks = [t for t in TASKS if any(r["task"] == t for r in results["runs"])]
    fig = Figure(figsize=(5.2 * max(len(tasks), 1), 3.8), dpi=130, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, max(len(tasks), 1), squeeze=False)[0]
    for ax, task in zip(axes, tasks, strict=False):
        names = []
        for i, method in enumerate(METHODS):
            curves = curves_of(results, task, method)
            names.append(LABELS[method].replace(" ", "\n", 1))
            if not curves.size:
                continue
            final = curves[:, -1]
            if task == "f1":
                final = bound - final
            jitter = np.linspace(-0.15, 0.15, final.size) if final.size > 1 else np.zeros(1)
            ax.scatter(i + jitter, final, s=14, color=COLOURS[method], alpha=0.8)
            ax.hlines(np.nanmedian(final), i - 0.3, i + 0.3, color="black", lw=1.5)
        ax.set_xticks(range(len(METHODS)), names, fontsize=7)
        ax.set_yscale("log")
        ax.grid(True, axis="y", which="both", alpha=0.25)
        budget = results["settings"]["budget"]
        if task == "f1":
            ax.set_ylabel(f"(l1 l2)² − best f1 after {budget}")
        else:
            ax.set_ylabel(f"best f2 after {budget} rollouts (m)")
        ax.set_title(f"{task}: every seed's final best (bar: median)", fontsize=10)
    fig.savefig(path)


def report(results: dict[str, Any], out: Path, console: Console) -> str:
    """Write search.md, search.png and search_final.png from every finished run."""
    stats = summary(results)
    text = table(stats)
    failures = [
        f"- {task} {method} seed {f['seed']}: {f['error']}"
        for task, block in stats.items()
        for method, row in block["rows"].items()
        for f in row["failed_runs"]
    ]
    notes = [
        "",
        "f1 is maximised (min_t det(JᵀJ)), f2 minimised (metres). 'rollouts to random's final "
        "median': the first rollout at which the method's median best so far (over seeds) is "
        "at least as good as random search's median final best "
        f"(f1 {_number(stats.get('f1', {}).get('random_final_median', math.nan))}, "
        f"f2 {_number(stats.get('f2', {}).get('random_final_median', math.nan))} m), "
        f"'>{results['settings']['budget']}' if it never is; in brackets, how many seeds' runs "
        "get there within the budget. Wall time: median per run, the service's including HTTP "
        "and its background fits.",
    ]
    if failures:
        notes += ["", "Failed runs:", *failures]
    body = text + "\n" + "\n".join(notes) + "\n"
    (out / "search.md").write_text(body, encoding="utf-8")
    results["summary"] = stats
    bound = f1_bound(default_task())
    plot_curves(results, out / "search.png", bound)
    plot_finals(results, out / "search_final.png", bound)
    print(body, flush=True)
    return body


# --------------------------------------------------------------------------------------------
# Model check: how well each kernel's GP predicts the task (a diagnostic, not a search)
# --------------------------------------------------------------------------------------------

MODEL_CHECK_TRAIN = (20, 40, 60)
MODEL_CHECK_TEST = 500
MODEL_CHECK_SEEDS = tuple(range(5))


def distance_moves(space: PolicySpace, n: int, seed: int) -> dict[str, dict[str, float]]:
    """How far the (normalised, squared) PPK distance of eq. 2 moves when only some
    coordinates of a random policy are redrawn: median and 90th percentile over ``n``
    policies. The x/y standard deviations do not change a deterministic rollout at all."""
    from service.bo.kernels.ppk import squared_ppk_distance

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


def model_check(
    out: Path, train_sizes: Sequence[int], n_test: int, seeds: Sequence[int], console: Console
) -> dict[str, Any]:
    """Fit each service kernel's GP (``service.bo.model.fit_model``, the service's own fit) on
    ``n`` uniform random policies and score its posterior mean on ``n_test`` others.

    Scores per (task, kernel, n), median over ``seeds``: the Spearman rank correlation of
    prediction and truth on all test policies, and on the best decile of them (does the
    model order the good policies?), and the held-out R². Writes DIR/search_model_check.json.
    """
    from scipy.stats import spearmanr

    from service.bo.model import fit_model, posterior_mean

    task = default_task()
    space = PolicySpace.from_spec(task.space())
    rows: list[dict[str, Any]] = []
    for seed in seeds:
        x = space.sample(max(train_sizes) + n_test, seed=10_000 + seed)
        results = [task.rollout(p) for p in space.to_policies(x)]
        y = {
            "f1": torch.tensor([r.f1 for r in results], dtype=DTYPE),
            "f2": torch.tensor([r.f2 for r in results], dtype=DTYPE),
        }
        test = slice(max(train_sizes), None)
        for task_name in TASKS:
            truth = y[task_name][test]
            best = (
                truth <= truth.quantile(0.1) if task_name == "f2" else truth >= truth.quantile(0.9)
            )
            for n in train_sizes:
                for kernel in SERVICE_KERNELS:
                    fitted = fit_model(
                        space, kernel, x[:n], y[task_name][:n].unsqueeze(-1), seed=seed
                    )
                    with torch.no_grad():
                        mean = posterior_mean(fitted.model, x[test])
                    residual = float(((mean - truth) ** 2).sum())
                    total = float(((truth - truth.mean()) ** 2).sum())
                    rows.append(
                        {
                            "task": task_name,
                            "kernel": kernel,
                            "n_train": n,
                            "seed": seed,
                            "spearman": float(spearmanr(mean, truth).statistic),
                            "spearman_best_decile": float(
                                spearmanr(mean[best], truth[best]).statistic
                            ),
                            "r2": 1.0 - residual / total,
                        }
                    )
        console.print(f"model check: seed {seed} done", soft_wrap=True)
    lines = [
        "| task | kernel | n | Spearman (all) | Spearman (best decile) | held-out R² |",
        "|---|---|---:|---:|---:|---:|",
    ]
    for task_name in TASKS:
        for n in train_sizes:
            for kernel in SERVICE_KERNELS:
                got = [
                    r
                    for r in rows
                    if r["task"] == task_name and r["kernel"] == kernel and r["n_train"] == n
                ]
                med = {
                    k: float(np.median([r[k] for r in got]))
                    for k in ("spearman", "spearman_best_decile", "r2")
                }
                lines.append(
                    f"| {task_name} | {kernel} | {n} | {med['spearman']:.2f} | "
                    f"{med['spearman_best_decile']:.2f} | {med['r2']:.2f} |"
                )
    moves = distance_moves(space, n_test, seed=0)
    lines += [
        "",
        "| coordinates redrawn | PPK d² median | p90 |",
        "|---|---:|---:|",
        *(f"| {label} | {v['median']:.3f} | {v['p90']:.3f} |" for label, v in moves.items()),
    ]
    text = "\n".join(lines)
    report = {
        "distance_moves": moves,
        "what": "GP posterior mean on random test policies after a fit on random policies",
        "train_sizes": list(train_sizes),
        "n_test": n_test,
        "seeds": list(seeds),
        "machine": machine(),
        "rows": rows,
        "table": text,
    }
    (out / "search_model_check.json").write_text(
        json.dumps(strict_json(report), indent=1) + "\n", encoding="utf-8"
    )
    print(text, flush=True)
    return report


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def parse_list(text: str, allowed: Sequence[str], what: str) -> list[str]:
    items = [item.strip() for item in text.split(",") if item.strip()]
    unknown = [item for item in items if item not in allowed]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"{what}: {unknown or text!r}; choose from {allowed}")
    return items


def parse_seeds(text: str) -> list[int]:
    """``"0-9"``, ``"0,3,5"`` or a mix (``"0-2,7"``)."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part.strip()[1:]:
                low, high = part.split("-", 1)
                seeds.extend(range(int(low), int(high) + 1))
            elif part.strip():
                seeds.append(int(part))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--seeds: not a list of seeds: {text!r}") from exc
    if not seeds or any(s < 0 or s > 2**31 - 3 for s in seeds):
        raise argparse.ArgumentTypeError(f"--seeds: need seeds in [0, 2^31 - 3]: {text!r}")
    return sorted(set(seeds))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.search",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory for the files")
    parser.add_argument("--quick", action="store_true", help="budget 6, seed 0 (the tests)")
    parser.add_argument(
        "--methods",
        type=lambda s: parse_list(s, METHODS, "--methods"),
        default=None,
        help=f"comma-separated, default all: {','.join(METHODS)}",
    )
    parser.add_argument(
        "--tasks",
        type=lambda s: parse_list(s, TASKS, "--tasks"),
        default=None,
        help="comma-separated, default f1,f2",
    )
    parser.add_argument("--seeds", type=parse_seeds, default=None, help="e.g. 0-9 or 0,3,5")
    parser.add_argument("--budget", type=int, default=None, help="rollouts per run")
    parser.add_argument(
        "--fresh", action="store_true", help="discard the runs already in DIR/search.json"
    )
    parser.add_argument(
        "--report-only", action="store_true", help="only redraw the table and plots"
    )
    parser.add_argument(
        "--model-check",
        action="store_true",
        help="instead of searching: how well each kernel's GP predicts f1 and f2 from random "
        "policies (DIR/search_model_check.json)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    settings = SearchSettings.quick() if args.quick else SearchSettings()
    if args.budget is not None:
        if args.budget < 1:
            parser.error("--budget: at least 1")
        settings = SearchSettings(**{**asdict(settings), "budget": args.budget})
    seeds = args.seeds or list(QUICK_SEEDS if args.quick else FULL_SEEDS)
    tasks = args.tasks or list(TASKS)
    methods = args.methods or list(METHODS)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=False)
    if args.model_check:
        if args.quick:
            model_check(out, (10,), 50, (0,), console)
        else:
            model_check(out, MODEL_CHECK_TRAIN, MODEL_CHECK_TEST, MODEL_CHECK_SEEDS, console)
        return 0
    start = time.perf_counter()
    interrupted = False
    if args.report_only:
        results = load_results(out / "search.json", settings, fresh=False)
    else:
        try:
            with sigterm_as_interrupt():
                results = run_all(out, settings, tasks, methods, seeds, args.fresh, console)
        except KeyboardInterrupt:
            interrupted = True
            console.print("[yellow]interrupted: the finished runs are in search.json[/yellow]")
            results = load_results(out / "search.json", settings, fresh=False)
    if not args.report_only:
        results["invocations"][-1]["seconds"] = round(time.perf_counter() - start, 1)
    if results["runs"]:
        report(results, out, console)
    save_results(out / "search.json", results)
    console.print(f"wrote {out}/search.json, search.md, search.png, search_final.png")
    failed = sum(r["status"] != "ok" for r in results["runs"])
    if failed:
        console.print(f"[red]{failed} run(s) failed: see search.md[/red]")
    return 130 if interrupted else 0


if __name__ == "__main__":
    raise SystemExit(main())
