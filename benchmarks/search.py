"""Policy search on the task suite: best objective against rollouts, per method.

    python -m benchmarks.search --out DIR             # budget 60, seeds 0-9, every task/method
    python -m benchmarks.search --out DIR --quick     # budget 5, seed 0 (the tests)
    python -m benchmarks.search --out DIR --tasks T1,T3 --methods auto,ax --seeds 0-4

The proof harness of issue 11 (section 5): does the service's default kernel (``auto``) find
better policies in a given number of rollouts than the other Bayesian optimisers, on every
task of ``gmmbo.simulator.suite`` (``T0-f1``, ``T0-f2``, ``T1`` … ``T5``; ``f1`` and ``f2`` are
accepted as the old names of ``T0-f1`` and ``T0-f2``)? Each task is a policy space (a
``SpaceSpec`` with its GMR execution declared) and an objective (``task.metric`` in the
direction ``task.goal``); a run's k-th evaluation is ``task.evaluate(policy, seed=k)``: the
deterministic tasks ignore the seed, the stochastic T4 draws fresh noise each time, the same
sequence of draws for every method.

Methods, each with its own documented defaults (no tuning for this benchmark):

* ``auto``, ``trajectory``, ``ppk-smooth``, ``euclidean``, ``gmm-ard``, ``gmm``: the gmmbo
  service (a real ``gmmbo serve`` on loopback with a temporary SQLite file,
  ``gmmbo.commands.local_service.LocalService``) through the HTTP API and the SDK (``Study.create``
  + ``Study.optimize``, one worker), with the study's ``kernel`` set; the service's
  defaults otherwise: ``n_initial`` = 8 Sobol trials, its acquisition settings, background
  fits. ``auto`` (the service's default) chooses among the others at its refits. A kernel
  this service cannot fit yet (not in ``gmmbo.service.bo.model.KERNEL_NAMES``), or ``trajectory``
  on a space without ``gmr``, is recorded as *skipped*, and retried by the next invocation.
* ``auto-tr``: ``auto`` in a study with a trust region (``trust_region: {}``, TuRBO-1's
  defaults: the acquisition is optimised in a box around the best trial that grows on
  improvements and shrinks on failures; ``gmmbo.service.bo.trust_region``).
* ``auto-nofail``: ``auto`` in a study with ``learn_failures: false``: trials told failed
  are ignored, as the service did before issue 14 part 3 (no failure model, failed policies
  not in the duplicate check); the baseline of the failure model on the failing tasks (F1,
  A1F), where ``failed_rollouts`` counts the rollouts each run wasted.
* ``auto-div``: ``auto`` with ``divergence_bound: 4.0`` (every suggestion within that
  normalised PPK distance of the space's centre; ``gmmbo.service.bo.divergence``): for the
  adaptation tasks, whose spaces have a centre (skipped elsewhere).
* ``optuna-gp``, ``optuna-tpe``: Optuna's ``GPSampler`` and ``TPESampler`` with their defaults
  (10 random startup trials), ask/tell in-process. GPSampler optimises its acquisition with
  batched L-BFGS-B when ``greenlet`` is importable (Optuna's recommendation; it is in the
  ``bench`` extra), else sequentially; each run records which (``extra.greenlet``).
* ``optuna-gp-centre``: ``optuna-gp`` with the middle of the box enqueued as its first trial
  (``study.enqueue_trial``), as a user with a nominal policy would: the control for the
  service's and Ax's designs, which start there (a reported peer, not one of the "Done
  when" check's).
* ``ax``: Ax (``ax-platform``) with its default generation strategy through its client API
  (``ax.api.client.Client``: ``configure_experiment``, ``configure_optimization``,
  ``get_next_trials``, ``complete_trial``): the centre of the box and 4 Sobol points, then
  BoTorch's default model (``MBM``: a ``SingleTaskGP`` and qLogNEI); ``random_seed`` = s.
* ``saasbo``: BoTorch's ``SaasFullyBayesianSingleTaskGP`` (sparse axis-aligned subspace
  prior), fitted by NUTS with ``fit_fully_bayesian_model_nuts`` at every step, and
  ``qLogNoisyExpectedImprovement`` optimised with the service's acquisition budget
  (4 restarts, 256 raw samples), in-process; 8 scrambled Sobol points first. NUTS settings
  for 2 cores: 128 warm-up steps, 64 samples, thinning 8 (8 posterior samples; BoTorch's
  defaults are 512 / 256 / 16), tree depth 6; JAX on one thread (``XLA_FLAGS``). It is by far
  the most expensive method (T0-f2, 60 rollouts, on 2 cores shared with other jobs: 52 min
  per run, 49 of them NUTS): every run records its NUTS and acquisition seconds per step,
  and the table's wall-time column shows the cost per run.
* ``cma-es``: ``cma.CMAEvolutionStrategy`` from the centre of the box, σ0 = 0.3 (of the unit
  box width), bounds [0, 1]^d (its default ``BoundTransform``), its default population size
  4 + ⌊3 ln d⌋.
* ``random``: uniform random points of the box.

Every method searches the same box: the service's own unit-cube encoding of the task's policy
space (``gmmbo.service.bo.space.PolicySpace``); the in-process methods get its d coordinates as
floats in [0, 1] and every point is decoded to a ``GMMPolicy`` with
``PolicySpace.to_policies``, the map the service uses. The budget is counted in rollouts
(evaluations); one that fails (``SimulationError``: the physics diverged) counts and improves
nothing.

Seeds: seed ``s`` is the service study's ``seed`` (the scrambled Sobol design, fit restarts,
the acquisition's raw samples), Optuna's sampler ``seed``, Ax's ``random_seed``, SAASBO's
Sobol seed (and, per step, NUTS's ``seed`` and torch's, from ``s``), ``cma``'s seed
``s + 1`` (``cma`` reads 0 as "seed from the clock") and ``random``'s generator. The service
kernels therefore share their first 8 policies per task and seed.

The service runs are reproducible: each study is seeded and has one worker, and a seeded
study's only worker always gets a GP fitted on exactly its data, warm-started from the model
its previous ask used (``gmmbo.service.model_cache``), whatever the machine's load; runs made
before that rule (revisions before e8289b5) could differ from trial 9 or 10 on.

Written to DIR: ``search.json`` (settings, machine, invocations and every run: its
best-so-far curve, per-rollout metrics, unit-cube points, wall and rollout time, method
details, or why it failed or was skipped; a service run's ``extra.suggested_kernels``: the
kernel of the GP that suggested each rollout, ``None`` for the Sobol design), rewritten after
every run; ``search.md`` (one table per task: median and IQR of the final best per method;
the issue's "Done when" check per task; one line per ``auto`` run: its kernels, rollout by
rollout); ``search.png`` (median and interquartile band of the best so far against
rollouts, one panel per task); ``search_final.png`` (every seed's final best).

Resume: runs are keyed by (task, method, seed) within one set of settings (budget and the
methods' settings): a run already in DIR/search.json is kept and skipped; a failed or skipped
one is retried. Runs of other tasks, methods or seeds are merged into the same file, under a
lock: invocations with disjoint parts may run at the same time into the same DIR. The table
and plots always show every finished run in the file. ``--fresh`` starts the file again;
``--redo-stale`` runs the selected parts again where the file holds them from a revision whose
measured code (``MEASURED_PATHS``: the service, client, simulator, the server's launch) differs
from this checkout's, so that one method's seeds measure one code; it resumes like the rest.
A file of the first version of this benchmark (tasks ``f1``/``f2`` of one default task,
before the suite) is refused: its runs are of an older service; use another ``--out``.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import importlib.metadata
import importlib.util
import json
import logging
import math
import os
import sys
import time
import traceback
import warnings
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from typing import Any, Literal, cast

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

from benchmarks.machine_info import describe, git_revision, last_change
from benchmarks.processes import wait_idle
from benchmarks.results import write_json, write_text
from gmmbo.client.schema import GMMPolicy, Goal, KernelName, SpaceSpec
from gmmbo.client.study import Progress as TrialProgress
from gmmbo.client.study import Study
from gmmbo.client.sync import Client
from gmmbo.commands.local_service import LocalService
from gmmbo.commands.signals import sigterm_as_interrupt
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.simulator.adaptation import ADAPTATION_TASKS, AdaptationTask, adaptation_task_named
from gmmbo.simulator.suite import FAILING_TASKS, SUITE, SuiteTask, suite_task

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "search"
SCHEMA_VERSION = 2

#: The tasks a run may name: the suite (the default) and the adaptation tasks A1 and A1F
#: (issue 15: the space is built around a demonstration, which Optuna enqueues first and
#: from which CMA-ES starts, and the table adds rollouts to success; in A1F contact fails
#: the rollout), and F1, whose elbow limit fails rollouts (issue 14 part 3).
TASKS: tuple[str, ...] = SUITE + ADAPTATION_TASKS + FAILING_TASKS
#: The names of the first version of this benchmark (one default task, two objectives).
TASK_ALIASES = {"f1": "T0-f1", "f2": "T0-f2"}
SERVICE_KERNELS: tuple[KernelName, ...] = (
    "auto",
    "trajectory",
    "ppk-smooth",
    "euclidean",
    "gmm-ard",
    "gmm",
)
#: Service methods that are a kernel with study options: ``auto-tr`` is ``auto`` with a
#: trust region at TuRBO-1's defaults (issue 15 part 3).
SERVICE_VARIANTS: dict[str, tuple[KernelName, dict[str, Any]]] = {
    "auto-tr": ("auto", {"trust_region": {}}),
    # The service before issue 14 part 3: failed trials ignored (no failure model).
    "auto-nofail": ("auto", {"learn_failures": False}),
    # Adaptation tasks only (a space with a centre): within half of A1's box by PPK
    # distance (random policies of it lie at 2.3-5.0 from the demonstration, median 3.9).
    "auto-div": ("auto", {"divergence_bound": 4.0}),
}
SERVICE_METHODS: tuple[str, ...] = (*SERVICE_KERNELS, *SERVICE_VARIANTS)
#: Variants that need a space with a centre (an adaptation task): skipped on the others.
CENTRE_METHODS: tuple[str, ...] = tuple(
    m for m, (_, options) in SERVICE_VARIANTS.items() if "divergence_bound" in options
)
#: The single kernels ``auto`` is compared with in the "Done when" check.
SINGLE_KERNELS: tuple[KernelName, ...] = tuple(k for k in SERVICE_KERNELS if k != "auto")
PEERS: tuple[str, ...] = (
    "optuna-gp",
    "optuna-gp-centre",
    "ax",
    "saasbo",
    "optuna-tpe",
    "cma-es",
    "random",
)
METHODS: tuple[str, ...] = (*SERVICE_METHODS, *PEERS)
#: The peers of the "Done when" check: auto at least as good as the best of these ...
DONE_PEERS: tuple[str, ...] = ("optuna-gp", "ax", "optuna-tpe", "cma-es")
#: ... and strictly better than these.
DONE_STRICT: tuple[str, ...] = ("optuna-gp", "ax")
LABELS = {
    "auto": "gmmbo auto",
    "auto-tr": "gmmbo auto, trust region",
    "auto-nofail": "gmmbo auto, failures ignored",
    "auto-div": "gmmbo auto, divergence bound 4",
    "trajectory": "gmmbo trajectory",
    "ppk-smooth": "gmmbo ppk-smooth",
    "euclidean": "gmmbo euclidean",
    "gmm-ard": "gmmbo gmm-ard",
    "gmm": "gmmbo gmm",
    "optuna-gp": "Optuna GPSampler",
    "optuna-gp-centre": "Optuna GPSampler, centre first",
    "ax": "Ax (default GS)",
    "saasbo": "SAASBO (BoTorch)",
    "optuna-tpe": "Optuna TPE",
    "cma-es": "CMA-ES (cma)",
    "random": "random search",
}
COLOURS = {
    "auto": "#000000",
    "auto-tr": "#7f8c8d",
    "auto-nofail": "#bdc3c7",
    "auto-div": "#95a5a6",
    "trajectory": "#27ae60",
    "ppk-smooth": "#d4ac0d",
    "euclidean": "#8e44ad",
    "gmm-ard": "#c0392b",
    "gmm": "#e67e22",
    "optuna-gp": "#2471a3",
    "optuna-gp-centre": "#1a5276",
    "ax": "#5dade2",
    "saasbo": "#a04000",
    "optuna-tpe": "#17a589",
    "cma-es": "#7d6608",
    "random": "#555555",
}

FULL_BUDGET = 60
FULL_SEEDS = tuple(range(10))
QUICK_BUDGET = 5
QUICK_SEEDS = (0,)
#: Quick mode only: small designs so that every model-based method gets to its model.
QUICK_N_INITIAL = 3
QUICK_CMA_POPSIZE = 3
CMA_SIGMA0 = 0.3
#: JAX (SAASBO's NUTS, imported by Ax too) on one thread, like torch here.
XLA_ONE_THREAD = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


# --------------------------------------------------------------------------------------------
# Settings and the machine
# --------------------------------------------------------------------------------------------


ServicePace = Literal["settled", "back-to-back"]


@dataclass(frozen=True)
class SearchSettings:
    """What every run of a benchmark shares. ``None`` means the method's own default.

    Attributes:
        budget: rollouts per run.
        evaluation_seed: the ``seed`` of a run's first ``task.evaluate``; the k-th
            evaluation of a run gets ``evaluation_seed + k`` (only T4 uses it: every
            rollout draws fresh noise, and every method sees the same draws in order).
        service_pace: ``settled``: after each tell the benchmark waits until the server is
            idle (its background refit done) before the next ask, as for a robot whose
            rollout takes longer than a refit, so that every method asks with a model of
            all the data (the library peers fit on their ask path); ``back-to-back``: the
            next ask follows at once (hyperparameters and auto's kernel choice then lag
            behind the data; latency is benchmarks.latency's subject).
        service_n_initial: Sobol trials of a service study (default 8).
        optuna_n_startup_trials: random trials before TPE / the GP (Optuna's default 10).
        ax_initialization_budget: Ax's initial trials (its default: 5, the centre and 4 Sobol).
        saasbo_n_initial: Sobol points before SAASBO's first fit.
        saasbo_warmup_steps, saasbo_num_samples, saasbo_thinning, saasbo_max_tree_depth: NUTS.
        cma_popsize: CMA-ES population (cma's default 4 + ⌊3 ln d⌋).
        cma_sigma0: CMA-ES initial step, in units of the unit box.
    """

    budget: int = FULL_BUDGET
    evaluation_seed: int = 0
    service_pace: ServicePace = "settled"
    service_n_initial: int | None = None
    optuna_n_startup_trials: int | None = None
    ax_initialization_budget: int | None = None
    saasbo_n_initial: int = 8
    saasbo_warmup_steps: int = 128
    saasbo_num_samples: int = 64
    saasbo_thinning: int = 8
    saasbo_max_tree_depth: int = 6
    cma_popsize: int | None = None
    cma_sigma0: float = CMA_SIGMA0

    @classmethod
    def quick(cls) -> SearchSettings:
        return cls(
            budget=QUICK_BUDGET,
            service_n_initial=QUICK_N_INITIAL,
            optuna_n_startup_trials=QUICK_N_INITIAL,
            ax_initialization_budget=QUICK_N_INITIAL,
            # One NUTS fit per run, as short as NUTS allows: the code path, not the method.
            saasbo_n_initial=QUICK_BUDGET - 1,
            saasbo_warmup_steps=8,
            saasbo_num_samples=8,
            saasbo_thinning=2,
            saasbo_max_tree_depth=4,
            cma_popsize=QUICK_CMA_POPSIZE,
        )


def package_version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def greenlet_importable() -> bool:
    """Whether ``greenlet`` imports (Optuna's GPSampler then batches its L-BFGS-B)."""
    try:
        import greenlet  # noqa: F401
    except ImportError:
        return False
    return True


#: The libraries whose versions a search file records (``machine()``).
RECORDED_PACKAGES = (
    "botorch",
    "gpytorch",
    "optuna",
    "cma",
    "ax-platform",
    "jax",
    "numpyro",
    "greenlet",
)


def machine() -> dict[str, Any]:
    """The machine (``machine_info.describe``), torch and the peers' library versions."""
    versions = {name.replace("-", "_"): package_version(name) for name in RECORDED_PACKAGES}
    return describe(
        torch=torch.__version__,
        torch_threads=torch.get_num_threads(),
        xla_flags=os.environ.get("XLA_FLAGS"),
        **versions,
        greenlet_importable=greenlet_importable(),
        gmmbo_revision=git_revision(),
    )


# --------------------------------------------------------------------------------------------
# Tasks
# --------------------------------------------------------------------------------------------


@cache
def get_task(name: str) -> SuiteTask | AdaptationTask:
    """The suite or adaptation task ``name`` (built once per process)."""
    return adaptation_task_named(name) if name in ADAPTATION_TASKS else suite_task(name)


@cache
def get_space(name: str) -> PolicySpace:
    return PolicySpace.from_spec(get_task(name).space())


def canonical_task(name: str) -> str:
    return TASK_ALIASES.get(name, name)


# --------------------------------------------------------------------------------------------
# One run: rollouts and their record
# --------------------------------------------------------------------------------------------


@dataclass
class RunLog:
    """What one run did, rollout by rollout (in the order of evaluation)."""

    task: str
    metric: str
    goal: Goal
    values: list[float | None] = field(default_factory=list)  # the objective; None: failed
    metrics: list[dict[str, float] | None] = field(default_factory=list)  # all of them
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


def better(a: float, b: float, goal: str) -> bool:
    """Whether ``a`` is strictly better than ``b``."""
    return a < b if goal == "minimize" else a > b


class Rollouts:
    """Evaluations of a suite task that log into a :class:`RunLog`.

    ``__call__`` returns the objective, or ``None`` when the evaluation failed (the physics
    diverged, or the policy was refused); ``on_rollout`` is called after each evaluation.
    """

    def __init__(
        self,
        task: SuiteTask | AdaptationTask,
        space: PolicySpace,
        log: RunLog,
        evaluation_seed: int = 0,
        on_rollout: Callable[[], None] | None = None,
    ) -> None:
        self.task = task
        self.space = space
        self.log = log
        self.evaluation_seed = evaluation_seed
        self.on_rollout = on_rollout

    def __call__(self, policy: GMMPolicy, u: Sequence[float] | None = None) -> float | None:
        start = time.perf_counter()
        try:
            metrics = {
                k: float(v)
                for k, v in self.task.evaluate(
                    policy, seed=self.evaluation_seed + len(self.log.values)
                ).items()
            }
            value = metrics[self.log.metric]
            if not math.isfinite(value):
                raise ValueError(f"{self.log.metric} = {value}")
        except Exception as exc:  # a failed rollout is a rollout: it counts, gives nothing
            self.log.rollout_seconds += time.perf_counter() - start
            self._append(None, u, policy)
            self.log.errors.append(f"rollout {len(self.log.values)}: {type(exc).__name__}: {exc}")
            return None
        self.log.rollout_seconds += time.perf_counter() - start
        self._append(metrics, u, policy)
        return value

    def _append(
        self, metrics: dict[str, float] | None, u: Sequence[float] | None, policy: GMMPolicy
    ) -> None:
        self.log.metrics.append(metrics)
        self.log.values.append(None if metrics is None else metrics[self.log.metric])
        if u is None:
            try:
                u = self.space.encode(policy).reshape(-1).tolist()
            except Exception:  # a service policy outside the space would be a bug: keep going
                u = None
        self.log.u.append(None if u is None else [round(float(v), 6) for v in u])
        if self.on_rollout is not None:
            self.on_rollout()

    @property
    def sign(self) -> float:
        """+1 when the goal is to maximise: ``sign * value`` is to be maximised."""
        return 1.0 if self.log.goal == "maximize" else -1.0


def unit_policy(space: PolicySpace, u: Sequence[float]) -> GMMPolicy:
    """The policy of one unit-cube point (``d`` floats)."""
    return space.to_policies(torch.tensor([list(u)], dtype=DTYPE))[0]


# --------------------------------------------------------------------------------------------
# The methods
# --------------------------------------------------------------------------------------------


class SkipRun(Exception):
    """This method cannot run here (yet): the run is recorded as skipped, not failed."""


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

    def wait_idle(self) -> float:
        """Wait until the server and its fit worker stop using CPU; the seconds waited."""
        process = self.service.process if self.service is not None else None
        return wait_idle(process.pid) if process is not None else 0.0

    def close(self) -> None:
        if self.client is not None:
            self.client.close()
            self.client = None
        if self.service is not None:
            self.service.stop()
            self.service = None


def service_skip_reason(kernel: str, spec: SpaceSpec) -> str | None:
    """Why the service cannot run ``kernel`` on ``spec`` here, or ``None`` if it can."""
    if kernel == "trajectory" and spec.gmr is None:
        return "the task's space declares no gmr (the trajectory kernel needs it)"
    from gmmbo.service.bo import model

    names = tuple(getattr(model, "KERNEL_NAMES", ()))
    if kernel == "auto":
        supported = (
            "auto" in names or importlib.util.find_spec("gmmbo.service.bo.selection") is not None
        )
    else:
        supported = kernel in names
    if not supported:
        return (
            f"this service cannot fit {kernel!r} yet "
            f"(gmmbo.service.bo.model.KERNEL_NAMES = {', '.join(names) or 'none'})"
        )
    return None


def run_service(
    kernel: KernelName,
    seed: int,
    rollouts: Rollouts,
    settings: SearchSettings,
    runner: ServiceRunner,
    extra: dict[str, Any],
    trust_region: dict[str, Any] | None = None,
    learn_failures: bool = True,
    divergence_bound: float | None = None,
) -> None:
    client = runner.ensure()
    log = rollouts.log
    kwargs: dict[str, Any] = {}
    if settings.service_n_initial is not None:
        kwargs["n_initial"] = settings.service_n_initial
    suffix = ("-tr" if trust_region is not None else "") + ("" if learn_failures else "-nofail")
    suffix += "-div" if divergence_bound is not None else ""
    study = Study.create(
        client,
        f"search-{log.task}-{kernel}{suffix}-seed{seed}",
        rollouts.task.space(),
        metric=log.metric,
        goal=log.goal,
        kernel=kernel,
        seed=seed,
        trust_region=trust_region,
        learn_failures=learn_failures,
        divergence_bound=divergence_bound,
        **kwargs,
    )
    extra["study_id"] = study.id
    extra["n_initial"] = study.info.n_initial
    extra["kernel"] = study.info.kernel
    extra["learn_failures"] = study.info.learn_failures

    def evaluate(policy: GMMPolicy) -> dict[str, float]:
        if rollouts(policy) is None:
            raise RuntimeError(log.errors[-1])  # told as a failed trial
        metrics = log.metrics[-1]
        assert metrics is not None
        return metrics

    waited: list[float] = []

    def settle(_: TrialProgress) -> None:
        if settings.service_pace == "settled":
            waited.append(runner.wait_idle())

    study.optimize(evaluate, settings.budget, n_workers=1, progress=settle)
    extra["pace"] = settings.service_pace
    extra["idle_wait_s"] = round(sum(waited), 3)
    trials = study.trials()
    # Which model suggested each rollout: the kernel of the GP (for auto, the one chosen
    # then), None for the Sobol design (issue 11: where auto lost, it used another kernel).
    extra["suggested_kernels"] = [t.suggested_kernel for t in trials]
    told = [study.objective_of(t) for t in trials]
    if told != log.values:  # the service's record must be what we evaluated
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
    if method.startswith("optuna-gp"):
        sampler = optuna.samplers.GPSampler(**kwargs)
        extra["greenlet"] = greenlet_importable()
    else:
        sampler = optuna.samplers.TPESampler(**kwargs)
    extra["sampler"] = type(sampler).__name__
    extra["n_startup_trials"] = kwargs.get("n_startup_trials", 10)
    study = optuna.create_study(direction=rollouts.log.goal, sampler=sampler)
    d = rollouts.space.dim
    if rollouts.space.centre is not None:  # a space around a demonstration: try it first
        centre = rollouts.space.encode(rollouts.space.centre).tolist()
        study.enqueue_trial({f"u{i:02d}": float(v) for i, v in enumerate(centre)})
        extra["enqueued"] = "the space's centre"
    elif method == "optuna-gp-centre":  # the middle of every box, as gmmbo and Ax start
        study.enqueue_trial({f"u{i:02d}": 0.5 for i in range(rollouts.space.dim)})
        extra["enqueued"] = "the middle of the box"
    for _ in range(settings.budget):
        trial = study.ask()
        u = [trial.suggest_float(f"u{i:02d}", 0.0, 1.0) for i in range(d)]
        value = rollouts(unit_policy(rollouts.space, u), u)
        if value is None:
            study.tell(trial, state=optuna.trial.TrialState.FAIL)
        else:
            study.tell(trial, value)


def run_ax(seed: int, rollouts: Rollouts, settings: SearchSettings, extra: dict[str, Any]) -> None:
    """Ax's default generation strategy through its client API, on the unit cube."""
    try:
        from ax.api.client import Client as AxClient
        from ax.api.configs import RangeParameterConfig
        from ax.utils.common.logger import set_stderr_log_level
    except ImportError as exc:
        raise SkipRun(f"Ax is not installed ({exc}); pip install -e '.[bench]'") from exc
    set_stderr_log_level(logging.WARNING)
    d = rollouts.space.dim
    names = [f"u{i:02d}" for i in range(d)]
    client = AxClient(random_seed=seed)
    client.configure_experiment(
        parameters=[
            RangeParameterConfig(name=name, parameter_type="float", bounds=(0.0, 1.0))
            for name in names
        ],
        name=f"search-{rollouts.log.task}-seed{seed}",
    )
    # Ax's objective is a metric name, negated to minimise; "objective" is always a valid one.
    client.configure_optimization(
        objective="objective" if rollouts.log.goal == "maximize" else "-objective"
    )
    if settings.ax_initialization_budget is not None:
        client.configure_generation_strategy(
            initialization_budget=settings.ax_initialization_budget
        )
    extra["ax"] = package_version("ax-platform")
    extra["initialization_budget"] = settings.ax_initialization_budget
    nodes: list[str] = []
    while len(rollouts.log.values) < settings.budget:
        trials = client.get_next_trials(max_trials=1)
        if not trials:
            raise RuntimeError("Ax generated no trial")
        for index, parameters in trials.items():
            u = [float(parameters[name]) for name in names]  # type: ignore[arg-type]
            nodes.append(_generation_node(client, index))
            value = rollouts(unit_policy(rollouts.space, u), u)
            if value is None:
                client.mark_trial_failed(index)
            else:
                client.complete_trial(index, raw_data={"objective": value})
    extra["generation_nodes"] = nodes
    with contextlib.suppress(Exception):
        extra["generation_strategy"] = str(client._generation_strategy.name)


def _generation_node(client: Any, index: int) -> str:
    """Which node of Ax's generation strategy made trial ``index`` (private API: best effort)."""
    try:
        return str(client._experiment.trials[index].generator_runs[0]._generation_node_name)
    except Exception:
        return "?"


def run_saasbo(
    seed: int, rollouts: Rollouts, settings: SearchSettings, extra: dict[str, Any]
) -> None:
    """SAASBO: a fully Bayesian GP with the SAAS prior (NUTS) and qLogNEI, in-process."""
    try:
        from botorch.acquisition.logei import qLogNoisyExpectedImprovement
        from botorch.fit import fit_fully_bayesian_model_nuts
        from botorch.models.fully_bayesian import SaasFullyBayesianSingleTaskGP
        from botorch.models.transforms.outcome import Standardize
        from botorch.optim import optimize_acqf
    except ImportError as exc:  # pragma: no cover - botorch is a service dependency
        raise SkipRun(f"BoTorch's fully Bayesian models are not importable: {exc}") from exc
    if importlib.util.find_spec("numpyro") is None or importlib.util.find_spec("jax") is None:
        raise SkipRun("SAASBO needs jax and numpyro: pip install -e '.[bench]'")
    space = rollouts.space
    d = space.dim
    extra.update(
        n_initial=settings.saasbo_n_initial,
        warmup_steps=settings.saasbo_warmup_steps,
        num_samples=settings.saasbo_num_samples,
        thinning=settings.saasbo_thinning,
        max_tree_depth=settings.saasbo_max_tree_depth,
        num_restarts=4,
        raw_samples=256,
    )
    sobol = torch.quasirandom.SobolEngine(d, scramble=True, seed=seed)
    for u in sobol.draw(min(settings.saasbo_n_initial, settings.budget), dtype=DTYPE).tolist():
        rollouts(unit_policy(space, u), u)
    bounds = torch.stack([torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)])
    fit_seconds: list[float] = []
    acquisition_seconds: list[float] = []
    step = 0
    gp: Any = None
    while len(rollouts.log.values) < settings.budget:
        step += 1
        done = [
            (u, v)
            for u, v in zip(rollouts.log.u, rollouts.log.values, strict=True)
            if u is not None and v is not None
        ]
        if len(done) < 2:  # nothing to model yet: one more space-filling point
            u = sobol.draw(1, dtype=DTYPE)[0].tolist()
            rollouts(unit_policy(space, u), u)
            continue
        train_x = torch.tensor([u for u, _ in done], dtype=DTYPE)
        train_y = torch.tensor([[rollouts.sign * v] for _, v in done], dtype=DTYPE)
        start = time.perf_counter()
        with warnings.catch_warnings():
            # JAX runs in float32 (BoTorch's default); it says so on every conversion.
            warnings.filterwarnings("ignore", message=".*dtype float64.*", category=UserWarning)
            gp = SaasFullyBayesianSingleTaskGP(train_x, train_y, outcome_transform=Standardize(m=1))
            fit_fully_bayesian_model_nuts(
                gp,
                max_tree_depth=settings.saasbo_max_tree_depth,
                warmup_steps=settings.saasbo_warmup_steps,
                num_samples=settings.saasbo_num_samples,
                thinning=settings.saasbo_thinning,
                disable_progbar=True,
                seed=seed * 1000 + step,
            )
        middle = time.perf_counter()
        torch.manual_seed(seed * 1000 + step)
        acquisition = qLogNoisyExpectedImprovement(gp, X_baseline=train_x, prune_baseline=True)
        candidate, _ = optimize_acqf(
            acquisition, bounds=bounds, q=1, num_restarts=4, raw_samples=256
        )
        acquisition_seconds.append(round(time.perf_counter() - middle, 3))
        fit_seconds.append(round(middle - start, 3))
        u = candidate.reshape(-1).clamp(0.0, 1.0).tolist()
        rollouts(unit_policy(space, u), u)
    extra["fit_seconds"] = fit_seconds
    extra["acquisition_seconds"] = acquisition_seconds
    extra["fit_seconds_total"] = round(sum(fit_seconds), 2)
    extra["acquisition_seconds_total"] = round(sum(acquisition_seconds), 2)
    if gp is not None:  # which coordinates the last model found relevant
        with contextlib.suppress(Exception):
            extra["median_lengthscales"] = [
                round(float(v), 4) for v in gp.median_lengthscale.detach().reshape(-1)
            ]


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
    space = rollouts.space
    if space.centre is not None:  # a space around a demonstration: start from it
        x0, where = space.encode(space.centre).numpy(), "the space's centre"
    else:
        x0, where = np.full(d, 0.5), "box centre"
    es = cma.CMAEvolutionStrategy(x0, settings.cma_sigma0, options)
    extra.update(popsize=int(es.popsize), sigma0=settings.cma_sigma0, x0=where)
    sign = -rollouts.sign  # cma minimises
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


def new_results(settings: SearchSettings) -> dict[str, Any]:
    return {
        "schema_version": SCHEMA_VERSION,
        "settings": asdict(settings),
        "runs": [],
        "invocations": [],
    }


def read_results(path: Path, settings: SearchSettings) -> dict[str, Any]:
    """The file's content, checked against ``settings``.

    Raises:
        SystemExit: the file is of another version or holds other settings.
    """
    results: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    if results.get("schema_version") != SCHEMA_VERSION:
        raise SystemExit(
            f"{path} is a results file of version {results.get('schema_version')} (tasks "
            "f1/f2 of the default task, before the suite, and an older service), not "
            f"{SCHEMA_VERSION}: use another --out or --fresh"
        )
    if results.get("settings") != asdict(settings):
        raise SystemExit(
            f"{path} holds runs with settings {results.get('settings')}, not "
            f"{asdict(settings)}: use another --out or --fresh"
        )
    results.setdefault("invocations", [])
    return results


def load_results(path: Path, settings: SearchSettings, fresh: bool) -> dict[str, Any]:
    """The results file's runs if it exists with the same settings, else a new one."""
    if path.exists() and not fresh:
        return read_results(path, settings)
    return new_results(settings)


@contextlib.contextmanager
def locked(path: Path) -> Iterator[None]:
    """An exclusive lock beside ``path`` (parallel invocations merge, one at a time)."""
    with open(path.with_name(path.name + ".lock"), "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def strict_json(value: Any) -> Any:
    """``value`` with NaN and infinities as None: the file stays standard JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def _order(run: dict[str, Any]) -> tuple[int, int, int]:
    task = TASKS.index(run["task"]) if run["task"] in TASKS else len(TASKS)
    method = METHODS.index(run["method"]) if run["method"] in METHODS else len(METHODS)
    return (task, method, int(run["seed"]))


def save_results(
    path: Path, results: dict[str, Any], mine: set[tuple[str, str, int]] | None = None
) -> None:
    """Merge ``results`` into the file under a lock and write it atomically.

    Runs of the file that this invocation did not produce (``mine``: their keys) are kept,
    so that invocations of disjoint parts can share DIR; ``results`` is updated in place to
    the merged content.
    """
    mine = mine or set()
    with locked(path):
        if path.exists():
            with contextlib.suppress(json.JSONDecodeError, OSError):
                on_disk = json.loads(path.read_text(encoding="utf-8"))
                if (
                    on_disk.get("schema_version") == SCHEMA_VERSION
                    and on_disk.get("settings") == results["settings"]
                ):
                    runs = {run_key(r): r for r in on_disk.get("runs", [])}
                    for run in results["runs"]:
                        key = run_key(run)
                        if key in mine or key not in runs:
                            runs[key] = run
                    results["runs"] = list(runs.values())
                    ours = {inv.get("id") for inv in results["invocations"]}
                    results["invocations"] = [
                        *(i for i in on_disk.get("invocations", []) if i.get("id") not in ours),
                        *results["invocations"],
                    ]
                    results["invocations"].sort(key=lambda i: str(i.get("started")))
        results["runs"].sort(key=_order)
        write_json(path, strict_json(results), indent=1, allow_nan=False)


# --------------------------------------------------------------------------------------------
# Running them all
# --------------------------------------------------------------------------------------------


def one_run(
    task_name: str,
    method: str,
    seed: int,
    settings: SearchSettings,
    runner: ServiceRunner,
    on_rollout: Callable[[], None],
    revision: str | None = None,
) -> dict[str, Any]:
    """Run one (task, method, seed) and return its record; a failure is recorded, not raised.

    ``revision``: the gmmbo revision the run measures (recorded with it, since one file
    gathers runs of many invocations and the service's code changes between them).
    """
    task = get_task(task_name)
    space = get_space(task_name)
    log = RunLog(task=task_name, metric=task.metric, goal=task.goal)
    rollouts = Rollouts(task, space, log, settings.evaluation_seed, on_rollout)
    extra: dict[str, Any] = {}
    error: str | None = None
    skipped: str | None = None
    start = time.perf_counter()
    try:
        if method in SERVICE_METHODS:
            kernel, options = SERVICE_VARIANTS.get(method, (cast(KernelName, method), {}))
            reason = service_skip_reason(kernel, task.space())
            if method in CENTRE_METHODS and task.space().centre is None:
                reason = "the task's space has no centre to bound the divergence from"
            if reason is not None:
                raise SkipRun(reason)
            runner.ensure()  # a (re)start of the service is not the run's time
            start = time.perf_counter()
            run_service(kernel, seed, rollouts, settings, runner, extra, **options)
        elif method.startswith("optuna-"):
            run_optuna(method, seed, rollouts, settings, extra)
        elif method == "ax":
            run_ax(seed, rollouts, settings, extra)
        elif method == "saasbo":
            run_saasbo(seed, rollouts, settings, extra)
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
    except SkipRun as exc:
        skipped = str(exc)
    except Exception as exc:
        error = f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=6)}"
        if method in SERVICE_METHODS:
            error += f"\nservice log:\n{runner.log_tail()}"
    wall = time.perf_counter() - start
    if method in SERVICE_METHODS and error is None and "study_id" in extra:
        # After the clock: what the final GP says (its kernel, which component matters).
        with contextlib.suppress(Exception):
            assert runner.client is not None
            model = runner.client.model(extra["study_id"])
            extra["model"] = model.model_dump(mode="json")
    status = "skipped" if skipped is not None else "ok" if error is None else "failed"
    return {
        "task": task_name,
        "metric": task.metric,
        "goal": log.goal,
        "method": method,
        "seed": seed,
        "status": status,
        "error": skipped if skipped is not None else error,
        "budget": settings.budget,
        "best_so_far": log.best_so_far(),
        "values": log.values,
        "metrics": log.metrics,
        "failed_rollouts": sum(v is None for v in log.values),
        "rollout_errors": log.errors[:10],
        "wall_time_s": round(wall, 4),
        "rollout_time_s": round(log.rollout_seconds, 4),
        "u": log.u,
        "extra": extra,
        "revision": revision,
        "finished_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }


#: The code a run measures besides the packages it records (``RECORDED_PACKAGES``: torch,
#: BoTorch, Optuna ... each run's versions are in the file): the service, its client and
#: schema, the simulator's tasks and the local server's launch. Commits that touch none of
#: them (docs, benchmarks, the CLI's other commands, dev tools) leave a run current.
MEASURED_PATHS: tuple[str, ...] = (
    "service",
    "client",
    "simulator",
    "commands/local_service.py",
    "commands/cli.py",
)


def measured_code(revision: str | None) -> str | None:
    """The last commit at or before ``revision`` that changed ``MEASURED_PATHS``: two runs
    measured the same code when theirs are equal (``None``: unknown, never equal)."""
    return last_change(revision, MEASURED_PATHS) if revision else None


def run_revision(run: dict[str, Any], invocations: Sequence[dict[str, Any]]) -> str | None:
    """The gmmbo revision a run measured: its own record, or for a run recorded before runs
    carried one, that of the last invocation started before the run finished and naming
    its method (or every method); ``None`` if none is known."""
    if run.get("revision"):
        return str(run["revision"])
    finished = run.get("finished_at") or ""
    best: str | None = None
    for invocation in sorted(invocations, key=lambda i: i.get("started", "")):
        if invocation.get("started", "") > finished:
            break
        argv = invocation.get("argv", [])
        methods = argv[argv.index("--methods") + 1].split(",") if "--methods" in argv else None
        if methods is None or run["method"] in methods:
            best = invocation.get("machine", {}).get("gmmbo_revision")
    return best


def revision_lines(results: dict[str, Any]) -> list[str]:
    """Per service method: how many finished runs measured each gmmbo revision (the peers'
    code does not change with it)."""
    counts: dict[str, Counter[str]] = {}
    for run in results["runs"]:
        if run["method"] in SERVICE_METHODS and run["status"] == "ok":
            revision = run_revision(run, results["invocations"]) or "unknown"
            counts.setdefault(run["method"], Counter())[revision] += 1
    return [
        f"- {method}: " + ", ".join(f"`{rev}` ×{n}" for rev, n in sorted(revs.items()))
        for method, revs in sorted(counts.items())
    ]


def run_all(
    out: Path,
    settings: SearchSettings,
    tasks: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    fresh: bool,
    console: Console,
    redo_stale: bool = False,
) -> dict[str, Any]:
    path = out / "search.json"
    with locked(path):
        results = load_results(path, settings, fresh)
    current = measured_code(git_revision())

    def stale(run: dict[str, Any]) -> bool:
        return (
            current is None or measured_code(run_revision(run, results["invocations"])) != current
        )

    done = {
        run_key(r) for r in results["runs"] if r["status"] == "ok" and not (redo_stale and stale(r))
    }
    # Seed-major: a partial benchmark has every method on its first seeds.
    todo = [(t, m, s) for s in seeds for t in tasks for m in methods if (t, m, s) not in done]
    skipped = len(tasks) * len(methods) * len(seeds) - len(todo)
    if skipped:
        console.print(f"{skipped} runs already in {path}: kept", soft_wrap=True)
    started = datetime.now(UTC).isoformat(timespec="seconds")
    results["invocations"].append(
        {
            "id": f"{started}-{os.getpid()}",
            "started": started,
            "argv": sys.argv[1:],
            "machine": machine(),
        }
    )
    invocation = results["invocations"][-1]
    mine: set[tuple[str, str, int]] = set()
    if fresh:  # the old file's runs go: everything in it now is this invocation's
        mine = {run_key(r) for r in results["runs"]}
        with locked(path):
            path.unlink(missing_ok=True)
    save_results(path, results, mine)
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
                    runner,
                    lambda: bar.advance(bar_id),
                    revision=invocation["machine"].get("gmmbo_revision"),
                )
                bar.update(bar_id, completed=(i + 1) * settings.budget)
                mine.add(run_key(run))
                results["runs"] = [r for r in results["runs"] if run_key(r) != run_key(run)]
                results["runs"].append(run)
                invocation["seconds"] = round(time.perf_counter() - start, 1)
                save_results(path, results, mine)
                if run["status"] != "skipped":
                    seconds.setdefault(method, []).append(run["wall_time_s"])
                final = run["best_so_far"][-1] if run["best_so_far"] else None
                metric = run["metric"]
                status = (
                    f"best {metric} {final:.4g}" if final is not None else "no completed rollout"
                )
                if run["status"] == "failed":
                    status = f"[red]FAILED[/red] {run['error'].splitlines()[0]}"
                elif run["status"] == "skipped":
                    status = f"[yellow]skipped[/yellow]: {run['error']}"
                cost = ""
                if method == "saasbo" and run["status"] == "ok":
                    cost = (
                        f" (NUTS {run['extra']['fit_seconds_total']:.0f} s, acquisition "
                        f"{run['extra']['acquisition_seconds_total']:.0f} s)"
                    )
                remaining = eta(todo[i + 1 :], seconds)
                bar.console.print(
                    f"[{i + 1}/{len(todo)}] {task_name} {method:<10} seed {seed}: {status}, "
                    f"{run['wall_time_s']:.1f} s{cost} (rollouts {run['rollout_time_s']:.2f} s); "
                    f"elapsed {time.perf_counter() - start:.0f} s, "
                    f"estimated remaining {remaining:.0f} s",
                    soft_wrap=True,
                )
    finally:
        runner.close()
        invocation["seconds"] = round(time.perf_counter() - start, 1)
    return results


def eta(todo: Sequence[tuple[str, str, int]], seconds: dict[str, list[float]]) -> float:
    """Seconds left: each method's mean run time so far (the overall mean for the others)."""
    if not seconds:
        return math.nan
    overall = float(np.mean([s for values in seconds.values() for s in values]))
    return sum(float(np.mean(seconds[m])) if m in seconds else overall for _, m, _ in todo)


# --------------------------------------------------------------------------------------------
# Summary, "Done when", tables and plots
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


def reached(curve: np.ndarray, target: float, goal: str) -> np.ndarray:
    """Booleans: where ``curve`` is at least as good as ``target`` (NaN never is)."""
    return curve <= target if goal == "minimize" else curve >= target


def first_reach(curve: np.ndarray, target: float, goal: str) -> int | None:
    """The first rollout count (1-based) at which ``curve`` reaches ``target``, else None."""
    hits = np.flatnonzero(reached(curve, target, goal))
    return int(hits[0]) + 1 if hits.size else None


def rollouts_to_reach(curves: np.ndarray, target: float, goal: str) -> dict[str, Any]:
    """How fast ``seeds x budget`` curves reach ``target``.

    ``median_curve``: the first rollout count at which the median over seeds of the best so
    far reaches it (None if it never does): when half the runs have got there. (The median of
    the per-seed counts would call random search's own final median unreached whenever the
    number of seeds is even, since exactly half its runs end beyond it.) ``per_seed``: each
    seed's first rollout count; ``n_reached``: how many seeds get there within the budget.
    """
    if not curves.size or not math.isfinite(target):
        return {"median_curve": None, "per_seed": [], "n_reached": 0, "n_seeds": 0}
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns: no value yet
        median = np.nanmedian(curves, axis=0)
    per_seed = [first_reach(curve, target, goal) for curve in curves]
    return {
        "median_curve": first_reach(median, target, goal),
        "per_seed": per_seed,
        "n_reached": sum(c is not None for c in per_seed),
        "n_seeds": len(per_seed),
    }


def task_info(results: dict[str, Any], task: str) -> dict[str, str]:
    """The task's metric, goal and description, from its runs (else from the suite)."""
    run = next((r for r in results["runs"] if r["task"] == task), None)
    info = {"metric": "", "goal": "minimize", "description": ""}
    with contextlib.suppress(Exception):
        suite = get_task(task)
        info = {"metric": suite.metric, "goal": suite.goal, "description": suite.description}
    if run is not None:
        info["metric"], info["goal"] = run["metric"], run["goal"]
    return info


def summary(results: dict[str, Any]) -> dict[str, Any]:
    """Per task and method: final median and quartiles, rollouts to reach random search's
    final median, wall and rollout time (medians over seeds), runs finished, failed and
    skipped; per task the "Done when" check."""
    budget = results["settings"]["budget"]
    out: dict[str, Any] = {}
    tasks = [t for t in TASKS if any(r["task"] == t for r in results["runs"])]
    for task in tasks:
        info = task_info(results, task)
        goal = info["goal"]
        present = [
            m
            for m in METHODS
            if any(r["task"] == task and r["method"] == m for r in results["runs"])
        ]
        random_curves = curves_of(results, task, "random")
        target = float(np.median(random_curves[:, -1])) if random_curves.size else math.nan
        success: float | None = getattr(get_task(task), "success_cost", None)
        rows = {}
        for method in present:
            runs = [r for r in results["runs"] if r["task"] == task and r["method"] == method]
            ok = [r for r in runs if r["status"] == "ok"]
            curves = curves_of(results, task, method)
            final = curves[:, -1] if curves.size else np.array([])
            final = final[np.isfinite(final)]
            q1, med, q3 = (
                np.percentile(final, [25, 50, 75]).tolist() if final.size else [math.nan] * 3
            )
            row: dict[str, Any] = {
                "n_runs": len(ok),
                "n_failed_runs": sum(r["status"] == "failed" for r in runs),
                "n_skipped_runs": sum(r["status"] == "skipped" for r in runs),
                "failed_runs": [
                    {"seed": r["seed"], "error": (r["error"] or "").splitlines()[0]}
                    for r in runs
                    if r["status"] == "failed"
                ],
                "skipped_because": sorted(
                    {r["error"] or "" for r in runs if r["status"] == "skipped"}
                ),
                "failed_rollouts": int(sum(r["failed_rollouts"] for r in ok)),
                "final_median": med,
                "final_q1": q1,
                "final_q3": q3,
                "to_random_median": rollouts_to_reach(curves, target, goal),
                "to_success": rollouts_to_reach(curves, success, goal)
                if success is not None
                else None,
                "wall_time_s_median": float(np.median([r["wall_time_s"] for r in ok]))
                if ok
                else math.nan,
                "rollout_time_s_median": float(np.median([r["rollout_time_s"] for r in ok]))
                if ok
                else math.nan,
            }
            if method == "saasbo" and ok:
                row["nuts_s_median"] = float(
                    np.median([r["extra"].get("fit_seconds_total", math.nan) for r in ok])
                )
                row["acquisition_s_median"] = float(
                    np.median([r["extra"].get("acquisition_seconds_total", math.nan) for r in ok])
                )
            if method.startswith("optuna-gp") and ok:
                row["greenlet"] = sorted({bool(r["extra"].get("greenlet")) for r in ok})
            rows[method] = row
        block = {
            **info,
            "random_final_median": target,
            "budget": budget,
            "rows": rows,
        }
        block["done_when"] = done_when(block)
        out[task] = block
    return out


def _finite(row: dict[str, Any] | None) -> bool:
    return row is not None and row["n_runs"] > 0 and math.isfinite(row["final_median"])


def at_least_as_good(a: float, b: float, goal: str) -> bool:
    return a <= b if goal == "minimize" else a >= b


def within_iqr(value: float, row: dict[str, Any]) -> bool:
    return bool(row["final_q1"] <= value <= row["final_q3"])


def beyond_iqr(value: float, row: dict[str, Any], goal: str) -> bool:
    """``value`` is better than the whole interquartile range of ``row``."""
    return value < row["final_q1"] if goal == "minimize" else value > row["final_q3"]


def best_of(rows: dict[str, Any], names: Sequence[str], goal: str) -> str | None:
    """The method of ``names`` with the best final median (None if none ran)."""
    present = [m for m in names if _finite(rows.get(m))]
    if not present:
        return None
    sign = 1.0 if goal == "minimize" else -1.0
    return min(present, key=lambda m: sign * rows[m]["final_median"])


def done_when(block: dict[str, Any]) -> dict[str, Any]:
    """Issue 11's "Done when", computed from a task's final bests (medians and IQRs over seeds).

    * ``as_good_as_best_peer``: auto's median is at least as good as the best median of
      optuna-gp, ax, optuna-tpe and cma-es (those that ran), or inside that peer's IQR;
    * ``better_than_<peer>`` for optuna-gp and ax: auto's median is better than the peer's
      whole IQR (strictly better, outside it); ``better_than_gp_peers``: both (``None`` if
      one of them did not run);
    * ``within_best_kernel``: auto's median is inside the IQR of the best single kernel
      (trajectory, ppk-smooth, euclidean, gmm-ard, gmm: the best median), or better than it.

    ``None`` where a method needed for the check has no finished run.
    """
    rows, goal = block["rows"], block["goal"]
    out: dict[str, Any] = {
        "auto_median": math.nan,
        "best_peer": None,
        "as_good_as_best_peer": None,
        "better_than_gp_peers": None,
        "best_kernel": None,
        "within_best_kernel": None,
    }
    for name in DONE_STRICT:
        out[f"better_than_{name}"] = None
    auto = rows.get("auto")
    if not _finite(auto):
        return out
    assert auto is not None
    value = auto["final_median"]
    out["auto_median"] = value
    peer = best_of(rows, DONE_PEERS, goal)
    if peer is not None:
        out["best_peer"] = peer
        out["as_good_as_best_peer"] = at_least_as_good(
            value, rows[peer]["final_median"], goal
        ) or within_iqr(value, rows[peer])
    strict = []
    for name in DONE_STRICT:
        if _finite(rows.get(name)):
            out[f"better_than_{name}"] = beyond_iqr(value, rows[name], goal)
        strict.append(out[f"better_than_{name}"])
    if all(s is not None for s in strict):
        out["better_than_gp_peers"] = all(strict)
    kernel = best_of(rows, SINGLE_KERNELS, goal)
    if kernel is not None:
        out["best_kernel"] = kernel
        row = rows[kernel]
        out["within_best_kernel"] = within_iqr(value, row) or at_least_as_good(
            value, row["final_median"], goal
        )
    return out


def _number(value: float, digits: int = 4) -> str:
    return "—" if value is None or not math.isfinite(value) else f"{value:.{digits}g}"


def _yes_no(value: bool | None) -> str:
    return "n/a" if value is None else "**yes**" if value else "no"


def task_table(task: str, block: dict[str, Any]) -> str:
    """One task's markdown table: a row per method."""
    direction = "maximised" if block["goal"] == "maximize" else "minimised"
    lines = [
        f"### {task}: {block['metric']}, {direction}",
        "",
        block.get("description", ""),
        "",
        "| method | runs | final best, median | IQR | rollouts to random's final median "
        "| wall time per run (s) | of which rollouts (s) |",
        "|---|---:|---:|---|---:|---:|---:|",
    ]
    for method, row in block["rows"].items():
        reach_text = _reach_text(row["to_random_median"], block["budget"])
        runs = f"{row['n_runs']}"
        if row["n_failed_runs"]:
            runs += f" (+{row['n_failed_runs']} failed)"
        if row["n_skipped_runs"]:
            runs += f" (+{row['n_skipped_runs']} skipped)"
        wall = _number(row["wall_time_s_median"], 3)
        if "nuts_s_median" in row:
            wall += f" (NUTS {_number(row['nuts_s_median'], 3)})"
        label = LABELS[method]
        if method.startswith("optuna-gp") and "greenlet" in row:
            label += " (greenlet)" if row["greenlet"] == [True] else " (no greenlet)"
        lines.append(
            f"| {label} | {runs} | {_number(row['final_median'])} | "
            f"{_number(row['final_q1'])}–{_number(row['final_q3'])} | {reach_text} | "
            f"{wall} | {_number(row['rollout_time_s_median'], 2)} |"
        )
    successes = [
        f"{LABELS[m]} {_reach_text(row['to_success'], block['budget'])}"
        for m, row in block["rows"].items()
        if row.get("to_success")
    ]
    if successes:
        lines += ["", "Rollouts to success (no contact, within 1 cm): " + "; ".join(successes)]
    return "\n".join(lines)


def _reach_text(reach: dict[str, Any], budget: int) -> str:
    """``12 (7/10)``: when the median run got there, and how many seeds did."""
    if not reach["n_seeds"]:
        return "—"
    first = f">{budget}" if reach["median_curve"] is None else str(reach["median_curve"])
    return f"{first} ({reach['n_reached']}/{reach['n_seeds']})"


def done_table(stats: dict[str, Any]) -> str:
    """The "Done when" check, a row per task."""
    lines = [
        "| task | auto, median | best peer (median) | auto ≥ best peer or in its IQR "
        "| auto beyond optuna-gp's IQR | auto beyond ax's IQR "
        "| best single kernel (median) | auto in its IQR (or better) |",
        "|---|---:|---|:---:|:---:|:---:|---|:---:|",
    ]
    for task, block in stats.items():
        done, rows = block["done_when"], block["rows"]
        peer, kernel = done["best_peer"], done["best_kernel"]
        peer_text = f"{peer} ({_number(rows[peer]['final_median'])})" if peer else "—"
        kernel_text = f"{kernel} ({_number(rows[kernel]['final_median'])})" if kernel else "—"
        lines.append(
            f"| {task} | {_number(done['auto_median'])} | {peer_text} | "
            f"{_yes_no(done['as_good_as_best_peer'])} | "
            f"{_yes_no(done['better_than_optuna-gp'])} | {_yes_no(done['better_than_ax'])} | "
            f"{kernel_text} | {_yes_no(done['within_best_kernel'])} |"
        )
    return "\n".join(lines)


def f1_bound() -> float:
    """(l1 l2)², the largest det(JᵀJ) of the arm: f1 can never exceed it."""
    l1, l2 = get_task("T0-f1").reaching_task.config.rollout.arm.lengths
    return (l1 * l2) ** 2


def plotted(task: str, metric: str, goal: str, curves: np.ndarray) -> tuple[np.ndarray, str]:
    """What a panel shows of ``curves``: f1 (maximised, bounded) as the gap to its bound, so
    that it goes down on a log scale; other objectives as they are."""
    if metric == "f1" and goal == "maximize":
        bound = f1_bound()
        return bound - curves, f"(l1 l2)² − best f1   [(l1 l2)² = {bound:.4g}]"
    return curves, f"best {metric} so far"


def _grid(n: int) -> tuple[int, int]:
    columns = min(4, max(n, 1))
    return math.ceil(max(n, 1) / columns), columns


def plot_curves(results: dict[str, Any], path: Path) -> None:
    """Median and interquartile band of the best so far, per method; one panel per task."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tasks = [t for t in TASKS if any(r["task"] == t for r in results["runs"])]
    nrows, ncols = _grid(len(tasks))
    fig = Figure(figsize=(4.6 * ncols, 3.8 * nrows + 0.6), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    for ax in axes[len(tasks) :]:
        ax.set_axis_off()
    handles: dict[str, Any] = {}
    for ax, task in zip(axes, tasks, strict=False):
        info = task_info(results, task)
        n_seeds = 0
        # A log axis needs a positive value: not one for a task whose rollouts all failed.
        positive, plotted_any = True, False
        for method in METHODS:
            curves = curves_of(results, task, method)
            if not curves.size:
                continue
            curves, ylabel = plotted(task, info["metric"], info["goal"], curves)
            n_seeds = max(n_seeds, curves.shape[0])
            x = np.arange(1, curves.shape[1] + 1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: no value yet
                q1, med, q3 = np.nanpercentile(curves, [25, 50, 75], axis=0)
            finite = curves[np.isfinite(curves)]
            plotted_any = plotted_any or finite.size > 0
            positive = positive and bool(np.all(finite > 0))
            service = method in SERVICE_METHODS
            (line,) = ax.plot(
                x,
                med,
                color=COLOURS[method],
                lw=2.2 if method == "auto" else 1.6 if service else 1.3,
                ls="-" if service or method == "random" else "--",
                label=LABELS[method],
            )
            handles[method] = line
            ax.fill_between(x, q1, q3, color=COLOURS[method], alpha=0.10, lw=0)
            ax.set_ylabel(ylabel, fontsize=8)
        if positive and plotted_any:
            ax.set_yscale("log")
        ax.set_xlabel("rollouts")
        direction = "max" if info["goal"] == "maximize" else "min"
        ax.set_title(f"{task}: {info['metric']} ({direction}), {n_seeds} seeds", fontsize=9)
        ax.grid(True, which="both", alpha=0.25)
        ax.set_xlim(1, results["settings"]["budget"])
    if handles:
        fig.legend(
            [handles[m] for m in METHODS if m in handles],
            [LABELS[m] for m in METHODS if m in handles],
            loc="outside lower center",
            ncol=max(2, min(len(handles), int(4.6 * ncols / 1.5))),
            fontsize=8,
        )
    fig.suptitle("best so far: median and interquartile band over seeds", fontsize=10)
    fig.savefig(path)


def plot_finals(results: dict[str, Any], path: Path) -> None:
    """Every seed's final best, per method (dots) with the median (bar); a panel per task."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tasks = [t for t in TASKS if any(r["task"] == t for r in results["runs"])]
    nrows, ncols = _grid(len(tasks))
    fig = Figure(figsize=(4.6 * ncols, 3.6 * nrows), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False).reshape(-1)
    for ax in axes[len(tasks) :]:
        ax.set_axis_off()
    budget = results["settings"]["budget"]
    for ax, task in zip(axes, tasks, strict=False):
        info = task_info(results, task)
        positive, plotted_any = True, False
        ylabel = ""
        for i, method in enumerate(METHODS):
            curves = curves_of(results, task, method)
            if not curves.size:
                continue
            curves, ylabel = plotted(task, info["metric"], info["goal"], curves)
            final = curves[:, -1]
            final = final[np.isfinite(final)]
            if not final.size:
                continue
            positive, plotted_any = positive and bool(np.all(final > 0)), True
            jitter = np.linspace(-0.15, 0.15, final.size) if final.size > 1 else np.zeros(1)
            ax.scatter(i + jitter, final, s=12, color=COLOURS[method], alpha=0.8)
            ax.hlines(np.median(final), i - 0.3, i + 0.3, color="black", lw=1.4)
        ax.set_xticks(range(len(METHODS)), [LABELS[m] for m in METHODS], fontsize=6, rotation=60)
        if positive and plotted_any:
            ax.set_yscale("log")
        ax.grid(True, axis="y", which="both", alpha=0.25)
        ax.set_ylabel(ylabel.replace("so far", f"after {budget}"), fontsize=8)
        ax.set_title(f"{task}: every seed's final best (bar: median)", fontsize=9)
    fig.savefig(path)


def kernel_runs(kernels: Sequence[str | None]) -> str:
    """``sobol×8, euclidean×2, trajectory×50``: a run's kernels, rollout by rollout."""
    out: list[str] = []
    previous, count = "", 0
    for kernel in [k or "sobol" for k in kernels]:
        if kernel != previous and count:
            out.append(f"{previous}×{count}")
            count = 0
        previous, count = kernel, count + 1
    if count:
        out.append(f"{previous}×{count}")
    return ", ".join(out)


def kernel_use_lines(results: dict[str, Any]) -> list[str]:
    """One line per finished ``auto`` run that recorded its suggesting kernels."""
    return [
        f"- {run['task']} seed {run['seed']}: {kernel_runs(run['extra']['suggested_kernels'])}"
        for run in sorted(results["runs"], key=_order)
        if run["method"] == "auto"
        and run["status"] == "ok"
        and run["extra"].get("suggested_kernels") is not None
    ]


def report(results: dict[str, Any], out: Path, console: Console) -> str:
    """Write search.md, search.png and search_final.png from every finished run."""
    stats = summary(results)
    parts = [
        "## Done when (issue 11), per task",
        "",
        done_table(stats),
        "",
        "Computed from the final best after "
        f"{results['settings']['budget']} rollouts, median and IQR over the seeds of each "
        "method. *auto ≥ best peer*: auto's median is at least as good as the best median of "
        f"{', '.join(DONE_PEERS)} (in the task's goal direction), or inside that peer's IQR. "
        "*Beyond optuna-gp's / ax's IQR*: auto's median is better than the peer's whole "
        "interquartile range (strictly better). *Best single kernel*: the best median among "
        f"the service's {', '.join(SINGLE_KERNELS)}. n/a: a method the check needs has no "
        "finished run.",
        "",
    ]
    for task, block in stats.items():
        parts += [task_table(task, block), ""]
    parts.append(
        "'rollouts to random's final median': the first rollout at which the method's median "
        "best so far (over seeds) is at least as good as random search's median final best, "
        f"'>{results['settings']['budget']}' if it never is; in brackets, how many seeds' runs "
        "get there within the budget. Wall time: median per run, the service's including HTTP "
        "and its background fits; SAASBO's NUTS seconds in brackets."
    )
    kernels = kernel_use_lines(results)
    if kernels:
        parts += [
            "",
            "auto's kernel, rollout by rollout (the kernel of the GP that suggested each "
            "rollout, in runs; `sobol`: the initial design):",
            "",
            *kernels,
        ]
    revisions = revision_lines(results)
    if revisions:
        parts += [
            "",
            "The service's runs by gmmbo revision (runs recorded before runs carried their "
            "revision: that of the invocation that ran them). One file gathers invocations "
            "of several sessions, so a service method's seeds may measure different code:",
            "",
            *revisions,
        ]
    failures = [
        f"- {task} {method} seed {f['seed']}: {f['error']}"
        for task, block in stats.items()
        for method, row in block["rows"].items()
        for f in row["failed_runs"]
    ]
    skips = [
        f"- {task} {method}: {reason}"
        for task, block in stats.items()
        for method, row in block["rows"].items()
        for reason in row["skipped_because"]
    ]
    if failures:
        parts += ["", "Failed runs:", *failures]
    if skips:
        parts += ["", "Skipped runs (retried by the next invocation):", *skips]
    body = "\n".join(parts) + "\n"
    write_text(out / "search.md", body)
    results["summary"] = stats
    plot_curves(results, out / "search.png")
    plot_finals(results, out / "search_final.png")
    print(body, flush=True)
    return body


# --------------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------------


def parse_list(
    text: str, allowed: Sequence[str], what: str, aliases: dict[str, str] | None = None
) -> list[str]:
    aliases = aliases or {}
    items = [aliases.get(i.strip(), i.strip()) for i in text.split(",") if i.strip()]
    unknown = [item for item in items if item not in allowed]
    if unknown or not items:
        raise argparse.ArgumentTypeError(f"{what}: {unknown or text!r}; choose from {allowed}")
    return list(dict.fromkeys(items))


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
    parser.add_argument(
        "--quick", action="store_true", help="budget 5, seed 0, tiny designs (the tests)"
    )
    parser.add_argument(
        "--methods",
        type=lambda s: parse_list(s, METHODS, "--methods"),
        default=None,
        help=f"comma-separated, default all: {','.join(METHODS)}",
    )
    parser.add_argument(
        "--tasks",
        type=lambda s: parse_list(s, TASKS, "--tasks", TASK_ALIASES),
        default=None,
        help=f"comma-separated, default the suite: {','.join(SUITE)} (f1, f2: T0-f1, T0-f2); "
        f"also {','.join(ADAPTATION_TASKS + FAILING_TASKS)}",
    )
    parser.add_argument("--seeds", type=parse_seeds, default=None, help="e.g. 0-9 or 0,3,5")
    parser.add_argument("--budget", type=int, default=None, help="rollouts per run")
    parser.add_argument(
        "--cma-sigma0",
        type=float,
        default=None,
        help=f"CMA-ES's initial step in units of the unit box (default {CMA_SIGMA0}; "
        "smaller to adapt a demonstration, e.g. 0.1 on A1)",
    )
    parser.add_argument(
        "--pace",
        choices=["settled", "back-to-back"],
        default="settled",
        help="service methods: wait for the server's refit after each tell (settled, the "
        "default: a robot whose rollout outlasts a refit) or ask at once (back-to-back)",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="discard the runs already in DIR/search.json"
    )
    parser.add_argument(
        "--redo-stale",
        action="store_true",
        help="run the selected parts again where the file holds them from a revision whose "
        "service, client or simulator code differs from this checkout's (each replaced when "
        "its new run ends; resumable)",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="only redraw the table and plots"
    )
    parser.add_argument(
        "--model-check",
        action="store_true",
        help="moved: python -m benchmarks.modelcheck (held-out R² of every kernel)",
    )
    args = parser.parse_args(argv)
    if args.model_check:
        parser.error("--model-check moved to its own benchmark: python -m benchmarks.modelcheck")
    torch.set_num_threads(1)
    os.environ.setdefault("XLA_FLAGS", XLA_ONE_THREAD)  # before jax is imported (Ax, SAASBO)
    settings = SearchSettings.quick() if args.quick else SearchSettings()
    if args.budget is not None:
        if args.budget < 1:
            parser.error("--budget: at least 1")
        settings = SearchSettings(**{**asdict(settings), "budget": args.budget})
    settings = SearchSettings(**{**asdict(settings), "service_pace": args.pace})
    if args.cma_sigma0 is not None:
        if not 0 < args.cma_sigma0 <= 1:
            parser.error("--cma-sigma0: in (0, 1]")
        settings = SearchSettings(**{**asdict(settings), "cma_sigma0": args.cma_sigma0})
    seeds = args.seeds or list(QUICK_SEEDS if args.quick else FULL_SEEDS)
    tasks = args.tasks or list(SUITE)
    methods = args.methods or list(METHODS)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    console = Console(stderr=False)
    path = out / "search.json"
    interrupted = False
    if args.report_only:
        results = load_results(path, settings, fresh=False)
    else:
        try:
            with sigterm_as_interrupt():
                results = run_all(
                    out, settings, tasks, methods, seeds, args.fresh, console, args.redo_stale
                )
        except KeyboardInterrupt:
            interrupted = True
            console.print("[yellow]interrupted: the finished runs are in search.json[/yellow]")
            with locked(path):
                results = load_results(path, settings, fresh=False)
    if results["runs"]:
        report(results, out, console)
    with contextlib.suppress(Exception):  # the summary is derived: never fail the run on it
        save_results(path, results)
    console.print(f"wrote {out}/search.json, search.md, search.png, search_final.png")
    failed = sum(r["status"] == "failed" for r in results["runs"])
    if failed:
        console.print(f"[red]{failed} run(s) failed: see search.md[/red]")
    return 130 if interrupted else 0


if __name__ == "__main__":
    raise SystemExit(main())
