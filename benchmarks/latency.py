"""Ask and tell latency of ``gmmbo serve`` over HTTP, side by side with Optuna's GPSampler.

    python -m benchmarks.latency                 # 50, 100 and 200 completed trials, 10 asks
    python -m benchmarks.latency --quick         # 10 and 20 trials, 2 asks (for the tests)
    python -m benchmarks.latency --out DIR       # DIR/latency.json, DIR/latency.png

gmmbo runs as a real ``gmmbo serve`` subprocess on loopback with a fresh SQLite file; the
benchmark talks to it with one keep-alive HTTP connection and times each request's round trip.
The space: K = 4 components in D = 3 dimensions, full covariances, learned weights (d = 39
unit-cube coordinates). The study is filled to each level of completed trials by attaching
random policies (``POST /v1/studies/{id}/trials``) with the values of a cheap synthetic
objective; then each ask is followed by its tell, at two paces:

* **settled**: before each ask the benchmark waits until the server process is idle (its
  CPU time stops growing), i.e. the background refit that the previous tell started has
  finished. This is a robot loop whose rollout takes longer than a refit.
* **back-to-back**: the next ask follows the previous tell at once and competes with that
  refit (same process, same cores). This is the worst case: evaluations that take no time.

Optuna's ``GPSampler`` (in-process, seed fixed) asks on the same space flattened into a box
(the d unit-cube coordinates as float parameters in [0, 1]) with the same history: the same
random policies and values, then its own suggestions, with as many completed trials as
gmmbo's study at every ask. Its ask is timed as ``study.ask()`` plus the ``suggest_float``
calls, which is where ``sample_relative`` (the GP fit and the acquisition search) runs.
Both sides get one untimed warm-up ask on a separate study first (imports, first calls).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import math
import os
import platform
import re
import signal
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import torch

from benchmarks.machine_info import cpu_model, git_revision, load_average
from client.local_service import LocalService
from client.schema import GMMPolicy, SpaceSpec
from service.bo.space import DTYPE, PolicySpace

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "latency"

FULL_LEVELS = (50, 100, 200)
FULL_ASKS = 10
QUICK_LEVELS = (10, 20)
QUICK_ASKS = 2
PACES = ("settled", "back-to-back")

METRIC = "cost"
N_INITIAL = 8
HISTORY_SEED = 0
OPTUNA_SEED = 0
TARGET = (0.3, -0.2, 0.5)

#: The server counts as idle when its CPU time grows by less than this over one window.
IDLE_CPU_SECONDS = 0.02
IDLE_WINDOW_SECONDS = 0.25
IDLE_TIMEOUT_SECONDS = 300.0


# --------------------------------------------------------------------------------------------
# Space, objective, history
# --------------------------------------------------------------------------------------------


def benchmark_spec() -> SpaceSpec:
    """K = 4, D = 3, full covariances, learned weights."""
    return SpaceSpec(
        n_components=4,
        n_dims=3,
        mean_bounds=[[-1.0, 1.0]] * 3,
        std_bounds=[0.05, 0.5],
        covariance="full",
        weights="learned",
    )


def objective(policy: GMMPolicy) -> float:
    """A cheap synthetic cost of a decoded policy: the mixture's mean far from a target, plus
    its spread (weighted traces of the covariances)."""
    mean = [
        math.fsum(w * mu[j] for w, mu in zip(policy.weights, policy.means, strict=True))
        for j in range(policy.n_dims)
    ]
    distance = math.fsum((m - t) ** 2 for m, t in zip(mean, TARGET, strict=True))
    spread = math.fsum(
        w * math.fsum(cov[j][j] for j in range(len(cov)))
        for w, cov in zip(policy.weights, policy.covariances, strict=True)
    )
    return distance + 0.5 * spread


@dataclass(frozen=True)
class History:
    """Random policies with their values, shared by both systems."""

    u: torch.Tensor  # n x d unit-cube vectors
    policies: list[GMMPolicy]
    values: list[float]


def make_history(space: PolicySpace, n: int, seed: int = HISTORY_SEED) -> History:
    u = space.sample(n, seed=seed)
    policies = space.to_policies(u)
    # Round-trip through the wire format, as the server will see them.
    policies = [GMMPolicy.model_validate(p.model_dump()) for p in policies]
    return History(u, policies, [objective(p) for p in policies])


# --------------------------------------------------------------------------------------------
# Statistics and the machine
# --------------------------------------------------------------------------------------------


def summarise(values: Sequence[float]) -> dict[str, float | int]:
    """p50, p95, p99 (linear interpolation), mean, max and count of ``values`` (seconds)."""
    array = np.asarray(values, dtype=float)
    p50, p95, p99 = np.percentile(array, [50, 95, 99])
    return {
        "n": len(values),
        "p50": float(p50),
        "p95": float(p95),
        "p99": float(p99),
        "mean": float(array.mean()),
        "max": float(array.max()),
    }


def machine() -> dict[str, Any]:
    import optuna

    return {
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "load_average_at_start": load_average(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "optuna": optuna.__version__,
        "gmmbo_revision": git_revision(),
    }


# --------------------------------------------------------------------------------------------
# The gmmbo server
# --------------------------------------------------------------------------------------------


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of ``/proc/PID/stat`` after the command name (state is field 0)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as stat:
            return stat.read().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def descendants(pid: int) -> list[int]:
    """Pids of the living descendants of ``pid`` (Linux; empty elsewhere)."""
    children: dict[int, list[int]] = {}
    with contextlib.suppress(OSError):
        for entry in os.listdir("/proc"):
            if not entry.isdigit():
                continue
            fields = _proc_stat(int(entry))
            if fields is not None:
                children.setdefault(int(fields[1]), []).append(int(entry))
    found: list[int] = []
    stack = list(children.get(pid, []))
    while stack:
        child = stack.pop()
        found.append(child)
        stack.extend(children.get(child, []))
    return found


class Server(LocalService):
    """``gmmbo serve`` on 127.0.0.1 with a fresh SQLite file, and its CPU use (for pacing)."""

    def __init__(self, directory: Path, env: dict[str, str] | None = None) -> None:
        super().__init__(directory, env=env, log_level="warning")

    @property
    def pid(self) -> int:
        assert self.process is not None, "the server is not running"
        return self.process.pid

    def processes(self) -> list[int]:
        """The server's pid and its descendants' (e.g. a GP-fit worker process)."""
        return [self.pid, *descendants(self.pid)]

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the server and its descendants (all their threads).

        Includes the children that ended, so that the figure never goes back."""
        total = 0.0
        for pid in self.processes():
            fields = _proc_stat(pid)
            if fields is None:
                if pid == self.pid:
                    return None
                continue
            total += int(fields[11]) + int(fields[12])  # utime, stime
            if pid == self.pid:
                total += int(fields[13]) + int(fields[14])  # cutime, cstime: reaped children
        return total / os.sysconf("SC_CLK_TCK")

    def wait_idle(self) -> float:
        """Wait until the server's CPU time stops growing (its background refit is done).

        Returns the seconds waited. Without /proc it sleeps for two seconds instead.
        """
        start = time.perf_counter()
        last = self.cpu_seconds()
        if last is None:  # pragma: no cover - not on Linux
            time.sleep(2.0)
            return time.perf_counter() - start
        while time.perf_counter() - start < IDLE_TIMEOUT_SECONDS:
            time.sleep(IDLE_WINDOW_SECONDS)
            now = self.cpu_seconds()
            if now is None or now - last < IDLE_CPU_SECONDS:
                break
            last = now
        return time.perf_counter() - start

    def stop(self) -> None:
        children = descendants(self.pid) if self.process is not None else []
        super().stop()
        # A worker the server started and did not take down with it (only those, by pid).
        for pid in children:
            with contextlib.suppress(OSError):
                if _proc_stat(pid) is not None:
                    os.kill(pid, signal.SIGTERM)


@contextlib.contextmanager
def running_server() -> Iterator[tuple[Server, httpx.Client]]:
    with tempfile.TemporaryDirectory(prefix="gmmbo-latency-") as directory:
        server = Server(Path(directory))
        server.start()
        try:
            with httpx.Client(base_url=server.url, timeout=600.0) as client:
                yield server, client
        finally:
            server.stop()


_METRIC_LINE = re.compile(r"^(?P<name>[a-z_]+)(?:\{(?P<labels>[^}]*)\})? (?P<value>\S+)$")


def server_counters(client: httpx.Client) -> dict[str, float]:
    """The counters of ``/metrics`` that tell what the server did during an ask."""
    wanted = {
        'gmmbo_ask_seconds_count{source="gp"}': "gp_asks",
        'gmmbo_ask_seconds_count{source="sobol"}': "sobol_asks",
        'gmmbo_ask_seconds_sum{source="gp"}': "gp_ask_seconds",
        'gmmbo_ask_seconds_sum{source="sobol"}': "sobol_ask_seconds",
        "gmmbo_gp_fit_seconds_count": "fits",
        "gmmbo_gp_fit_seconds_sum": "fit_seconds",
    }
    counters = dict.fromkeys(wanted.values(), 0.0)
    for line in client.get("/metrics").text.splitlines():
        match = _METRIC_LINE.match(line)
        if match is None:
            continue
        key = match["name"] + (f"{{{match['labels']}}}" if match["labels"] else "")
        if key in wanted:
            counters[wanted[key]] = float(match["value"])
    return counters


def _checked(response: httpx.Response, expected: int) -> dict[str, Any]:
    if response.status_code != expected:
        raise RuntimeError(
            f"{response.request.method} {response.request.url.path}: "
            f"{response.status_code} {response.text[:500]}"
        )
    body: dict[str, Any] = response.json()
    return body


def create_study(client: httpx.Client, name: str) -> str:
    body = {
        "name": name,
        "space": benchmark_spec().model_dump(),
        "objective": {"metric": METRIC, "goal": "minimize"},
        "n_initial": N_INITIAL,
        "seed": 0,
    }
    study_id: str = _checked(client.post("/v1/studies", json=body), 201)["id"]
    return study_id


def attach(client: httpx.Client, study_id: str, policy: GMMPolicy, value: float) -> float:
    body = {"policy": policy.model_dump(), "values": {METRIC: value}}
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/trials", json=body)
    elapsed = time.perf_counter() - start
    _checked(response, 201)
    return elapsed


def ask_and_tell(
    client: httpx.Client, study_id: str, server: Server | None = None
) -> tuple[float, float, float | None]:
    """One ask, the objective of its policy, and its tell: (ask seconds, tell seconds, CPU
    seconds the server's processes spent during the ask, if ``server`` is given)."""
    cpu_before = server.cpu_seconds() if server is not None else None
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/ask", json={"count": 1})
    ask_seconds = time.perf_counter() - start
    cpu_after = server.cpu_seconds() if server is not None else None
    ask_cpu = cpu_after - cpu_before if cpu_before is not None and cpu_after is not None else None
    trial = _checked(response, 200)["trials"][0]
    value = objective(GMMPolicy.model_validate(trial["policy"]))
    body = {"trial_id": trial["id"], "values": {METRIC: value}}
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/tell", json=body)
    tell_seconds = time.perf_counter() - start
    _checked(response, 200)
    return ask_seconds, tell_seconds, ask_cpu


def measure_gmmbo(
    levels: Sequence[int], asks: int, paces: Sequence[str], history: History
) -> dict[str, Any]:
    """Ask/tell latency of a real ``gmmbo serve`` at each level of completed trials."""
    results: list[dict[str, Any]] = []
    with running_server() as (server, client):
        # Warm-up (imports, first calls of the GP code), on a study of its own.
        warm = create_study(client, "latency-warm-up")
        for i in range(N_INITIAL + 2):
            attach(client, warm, history.policies[i], history.values[i])
        ask_and_tell(client, warm)
        server.wait_idle()

        study_id = create_study(client, "latency-benchmark")
        completed = 0
        for level in levels:
            attach_seconds = []
            while completed < level:
                index = min(completed, len(history.policies) - 1)
                attach_seconds.append(
                    attach(client, study_id, history.policies[index], history.values[index])
                )
                completed += 1
            waited = server.wait_idle()
            row: dict[str, Any] = {
                "level": level,
                "attach": summarise(attach_seconds) if attach_seconds else None,
                "idle_wait_after_fill_s": waited,
            }
            tells: list[float] = []
            for pace in paces:
                record: dict[str, list[Any]] = {
                    "completed_before_ask": [],
                    "ask_s": [],
                    "tell_s": [],
                    "server_ask_s": [],
                    "fits_during_ask": [],
                    "source": [],
                    "idle_wait_s": [],
                    "ask_cpu_s": [],
                }
                for _ in range(asks):
                    record["idle_wait_s"].append(server.wait_idle() if pace == "settled" else 0.0)
                    before = server_counters(client)
                    ask_seconds, tell_seconds, ask_cpu = ask_and_tell(client, study_id, server)
                    record["ask_cpu_s"].append(ask_cpu)
                    after = server_counters(client)
                    completed += 1
                    source = "gp" if after["gp_asks"] > before["gp_asks"] else "sobol"
                    record["completed_before_ask"].append(completed - 1)
                    record["ask_s"].append(ask_seconds)
                    record["tell_s"].append(tell_seconds)
                    record["server_ask_s"].append(
                        after[f"{source}_ask_seconds"] - before[f"{source}_ask_seconds"]
                    )
                    record["fits_during_ask"].append(int(after["fits"] - before["fits"]))
                    record["source"].append(source)
                    tells.append(tell_seconds)
                    print(
                        f"  gmmbo  {completed - 1:4d} completed  {pace:<12}  "
                        f"ask {ask_seconds:7.3f} s  tell {tell_seconds * 1000:6.1f} ms",
                        file=sys.stderr,
                        flush=True,
                    )
                cpu = [c for c in record["ask_cpu_s"] if c is not None]
                row[pace] = {
                    "ask": summarise(record["ask_s"]),
                    "ask_cpu": summarise(cpu) if cpu else None,
                    **record,
                }
            row["tell"] = summarise(tells)
            results.append(row)
        totals = server_counters(client)
    return {"levels": results, "server_totals": totals}


# --------------------------------------------------------------------------------------------
# Optuna
# --------------------------------------------------------------------------------------------


def measure_optuna(
    levels: Sequence[int], asks_per_level: int, history: History, space: PolicySpace
) -> dict[str, Any]:
    """GPSampler's in-process ask on the unit cube of ``space``, with the same history."""
    import optuna
    from optuna.distributions import FloatDistribution

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    names = [f"u{i:02d}" for i in range(space.dim)]
    distributions: dict[str, optuna.distributions.BaseDistribution] = {
        name: FloatDistribution(0.0, 1.0) for name in names
    }

    def load(study: optuna.Study, index: int) -> None:
        params = {name: float(x) for name, x in zip(names, history.u[index].tolist(), strict=True)}
        trial = optuna.trial.create_trial(
            params=params, distributions=distributions, value=history.values[index]
        )
        study.add_trial(trial)

    def timed_ask(study: optuna.Study) -> tuple[float, float]:
        cpu_start = time.process_time()
        start = time.perf_counter()
        trial = study.ask()
        u = [trial.suggest_float(name, 0.0, 1.0) for name in names]
        elapsed = time.perf_counter() - start
        cpu = time.process_time() - cpu_start
        policy = space.to_policies(torch.tensor([u], dtype=DTYPE))[0]
        study.tell(trial, objective(policy))
        return elapsed, cpu

    warm = optuna.create_study(sampler=optuna.samplers.GPSampler(seed=OPTUNA_SEED))
    for i in range(N_INITIAL + 4):
        load(warm, i)
    timed_ask(warm)

    study = optuna.create_study(
        direction="minimize", sampler=optuna.samplers.GPSampler(seed=OPTUNA_SEED)
    )
    completed = 0
    results: list[dict[str, Any]] = []
    for level in levels:
        while completed < level:
            load(study, min(completed, len(history.values) - 1))
            completed += 1
        asks: list[float] = []
        cpus: list[float] = []
        completed_before: list[int] = []
        for _ in range(asks_per_level):
            elapsed, cpu = timed_ask(study)
            asks.append(elapsed)
            cpus.append(cpu)
            completed_before.append(completed)
            completed += 1
            print(
                f"  optuna {completed - 1:4d} completed  {'in-process':<12}  ask {elapsed:7.3f} s",
                file=sys.stderr,
                flush=True,
            )
        results.append(
            {
                "level": level,
                "ask": summarise(asks),
                "ask_cpu": summarise(cpus),
                "ask_s": asks,
                "ask_cpu_s": cpus,
                "completed_before_ask": completed_before,
            }
        )
    return {"levels": results, "sampler": "GPSampler", "seed": OPTUNA_SEED}


# --------------------------------------------------------------------------------------------
# Report
# --------------------------------------------------------------------------------------------


def table_rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    paces = report["config"]["paces"]
    for g, o in zip(report["gmmbo"]["levels"], report["optuna"]["levels"], strict=True):
        row: dict[str, Any] = {"trials": g["level"], "optuna_ask": o["ask"], "tell": g["tell"]}
        for pace in paces:
            row[pace] = g[pace]["ask"]
            row[f"ratio_{pace}"] = g[pace]["ask"]["p50"] / o["ask"]["p50"]
        # CPU time per ask does not depend on what else the machine runs: the fair figure
        # on a loaded machine. gmmbo's is its server's (settled pace: nothing else runs there).
        settled = g.get("settled", {}).get("ask_cpu")
        if settled is not None and o.get("ask_cpu") is not None:
            row["cpu_settled"] = settled
            row["optuna_cpu"] = o["ask_cpu"]
            row["ratio_cpu"] = settled["p50"] / o["ask_cpu"]["p50"]
        rows.append(row)
    return rows


def markdown_table(report: dict[str, Any]) -> str:
    paces = report["config"]["paces"]
    header = ["trials"]
    header += [f"gmmbo ask p50 / p95, {pace} (s)" for pace in paces]
    header += ["gmmbo tell p50 / p95 / p99 (ms)", "Optuna GPSampler ask p50 / p95 (s)"]
    header += [f"ratio p50, {pace}" for pace in paces]
    with_cpu = all("ratio_cpu" in row for row in report["table"])
    if with_cpu:
        header += ["CPU s per ask p50: gmmbo settled / GPSampler", "ratio CPU"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in report["table"]:
        cells = [str(row["trials"])]
        cells += [f"{row[pace]['p50']:.2f} / {row[pace]['p95']:.2f}" for pace in paces]
        tell = row["tell"]
        cells.append(f"{tell['p50'] * 1e3:.1f} / {tell['p95'] * 1e3:.1f} / {tell['p99'] * 1e3:.1f}")
        cells.append(f"{row['optuna_ask']['p50']:.2f} / {row['optuna_ask']['p95']:.2f}")
        cells += [f"{row[f'ratio_{pace}']:.1f}×" for pace in paces]
        if with_cpu:
            cells.append(f"{row['cpu_settled']['p50']:.2f} / {row['optuna_cpu']['p50']:.2f}")
            cells.append(f"{row['ratio_cpu']:.2f}×")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(report: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter

    trials = [row["trials"] for row in report["table"]]
    figure, axes = plt.subplots(figsize=(6.4, 4.2), dpi=120)
    series = [
        (f"gmmbo over HTTP, {pace}", pace, marker)
        for pace, marker in zip(report["config"]["paces"], ("o", "s"), strict=False)
    ]
    series.append(("Optuna GPSampler, in-process", "optuna_ask", "^"))
    for label, key, marker in series:
        p50 = [row[key]["p50"] for row in report["table"]]
        p95 = [row[key]["p95"] for row in report["table"]]
        line = axes.plot(trials, p50, marker=marker, label=f"{label} (p50)")[0]
        axes.plot(trials, p95, linestyle=":", color=line.get_color(), label=f"{label} (p95)")
    axes.set_xlabel("completed trials")
    axes.set_ylabel("ask latency (s)")
    axes.set_yscale("log")
    axes.yaxis.set_major_formatter(FormatStrFormatter("%g"))
    axes.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
    axes.set_xticks(trials)
    space = report["config"]
    axes.set_title(
        f"Ask latency, K = {space['K']}, D = {space['D']}, full covariances (d = {space['d']})",
        fontsize=10,
    )
    axes.grid(True, which="both", alpha=0.3)
    axes.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def run(levels: Sequence[int], asks: int, paces: Sequence[str], out: Path) -> dict[str, Any]:
    torch.set_num_threads(1)  # as the server runs (GPSampler sets this itself too)
    spec = benchmark_spec()
    space = PolicySpace.from_spec(spec)
    history = make_history(space, max(max(levels), N_INITIAL + 4), seed=HISTORY_SEED)
    started = dt.datetime.now(dt.UTC)
    report: dict[str, Any] = {
        "started_at": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "config": {
            "levels": list(levels),
            "asks_per_level_and_pace": asks,
            "paces": list(paces),
            "K": spec.n_components,
            "D": spec.n_dims,
            "d": space.dim,
            "covariance": spec.covariance,
            "weights": spec.weights,
            "kernel": "gmm-ard",
            "n_initial": N_INITIAL,
            "storage": "sqlite (fresh file)",
            "torch_threads": 1,
        },
    }
    print(
        f"gmmbo serve vs Optuna GPSampler: d = {space.dim}, levels {list(levels)}, "
        f"{asks} asks per level and pace ({', '.join(paces)})",
        file=sys.stderr,
    )
    report["gmmbo"] = measure_gmmbo(levels, asks, paces, history)
    report["optuna"] = measure_optuna(levels, asks * len(paces), history, space)
    report["table"] = table_rows(report)
    report["machine"]["load_average_at_end"] = load_average()
    report["duration_s"] = (dt.datetime.now(dt.UTC) - started).total_seconds()
    out.mkdir(parents=True, exist_ok=True)
    (out / "latency.json").write_text(json.dumps(report, indent=2))
    plot(report, out / "latency.png")
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"levels {list(QUICK_LEVELS)}, {QUICK_ASKS} asks each (for the tests)",
    )
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory for the results")
    parser.add_argument(
        "--levels", type=int, nargs="+", help="completed trials to measure at (ascending)"
    )
    parser.add_argument("--asks", type=int, help="asks per level and pace")
    parser.add_argument(
        "--pace",
        choices=[*PACES, "both"],
        default="both",
        help="settled (wait for the server to be idle before each ask), back-to-back, or both",
    )
    args = parser.parse_args(argv)
    levels = args.levels or (QUICK_LEVELS if args.quick else FULL_LEVELS)
    asks = args.asks or (QUICK_ASKS if args.quick else FULL_ASKS)
    if list(levels) != sorted(set(levels)) or levels[0] < 2:
        parser.error("--levels must be distinct, ascending and at least 2")
    if asks < 1:
        parser.error("--asks must be at least 1")
    paces = PACES if args.pace == "both" else (args.pace,)
    report = run(levels, asks, paces, args.out)
    machine_info = report["machine"]
    print(
        f"\n{machine_info['cpu_model']}, {machine_info['cores']} cores, load average at start "
        f"{machine_info['load_average_at_start']}, at end {machine_info['load_average_at_end']}"
    )
    print(markdown_table(report))
    print(f"\nwrote {args.out / 'latency.json'} and {args.out / 'latency.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
