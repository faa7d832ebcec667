"""Several objectives, outcome constraints and noisy rollouts: the service against Optuna
and random search (issue 14 part 5).

* ``front``: maximise f1 and minimise f2 of the default task together; the hypervolume of
  the observed front (f1 against f2, above the reference point f1 = 0, f2 =
  ``F2_REFERENCE``) after each rollout. The service (qLogNEHVI), Optuna's NSGA-II,
  multi-objective TPE and GPSampler, and random search.
* ``constrained``: minimise f2 subject to f1 >= ``F1_BOUND``; the best feasible f2 after
  each rollout and the infeasible rollouts spent. The service (constrained LogEI/qLogNEI),
  Optuna's TPE and GPSampler with the trials' constraints (``Trial.set_constraint``,
  Optuna 5's form of ``constraints_func``), and random search.
* ``noisy``: the suite's T4 (the mean f2 of 5 stochastic rollouts) with a fresh noise seed
  per evaluation, so the same policy scores differently each time; after the budget, the
  *true* cost (the mean over ``TRUE_ROLLOUTS`` rollouts on seeds no run saw) of the trial
  each method reports as best. The service told the 5 rollouts as episodes (mean and
  standard error; best ``by=model``, the default for a noisy study), the service told only
  the mean (the GP learns the noise; best ``by=observed``), Optuna's GPSampler and TPE told
  the mean (``study.best_trial``), and random search (the best observed mean).

Every method searches the same unit cube (``PolicySpace`` of the task's space)::

    python -m benchmarks.outcomes --quick --out /tmp/outcomes   # the harness, in seconds
    python -m benchmarks.outcomes --budget 60 --seeds 0-9 --problems front --out runs/front

A run resumes: the runs already in ``DIR/outcomes.json`` (same budget and initial design)
are kept, and the file, its table (``outcomes.md``) and picture (``outcomes.png``) are
rewritten after every run. Give concurrent invocations different ``--out`` directories.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import statistics
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from benchmarks.machine_info import describe, git_revision
from benchmarks.results import write_json, write_text
from gmmbo.client import Client, GMMPolicy, Study
from gmmbo.commands.local_service import LocalService
from gmmbo.service.bo.space import PolicySpace
from gmmbo.simulator import default_task
from gmmbo.simulator.suite import SuiteTask, rollout_seeds, suite_task

#: f1 >= F1_BOUND keeps the arm away from singular poses (docs/client.md's example).
F1_BOUND = 0.02
#: The hypervolume's reference point: f1 = 0 (singular), f2 = 0.3 m (the worst of 40 Sobol
#: policies of the default task is 0.31 m).
F2_REFERENCE = 0.3
#: Stochastic rollouts behind a reported policy's true cost (on seeds no run evaluates).
TRUE_ROLLOUTS = 50
TRUE_SEED = 987_654_321
PROBLEMS = ("front", "constrained", "noisy")
METHODS: dict[str, tuple[str, ...]] = {
    "front": ("service", "optuna-nsga2", "optuna-tpe", "optuna-gp", "random"),
    "constrained": ("service", "optuna-tpe", "optuna-gp", "random"),
    "noisy": ("service", "service-mean", "optuna-gp", "optuna-tpe", "random"),
}
QUICK_METHODS: dict[str, tuple[str, ...]] = {
    "front": ("service", "optuna-nsga2", "random"),
    "constrained": ("service", "optuna-tpe", "random"),
    "noisy": ("service", "optuna-tpe"),
}
#: What each problem's final number is, and whether larger is better.
MEASURES: dict[str, tuple[str, bool]] = {
    "front": ("hypervolume", True),
    "constrained": ("best feasible f2 (m)", False),
    "noisy": ("true cost of the reported best (m)", False),
}
LABELS = {
    "service": "gmmbo",
    "service-mean": "gmmbo, mean told",
    "optuna-nsga2": "Optuna NSGA-II",
    "optuna-tpe": "Optuna TPE",
    "optuna-gp": "Optuna GPSampler",
    "random": "random",
}
COLOURS = {
    "service": "#c0392b",
    "service-mean": "#e59866",
    "optuna-nsga2": "#7d3c98",
    "optuna-tpe": "#27ae60",
    "optuna-gp": "#2471a3",
    "random": "#7f8c8d",
}


def hypervolume(points: Sequence[tuple[float, float]]) -> float:
    """The area that ``(f1, f2)`` points dominate (f1 maximised, f2 minimised) above the
    reference point ``(0, F2_REFERENCE)``."""
    kept = [(f1, f2) for f1, f2 in points if f1 > 0 and f2 < F2_REFERENCE]
    # A sweep over f1 from 0 up: each strip's height is the best f2 among the points whose
    # f1 reaches past it.
    area = 0.0
    edges = sorted({0.0, *(f1 for f1, _ in kept)})
    for low, high in itertools.pairwise(edges):
        covering = [f2 for f1, f2 in kept if f1 >= high]
        area += (high - low) * (F2_REFERENCE - min(covering))
    return area


@dataclass
class Run:
    """One method's rollouts on one problem and seed.

    ``f1``/``f2``: per rollout (``noisy``: ``f2`` holds each evaluation's observed mean
    cost, ``f1`` stays empty); ``reported``: ``noisy`` only, the true cost of the trial the
    method reports as best (keys ``default``, and for the service ``model``/``observed``)."""

    problem: str
    method: str
    seed: int
    f1: list[float] = field(default_factory=list)
    f2: list[float] = field(default_factory=list)
    reported: dict[str, float] = field(default_factory=dict)
    seconds: float = 0.0

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.problem, self.method, self.seed)

    def curve(self) -> list[float]:
        """After each rollout: the hypervolume (``front``), the best feasible f2
        (``constrained``; ``inf`` before a feasible rollout) or the best observed mean cost
        (``noisy``)."""
        if self.problem == "noisy":
            return list(np.minimum.accumulate(self.f2)) if self.f2 else []
        out: list[float] = []
        for n in range(1, len(self.f1) + 1):
            pairs = list(zip(self.f1[:n], self.f2[:n], strict=True))
            if self.problem == "front":
                out.append(hypervolume(pairs))
            else:
                out.append(min((f2 for f1, f2 in pairs if f1 >= F1_BOUND), default=float("inf")))
        return out

    def final(self) -> float:
        """The problem's final number (``inf``: no feasible rollout)."""
        if self.problem == "noisy":
            return self.reported["default"]
        curve = self.curve()
        return curve[-1] if curve else float("inf")

    def infeasible(self) -> int:
        return sum(f1 < F1_BOUND for f1 in self.f1)

    def to_json(self) -> dict[str, Any]:
        final = self.final()
        return {
            "problem": self.problem,
            "method": self.method,
            "seed": self.seed,
            "f1": self.f1,
            "f2": self.f2,
            "curve": [c if c != float("inf") else None for c in self.curve()],
            "final": final if final != float("inf") else None,
            "infeasible": self.infeasible(),
            "reported": self.reported,
            "seconds": round(self.seconds, 2),
        }

    @classmethod
    def from_json(cls, body: dict[str, Any]) -> Run:
        return cls(
            body["problem"],
            body["method"],
            int(body["seed"]),
            list(body["f1"]),
            list(body["f2"]),
            dict(body.get("reported", {})),
            float(body["seconds"]),
        )


class Rollouts:
    """The default task's rollouts, recorded in ``run``."""

    def __init__(self, run: Run) -> None:
        self.task = default_task()
        self.space = PolicySpace.from_spec(self.task.space())
        self.run = run

    def __call__(self, policy: GMMPolicy) -> dict[str, float]:
        result = self.task.rollout(policy)
        self.run.f1.append(float(result.f1))
        self.run.f2.append(float(result.f2))
        return {"f1": float(result.f1), "f2": float(result.f2)}

    def of_unit(self, u: Sequence[float]) -> dict[str, float]:
        return self(_policy_of_unit(self.space, u))


class NoisyRollouts:
    """T4's evaluations with a fresh noise seed each: ``episodes(policy)`` gives the 5
    rollouts' f2 and records their mean in ``run.f2``."""

    def __init__(self, run: Run) -> None:
        self.task: SuiteTask = suite_task("T4")
        self.space = PolicySpace.from_spec(self.task.space())
        self.run = run

    def episodes(self, policy: GMMPolicy) -> list[float]:
        # Evaluation i of seed s draws its noise from seed 10,000 (s + 1) + i: every method
        # sees fresh noise each time, and a rerun sees the same.
        seed = 10_000 * (self.run.seed + 1) + len(self.run.f2)
        values = [float(r.f2) for r in self.task.rollouts(policy, seed=seed)]
        self.run.f2.append(float(np.mean(values)))
        return values

    def of_unit(self, u: Sequence[float]) -> float:
        return float(np.mean(self.episodes(_policy_of_unit(self.space, u))))

    def true_cost(self, policy: GMMPolicy) -> float:
        """The mean f2 over ``TRUE_ROLLOUTS`` stochastic rollouts on seeds no run sees."""
        task = self.task.reaching_task
        seeds = rollout_seeds(TRUE_SEED, TRUE_ROLLOUTS)
        return float(np.mean([task.rollout(policy, seed=s, stochastic=True).f2 for s in seeds]))


def _policy_of_unit(space: PolicySpace, u: Sequence[float]) -> GMMPolicy:
    import torch

    from gmmbo.service.bo.space import DTYPE

    return space.to_policies(torch.tensor([list(u)], dtype=DTYPE))[0]


def run_service(client: Client, rollouts: Rollouts, budget: int, n_initial: int) -> None:
    run = rollouts.run
    common: dict[str, Any] = {"n_initial": n_initial, "seed": run.seed}
    name = f"outcomes-{run.problem}-seed{run.seed}-{time.time_ns()}"
    if run.problem == "front":
        study = Study.create(
            client,
            name,
            rollouts.task.space(),
            objectives=[{"metric": "f1", "goal": "maximize"}, {"metric": "f2"}],
            reference_point=[0.0, F2_REFERENCE],
            **common,
        )
    else:
        study = Study.create(
            client,
            name,
            rollouts.task.space(),
            metric="f2",
            constraints=[{"metric": "f1", "op": ">=", "bound": F1_BOUND}],
            **common,
        )
    study.optimize(rollouts, budget)


def run_service_noisy(client: Client, rollouts: NoisyRollouts, budget: int, n_initial: int) -> None:
    run = rollouts.run
    name = f"outcomes-noisy-{run.method}-seed{run.seed}-{time.time_ns()}"
    study = Study.create(
        client, name, rollouts.task.space(), metric="cost", n_initial=n_initial, seed=run.seed
    )
    for _ in range(budget):
        (trial,) = study.ask()
        episodes = rollouts.episodes(trial.policy)
        if run.method == "service":
            study.tell(trial, episodes=episodes)
        else:  # the mean alone, as a user who does not know the noise tells it
            study.tell(trial, float(np.mean(episodes)))
    for by in ("model", "observed", None):
        best = study.best(by)
        assert best is not None  # every trial completed
        run.reported[by or "default"] = rollouts.true_cost(best.policy)


def run_optuna(method: str, rollouts: Rollouts, budget: int, n_initial: int) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    run = rollouts.run
    constrained = run.problem == "constrained"
    directions: list[Literal["minimize", "maximize"]] = (
        ["minimize"] if constrained else ["maximize", "minimize"]
    )
    study = optuna.create_study(directions=directions, sampler=_sampler(method, run, n_initial))
    for _ in range(budget):
        trial = study.ask()
        u = [trial.suggest_float(f"u{i:02d}", 0.0, 1.0) for i in range(rollouts.space.dim)]
        values = rollouts.of_unit(u)
        if constrained:  # Optuna 5's constraints (constraints_func is deprecated): <= 0 holds
            trial.set_constraint("f1_bound", F1_BOUND - values["f1"])
        study.tell(trial, values["f2"] if constrained else [values["f1"], values["f2"]])


def run_optuna_noisy(method: str, rollouts: NoisyRollouts, budget: int, n_initial: int) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    run = rollouts.run
    study = optuna.create_study(direction="minimize", sampler=_sampler(method, run, n_initial))
    for _ in range(budget):
        trial = study.ask()
        u = [trial.suggest_float(f"u{i:02d}", 0.0, 1.0) for i in range(rollouts.space.dim)]
        study.tell(trial, rollouts.of_unit(u))
    params = study.best_trial.params
    best = _policy_of_unit(rollouts.space, [params[f"u{i:02d}"] for i in range(rollouts.space.dim)])
    run.reported["default"] = rollouts.true_cost(best)


def _sampler(method: str, run: Run, n_initial: int) -> Any:
    import optuna

    if method == "optuna-nsga2":
        return optuna.samplers.NSGAIISampler(seed=run.seed, population_size=n_initial)
    if method == "optuna-gp":
        return optuna.samplers.GPSampler(seed=run.seed, n_startup_trials=n_initial)
    return optuna.samplers.TPESampler(seed=run.seed, n_startup_trials=n_initial)


def run_random(rollouts: Rollouts | NoisyRollouts, budget: int) -> None:
    points = rollouts.space.sample(budget, seed=rollouts.run.seed).tolist()
    for point in points:
        rollouts.of_unit(point)
    if isinstance(rollouts, NoisyRollouts):
        best = points[int(np.argmin(rollouts.run.f2))]
        rollouts.run.reported["default"] = rollouts.true_cost(_policy_of_unit(rollouts.space, best))


def run_one(client: Client, run: Run, budget: int, n_initial: int) -> None:
    """Carry out ``run`` (its rollouts and, for ``noisy``, the reported best's true cost)."""
    start = time.perf_counter()
    if run.problem == "noisy":
        noisy = NoisyRollouts(run)
        if run.method.startswith("service"):
            run_service_noisy(client, noisy, budget, n_initial)
        elif run.method == "random":
            run_random(noisy, budget)
        else:
            run_optuna_noisy(run.method, noisy, budget, n_initial)
    else:
        rollouts = Rollouts(run)
        if run.method == "service":
            run_service(client, rollouts, budget, n_initial)
        elif run.method == "random":
            run_random(rollouts, budget)
        else:
            run_optuna(run.method, rollouts, budget, n_initial)
    run.seconds = time.perf_counter() - start


def summary(runs: Sequence[Run]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Per problem and method: the median (and quartiles) of the final value, the median
    number of infeasible rollouts and of seconds per run, and the number of runs."""
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for problem in PROBLEMS:
        for method in sorted({r.method for r in runs if r.problem == problem}):
            mine = [r for r in runs if r.problem == problem and r.method == method]
            finals = [r.final() for r in mine]
            out.setdefault(problem, {})[method] = {
                "median": _finite(statistics.median(finals)),
                "q1": _finite(quantile(finals, 0.25)),
                "q3": _finite(quantile(finals, 0.75)),
                "infeasible": statistics.median(r.infeasible() for r in mine),
                "seconds": statistics.median(r.seconds for r in mine),
                "runs": len(mine),
            }
    return out


def quantile(values: Sequence[float], q: float) -> float:
    """The ``q`` quantile, linear between the sorted values (numpy's default: the quartiles
    of a few runs lie between them); ``inf`` (no feasible rollout) where a neighbour is."""
    ordered = sorted(values)
    position = q * (len(ordered) - 1)
    low, high = ordered[int(position)], ordered[min(int(position) + 1, len(ordered) - 1)]
    if math.isinf(low) or math.isinf(high):
        return high if position > int(position) else low
    return low + (high - low) * (position - int(position))


def _finite(value: float) -> float | None:
    return value if value != float("inf") else None


def _g(value: float | None) -> str:
    return "none" if value is None else f"{value:.3g}"


def markdown(body: dict[str, Any]) -> str:
    """The summary as one table per problem."""
    machine = body["machine"]
    lines = [
        "# Several objectives, constraints and noise (benchmarks.outcomes)",
        "",
        f"Budget {body['budget']} rollouts, {body['n_initial']} initial; revision "
        f"{machine.get('revision')}; load at start {machine['load_average_at_start']}.",
        "Median [quartiles] of the final value over seeds; `none`: no feasible rollout.",
    ]
    for problem, methods in body["summary"].items():
        measure, larger = MEASURES[problem]
        infeasible = problem == "constrained"
        lines += [
            "",
            f"## {problem}: {measure} ({'larger' if larger else 'smaller'} is better)",
            "",
            "| method | runs | median | quartiles |"
            + (" infeasible rollouts (median) |" if infeasible else "")
            + " s per run |",
            "|---|---:|---:|---|" + ("---:|" if infeasible else "") + "---:|",
        ]
        for method, s in methods.items():
            lines.append(
                f"| {LABELS.get(method, method)} | {s['runs']} | {_g(s['median'])} | "
                f"[{_g(s['q1'])}, {_g(s['q3'])}] |"
                + (f" {s['infeasible']:g} |" if infeasible else "")
                + f" {s['seconds']:.0f} |"
            )
    return "\n".join(lines) + "\n"


def draw(runs: Sequence[Run], path: Path) -> None:
    """One panel per problem: median curves with quartile bands against rollouts
    (``front``, ``constrained``), the reported bests' true costs per method (``noisy``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    problems = [p for p in PROBLEMS if any(r.problem == p for r in runs)]
    fig, axes = plt.subplots(1, len(problems), figsize=(5.2 * len(problems), 4.0), squeeze=False)
    for ax, problem in zip(axes[0], problems, strict=True):
        measure, _ = MEASURES[problem]
        mine = [r for r in runs if r.problem == problem]
        methods = [m for m in METHODS[problem] if any(r.method == m for r in mine)]
        if problem == "noisy":
            for i, method in enumerate(methods):
                finals = [r.final() for r in mine if r.method == method]
                ax.scatter([i] * len(finals), finals, color=COLOURS[method], alpha=0.6, s=18)
                ax.hlines(statistics.median(finals), i - 0.3, i + 0.3, color=COLOURS[method])
            ax.set_xticks(range(len(methods)), [LABELS[m] for m in methods], rotation=20)
            ax.set_yscale("log")
            ax.set_ylabel(measure)
        else:
            for method in methods:
                curves = np.array([r.curve() for r in mine if r.method == method], dtype=float)
                curves[~np.isfinite(curves)] = np.nan
                x = np.arange(1, curves.shape[1] + 1)
                with warnings.catch_warnings():  # all-NaN columns: no feasible rollout yet
                    warnings.simplefilter("ignore", RuntimeWarning)
                    low, mid, high = np.nanpercentile(curves, [25, 50, 75], axis=0)
                label = f"{LABELS[method]} ({len(curves)})"
                ax.plot(x, mid, color=COLOURS[method], label=label)
                ax.fill_between(x, low, high, color=COLOURS[method], alpha=0.15)
            if problem == "constrained":
                ax.set_yscale("log")
            ax.set_xlabel("rollouts")
            ax.set_ylabel(measure)
            ax.legend(fontsize=8)
        ax.set_title(problem)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_runs(path: Path, budget: int, n_initial: int, fresh: bool) -> list[Run]:
    """The runs already in ``path`` (none with ``fresh``); a file of another budget or
    initial design is an error rather than a silent mix."""
    if fresh or not path.exists():
        return []
    body = json.loads(path.read_text())
    if (body["budget"], body["n_initial"]) != (budget, n_initial):
        raise SystemExit(
            f"{path}: budget {body['budget']} and n_initial {body['n_initial']}, not "
            f"{budget} and {n_initial}; use --fresh or another --out"
        )
    return [Run.from_json(r) for r in body["runs"]]


def parse_seeds(text: str) -> list[int]:
    """``"0-2"`` -> ``[0, 1, 2]``; ``"1,4"`` -> ``[1, 4]``."""
    if "-" in text:
        low, high = text.split("-")
        return list(range(int(low), int(high) + 1))
    return [int(s) for s in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.outcomes", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1 seed, budget 4, few methods")
    parser.add_argument("--budget", type=int, default=60)
    parser.add_argument("--n-initial", type=int, default=8)
    parser.add_argument("--seeds", type=parse_seeds, default=[0])
    parser.add_argument("--problems", default=",".join(PROBLEMS))
    parser.add_argument("--methods", default=None, help="comma-separated; default all")
    parser.add_argument("--fresh", action="store_true", help="discard the runs in DIR")
    parser.add_argument(
        "--report-only", action="store_true", help="only rewrite DIR's table and picture"
    )
    parser.add_argument("--out", type=Path, default=Path("runs/outcomes"))
    args = parser.parse_args(argv)
    budget, n_initial, methods = args.budget, args.n_initial, METHODS
    if args.quick:
        budget, n_initial, methods, args.seeds = 4, 3, QUICK_METHODS, args.seeds[:1]
    problems = [p for p in args.problems.split(",") if p]
    for problem in problems:
        if problem not in PROBLEMS:
            parser.error(f"--problems: {problem!r} is not one of {', '.join(PROBLEMS)}")
    wanted = set(args.methods.split(",")) if args.methods else None
    path = args.out / "outcomes.json"
    runs = load_runs(path, budget, n_initial, args.fresh)
    done = {r.key for r in runs}

    # Seed by seed, every method: a run cut short leaves whole seeds to compare.
    todo = [
        Run(problem, method, seed)
        for seed in args.seeds
        for problem in problems
        for method in methods[problem]
        if (wanted is None or method in wanted) and (problem, method, seed) not in done
    ]
    machine = describe(revision=git_revision())
    if (args.report_only or not todo) and path.exists():  # the runs' machine: none run here
        machine = json.loads(path.read_text()).get("machine", machine)
    if todo and not args.report_only:
        # A seeded ask waits for the fit on its data: minutes at nice 19 on a busy machine.
        with (
            LocalService(log_level="warning") as service,
            Client(service.url, timeout=1800.0) as client,
        ):
            for number, run in enumerate(todo, 1):
                run_one(client, run, budget, n_initial)
                runs.append(run)
                print(
                    f"[{number}/{len(todo)}] {run.problem} {run.method} seed {run.seed}: "
                    f"{run.final():.4g} ({run.seconds:.0f} s)",
                    flush=True,
                )
                write(args.out, runs, budget, n_initial, machine)
    else:  # nothing left to run: the table and picture are redrawn
        write(args.out, runs, budget, n_initial, machine)
    return 0


def write(
    out: Path, runs: Sequence[Run], budget: int, n_initial: int, machine: dict[str, Any]
) -> None:
    """``outcomes.json``, ``outcomes.md`` and ``outcomes.png`` in ``out``, each whole."""
    body: dict[str, Any] = {
        "budget": budget,
        "n_initial": n_initial,
        "f1_bound": F1_BOUND,
        "f2_reference": F2_REFERENCE,
        "true_rollouts": TRUE_ROLLOUTS,
        "machine": machine,
        "runs": [r.to_json() for r in runs],
        "summary": summary(runs),
    }
    write_json(out / "outcomes.json", body, allow_nan=False)
    write_text(out / "outcomes.md", markdown(body))
    if runs:
        draw(runs, out / "outcomes.png")


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
