"""Several workers on one study: ask latency and search quality with and without prepared
suggestions (issue 13 part 1's trade-off).

    python -m benchmarks.parallel --out DIR           # T0-f2, 4 workers, budget 40, lags 0, 4
    python -m benchmarks.parallel --out DIR --quick   # 2 workers, budget 12 (the tests)
    python -m benchmarks.parallel --out DIR --lags 0,2,4 --seeds 0-4 --rollout-seconds 2

For each ``GMMBO_PREPARED_MAX_LAG`` in ``--lags`` a real ``gmmbo serve`` (``LocalService``,
temporary SQLite file, the service's default settings otherwise) and, per seed, one seeded
study of the suite task (``gmmbo.simulator.suite``, kernel ``auto``: the default) run by the
SDK's ``Study.optimize`` with ``--workers`` threads. Each evaluation is the task's rollout
plus ``--rollout-seconds`` of sleep, a robot's time in the loop (during it the service can
prepare the next asks). Measured per run: every ask's latency at the client (an httpx
transport that times ``POST .../ask``), the asks the server served from prepared
suggestions (``gmmbo_ask_seconds_count{source="prepared"}`` in ``/metrics``), the final best
and the wall time. ``lag 0`` is the service without prepared suggestions; the other lags
serve suggestions computed while up to that many of the trials they treated as pending
have finished since, which is what can cost quality.

Written to DIR: ``parallel.json`` (settings, machine, every run; runs already there, keyed
by lag and seed, are kept: the benchmark resumes) and ``parallel.md`` (one row per lag).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from benchmarks.machine_info import describe
from benchmarks.results import write_json, write_text
from benchmarks.search import parse_seeds
from gmmbo.client import Client, GMMPolicy, Study
from gmmbo.commands.local_service import LocalService, start_all
from gmmbo.simulator.suite import suite_task

DEFAULT_OUT = Path("benchmarks/out/parallel")


@dataclass(frozen=True)
class ParallelSettings:
    task: str = "T0-f2"
    workers: int = 4
    budget: int = 40
    rollout_seconds: float = 1.0
    lags: tuple[int, ...] = (0, 4)
    seeds: tuple[int, ...] = (0, 1, 2)
    #: A final best to reach (e.g. one worker's median after 60 rollouts, from
    #: ``benchmarks.search``): each run then records how many rollouts it took.
    target: float | None = None


#: The initial design (8) and four GP trials, two workers.
QUICK = ParallelSettings(workers=2, budget=12, rollout_seconds=0.3, lags=(0, 2), seeds=(0,))


class TimedAsks(httpx.HTTPTransport):
    """The real transport, recording how long each ``POST .../ask`` took (seconds)."""

    def __init__(self) -> None:
        super().__init__()
        self.seconds: list[float] = []
        self._lock = threading.Lock()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        start = time.perf_counter()
        response = super().handle_request(request)
        if request.method == "POST" and request.url.path.endswith("/ask"):
            response.read()
            with self._lock:
                self.seconds.append(time.perf_counter() - start)
        return response


def served_prepared(url: str) -> int:
    """Asks the server answered from prepared suggestions so far (``/metrics``)."""
    text = httpx.get(f"{url}/metrics", timeout=30).text
    return sum(
        int(sample.value)
        for family in text_string_to_metric_families(text)
        for sample in family.samples
        if sample.name == "gmmbo_ask_seconds_count" and sample.labels.get("source") == "prepared"
    )


def one_run(
    settings: ParallelSettings, lag: int, seed: int, service: LocalService
) -> dict[str, Any]:
    task = suite_task(settings.task)
    transport = TimedAsks()
    sign = 1.0 if task.goal == "maximize" else -1.0
    with Client(service.url, transport=transport) as client:
        before = served_prepared(service.url)
        study = Study.create(
            client,
            f"parallel-lag{lag}-seed{seed}",
            task.space(),
            metric=task.metric,
            goal=task.goal,
            seed=seed,
        )

        def evaluate(policy: GMMPolicy) -> dict[str, float]:
            time.sleep(settings.rollout_seconds)
            return task.evaluate(policy)

        start = time.perf_counter()
        study.optimize(evaluate, settings.budget, n_workers=settings.workers)
        wall = time.perf_counter() - start
        values = [study.objective_of(t) for t in study.trials()]
        prepared = served_prepared(service.url) - before
    told = [v for v in values if v is not None]
    best = max(told, key=lambda v: sign * v)
    asks = np.array(transport.seconds)
    return {
        "lag": lag,
        "seed": seed,
        "final_best": best,
        "values": values,
        "wall_time_s": round(wall, 2),
        "asks": len(asks),
        "asks_prepared": prepared,
        "ask_p50_s": float(np.percentile(asks, 50)),
        "ask_p95_s": float(np.percentile(asks, 95)),
        "ask_max_s": float(asks.max()),
        "ask_seconds": [round(float(s), 4) for s in asks],
        "rollouts_to_target": (
            None
            if settings.target is None
            else rollouts_to_reach(values, settings.target, task.goal)
        ),
    }


def rollouts_to_reach(values: Sequence[float | None], target: float, goal: str) -> int | None:
    """Trials, in the order they were asked, up to and including the first whose value is
    at least as good as ``target`` (``None``: never). Every trial asked before it counts,
    finished or not: the rollouts the study had spent by then."""
    sign = 1.0 if goal == "maximize" else -1.0
    for number, value in enumerate(values, start=1):
        if value is not None and sign * value >= sign * target:
            return number
    return None


def table(results: dict[str, Any]) -> str:
    settings = results["settings"]
    lines = [
        f"Task {settings['task']}, {settings['workers']} workers, budget {settings['budget']}, "
        f"rollouts +{settings['rollout_seconds']} s; median over seeds (runs).",
        "",
        "| prepared_max_lag | runs | final best (median [min, max]) | ask p50 | ask p95 | "
        "ask max | asks served prepared | wall |",
        "|---:|---:|---|---:|---:|---:|---:|---:|",
    ]
    target = settings.get("target")
    if target is not None:
        lines[0] += f" Rollouts to reach {target:.4g}: median over seeds (seeds that never did)."
        lines[2] = lines[2].replace(" wall |", " wall | rollouts to reach target |")
        lines[3] += "---:|"
    for lag in sorted({r["lag"] for r in results["runs"]}):
        runs = [r for r in results["runs"] if r["lag"] == lag]
        best = [r["final_best"] for r in runs]
        asks = np.concatenate([np.array(r["ask_seconds"]) for r in runs])
        reach = ""
        if target is not None:
            counts = [r.get("rollouts_to_target") for r in runs]
            reached = [c for c in counts if c is not None]
            # A seed that never reached counts as more than the budget: the median is then
            # a lower bound, shown with a ">".
            ranked = sorted(c if c is not None else math.inf for c in counts)
            middle = statistics.median(ranked)
            shown = f"> {settings['budget']}" if math.isinf(middle) else f"{middle:g}"
            reach = f" {shown} ({len(counts) - len(reached)}) |"
        lines.append(
            f"| {lag} | {len(runs)} | {statistics.median(best):.4g} "
            f"[{min(best):.4g}, {max(best):.4g}] | {np.percentile(asks, 50):.3f} s | "
            f"{np.percentile(asks, 95):.3f} s | {asks.max():.3f} s | "
            f"{sum(r['asks_prepared'] for r in runs)} / {sum(r['asks'] for r in runs)} | "
            f"{statistics.median(r['wall_time_s'] for r in runs):.0f} s |" + reach
        )
    return "\n".join(lines) + "\n"


def run(settings: ParallelSettings, out: Path) -> dict[str, Any]:
    path = out / "parallel.json"
    # As JSON has it (tuples become lists), so that a resumed file's settings compare equal.
    plain = json.loads(json.dumps(asdict(settings)))
    results: dict[str, Any] = {"settings": plain, "machine": describe(), "runs": []}
    if path.exists():
        old = json.loads(path.read_text())
        if old.get("settings") == results["settings"]:
            results["runs"] = old["runs"]
    done = {(r["lag"], r["seed"]) for r in results["runs"]}
    todo = [(s, lag) for s in settings.seeds for lag in settings.lags if (lag, s) not in done]
    services = {
        lag: LocalService(
            env={"GMMBO_PREPARED_MAX_LAG": str(lag), "GMMBO_TORCH_THREADS": "1"},
            log_level="warning",
        )
        for lag in sorted({lag for _, lag in todo})
    }
    try:
        start_all(services.values())
        # Seeds outer, lags inner: a change of the machine's load hits every lag alike.
        for seed, lag in todo:
            row = one_run(settings, lag, seed, services[lag])
            results["runs"].append(row)
            write_json(path, results)
            print(
                f"lag {lag} seed {seed}: best {row['final_best']:.4g}, asks p50/p95 "
                f"{row['ask_p50_s']:.3f}/{row['ask_p95_s']:.3f} s, prepared "
                f"{row['asks_prepared']}/{row['asks']}, {row['wall_time_s']:.0f} s",
                file=sys.stderr,
            )
    finally:
        for service in services.values():
            service.stop()
    results["machine"] = describe()
    write_json(path, results)
    write_text(out / "parallel.md", table(results))
    return results


def parse_lags(text: str) -> tuple[int, ...]:
    """``"0,4"``: each a ``GMMBO_PREPARED_MAX_LAG`` (0 to 64)."""
    try:
        lags = tuple(dict.fromkeys(int(part) for part in text.split(",")))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--lags: not a list of integers: {text!r}") from exc
    if any(lag < 0 or lag > 64 for lag in lags):
        raise argparse.ArgumentTypeError(f"--lags: each in 0..64: {text!r}")
    return lags


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--quick", action="store_true", help="a small version (the tests)")
    parser.add_argument("--task")
    parser.add_argument("--workers", type=int)
    parser.add_argument("--budget", type=int)
    parser.add_argument("--rollout-seconds", type=float)
    parser.add_argument("--lags", type=parse_lags, help="e.g. 0,4")
    parser.add_argument("--seeds", type=parse_seeds, help="e.g. 0-2")
    parser.add_argument(
        "--target",
        type=float,
        help="a final best to reach (e.g. one worker's median from benchmarks.search): "
        "each run records the rollouts it took",
    )
    args = parser.parse_args(argv)
    base = QUICK if args.quick else ParallelSettings()
    overrides = {
        key: value
        for key, value in {
            "task": args.task,
            "workers": args.workers,
            "budget": args.budget,
            "rollout_seconds": args.rollout_seconds,
            "lags": args.lags,
            "seeds": tuple(args.seeds) if args.seeds else None,
            "target": args.target,
        }.items()
        if value is not None
    }
    settings = ParallelSettings(**(asdict(base) | overrides))
    run(settings, args.out)
    print((args.out / "parallel.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
