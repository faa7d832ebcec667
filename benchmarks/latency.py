"""Ask and tell latency of ``gmmbo serve`` over HTTP for several kernels, side by side with
Optuna's GPSampler.

    python -m benchmarks.latency                 # 50 ... 2,000 completed trials, 10 asks
    python -m benchmarks.latency --quick         # 12 completed trials, 1 ask per pace (tests)
    python -m benchmarks.latency --kernels auto,gmm-ard,euclidean
    python -m benchmarks.latency --out DIR       # DIR/latency.json, DIR/latency.png

gmmbo runs as a real ``gmmbo serve`` subprocess on loopback with a fresh SQLite file; the
benchmark talks to it with one keep-alive HTTP connection and times each request's round trip.
The space: K = 4 components in D = 3 dimensions, full covariances, learned weights (d = 39
unit-cube coordinates), executed by GMR on dimension 0 over a 41-point grid (so that ``auto``
also considers the ``trajectory`` kernel). Every kernel of ``--kernels`` (default ``auto`` and
``gmm-ard``) gets a study of its own on the same server, filled with the same history: at each
level of completed trials the kernels are measured in turn, each after the server went idle,
so that they run under the same conditions of a shared machine. A study is filled to each
level by attaching random policies (``POST /v1/studies/{id}/trials``) with the values of a
cheap synthetic objective; then each ask is followed by its tell, at two paces:

* **settled**: before each ask the benchmark waits until the server process is idle (its
  CPU time stops growing), i.e. the background refit that the previous tell started has
  finished. This is a robot loop whose rollout takes longer than a refit. After each settled
  ask (outside the timed part, before the tell) ``GET /model`` records which kernel the ask's
  model had: for ``auto``, the kernel it had chosen.
* **back-to-back**: the next ask follows the previous tell at once and competes with that
  refit (same process, same cores). This is the worst case: evaluations that take no time.
  No ``GET /model`` here: it waits for the refit in flight, which would settle the pace.

By default the server prepares no suggestion (``GMMBO_PREPARED_MAX_LAG=0``): every ask is
*cold*, computing its own suggestion, and that is what the CPU columns compare with
GPSampler. With ``--prepared`` the server keeps its default, and a settled ask is served the
suggestion the server computed after the refit (source ``prepared``): the latency a robot
whose reset outlasts the refit sees.

Optuna's ``GPSampler`` (in-process, seed fixed) asks once per run on the same space flattened
into a box (the d unit-cube coordinates as float parameters in [0, 1]) with the same history:
the same random policies and values, then its own suggestions, with as many completed trials
as each gmmbo study at every ask. Its ask is timed as ``study.ask()`` plus the
``suggest_float`` calls, which is where ``sample_relative`` (the GP fit and the acquisition
search) runs. The JSON records whether ``greenlet`` was importable (GPSampler runs its L-BFGS-B
restarts batched with it, one after another without it). Both sides get one untimed warm-up
ask first (gmmbo: one per kernel, each on a study of its own).
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import hashlib
import importlib
import math
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, get_args

import httpx
import numpy as np
import torch

from benchmarks.machine_info import describe, git_revision, load_average, usable_cores
from benchmarks.processes import descendants, tree_cpu_seconds, wait_idle
from benchmarks.results import write_json
from gmmbo.client.schema import GMMPolicy, GMRGrid, GMRSpec, KernelName, SpaceSpec
from gmmbo.commands.local_service import LocalService
from gmmbo.service.bo.space import DTYPE, PolicySpace
from gmmbo.service.bo.subset import MAX_EXACT

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "latency"

#: Up to 200 trials the study's GP is exact; past ``MAX_EXACT`` it is fitted on a local subset
#: (``gmmbo.service.bo.subset``): 500, 1,000 and 2,000 measure how an ask grows past it.
FULL_LEVELS = (50, 100, 200, 500, 1000, 2000)
FULL_ASKS = 10
QUICK_LEVELS = (12,)
QUICK_ASKS = 1
PACES = ("settled", "back-to-back")
#: Every kernel a study can ask for, and the ones a run compares by default (issue 11: an
#: ``auto`` ask must cost no more than a ``gmm-ard`` one, measured in the same run).
KERNELS: tuple[str, ...] = get_args(KernelName)
DEFAULT_KERNELS = ("auto", "gmm-ard")

METRIC = "cost"
N_INITIAL = 8
HISTORY_SEED = 0
OPTUNA_SEED = 0
TARGET = (0.3, -0.2, 0.5)
MEAN_BOUNDS = (-1.0, 1.0)
#: GMR on dimension 0 (the input) over its mean range: what the trajectory kernel compares.
GMR_INPUT = 0
GMR_POINTS = 41


# --------------------------------------------------------------------------------------------
# Space, objective, history
# --------------------------------------------------------------------------------------------


def benchmark_spec() -> SpaceSpec:
    """K = 4, D = 3, full covariances, learned weights; GMR on dimension 0 over its mean
    range (41 points), so that ``auto`` considers the ``trajectory`` kernel too."""
    low, high = MEAN_BOUNDS
    return SpaceSpec(
        n_components=4,
        n_dims=3,
        mean_bounds=[[low, high]] * 3,
        std_bounds=[0.05, 0.5],
        covariance="full",
        weights="learned",
        gmr=GMRSpec(inputs=[GMR_INPUT], grid=GMRGrid(low=low, high=high, n=GMR_POINTS)),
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


def greenlet_status() -> dict[str, Any]:
    """Whether ``greenlet`` is importable, and whether Optuna's GP code found it.

    ``optuna._gp.batched_lbfgsb`` imports it to run GPSampler's L-BFGS-B restarts as one batch
    (one posterior evaluation for all restarts per step); without it they run one after
    another (and Optuna logs a warning)."""
    status: dict[str, Any] = {"importable": False, "version": None, "used_by_optuna": None}
    try:
        greenlet = importlib.import_module("greenlet")
    except ImportError:
        pass
    else:
        status["importable"] = True
        status["version"] = getattr(greenlet, "__version__", None)
    try:
        batched = importlib.import_module("optuna._gp.batched_lbfgsb")
    except ImportError:  # pragma: no cover - another Optuna layout
        return status
    imports = getattr(batched, "_greenlet_imports", None)
    if imports is not None:
        status["used_by_optuna"] = bool(imports.is_successful())
    return status


def working_tree_digest() -> str | None:
    """SHA-256 of ``git diff HEAD`` (uncommitted changes the run measured), ``None`` if clean."""
    try:
        diff = subprocess.run(
            ["git", "diff", "HEAD", "--", "service", "client"],
            cwd=ROOT,
            capture_output=True,
            timeout=30,
            check=True,
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return None
    return hashlib.sha256(diff).hexdigest()[:16] if diff else None


def machine() -> dict[str, Any]:
    import optuna

    return describe(
        usable_cores=usable_cores(),
        torch=torch.__version__,
        optuna=optuna.__version__,
        greenlet=greenlet_status(),
        gmmbo_revision=git_revision(),
        service_client_diff_sha256=working_tree_digest(),
    )


# --------------------------------------------------------------------------------------------
# The gmmbo server
# --------------------------------------------------------------------------------------------


class Server(LocalService):
    """``gmmbo serve`` on 127.0.0.1 with a fresh SQLite file, and its CPU use (for pacing).

    Stopping it takes its GP-fit worker along (``LocalService`` kills what is left of its
    process group)."""

    def __init__(
        self, directory: Path, env: dict[str, str] | None = None, database_url: str | None = None
    ) -> None:
        super().__init__(directory, env=env, log_level="warning", database_url=database_url)

    def processes(self) -> list[int]:
        """The server's pid and its descendants' (e.g. a GP-fit worker process)."""
        return [self.pid, *descendants(self.pid)]

    def cpu_seconds(self) -> float | None:
        """User + system CPU time of the server and its descendants (all their threads)."""
        return tree_cpu_seconds(self.pid)

    def wait_idle(self) -> float:
        """Wait until the server's CPU time stops growing (its background refit is done)."""
        return wait_idle(self.pid)


@contextlib.contextmanager
def running_server(
    *, prepared: bool = False, database_url: str | None = None
) -> Iterator[tuple[Server, httpx.Client]]:
    """A server for the measurement, on a fresh SQLite file or ``database_url``; without
    ``prepared`` it prepares no suggestion, so that every ask computes its own (a cold
    ask: what the CPU columns compare)."""
    env = None if prepared else {"GMMBO_PREPARED_MAX_LAG": "0"}
    with tempfile.TemporaryDirectory(prefix="gmmbo-latency-") as directory:
        server = Server(Path(directory), env=env, database_url=database_url)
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
        'gmmbo_ask_seconds_count{source="prepared"}': "prepared_asks",
        'gmmbo_ask_seconds_sum{source="prepared"}': "prepared_ask_seconds",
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


def create_study(client: httpx.Client, name: str, kernel: str | None = None) -> str:
    """A study of ``benchmark_spec``; ``kernel`` ``None``: the service's default."""
    body: dict[str, Any] = {
        "name": name,
        "space": benchmark_spec().model_dump(),
        "objective": {"metric": METRIC, "goal": "minimize"},
        "n_initial": N_INITIAL,
        "seed": 0,
    }
    if kernel is not None:
        body["kernel"] = kernel
    study_id: str = _checked(client.post("/v1/studies", json=body), 201)["id"]
    return study_id


def attach(client: httpx.Client, study_id: str, policy: GMMPolicy, value: float) -> float:
    body = {"policy": policy.model_dump(), "values": {METRIC: value}}
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/trials", json=body)
    elapsed = time.perf_counter() - start
    _checked(response, 201)
    return elapsed


def model_info(client: httpx.Client, study_id: str) -> dict[str, Any]:
    """What ``GET /model`` says about the study's model: the kernel in use and, for
    ``auto``, the candidates it compared."""
    body = _checked(client.get(f"/v1/studies/{study_id}/model"), 200)
    return {
        "kernel": body["kernel"],
        "requested_kernel": body.get("requested_kernel"),
        "n_observations": body["n_observations"],
        "selection": body.get("selection"),
        "candidates": body.get("candidates", []),
    }


@dataclass(frozen=True)
class AskOutcome:
    ask_s: float
    tell_s: float
    ask_cpu_s: float | None  # CPU the server's processes spent during the ask
    model: dict[str, Any] | None  # GET /model between the ask and its tell (untimed)


def ask_and_tell(
    client: httpx.Client, study_id: str, server: Server | None = None, *, model: bool = False
) -> AskOutcome:
    """One ask, the objective of its policy, and its tell. With ``server``, the CPU seconds
    its processes spent during the ask; with ``model``, ``GET /model`` after the ask's
    response and before the tell (outside both timings): the model the ask used, since the
    completed data did not change in between."""
    cpu_before = server.cpu_seconds() if server is not None else None
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/ask", json={"count": 1})
    ask_seconds = time.perf_counter() - start
    cpu_after = server.cpu_seconds() if server is not None else None
    ask_cpu = cpu_after - cpu_before if cpu_before is not None and cpu_after is not None else None
    trial = _checked(response, 200)["trials"][0]
    info = model_info(client, study_id) if model else None
    value = objective(GMMPolicy.model_validate(trial["policy"]))
    body = {"trial_id": trial["id"], "values": {METRIC: value}}
    start = time.perf_counter()
    response = client.post(f"/v1/studies/{study_id}/tell", json=body)
    tell_seconds = time.perf_counter() - start
    _checked(response, 200)
    return AskOutcome(ask_seconds, tell_seconds, ask_cpu, info)


@dataclass
class KernelStudy:
    """One kernel's study on the server, and how many trials it has completed."""

    kernel: str
    study_id: str
    completed: int = 0


def measure_level(
    server: Server,
    client: httpx.Client,
    study: KernelStudy,
    level: int,
    asks: int,
    paces: Sequence[str],
    history: History,
) -> dict[str, Any]:
    """Fill ``study`` to ``level`` completed trials, then ``asks`` asks and tells per pace."""
    attach_seconds = []
    while study.completed < level:
        index = min(study.completed, len(history.policies) - 1)
        attach_seconds.append(
            attach(client, study.study_id, history.policies[index], history.values[index])
        )
        study.completed += 1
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
            "model_kernel": [],
            "model_n_observations": [],
        }
        for _ in range(asks):
            record["idle_wait_s"].append(server.wait_idle() if pace == "settled" else 0.0)
            before = server_counters(client)
            outcome = ask_and_tell(client, study.study_id, server, model=pace == "settled")
            after = server_counters(client)
            study.completed += 1
            source = next(
                (s for s in ("gp", "prepared") if after[f"{s}_asks"] > before[f"{s}_asks"]),
                "sobol",
            )
            record["completed_before_ask"].append(study.completed - 1)
            record["ask_s"].append(outcome.ask_s)
            record["tell_s"].append(outcome.tell_s)
            record["ask_cpu_s"].append(outcome.ask_cpu_s)
            record["server_ask_s"].append(
                after[f"{source}_ask_seconds"] - before[f"{source}_ask_seconds"]
            )
            record["fits_during_ask"].append(int(after["fits"] - before["fits"]))
            record["source"].append(source)
            info = outcome.model
            record["model_kernel"].append(info["kernel"] if info else None)
            record["model_n_observations"].append(info["n_observations"] if info else None)
            if info is not None:
                row["model_at_last_settled_ask"] = info
            tells.append(outcome.tell_s)
            cpu = "" if outcome.ask_cpu_s is None else f"  cpu {outcome.ask_cpu_s:6.3f} s"
            ran_on = f"  on {info['kernel']}" if info else ""
            print(
                f"  gmmbo  {study.kernel:<10} {study.completed - 1:4d} completed  {pace:<12}  "
                f"ask {outcome.ask_s:7.3f} s{cpu}  tell {outcome.tell_s * 1000:6.1f} ms{ran_on}",
                file=sys.stderr,
                flush=True,
            )
        cpu_values = [c for c in record["ask_cpu_s"] if c is not None]
        row[pace] = {
            "ask": summarise(record["ask_s"]),
            "ask_cpu": summarise(cpu_values) if cpu_values else None,
            **record,
        }
    row["tell"] = summarise(tells)
    return row


def measure_gmmbo(
    kernels: Sequence[str],
    levels: Sequence[int],
    asks: int,
    paces: Sequence[str],
    history: History,
    *,
    warm_up: bool = True,
    prepared: bool = False,
    database_url: str | None = None,
) -> dict[str, Any]:
    """Ask/tell latency of a real ``gmmbo serve``, one study per kernel, at each level.

    One server for all kernels: at every level each kernel is measured in turn, after the
    server went idle (no other study's refit runs during its asks), so that a change in the
    machine's load over the run does not fall on one kernel only. ``warm_up``: one untimed
    ask per kernel first, on studies of their own (imports, first calls of its GP code)."""
    results: dict[str, list[dict[str, Any]]] = {kernel: [] for kernel in kernels}
    with running_server(prepared=prepared, database_url=database_url) as (server, client):
        for kernel in kernels if warm_up else ():
            warm = create_study(client, f"latency-warm-up-{kernel}", kernel)
            for i in range(N_INITIAL + 2):
                attach(client, warm, history.policies[i], history.values[i])
            ask_and_tell(client, warm)
            server.wait_idle()
        studies = [
            KernelStudy(kernel, create_study(client, f"latency-{kernel}", kernel))
            for kernel in kernels
        ]
        for level in levels:
            for study in studies:
                server.wait_idle()  # the previous kernel's refits are done
                row = measure_level(server, client, study, level, asks, paces, history)
                results[study.kernel].append(row)
        totals = server_counters(client)
        study_ids = {study.kernel: study.study_id for study in studies}
    return {
        "kernels": {
            kernel: {"study_id": study_ids[kernel], "levels": rows}
            for kernel, rows in results.items()
        },
        "server_totals": totals,
    }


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
                f"  optuna {completed - 1:4d} completed  {'in-process':<12}  ask {elapsed:7.3f} s"
                f"  cpu {cpu:6.3f} s",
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


def _ran_on(kernels: Sequence[str | None]) -> dict[str, int]:
    """How many asks ran on each kernel, most first (``None``: not recorded)."""
    counts = Counter(k for k in kernels if k is not None)
    return dict(counts.most_common())


def table_rows(report: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per level and kernel, with GPSampler's figures at that level."""
    rows = []
    paces = report["config"]["paces"]
    kernels = report["config"]["kernels"]
    per_kernel = report["gmmbo"]["kernels"]
    for i, o in enumerate(report["optuna"]["levels"]):
        cpu_p50: dict[str, float] = {}
        level_rows = []
        for kernel in kernels:
            g = per_kernel[kernel]["levels"][i]
            assert g["level"] == o["level"], "gmmbo and Optuna levels differ"
            row: dict[str, Any] = {
                "trials": g["level"],
                "kernel": kernel,
                "optuna_ask": o["ask"],
                "tell": g["tell"],
            }
            for pace in paces:
                row[pace] = g[pace]["ask"]
                row[f"ratio_{pace}"] = g[pace]["ask"]["p50"] / o["ask"]["p50"]
            # CPU time per ask depends far less than wall time on what else the machine
            # runs: the fair figure on a loaded machine. gmmbo's is its server's at the
            # settled pace (nothing else runs there then).
            settled = g.get("settled", {})
            if settled.get("ask_cpu") is not None and o.get("ask_cpu") is not None:
                row["cpu_settled"] = settled["ask_cpu"]
                row["optuna_cpu"] = o["ask_cpu"]
                row["ratio_cpu"] = settled["ask_cpu"]["p50"] / o["ask_cpu"]["p50"]
                cpu_p50[kernel] = settled["ask_cpu"]["p50"]
            row["settled_ran_on"] = _ran_on(settled.get("model_kernel", []))
            level_rows.append(row)
        if "auto" in cpu_p50 and "gmm-ard" in cpu_p50:
            for row in level_rows:
                if row["kernel"] == "auto":
                    row["auto_over_gmm_ard_cpu"] = cpu_p50["auto"] / cpu_p50["gmm-ard"]
        rows += level_rows
    return rows


def growth_exponent(levels: Sequence[int], seconds: Sequence[float]) -> float | None:
    """The exponent ``b`` of ``seconds ≈ a nᵇ`` (least squares on log-log), ``None`` for
    fewer than two levels."""
    if len(levels) < 2:
        return None
    slope, _ = np.polyfit(np.log(np.asarray(levels, float)), np.log(np.asarray(seconds, float)), 1)
    return float(slope)


def growth(report: dict[str, Any]) -> list[dict[str, Any]]:
    """How the p50 ask (wall time at the first pace, CPU time where recorded) grows with the
    number of completed trials, per kernel and for GPSampler: the exponent fitted over the
    levels where the GP is exact (up to ``MAX_EXACT``) and over those past it."""
    pace = report["config"]["paces"][0]
    series: list[tuple[str, list[int], list[float], list[float | None]]] = []
    for kernel in report["config"]["kernels"]:
        rows = report["gmmbo"]["kernels"][kernel]["levels"]
        cpu = [r[pace]["ask_cpu"]["p50"] if r[pace].get("ask_cpu") else None for r in rows]
        wall = [r[pace]["ask"]["p50"] for r in rows]
        series.append((f"gmmbo {kernel}", [r["level"] for r in rows], wall, cpu))
    rows = report["optuna"]["levels"]
    series.append(
        (
            "GPSampler",
            [r["level"] for r in rows],
            [r["ask"]["p50"] for r in rows],
            [r["ask_cpu"]["p50"] for r in rows],
        )
    )
    out = []
    for name, levels, wall, cpu in series:
        entry: dict[str, Any] = {"system": name, "pace": pace if name != "GPSampler" else None}
        for part, keep in (
            ("exact", [n <= MAX_EXACT for n in levels]),
            ("subset", [n >= MAX_EXACT for n in levels]),
        ):
            chosen = [i for i, k in enumerate(keep) if k]
            entry[f"levels_{part}"] = [levels[i] for i in chosen]
            entry[f"wall_exponent_{part}"] = growth_exponent(
                [levels[i] for i in chosen], [wall[i] for i in chosen]
            )
            with_cpu = [i for i in chosen if cpu[i] is not None]
            entry[f"cpu_exponent_{part}"] = growth_exponent(
                [levels[i] for i in with_cpu],
                [float(cpu[i]) for i in with_cpu],  # type: ignore[arg-type]
            )
        out.append(entry)
    return out


def growth_table(report: dict[str, Any]) -> str:
    """The growth exponents as a markdown table."""

    def cell(value: float | None) -> str:
        return "–" if value is None else f"{value:.2f}"

    lines = [
        f"| system | exponent, wall (≤ {MAX_EXACT}) | exponent, CPU (≤ {MAX_EXACT}) "
        f"| exponent, wall (≥ {MAX_EXACT}) | exponent, CPU (≥ {MAX_EXACT}) |",
        "|---|---|---|---|---|",
    ]
    for entry in report["growth"]:
        lines.append(
            f"| {entry['system']} | {cell(entry['wall_exponent_exact'])} "
            f"| {cell(entry['cpu_exponent_exact'])} | {cell(entry['wall_exponent_subset'])} "
            f"| {cell(entry['cpu_exponent_subset'])} |"
        )
    return "\n".join(lines)


def _pair(summary: dict[str, Any] | None, scale: float = 1.0, fmt: str = ".2f") -> str:
    if summary is None:
        return "–"
    return f"{summary['p50'] * scale:{fmt}} / {summary['p95'] * scale:{fmt}}"


def markdown_table(report: dict[str, Any]) -> str:
    paces = report["config"]["paces"]
    rows = report["table"]
    with_cpu = any("ratio_cpu" in row for row in rows)
    with_auto = any("auto_over_gmm_ard_cpu" in row for row in rows)
    header = ["trials", "kernel"]
    header += [f"ask p50 / p95, {pace} (s)" for pace in paces]
    header += ["tell p50 / p95 / p99 (ms)"]
    if with_cpu:
        header += ["CPU s per ask p50 / p95, settled"]
    header += ["GPSampler ask p50 / p95 (s)"]
    if with_cpu:
        header += ["GPSampler CPU s per ask p50", "CPU ratio to GPSampler"]
    if with_auto:
        header += ["auto CPU / gmm-ard CPU"]
    header += ["settled asks ran on"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for row in rows:
        cells = [str(row["trials"]), row["kernel"]]
        cells += [_pair(row[pace]) for pace in paces]
        tell = row["tell"]
        cells.append(f"{tell['p50'] * 1e3:.1f} / {tell['p95'] * 1e3:.1f} / {tell['p99'] * 1e3:.1f}")
        if with_cpu:
            cells.append(_pair(row.get("cpu_settled")))
        cells.append(_pair(row["optuna_ask"]))
        if with_cpu:
            optuna_cpu = row.get("optuna_cpu")
            cells.append(f"{optuna_cpu['p50']:.2f}" if optuna_cpu else "–")
            cells.append(f"{row['ratio_cpu']:.2f}×" if "ratio_cpu" in row else "–")
        if with_auto:
            ratio = row.get("auto_over_gmm_ard_cpu")
            cells.append(f"{ratio:.2f}×" if ratio is not None else "")
        ran_on = row["settled_ran_on"]
        cells.append(", ".join(f"{k} ×{n}" for k, n in ran_on.items()) or "–")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(report: dict[str, Any], path: Path) -> None:
    """Settled ask latency (p50, p95 dotted) and CPU seconds per ask (p50) against completed
    trials: one line per kernel, and GPSampler's."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.axes import Axes
    from matplotlib.ticker import FormatStrFormatter

    rows = report["table"]
    kernels = report["config"]["kernels"]
    levels = report["config"]["levels"]
    pace = "settled" if "settled" in report["config"]["paces"] else report["config"]["paces"][0]
    with_cpu = any("cpu_settled" in row for row in rows)
    figure, panels = plt.subplots(1, 2 if with_cpu else 1, figsize=(11.0, 4.2), dpi=120)
    axes_list: list[Axes] = list(np.atleast_1d(panels))
    markers = ("o", "s", "D", "v", "P", "X")

    def series(axes: Axes, label: str, p50: list[float], p95: list[float] | None, m: str) -> None:
        line = axes.plot(levels, p50, marker=m, label=f"{label} (p50)")[0]
        if p95 is not None:
            axes.plot(levels, p95, linestyle=":", color=line.get_color(), label=f"{label} (p95)")

    latency = axes_list[0]
    for kernel, marker in zip(kernels, markers, strict=False):
        mine = [row for row in rows if row["kernel"] == kernel]
        series(
            latency,
            f"gmmbo {kernel}, HTTP, {pace}",
            [row[pace]["p50"] for row in mine],
            [row[pace]["p95"] for row in mine],
            marker,
        )
    first = [row for row in rows if row["kernel"] == kernels[0]]
    optuna_p50 = [row["optuna_ask"]["p50"] for row in first]
    optuna_p95 = [row["optuna_ask"]["p95"] for row in first]
    series(latency, "Optuna GPSampler, in-process", optuna_p50, optuna_p95, "^")
    latency.set_ylabel("ask latency (s)")
    if with_cpu:
        cpu = axes_list[1]
        for kernel, marker in zip(kernels, markers, strict=False):
            mine = [row for row in rows if row["kernel"] == kernel]
            p50 = [row["cpu_settled"]["p50"] if "cpu_settled" in row else math.nan for row in mine]
            series(cpu, f"gmmbo {kernel}, server", p50, None, marker)
        series(cpu, "Optuna GPSampler", [row["optuna_cpu"]["p50"] for row in first], None, "^")
        cpu.set_ylabel("CPU seconds per ask (settled)")
    config = report["config"]
    figure.suptitle(
        f"Ask cost, K = {config['K']}, D = {config['D']}, full covariances (d = {config['d']}), "
        f"GMR grid of {config['gmr_points']} points",
        fontsize=10,
    )
    for axes in axes_list:
        axes.set_xlabel("completed trials")
        axes.set_yscale("log")
        axes.yaxis.set_major_formatter(FormatStrFormatter("%g"))
        axes.yaxis.set_minor_formatter(FormatStrFormatter("%g"))
        axes.set_xscale("log")
        axes.set_xticks(levels)
        axes.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        axes.xaxis.set_minor_formatter(FormatStrFormatter(""))
        axes.grid(True, which="both", alpha=0.3)
        axes.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def run(
    levels: Sequence[int],
    asks: int,
    paces: Sequence[str],
    out: Path,
    kernels: Sequence[str] = DEFAULT_KERNELS,
    *,
    warm_up: bool = True,
    prepared: bool = False,
    database_url: str | None = None,
) -> dict[str, Any]:
    torch.set_num_threads(1)  # as the server runs (GPSampler sets this itself too)
    spec = benchmark_spec()
    space = PolicySpace.from_spec(spec)
    history = make_history(space, max(max(levels), N_INITIAL + 4), seed=HISTORY_SEED)
    started = dt.datetime.now(dt.UTC)
    assert spec.gmr is not None
    report: dict[str, Any] = {
        "started_at": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "config": {
            "levels": list(levels),
            "asks_per_level_and_pace": asks,
            "paces": list(paces),
            "kernels": list(kernels),
            "server": "one gmmbo serve for all kernels, a study per kernel, "
            "kernels measured in turn at each level after the server went idle",
            "K": spec.n_components,
            "D": spec.n_dims,
            "d": space.dim,
            "covariance": spec.covariance,
            "weights": spec.weights,
            "gmr": spec.gmr.model_dump(),
            "gmr_points": spec.gmr.n_points,
            "n_initial": N_INITIAL,
            "max_exact": MAX_EXACT,
            "gmmbo_warm_up": warm_up,
            "prepared_suggestions": prepared,
            "storage": "sqlite (fresh file)" if database_url is None else _dialect(database_url),
            "torch_threads": 1,
        },
    }
    print(
        f"gmmbo serve ({', '.join(kernels)}) vs Optuna GPSampler: d = {space.dim}, levels "
        f"{list(levels)}, {asks} asks per level and pace ({', '.join(paces)}); greenlet "
        f"importable: {report['machine']['greenlet']['importable']}",
        file=sys.stderr,
    )
    report["gmmbo"] = measure_gmmbo(
        kernels,
        levels,
        asks,
        paces,
        history,
        warm_up=warm_up,
        prepared=prepared,
        database_url=database_url,
    )
    report["optuna"] = measure_optuna(levels, asks * len(paces), history, space)
    report["table"] = table_rows(report)
    report["growth"] = growth(report)
    report["machine"]["load_average_at_end"] = load_average()
    report["duration_s"] = (dt.datetime.now(dt.UTC) - started).total_seconds()
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "latency.json", report)
    plot(report, out / "latency.png")
    return report


def parse_kernels(text: str) -> tuple[str, ...]:
    """``auto,gmm-ard`` -> ``("auto", "gmm-ard")``: known kernel names, each once."""
    names = tuple(name.strip() for name in text.split(","))
    unknown = [name for name in names if name not in KERNELS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(
            f"unknown kernel(s) {', '.join(map(repr, unknown))}; choose from {', '.join(KERNELS)}"
        )
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"each kernel once, got {text!r}")
    return names


def _dialect(database_url: str) -> str:
    """``postgresql+psycopg://user@host/db`` -> ``postgresql (db)``: no credentials."""
    scheme, _, rest = database_url.partition("://")
    return f"{scheme.split('+')[0]} ({rest.rsplit('/', 1)[-1]})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"level {list(QUICK_LEVELS)}, {QUICK_ASKS} ask per pace, no gmmbo warm-up "
        "(for the tests: first calls land in the figures)",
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
    parser.add_argument(
        "--kernels",
        type=parse_kernels,
        default=DEFAULT_KERNELS,
        metavar="K1,K2,...",
        help=f"comma-separated study kernels, each measured on a study of its own "
        f"(default {','.join(DEFAULT_KERNELS)}; any of {', '.join(KERNELS)})",
    )
    parser.add_argument(
        "--prepared",
        action="store_true",
        help="leave the server's prepared suggestions on (GMMBO_PREPARED_MAX_LAG): a settled "
        "ask is then served what was computed after the refit; by default every ask is cold",
    )
    parser.add_argument(
        "--database-url",
        help="an empty database for the server (e.g. postgresql+psycopg://postgres@127.0.0.1/"
        "latency); default a fresh SQLite file",
    )
    args = parser.parse_args(argv)
    levels = args.levels or (QUICK_LEVELS if args.quick else FULL_LEVELS)
    asks = args.asks or (QUICK_ASKS if args.quick else FULL_ASKS)
    if list(levels) != sorted(set(levels)) or levels[0] < 2:
        parser.error("--levels must be distinct, ascending and at least 2")
    if asks < 1:
        parser.error("--asks must be at least 1")
    paces = PACES if args.pace == "both" else (args.pace,)
    report = run(
        levels,
        asks,
        paces,
        args.out,
        kernels=args.kernels,
        warm_up=not args.quick,
        prepared=args.prepared,
        database_url=args.database_url,
    )
    machine_info = report["machine"]
    print(
        f"\n{machine_info['cpu_model']}, {machine_info['cores']} cores, load average at start "
        f"{machine_info['load_average_at_start']}, at end {machine_info['load_average_at_end']}; "
        f"greenlet importable: {machine_info['greenlet']['importable']}"
    )
    print(markdown_table(report))
    print("\nask time against completed trials, p50 ≈ a nᵇ:\n")
    print(growth_table(report))
    print(f"\nwrote {args.out / 'latency.json'} and {args.out / 'latency.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
