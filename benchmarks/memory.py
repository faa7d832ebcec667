"""Memory of ``gmmbo serve`` as studies pile up: the GP cache keeps it bounded.

    python -m benchmarks.memory                  # 1,000 studies x 20 trials
    python -m benchmarks.memory --quick          # 8 studies x 8 trials, cache of 3 (tests)
    python -m benchmarks.memory --out DIR        # DIR/memory.json, DIR/memory.png

A real ``gmmbo serve`` (fresh SQLite file, default settings unless ``--cache-size``) gets
one study after another: each study attaches ``trials`` random policies with the values of
a cheap synthetic objective and then asks once, so that the service fits the study's GP and
keeps it (hyperparameters, training data, the cached Cholesky solve) in its per-study cache.
After every ``--every`` studies the benchmark reads the memory (RSS and PSS) of the server
process and of its descendants (the GP-fit worker) from ``/proc``. With a bounded
cache the curve flattens once the cache is full (``gp_cache_size`` studies); without a
bound it would grow linearly with the number of studies.

The space is the latency benchmark's: K = 4 components in D = 3 dimensions, full
covariances, learned weights (d = 39 unit-cube coordinates).
"""

from __future__ import annotations

import argparse
import datetime as dt
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import torch
from tqdm import tqdm

from benchmarks.latency import (
    Server,
    attach,
    benchmark_spec,
    create_study,
    machine,
    make_history,
)
from benchmarks.results import write_json
from gmmbo.service.bo.space import PolicySpace

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "memory"


@dataclass(frozen=True)
class Plan:
    """How many studies, with how many trials each, and how often to read the memory."""

    studies: int
    trials: int
    every: int
    cache_size: int | None  # None: the service's default


FULL = Plan(studies=1000, trials=20, every=25, cache_size=None)
QUICK = Plan(studies=8, trials=8, every=2, cache_size=3)


def _kib_field(path: str, name: str) -> int | None:
    """A ``Name:   123 kB`` field of a ``/proc`` file, in bytes (``None``: no such process)."""
    try:
        with open(path, encoding="ascii") as lines:
            for line in lines:
                if line.startswith(name + ":"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def memory_reading(server: Server) -> dict[str, float]:
    """MiB used by the server process and by its descendants (the GP-fit worker).

    RSS counts the pages of shared libraries (torch's are about 300 MiB) in every process
    that maps them; PSS splits shared pages among the processes that share them, so the
    PSS of several processes adds up to what they cost the machine together.
    """
    mib = 1024.0 * 1024.0
    reading: dict[str, float] = {}
    pids = server.processes()
    for kind, path, name in (("rss", "status", "VmRSS"), ("pss", "smaps_rollup", "Pss")):
        own = _kib_field(f"/proc/{pids[0]}/{path}", name) or 0
        children = sum(_kib_field(f"/proc/{pid}/{path}", name) or 0 for pid in pids[1:])
        reading[f"server_{kind}_mib"] = own / mib
        reading[f"children_{kind}_mib"] = children / mib
        reading[f"total_{kind}_mib"] = (own + children) / mib
    reading["processes"] = float(len(pids))
    return reading


def cached_studies(client: httpx.Client) -> float:
    """The server's ``gmmbo_gp_cached_studies`` gauge (studies whose GP it keeps)."""
    for line in client.get("/metrics").text.splitlines():
        if line.startswith("gmmbo_gp_cached_studies "):
            return float(line.split()[1])
    raise RuntimeError("the server reports no gmmbo_gp_cached_studies")


def fill_study(client: httpx.Client, space: PolicySpace, index: int, trials: int) -> None:
    """One study with ``trials`` attached random trials, then one ask (fits and caches its GP)."""
    study_id = create_study(client, f"memory-{index}")
    history = make_history(space, trials, seed=index)
    for policy, value in zip(history.policies, history.values, strict=True):
        attach(client, study_id, policy, value)
    response = client.post(f"/v1/studies/{study_id}/ask", json={"worker_id": "memory"})
    if response.status_code != 200:
        raise RuntimeError(f"ask failed with {response.status_code}: {response.text[:500]}")


def run(plan: Plan, progress: bool = True) -> dict[str, Any]:
    """Fill a fresh server with ``plan.studies`` studies; the memory after every ``every``."""
    torch.set_num_threads(1)
    space = PolicySpace.from_spec(benchmark_spec())
    env = {} if plan.cache_size is None else {"GMMBO_GP_CACHE_SIZE": str(plan.cache_size)}
    readings: list[dict[str, float]] = []
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="gmmbo-memory-") as directory:
        server = Server(Path(directory), env=env)
        server.start()
        try:
            with httpx.Client(base_url=server.url, timeout=600.0) as client:
                cache_size = int(
                    plan.cache_size if plan.cache_size is not None else _default_cache_size()
                )
                readings.append({"studies": 0, "cached_studies": 0.0, **memory_reading(server)})
                bar = tqdm(range(plan.studies), desc="studies", unit="study", disable=not progress)
                for index in bar:
                    fill_study(client, space, index, plan.trials)
                    if (index + 1) % plan.every == 0 or index + 1 == plan.studies:
                        reading = {
                            "studies": index + 1,
                            "cached_studies": cached_studies(client),
                            **memory_reading(server),
                        }
                        readings.append(reading)
                        bar.set_postfix(pss_mib=f"{reading['total_pss_mib']:.0f}")
                database_bytes = (Path(directory) / "gmmbo.db").stat().st_size
        finally:
            server.stop()
    return {
        "benchmark": "memory",
        "date": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "plan": {
            "studies": plan.studies,
            "trials_per_study": plan.trials,
            "every": plan.every,
            "gp_cache_size": cache_size,
            "space": benchmark_spec().model_dump(),
        },
        "readings": readings,
        "summary": summarise(readings, cache_size),
        "database_mib": database_bytes / (1024.0 * 1024.0),
        "seconds": time.perf_counter() - started,
    }


def _default_cache_size() -> int:
    from gmmbo.service.settings import Settings

    return Settings.model_fields["gp_cache_size"].default  # type: ignore[no-any-return]


def summarise(readings: list[dict[str, float]], cache_size: int) -> dict[str, float]:
    """Memory (PSS, server and fit worker together) once the cache is full and at the end.

    ``growth_per_100_studies_mib`` is the slope (least squares) of the total over the
    readings taken after the cache filled (twice its size, so the fill is over): about 0
    when memory is bounded, the cost of a cached study times 100 when it is not.
    """
    after = [r for r in readings if r["studies"] >= 2 * cache_size]
    first_full = after[0] if after else readings[-1]
    last = readings[-1]
    slope = 0.0
    if len(after) >= 2:
        xs = [r["studies"] for r in after]
        ys = [r["total_pss_mib"] for r in after]
        mean_x = sum(xs) / len(xs)
        mean_y = sum(ys) / len(ys)
        var = sum((x - mean_x) ** 2 for x in xs)
        slope = sum((x - mean_x) * (y - mean_y) for x, y in zip(xs, ys, strict=True)) / var
    return {
        "start_total_mib": readings[0]["total_pss_mib"],
        "cache_full_at_studies": first_full["studies"],
        "cache_full_total_mib": first_full["total_pss_mib"],
        "end_total_mib": last["total_pss_mib"],
        "peak_total_mib": max(r["total_pss_mib"] for r in readings),
        "end_server_rss_mib": last["server_rss_mib"],
        "growth_per_100_studies_mib": 100.0 * slope,
    }


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    readings = result["readings"]
    studies = [r["studies"] for r in readings]
    fig, ax = plt.subplots(figsize=(6.4, 3.6), layout="constrained")
    ax.plot(
        studies,
        [r["total_pss_mib"] for r in readings],
        marker=".",
        label="server + fit worker (PSS)",
    )
    ax.plot(
        studies, [r["server_pss_mib"] for r in readings], marker=".", label="server process (PSS)"
    )
    ax.plot(studies, [r["server_rss_mib"] for r in readings], ":", label="server process (RSS)")
    ax.axvline(result["plan"]["gp_cache_size"], color="grey", linestyle=":", label="GP cache size")
    ax.set_xlabel("studies (each with its GP fitted once)")
    ax.set_ylabel("resident memory (MiB)")
    ax.set_ylim(bottom=0)
    ax.set_title(f"{result['plan']['trials_per_study']} trials per study")
    ax.legend(loc="lower right")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def markdown(result: dict[str, Any]) -> str:
    s = result["summary"]
    plan = result["plan"]
    return (
        "Memory in PSS of the server and its fit worker together (MiB).\n\n"
        f"| studies | trials each | GP cache | start | cache full (at {s['cache_full_at_studies']}"
        f" studies) | end | peak | growth per 100 studies after the fill |\n"
        "|---:|---:|---:|---:|---:|---:|---:|---:|\n"
        f"| {plan['studies']} | {plan['trials_per_study']} | {plan['gp_cache_size']} | "
        f"{s['start_total_mib']:.0f} MiB | {s['cache_full_total_mib']:.0f} MiB | "
        f"{s['end_total_mib']:.0f} MiB | {s['peak_total_mib']:.0f} MiB | "
        f"{s['growth_per_100_studies_mib']:+.1f} MiB |"
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    parser.add_argument("--quick", action="store_true", help="a small run (for the tests)")
    parser.add_argument("--studies", type=int, help="number of studies")
    parser.add_argument("--trials", type=int, help="trials per study")
    parser.add_argument("--cache-size", type=int, help="GMMBO_GP_CACHE_SIZE of the server")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    base = QUICK if args.quick else FULL
    plan = Plan(
        studies=args.studies or base.studies,
        trials=args.trials or base.trials,
        every=max(1, min(base.every, (args.studies or base.studies) // 10 or 1)),
        cache_size=args.cache_size if args.cache_size is not None else base.cache_size,
    )
    if plan.studies < 1 or plan.trials < 2:
        parser.error("--studies must be at least 1 and --trials at least 2")
    result = run(plan, progress=not args.no_progress and sys.stderr.isatty())
    args.out.mkdir(parents=True, exist_ok=True)
    write_json(args.out / "memory.json", result)
    plot(result, args.out / "memory.png")
    print(markdown(result))
    print(f"wrote {args.out / 'memory.json'} and {args.out / 'memory.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
