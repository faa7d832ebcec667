"""``gmmbo optimize``: search the simulator's default task for a policy, with the service.

Registered by ``commands/cli.py``; ``gmmbo demo`` (``commands/demo.py``) is a short run of the
same search. This module imports the standard library, httpx and rich only; the simulator
(numpy, pymunk), matplotlib and, for a local service, torch are imported when the command
runs, so ``gmmbo --help`` works on a bare client install.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import ModuleType
from typing import Any, Literal, get_args

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
)

from gmmbo.client.exceptions import ConflictError, GmmboClientError, UnavailableError
from gmmbo.client.schema import ConstraintOp, Goal, KernelName, ModelSummary, TrialPublic
from gmmbo.client.study import Progress as TrialProgress
from gmmbo.client.study import Study
from gmmbo.client.sync import Client
from gmmbo.commands.local_service import LocalService, LocalServiceError
from gmmbo.commands.signals import sigterm_as_interrupt

TaskName = Literal["f1", "f2"]

#: The objective of each task: f1 = min_t det(JᵀJ) is larger-is-better, f2 = ||x_T - x̂||
#: smaller-is-better.
OBJECTIVES: dict[TaskName, Goal] = {"f1": "maximize", "f2": "minimize"}
UNITS: dict[TaskName, str] = {"f1": "", "f2": " m"}
#: The y axis of best_so_far.png, with the unit (det(JᵀJ) = (l1 l2 sin q2)², lengths in m).
AXIS_LABELS: dict[TaskName, str] = {
    "f1": "f1 = min_t det(JᵀJ) [m⁴]",
    "f2": "f2 = ‖x_T − x̂‖, distance to the target at the end [m]",
}
DEFAULT_OUT = Path("gmmbo-optimize")
KERNELS: tuple[KernelName, ...] = get_args(KernelName)
OUTPUTS = (
    "trials.json",
    "trials.csv",
    "best_so_far.png",
    "pareto_front.png",
    "best_rollout.png",
    "relevance.png",
    "model.json",
)

DESCRIPTION = """\
Search the simulator's default task (the planar two-link arm of `gmmbo rollout`, K = 4
components over (t, x, y)) for the best GMM policy with the gmmbo service: create a study
with the task's policy space, and let W workers ask for policies, roll them out and tell
the service both costs (f1 and f2). --task says which one the study optimises:

  f2  ||x_T - x_hat||, the distance of the hand from the target at the end (minimised)
  f1  min_t det(J^T J), how far the arm stays from a singular pose (maximised)

Without --server a local service is started for the run (`gmmbo serve` on a free port of
127.0.0.1, on a temporary SQLite database) and stopped at the end, also on Ctrl-C. With
--server the API key is read from GMMBO_API_KEY. A progress bar shows the trials done and
the best cost so far. Ctrl-C stops the search and still writes what it found.

--objectives f1:max,f2:min optimises both costs together (instead of --task): the study
searches for their Pareto front (qLogNEHVI), and pareto_front.png shows it. --constraint
'f1>=0.02' (repeatable) keeps to the policies whose metric meets the bound: the best (or
the front) counts those only, and the search weighs by the probability that it holds.

Written to --out DIR: trials.json (the study and every trial with its policy), trials.csv
(one row per trial: f1, f2, best so far), best_so_far.png, best_rollout.png (the best
policy's rollout, via gmmbo.simulator.picture), relevance.png and model.json (the fitted GP:
each component's relevance and the lengthscales); with two objectives pareto_front.png
instead of the last four."""

EPILOG = """\
examples:
  gmmbo optimize --task f2 --budget 40 --workers 2 --out runs/f2
  gmmbo optimize --task f1 --kernel gmm --budget 60 --n-initial 10 --seed 3 --out runs/f1
  gmmbo optimize --objectives f1:max,f2:min --budget 40 --out runs/front
  gmmbo optimize --task f2 --constraint 'f1>=0.02' --budget 40 --out runs/safe-f2
  GMMBO_API_KEY=... gmmbo optimize --server https://gmmbo.example.org --budget 100

exit status: 0 on success, 1 if the service failed or could not be reached, 2 for bad
usage or a missing extra (needs gmmbo[sim], and gmmbo[service] for a local service),
130 when interrupted (the files are written all the same)."""

PROG = "gmmbo optimize"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the options of ``gmmbo optimize`` to ``parser``."""
    parser.add_argument(
        "--task", choices=sorted(OBJECTIVES), default="f2", help="the objective (default f2)"
    )
    add_search_arguments(parser, budget=30, out=DEFAULT_OUT)
    parser.add_argument(
        "--kernel",
        choices=KERNELS,
        default="auto",
        help="the GP's kernel (default auto: the best-predicting kernel, chosen at each refit)",
    )
    parser.add_argument(
        "--n-initial",
        type=int,
        default=None,
        metavar="N",
        help="Sobol trials before the GP takes over (default: 8, at most the budget)",
    )
    parser.add_argument(
        "--start-at-centre",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="trial 0 is the middle of every box (default); --no-start-at-centre: the "
        "initial design is Sobol points only",
    )
    parser.add_argument("--name", default=None, help="the study's name (default: task and time)")


def add_search_arguments(parser: argparse.ArgumentParser, *, budget: int, out: Path) -> None:
    """The options ``gmmbo optimize`` and ``gmmbo demo`` share."""
    parser.add_argument(
        "--budget",
        type=int,
        default=budget,
        metavar="N",
        help=f"rollouts (trials) in all (default {budget})",
    )
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        metavar="W",
        help="parallel workers, each asking with its own worker id (default 1: a rollout "
        "takes ~50 ms, far less than an ask, so more workers only pay off for slow "
        "evaluations)",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=out,
        metavar="DIR",
        help=f"directory for the results (default ./{out})",
    )
    parser.add_argument(
        "--seed", type=int, default=0, help="seed of the study's Sobol design and fits (default 0)"
    )
    parser.add_argument(
        "--objectives",
        type=parse_objectives,
        default=(),
        metavar="M:GOAL,...",
        help="optimise several of the task's costs together, e.g. f1:max,f2:min (instead "
        "of --task; the study searches for their Pareto front)",
    )
    parser.add_argument(
        "--constraint",
        type=parse_constraint,
        action="append",
        default=[],
        metavar="M<=B",
        dest="constraints",
        help="an outcome constraint on a cost the study does not optimise, e.g. 'f1>=0.02' "
        "(repeatable): only policies that meet it count",
    )
    parser.add_argument(
        "--server",
        metavar="URL",
        default=None,
        help="a running gmmbo service, e.g. one `gmmbo serve` started, whose dashboard shows "
        "the search live (default: start a local one for this run)",
    )


GOALS: dict[str, Goal] = {
    "max": "maximize",
    "maximize": "maximize",
    "min": "minimize",
    "minimize": "minimize",
}


def parse_objectives(text: str) -> tuple[tuple[TaskName, Goal], ...]:
    """``"f1:max,f2:min"`` -> ``(("f1", "maximize"), ("f2", "minimize"))``."""
    out: list[tuple[TaskName, Goal]] = []
    for part in text.split(","):
        metric, _, goal = part.strip().partition(":")
        if metric not in OBJECTIVES:
            raise argparse.ArgumentTypeError(f"{metric!r} is not one of {sorted(OBJECTIVES)}")
        if goal.lower() not in GOALS:
            raise argparse.ArgumentTypeError(f"{part!r}: the goal is max or min, e.g. f1:max")
        out.append((metric, GOALS[goal.lower()]))  # type: ignore[arg-type]
    return tuple(out)


def parse_constraint(text: str) -> tuple[TaskName, ConstraintOp, float]:
    """``"f1>=0.02"`` -> ``("f1", ">=", 0.02)``."""
    for op in get_args(ConstraintOp):
        metric, found, bound = text.partition(op)
        if found:
            metric = metric.strip()
            if metric not in OBJECTIVES:
                raise argparse.ArgumentTypeError(f"{metric!r} is not one of {sorted(OBJECTIVES)}")
            try:
                return metric, op, float(bound)  # type: ignore[return-value]
            except ValueError:
                raise argparse.ArgumentTypeError(f"{bound!r} is not a number") from None
    raise argparse.ArgumentTypeError(f"{text!r}: expected METRIC<=BOUND or METRIC>=BOUND")


@dataclass(frozen=True)
class SearchOptions:
    """What one search does (the parsed options of ``gmmbo optimize``)."""

    task: TaskName = "f2"
    budget: int = 30
    workers: int = 1
    kernel: KernelName = "auto"
    n_initial: int | None = None
    start_at_centre: bool = True
    seed: int | None = 0
    server: str | None = None
    out: Path = DEFAULT_OUT
    name: str | None = None
    #: Several objectives (instead of ``task``): ``(metric, goal)`` pairs.
    objectives: tuple[tuple[TaskName, Goal], ...] = ()
    #: Outcome constraints: ``(metric, op, bound)``.
    constraints: tuple[tuple[TaskName, ConstraintOp, float], ...] = ()

    @property
    def goal(self) -> Goal:
        return self.objectives[0][1] if self.objectives else OBJECTIVES[self.task]

    @property
    def metric(self) -> TaskName:
        """The (first) objective."""
        return self.objectives[0][0] if self.objectives else self.task

    @property
    def multi_objective(self) -> bool:
        return len(self.objectives) > 1

    def label(self) -> str:
        """What the study optimises, in a few words."""
        pairs = self.objectives or ((self.task, self.goal),)
        text = ", ".join(f"{m} ({g})" for m, g in pairs)
        return text + "".join(f", {m} {op} {b:g}" for m, op, b in self.constraints)

    def initial(self) -> int:
        return self.n_initial if self.n_initial is not None else max(1, min(8, self.budget))


@dataclass
class SearchOutcome:
    """What a search found and wrote."""

    study_id: str
    trials: list[TrialPublic]
    best: TrialPublic | None
    seconds: float
    written: list[Path] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    interrupted: bool = False
    #: The GP on every completed trial, read after the run (``GET /model``).
    model: ModelSummary | None = None
    #: Several objectives: the Pareto front (``GET /pareto``).
    front: list[TrialPublic] = field(default_factory=list)


class UsageError(Exception):
    """Bad options or a missing extra: one line on stderr, exit status 2."""


class _Simulator:
    """The parts of the simulator a search needs, imported when it runs."""

    def __init__(self) -> None:
        try:
            import gmmbo.simulator as simulator
            import gmmbo.simulator.picture
        except ImportError as exc:
            raise UsageError(
                f"needs the simulator: pip install 'gmmbo[sim]' ({exc.name} is missing)"
            ) from exc
        self.simulator: ModuleType = simulator
        self.picture: ModuleType = gmmbo.simulator.picture
        self.task = simulator.default_task()


def check_options(options: SearchOptions) -> None:
    if options.budget < 1:
        raise UsageError("--budget: at least 1 rollout")
    if options.workers < 1:
        raise UsageError("--workers: at least 1")
    if options.n_initial is not None and options.n_initial < 1:
        raise UsageError("--n-initial: at least 1")
    if options.seed is not None and not 0 <= options.seed <= 2**31 - 1:
        raise UsageError("--seed: between 0 and 2**31 - 1")
    metrics = [m for m, _ in options.objectives] or [options.task]
    if len(set(metrics)) != len(metrics):
        raise UsageError("--objectives: each metric once")
    for metric, _, _ in options.constraints:
        if metric in metrics:
            raise UsageError(f"--constraint: {metric} is an objective; constrain the other cost")
    if options.out.exists() and not options.out.is_dir():
        raise UsageError(f"--out: {options.out} exists and is not a directory")


def search(options: SearchOptions, console: Console) -> SearchOutcome:
    """Run one search (see the module) and write its files; returns what it found.

    Raises:
        UsageError: bad options, or the simulator is not installed.
        LocalServiceError: the local service did not start.
        gmmbo.client.exceptions.GmmboClientError: the service failed.
    """
    check_options(options)
    sim = _Simulator()
    metric, goal = options.metric, options.goal
    with contextlib.ExitStack() as stack:
        if options.server is None:
            console.print("[dim]starting a local gmmbo service...[/dim]")
            service = stack.enter_context(LocalService())
            url = service.url
            console.print(f"[dim]local service at {url} (temporary SQLite database)[/dim]")
        else:
            url = options.server
        client = stack.enter_context(Client(url))
        task = "-".join(m for m, _ in options.objectives) or options.task
        name = options.name or f"{task}-{datetime.now(UTC):%Y%m%dT%H%M%SZ}"
        study = Study.create(
            client,
            name,
            sim.task.space(),
            metric=metric,
            goal=goal,
            kernel=options.kernel,
            n_initial=options.initial(),
            start_at_centre=options.start_at_centre,
            seed=options.seed,
            objectives=[{"metric": m, "goal": g} for m, g in options.objectives] or None,
            constraints=[{"metric": m, "op": op, "bound": b} for m, op, b in options.constraints],
        )
        # soft_wrap: the address stays on one line, whatever the terminal's width.
        console.print(f"watch it live: {url.rstrip('/')}/ui/#/study/{study.id}", soft_wrap=True)

        def evaluate(policy: Any) -> dict[str, float]:
            result = sim.task.rollout(policy)
            return {"f1": float(result.f1), "f2": float(result.f2)}

        start = time.perf_counter()
        interrupted = False
        try:
            _run_with_progress(study, evaluate, options, console)
        except KeyboardInterrupt:
            interrupted = True
            console.print("[yellow]interrupted: writing the trials so far[/yellow]")
        seconds = time.perf_counter() - start
        outcome = SearchOutcome(
            study.id, study.trials(), study.best(), seconds, interrupted=interrupted
        )
        if study.multi_objective:
            outcome.front = study.pareto_front()
        write_results(study, outcome, options, sim)
        return outcome


def _run_with_progress(
    study: Study, evaluate: Any, options: SearchOptions, console: Console
) -> None:
    unit = UNITS[options.metric]
    columns = (
        SpinnerColumn(),
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[best]}"),
        TextColumn("[red]{task.fields[failed]}"),
        TimeElapsedColumn(),
    )
    with Progress(*columns, console=console, transient=False) as bar:
        task_id = bar.add_task(options.label(), total=options.budget, best="", failed="")

        def update(progress: TrialProgress) -> None:
            best = study.objective_of(progress.best) if progress.best is not None else None
            bar.update(
                task_id,
                completed=progress.n_done,
                best="" if best is None else f"best {options.metric} {best:.4g}{unit}",
                failed=f"{progress.n_failed} failed" if progress.n_failed else "",
            )

        study.optimize(evaluate, options.budget, n_workers=options.workers, progress=update)


def write_results(
    study: Study, outcome: SearchOutcome, options: SearchOptions, sim: _Simulator
) -> None:
    """Write the files of the module docstring to ``options.out`` (adds to ``outcome``)."""
    from gmmbo.commands import figures

    out = options.out
    out.mkdir(parents=True, exist_ok=True)
    for name in OUTPUTS:  # none of an earlier run's files may pass for this run's
        (out / name).unlink(missing_ok=True)
    trials, best = outcome.trials, outcome.best
    metric = study.metric
    # Infeasible trials (an outcome constraint missed) never count as the best.
    values = [study.objective_of(t) if study.feasible(t) else None for t in trials]

    path = out / "trials.json"
    body = {
        "study": study.refresh().model_dump(mode="json"),
        "best_trial": None if best is None else best.number,
        "pareto_front": [t.number for t in outcome.front],
        "seconds": round(outcome.seconds, 3),
        "trials": [t.model_dump(mode="json") for t in trials],
    }
    path.write_text(json.dumps(body, indent=2) + "\n", encoding="utf-8")
    outcome.written.append(path)

    path = out / "trials.csv"
    best_so_far = figures.best_so_far(values, study.goal)
    with path.open("w", newline="", encoding="utf-8") as handle:
        writer = csv.writer(handle)
        writer.writerow(
            ["number", "status", "worker_id", "f1", "f2", metric + "_best_so_far", "id"]
        )
        for trial, best_value in zip(trials, best_so_far, strict=True):
            got = trial.values or {}
            writer.writerow(
                [
                    trial.number,
                    trial.status,
                    trial.worker_id or "",
                    _cell(got.get("f1")),
                    _cell(got.get("f2")),
                    _cell(best_value),
                    trial.id,
                ]
            )
    outcome.written.append(path)

    if study.multi_objective:
        _write_front(study, outcome, options, figures)
        return
    path = out / "best_so_far.png"
    figures.best_so_far_figure(
        [t.number for t in trials],
        values,
        failed=[t.number for t in trials if t.status == "failed"],
        goal=study.goal,
        metric=metric,
        n_initial=study.info.n_initial,
        path=path,
        axis_label=AXIS_LABELS[options.metric],
        title=f"{metric} ({study.goal}) with the {study.info.kernel} kernel: "
        f"best so far over {len(trials)} trials",
    )
    outcome.written.append(path)

    if best is None:
        outcome.notes.append("no trial completed: no best rollout, no model")
        return
    path = out / "best_rollout.png"
    task = sim.task
    result = task.rollout(best.policy)
    others = [task.rollout(best.policy, seed=s, stochastic=True) for s in range(1, 9)]
    sim.picture.draw_rollout(
        result,
        best.policy,
        task.config.rollout,
        path,
        others=others,
        space=task.space(),
        profiles=True,
        title=f"the best of {len(trials)} trials: #{best.number} ({metric} {study.goal}d)\n"
        f"f1 = {result.f1:.3g}, f2 = {result.f2:.4f} m (black); 8 stochastic rollouts (gray)",
    )
    outcome.written.append(path)

    try:
        model = study.model()  # fitted to every completed trial (the service waits for it)
    except (ConflictError, UnavailableError) as exc:
        outcome.notes.append(f"no model summary: {exc.detail}")
        return
    outcome.model = model
    path = out / "model.json"
    path.write_text(model.model_dump_json(indent=2) + "\n", encoding="utf-8")
    outcome.written.append(path)
    path = out / "relevance.png"
    colours = [sim.picture.component_colour(k) for k in range(len(model.component_relevance))]
    figures.relevance_figure(model, metric=metric, colours=colours, path=path)
    outcome.written.append(path)


def _write_front(
    study: Study, outcome: SearchOutcome, options: SearchOptions, figures: ModuleType
) -> None:
    """pareto_front.png: the first two objectives of every completed trial and the front."""
    (first, goal_1), (second, goal_2) = options.objectives[:2]
    done = [t for t in outcome.trials if t.status == "completed" and t.values]

    def pair(trial: TrialPublic) -> tuple[float, float]:
        assert trial.values is not None
        return float(trial.values[first]), float(trial.values[second])

    path = options.out / "pareto_front.png"
    figures.pareto_front_figure(
        [pair(t) for t in done if study.feasible(t)],
        [pair(t) for t in outcome.front],
        infeasible=[pair(t) for t in done if not study.feasible(t)],
        metrics=(first, second),
        goals=(goal_1, goal_2),
        axis_labels=(AXIS_LABELS[first], AXIS_LABELS[second]),
        path=path,
        title=f"{options.label()}: the Pareto front of {len(outcome.trials)} trials "
        f"({study.info.kernel} kernel)",
    )
    outcome.written.append(path)


def relevance_line(model: ModelSummary, metric: str) -> str:
    """Which component the GP on all the trials says ``metric`` depends on, in one line."""
    relevance = model.component_relevance
    top = max(range(len(relevance)), key=relevance.__getitem__)
    chosen = " (chosen by auto)" if model.requested_kernel == "auto" else ""
    shares = ", ".join(f"{r:.2f}" for r in relevance)
    return (
        f"the {model.kernel} GP{chosen} on {model.n_observations} trials: {metric} depends "
        f"on component {top + 1} (relevance {shares})"
    )


def _cell(value: float | None) -> str:
    return "" if value is None else repr(float(value))


def describe(outcome: SearchOutcome, options: SearchOptions) -> list[str]:
    """The summary lines printed at the end."""
    n = len(outcome.trials)
    failed = sum(t.status == "failed" for t in outcome.trials)
    lines = []
    metric = options.metric
    if outcome.front:
        lines.append(
            f"Pareto front ({options.label()}): {len(outcome.front)} of {n} trials"
            + (f", {failed} failed" if failed else "")
            + f", in {outcome.seconds:.1f} s"
        )
        for trial in outcome.front:
            got = trial.values or {}
            shown = ", ".join(f"{m} = {got[m]:.4g}{UNITS[m]}" for m, _ in options.objectives)
            lines.append(f"  trial {trial.number}: {shown}")
    elif outcome.best is not None and outcome.best.values is not None:
        value = outcome.best.values[metric]
        lines.append(
            f"best {metric} = {value:.4g}{UNITS[metric]} "
            f"(trial {outcome.best.number} of {n}"
            + (f", {failed} failed" if failed else "")
            + f") in {outcome.seconds:.1f} s"
        )
    else:
        which = "trial meets the constraints" if options.constraints else "completed trial"
        lines.append(f"no {which} among {n} in {outcome.seconds:.1f} s")
    if outcome.model is not None:
        lines.append(relevance_line(outcome.model, metric))
    names = " ".join(p.name for p in outcome.written)
    lines.append(f"wrote {options.out}/: {names}")
    lines.extend(outcome.notes)
    return lines


def run_search(options: SearchOptions, prog: str) -> tuple[int, SearchOutcome | None]:
    """Run a search as a command: messages, exit status, Ctrl-C and SIGTERM."""
    console = Console(stderr=True)
    try:
        with sigterm_as_interrupt():
            outcome = search(options, console)
    except UsageError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2, None
    except LocalServiceError as exc:
        print(f"{prog}: the local service did not start: {exc}", file=sys.stderr)
        return 1, None
    except GmmboClientError as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 1, None
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130, None
    for line in describe(outcome, options):
        print(line)
    return (130 if outcome.interrupted else 0), outcome


def run(args: argparse.Namespace) -> int:
    """Run ``gmmbo optimize``; returns the exit status."""
    options = SearchOptions(
        task=args.task,
        budget=args.budget,
        workers=args.workers,
        kernel=args.kernel,
        n_initial=args.n_initial,
        start_at_centre=args.start_at_centre,
        seed=args.seed,
        server=args.server,
        out=args.out,
        name=args.name,
        objectives=args.objectives,
        constraints=tuple(args.constraints),
    )
    status, _ = run_search(options, PROG)
    return status
