"""Several objectives and outcome constraints on the default task: the service against
Optuna and random search (the harness of issue 14 part 5; its RESULTS are not run yet).

* ``front``: maximise f1 and minimise f2 together; the hypervolume of the observed front
  (f1 against f2, above the reference point f1 = 0, f2 = ``F2_REFERENCE``) after each
  rollout. The service (qLogNEHVI), Optuna's NSGA-II, multi-objective TPE and GPSampler,
  and random search.
* ``constrained``: minimise f2 subject to f1 >= ``F1_BOUND``; the best feasible f2 after
  each rollout and the infeasible rollouts spent. The service (constrained LogEI/qLogNEI),
  Optuna's TPE and GPSampler with the trials' constraints (``Trial.set_constraint``,
  Optuna 5's form of ``constraints_func``), and random search.

Every method searches the same unit cube (``PolicySpace`` of ``default_task().space()``)::

    python -m benchmarks.outcomes --quick --out /tmp/outcomes   # the harness, in seconds
    python -m benchmarks.outcomes --budget 60 --seeds 0-9 --out runs/outcomes
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from gmmbo.client import Client, GMMPolicy, Study
from gmmbo.commands.local_service import LocalService
from gmmbo.service.bo.space import PolicySpace
from gmmbo.simulator import default_task

#: f1 >= F1_BOUND keeps the arm away from singular poses (docs/client.md's example).
F1_BOUND = 0.02
#: The hypervolume's reference point: f1 = 0 (singular), f2 = 0.3 m (the worst of 40 Sobol
#: policies of the default task is 0.31 m).
F2_REFERENCE = 0.3
PROBLEMS = ("front", "constrained")
METHODS: dict[str, tuple[str, ...]] = {
    "front": ("service", "optuna-nsga2", "optuna-tpe", "optuna-gp", "random"),
    "constrained": ("service", "optuna-tpe", "optuna-gp", "random"),
}
QUICK_METHODS: dict[str, tuple[str, ...]] = {
    "front": ("service", "optuna-nsga2", "random"),
    "constrained": ("service", "optuna-tpe", "random"),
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
    """One method's rollouts on one problem and seed."""

    problem: str
    method: str
    seed: int
    f1: list[float] = field(default_factory=list)
    f2: list[float] = field(default_factory=list)
    seconds: float = 0.0

    def curve(self) -> list[float]:
        """After each rollout: the hypervolume (``front``) or the best feasible f2
        (``constrained``; ``inf`` before a feasible rollout)."""
        out: list[float] = []
        for n in range(1, len(self.f1) + 1):
            pairs = list(zip(self.f1[:n], self.f2[:n], strict=True))
            if self.problem == "front":
                out.append(hypervolume(pairs))
            else:
                out.append(min((f2 for f1, f2 in pairs if f1 >= F1_BOUND), default=float("inf")))
        return out

    def infeasible(self) -> int:
        return sum(f1 < F1_BOUND for f1 in self.f1)

    def to_json(self) -> dict[str, Any]:
        curve = self.curve()
        return {
            "problem": self.problem,
            "method": self.method,
            "seed": self.seed,
            "f1": self.f1,
            "f2": self.f2,
            "curve": [c if c != float("inf") else None for c in curve],
            "final": curve[-1] if curve and curve[-1] != float("inf") else None,
            "infeasible": self.infeasible(),
            "seconds": round(self.seconds, 2),
        }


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
        import torch

        from gmmbo.service.bo.space import DTYPE

        return self(self.space.to_policies(torch.tensor([list(u)], dtype=DTYPE))[0])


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


def run_optuna(method: str, rollouts: Rollouts, budget: int, n_initial: int) -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    run = rollouts.run
    constrained = run.problem == "constrained"
    sampler: Any
    if method == "optuna-nsga2":
        sampler = optuna.samplers.NSGAIISampler(seed=run.seed, population_size=n_initial)
    elif method == "optuna-gp":
        sampler = optuna.samplers.GPSampler(seed=run.seed, n_startup_trials=n_initial)
    else:
        sampler = optuna.samplers.TPESampler(seed=run.seed, n_startup_trials=n_initial)
    directions: list[Literal["minimize", "maximize"]] = (
        ["minimize"] if constrained else ["maximize", "minimize"]
    )
    study = optuna.create_study(directions=directions, sampler=sampler)
    for _ in range(budget):
        trial = study.ask()
        u = [trial.suggest_float(f"u{i:02d}", 0.0, 1.0) for i in range(rollouts.space.dim)]
        values = rollouts.of_unit(u)
        if constrained:  # Optuna 5's constraints (constraints_func is deprecated): <= 0 holds
            trial.set_constraint("f1_bound", F1_BOUND - values["f1"])
        study.tell(trial, values["f2"] if constrained else [values["f1"], values["f2"]])


def run_random(rollouts: Rollouts, budget: int) -> None:
    for point in rollouts.space.sample(budget, seed=rollouts.run.seed).tolist():
        rollouts.of_unit(point)


def summary(runs: Sequence[Run]) -> dict[str, dict[str, dict[str, float | None]]]:
    """Per problem and method: the median (and quartiles) of the final curve value, and
    the median number of infeasible rollouts."""
    out: dict[str, dict[str, dict[str, float | None]]] = {}
    for problem in PROBLEMS:
        for method in {r.method for r in runs if r.problem == problem}:
            mine = [r for r in runs if r.problem == problem and r.method == method]
            finals = [r.curve()[-1] for r in mine]
            quartiles = statistics.quantiles(finals, n=4) if len(finals) > 1 else finals * 3
            out.setdefault(problem, {})[method] = {
                "median": _finite(statistics.median(finals)),
                "q1": _finite(quartiles[0]),
                "q3": _finite(quartiles[-1]),
                "infeasible": statistics.median(r.infeasible() for r in mine),
            }
    return out


def _finite(value: float) -> float | None:
    return value if value != float("inf") else None


def parse_seeds(text: str) -> list[int]:
    """``"0-2"`` -> ``[0, 1, 2]``; ``"1,4"`` -> ``[1, 4]``."""
    if "-" in text:
        low, high = text.split("-")
        return list(range(int(low), int(high) + 1))
    return [int(s) for s in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.outcomes", description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1 seed, budget 4, 3 methods")
    parser.add_argument("--budget", type=int, default=60)
    parser.add_argument("--n-initial", type=int, default=8)
    parser.add_argument("--seeds", type=parse_seeds, default=[0])
    parser.add_argument("--problems", default=",".join(PROBLEMS))
    parser.add_argument("--out", type=Path, default=Path("runs/outcomes"))
    args = parser.parse_args(argv)
    budget, n_initial, methods = args.budget, args.n_initial, METHODS
    if args.quick:
        budget, n_initial, methods, args.seeds = 4, 3, QUICK_METHODS, args.seeds[:1]
    problems = [p for p in args.problems.split(",") if p]
    runs: list[Run] = []
    with LocalService(log_level="warning") as service, Client(service.url) as client:
        for problem in problems:
            for method in methods[problem]:
                for seed in args.seeds:
                    run = Run(problem, method, seed)
                    rollouts = Rollouts(run)
                    start = time.perf_counter()
                    if method == "service":
                        run_service(client, rollouts, budget, n_initial)
                    elif method == "random":
                        run_random(rollouts, budget)
                    else:
                        run_optuna(method, rollouts, budget, n_initial)
                    run.seconds = time.perf_counter() - start
                    runs.append(run)
                    print(f"{problem} {method} seed {seed}: {run.curve()[-1]:.4g}", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    body = {
        "budget": budget,
        "n_initial": n_initial,
        "f1_bound": F1_BOUND,
        "f2_reference": F2_REFERENCE,
        "runs": [r.to_json() for r in runs],
        "summary": summary(runs),
    }
    (args.out / "outcomes.json").write_text(json.dumps(body, indent=2, allow_nan=False) + "\n")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
