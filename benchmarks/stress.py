"""Stress: concurrent workers and kill -9 crashes against real ``gmmbo serve`` processes.

    python -m benchmarks.stress --out DIR            # 8 processes x 25 cycles, 20 kills each
    python -m benchmarks.stress --out DIR --quick    # 3 x 4 cycles, 1 kill each (the tests)
    python -m benchmarks.stress --no-postgres        # SQLite only
    python -m benchmarks.stress --no-postgres --rounds 0 --server-log-level debug
                                                     # concurrency only, with ask phases
    python -m benchmarks.stress --postgres-outage    # part 3 only: 4 processes, 10 s outages

Writes ``DIR/stress.json``, ``DIR/stress.md`` (the summary that is also printed), the
workers' ledgers and the servers' logs.

**Concurrency** (issue 7, part 1). N worker processes (the SDK's ``Client``, one
``worker_id`` per cycle, so that a retried ask is harmless and an abandoned trial is not
handed back to the next cycle) run ask -> evaluate -> tell cycles on ONE study, starting
together at a barrier. 10 % of the asks are never told and 10 % of the tells are sent
twice. Three configurations: a SQLite file; a fresh PostgreSQL database; a fresh PostgreSQL
database served by two ``gmmbo serve`` replicas (worker i talks to replica i mod 2). The
study uses the default settings (kernel ``auto``, ``n_initial`` 8), so all but the first
8 asks are GP asks. Checked against the ledgers: every acknowledged ask is exactly one
stored trial (same id, number and policy), trial numbers are 0..n-1, every acknowledged
tell is stored with the value sent and its repeat returned the same trial, no two trials
that were pending at the same time got the same policy, and the study's counters match its
rows.

**Crash safety** (part 2). On the same database and server, each round creates a study,
lets T threads hammer it over HTTP (asks of 1-3 trials, tells completed or failed, some
sent twice, attaches), kills the server's process group with SIGKILL at a random moment,
checks the database as the crash left it, restarts the server on it and checks that
numbering continues. Every write whose 2xx response arrived is in a ledger. After each
kill: SQLite's ``PRAGMA integrity_check`` and ``foreign_key_check``; for every study,
trial numbers 0..n-1, ``next_trial_number`` = rows, ``version`` = ask transactions +
attaches + finished asked trials, completed trials carry the metric, pending ones nothing;
every acknowledged write (of every round so far) is stored as acknowledged; an ask that was
in flight is all there or not at all; nothing is stored twice. The crash studies keep
asks in the Sobol design (``n_initial`` 1000), so that requests are short and many are in
flight when the kill lands.

**PostgreSQL outage** (part 3, issue 12; ``--postgres-outage``, run on its own). One
``gmmbo serve`` on a fresh PostgreSQL database; 4 worker processes run ask -> tell cycles
with the SDK's default retries; once they are going the database goes away for
``--outage-seconds`` (10), in two ways (``--outage-kind``, default both): ``restart``, a
private cluster (``initdb`` in a temporary directory, ``tests.system.faults.PrivateCluster``)
stopped with ``pg_ctl stop -m fast`` and started again; ``proxy``, a TCP proxy in front of
the ``--postgres-url`` server (``tests.system.faults.TcpProxy``) cut (live connections
reset, new ones refused) and restored. The shared server is never restarted. Reported: the
attempts during the outage and their statuses (503 ``unavailable`` with ``Retry-After``
expected, nothing else), the retries, calls that failed (none expected), the seconds of the
calls that spanned the outage, the first success after it, acknowledged asks and tells
against the stored rows (the concurrency oracle), that the service was not restarted and
its processes (the GP-fit workers) are the same ones after, and that a GP ask works after
it. ``tests/system/test_faults_postgres.py`` is its quick version (3 s, threads).

The checks are the system tests' oracles, in ``tests/system/oracles.py`` (this script runs
from a checkout, like the tests); the servers are ``gmmbo.commands.local_service``'s
``LocalService``, the launcher of the tests and commands too.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import itertools
import json
import math
import multiprocessing
import os
import random
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import httpx
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from sqlalchemy import create_engine, text
from sqlalchemy.engine import URL, make_url
from sqlalchemy.pool import NullPool

from benchmarks.machine_info import describe, git_revision, load_average
from benchmarks.results import write_json, write_text
from gmmbo.client import Client, RetryPolicy
from gmmbo.client.exceptions import GmmboClientError
from gmmbo.commands.local_service import LocalService, start_all
from gmmbo.service.storage.engine import normalise_database_url
from tests.system.faults import (
    PrivateCluster,
    TcpProxy,
    cut_while_working,
    fault_worker,
    outage_summary,
    process_group,
)
from tests.system.oracles import (
    Write,
    check_concurrency,
    check_crash_ledger,
    consistency_problems,
    dump_database,
    integrity_problems,
    unacknowledged_outcomes,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "benchmarks" / "out" / "stress"
POSTGRES_URL_VARIABLE = "GMMBO_TEST_POSTGRES_URL"
DEFAULT_POSTGRES_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/postgres"

METRIC = "cost"
#: K = 4 components over (t, x, y); each component's time is fixed (d = 8 coordinates).
SPACE: dict[str, Any] = {
    "n_components": 4,
    "n_dims": 3,
    "mean_bounds": [[[t, t], [-0.5, 0.5], [0.3, 1.0]] for t in (0.0, 0.33, 0.67, 1.0)],
    "std_bounds": [[0.1, 0.1], [0.03, 0.2], [0.03, 0.2]],
    "covariance": "diagonal",
    "weights": "equal",
}
TARGET = (0.2, 0.6)
STARTUP_TIMEOUT_SECONDS = 240.0
REQUEST_TIMEOUT_SECONDS = 300.0


@dataclass(frozen=True)
class StressConfig:
    """How hard each part pushes."""

    processes: int
    cycles: int
    abandon_fraction: float
    repeat_tell_fraction: float
    crash_rounds: int
    crash_threads: int
    #: The kill lands uniformly in this window (seconds after the hammering starts).
    kill_window: tuple[float, float]
    #: The concurrency study's initial design (``None``: the service's default, 8).
    n_initial: int | None = None
    #: Where the servers fit GPs: ``"process"`` (the default, a worker process per server)
    #: or ``"thread"`` (no worker to start: quicker to a first GP ask).
    gp_fit_mode: str = "process"
    #: The servers' ``GMMBO_ACQUISITION_EFFORT``: ``"fast"`` where no suggestion's quality
    #: is looked at, only that the service stays consistent.
    acquisition_effort: str = "default"
    #: The concurrency servers' ``GMMBO_PREPARED_MAX_LAG`` (``None``: the service's default;
    #: ``0``: no prepared suggestions, every ask computes its own).
    prepared_max_lag: int | None = None
    #: The servers' log level: ``debug`` logs every ask's phases, ``info`` every
    #: computation's (``gmmbo.service.ask_phases``), which the report then breaks down.
    server_log_level: str = "warning"


FULL = StressConfig(8, 25, 0.1, 0.1, crash_rounds=20, crash_threads=4, kill_window=(0.3, 3.0))
#: Two GP asks per configuration (the first fits the GP), the rest from the initial design.
QUICK = StressConfig(
    3,
    4,
    0.1,
    0.1,
    crash_rounds=1,
    crash_threads=3,
    kill_window=(0.3, 1.0),
    n_initial=10,
    gp_fit_mode="thread",
    acquisition_effort="fast",
)


# --------------------------------------------------------------------------------------------
# Policies and values
# --------------------------------------------------------------------------------------------


def objective(policy: Mapping[str, Any]) -> float:
    """A cheap synthetic cost: the last component's (x, y) far from ``TARGET``."""
    x, y = policy["means"][-1][1:]
    return math.hypot(x - TARGET[0], y - TARGET[1])


def random_policy(rng: random.Random) -> dict[str, Any]:
    """A uniformly random policy of ``SPACE`` (log-uniform standard deviations)."""
    means, covariances = [], []
    for box in SPACE["mean_bounds"]:
        means.append([rng.uniform(low, high) for low, high in box])
        stds = [math.exp(rng.uniform(math.log(lo), math.log(hi))) for lo, hi in SPACE["std_bounds"]]
        covariances.append(
            [[s * s if i == j else 0.0 for j in range(3)] for i, s in enumerate(stds)]
        )
    return {"weights": [0.25] * 4, "means": means, "covariances": covariances}


# --------------------------------------------------------------------------------------------
# Databases and servers
# --------------------------------------------------------------------------------------------


@dataclass
class Database:
    """A database the stress run created (and drops): a SQLite file or a PostgreSQL database."""

    kind: str  # "sqlite" or "postgresql"
    url: str
    _maintenance: URL | None = None
    _name: str | None = None

    @classmethod
    def sqlite(cls, path: Path) -> Database:
        path.unlink(missing_ok=True)
        return cls("sqlite", f"sqlite:///{path}")

    @classmethod
    def postgres(cls, server: URL, label: str) -> Database:
        """``CREATE DATABASE gmmbo_stress_<pid>_<label>`` on ``server``."""
        maintenance = server.set(database="postgres")
        name = f"gmmbo_stress_{os.getpid()}_{label}"
        engine = create_engine(maintenance, isolation_level="AUTOCOMMIT", poolclass=NullPool)
        try:
            with engine.connect() as connection:
                connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
                connection.execute(text(f'CREATE DATABASE "{name}"'))
        finally:
            engine.dispose()
        url = server.set(database=name).render_as_string(hide_password=False)
        return cls("postgresql", url, maintenance, name)

    def drop(self) -> None:
        if self.kind == "sqlite":
            path = Path(self.url.removeprefix("sqlite:///"))
            for suffix in ("", "-wal", "-shm"):
                Path(f"{path}{suffix}").unlink(missing_ok=True)
            return
        assert self._maintenance is not None
        engine = create_engine(self._maintenance, isolation_level="AUTOCOMMIT", poolclass=NullPool)
        try:
            with engine.connect() as connection:
                connection.execute(text(f'DROP DATABASE IF EXISTS "{self._name}" WITH (FORCE)'))
        finally:
            engine.dispose()


def postgres_server(raw_url: str) -> tuple[URL | None, str | None]:
    """The PostgreSQL server at ``raw_url`` if it answers, else ``(None, why not)``."""
    url = normalise_database_url(raw_url)
    engine = create_engine(url.set(database="postgres"), poolclass=NullPool)
    try:
        with engine.connect() as connection:
            connection.execute(text("SELECT 1"))
    except Exception as exc:  # any failure to connect means: no PostgreSQL for this run
        return None, f"{type(exc).__name__}: {str(exc).splitlines()[0]}"
    finally:
        engine.dispose()
    return url, None


def new_server(
    database_url: str,
    log_path: Path,
    gp_fit_mode: str,
    acquisition_effort: str = "default",
    prepared_max_lag: int | None = None,
    log_level: str = "warning",
) -> LocalService:
    """One ``gmmbo serve`` on ``database_url`` with only these settings (no ``GMMBO_*`` of the
    caller's). ``LocalService`` runs it in its own process group, so that ``kill()`` takes
    its GP-fit worker along, as a crashed container would, and restarts it on the same
    port; each start appends to ``log_path``."""
    return LocalService(
        log_path.parent,
        database_url=database_url,
        env={
            "GMMBO_TORCH_THREADS": "1",
            "GMMBO_GP_FIT_MODE": gp_fit_mode,
            "GMMBO_ACQUISITION_EFFORT": acquisition_effort,
        }
        | ({} if prepared_max_lag is None else {"GMMBO_PREPARED_MAX_LAG": str(prepared_max_lag)}),
        inherit_settings=False,
        log_path=log_path,
        log_level=log_level,
        startup_timeout=STARTUP_TIMEOUT_SECONDS,
    )


def scraped_phases(url: str) -> dict[str, Any]:
    """The server's ``gmmbo_ask_phase_seconds`` (seconds and asks by phase) and
    ``gmmbo_ask_models`` (GP asks by how the GP was got), from its ``/metrics``."""
    from prometheus_client.parser import text_string_to_metric_families

    out: dict[str, Any] = {"seconds": {}, "asks": {}, "model_ways": {}}
    text_ = httpx.get(f"{url}/metrics", timeout=30.0).text
    for family in text_string_to_metric_families(text_):
        for sample in family.samples:
            if sample.name == "gmmbo_ask_phase_seconds_sum":
                out["seconds"][sample.labels["phase"]] = round(sample.value, 3)
            elif sample.name == "gmmbo_ask_phase_seconds_count":
                out["asks"][sample.labels["phase"]] = int(sample.value)
            elif sample.name == "gmmbo_ask_models_total":
                out["model_ways"][sample.labels["way"]] = int(sample.value)
    return out


def logged_phases(log_path: Path, study_id: str) -> dict[str, Any]:
    """The study's ask phases from a server log: per ask (``ask phases`` lines, at
    ``debug``) and per computation (``ask computation`` lines, at ``info``), each phase's
    sum, p50, p95 and max, and how the computations got their GPs."""
    asks: list[dict[str, Any]] = []
    computations: list[dict[str, Any]] = []
    for line in log_path.read_text(errors="replace").splitlines():
        if not line.startswith("{"):
            continue
        entry = json.loads(line)
        if entry.get("study_id") != study_id:
            continue
        if entry.get("message") == "ask phases":
            asks.append(entry)
        elif entry.get("message") == "ask computation":
            computations.append(entry)

    def spread(rows: Sequence[Mapping[str, float]]) -> dict[str, dict[str, float | None]]:
        phases = sorted({k for row in rows for k in row})
        table: dict[str, dict[str, float | None]] = {}
        for phase in phases:
            values = sorted(float(row.get(phase, 0.0)) for row in rows)
            table[phase] = {
                "sum": round(sum(values), 3),
                "p50": _rounded(_nearest_rank(values, 0.5)),
                "p95": _rounded(_nearest_rank(values, 0.95)),
                "max": _rounded(values[-1] if values else None),
            }
        return table

    group = [c for c in computations if c.get("asks", 0) > 1]
    return {
        "asks": len(asks),
        "per_ask": spread([a["phases"] for a in asks]),
        "per_ask_model_ways": dict(Counter(str(a.get("model_way")) for a in asks)),
        "computations": len(computations),
        "per_computation": spread([c["phases"] | {"total": c["seconds"]} for c in computations]),
        "group_computations": len(group),
        "per_group_computation": spread([c["phases"] | {"total": c["seconds"]} for c in group]),
        "computation_model_ways": dict(
            Counter(",".join(c.get("model_ways") or ["none"]) for c in computations)
        ),
        "asks_per_computation": dict(Counter(c.get("asks", 0) for c in computations)),
    }


def _nearest_rank(values: Sequence[float], q: float) -> float | None:
    if not values:
        return None
    return values[min(len(values) - 1, max(0, math.ceil(q * len(values)) - 1))]


def _rounded(value: float | None) -> float | None:
    return None if value is None else round(value, 3)


# --------------------------------------------------------------------------------------------
# Part 1: concurrency
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WorkerTask:
    """What one worker process does (picklable: it crosses into a spawned process)."""

    index: int
    url: str
    study_id: str
    cycles: int
    abandoned: frozenset[int]  # cycles whose trial is never told
    repeated: frozenset[int]  # cycles whose tell is sent twice
    ledger_path: str
    seed: int


def concurrency_worker(task: WorkerTask, barrier: Any) -> None:
    """One worker process: ask -> evaluate -> tell, writing every acknowledged call down."""
    rng = random.Random(task.seed)
    retries = RetryPolicy(max_attempts=8, backoff=0.25, max_backoff=4.0)
    ledger: dict[str, Any] = {"index": task.index, "asks": [], "tells": [], "errors": []}
    with Client(task.url, timeout=REQUEST_TIMEOUT_SECONDS, retries=retries) as client:
        barrier.wait(timeout=300)  # every worker starts at once
        for cycle in range(task.cycles):
            worker_id = f"p{task.index}-c{cycle}"
            start = time.perf_counter()
            try:
                (trial,) = client.ask(task.study_id, worker_id=worker_id)
            except GmmboClientError as exc:
                ledger["errors"].append({"cycle": cycle, "call": "ask", "error": repr(exc)})
                continue
            policy = trial.policy.model_dump(mode="json")
            ledger["asks"].append(
                {
                    "cycle": cycle,
                    "worker_id": worker_id,
                    "trial_id": trial.id,
                    "number": trial.number,
                    "policy": policy,
                    "abandoned": cycle in task.abandoned,
                    "seconds": time.perf_counter() - start,
                    "at": time.time(),
                }
            )
            if cycle in task.abandoned:
                continue
            time.sleep(rng.uniform(0.0, 0.05))  # the rollout
            values = {METRIC: objective(policy), "cycle": float(cycle)}
            entry: dict[str, Any] = {"trial_id": trial.id, "values": values, "responses": []}
            for _ in range(2 if cycle in task.repeated else 1):
                try:
                    told = client.tell(task.study_id, trial.id, values)
                except GmmboClientError as exc:
                    ledger["errors"].append({"cycle": cycle, "call": "tell", "error": repr(exc)})
                    break
                entry["responses"].append(
                    {"id": told.id, "status": told.status, "values": told.values}
                )
            if entry["responses"]:
                ledger["tells"].append(entry)
    Path(task.ledger_path).write_text(json.dumps(ledger))


def plan_cycles(
    config: StressConfig, rng: random.Random
) -> tuple[set[tuple[int, int]], set[tuple[int, int]]]:
    """Which (process, cycle) pairs abandon their trial and which tell twice: exact shares."""
    pairs = list(itertools.product(range(config.processes), range(config.cycles)))
    n_abandon = max(1, round(config.abandon_fraction * len(pairs)))
    abandoned = set(rng.sample(pairs, n_abandon))
    told = [p for p in pairs if p not in abandoned]
    repeated = set(rng.sample(told, max(1, round(config.repeat_tell_fraction * len(told)))))
    return abandoned, repeated


def run_concurrency(
    name: str,
    urls: Sequence[str],
    config: StressConfig,
    out: Path,
    seed: int,
    progress: Progress,
) -> dict[str, Any]:
    """N worker processes on one study over ``urls`` (worker i uses ``urls[i % len]``)."""
    rng = random.Random(seed)
    with Client(urls[0], timeout=REQUEST_TIMEOUT_SECONDS) as client:
        options: dict[str, Any] = {"n_initial": config.n_initial} if config.n_initial else {}
        study = client.create_study(f"stress-{name}", SPACE, metric=METRIC, seed=seed, **options)
    abandoned, repeated = plan_cycles(config, rng)
    ledger_dir = out / "ledgers"
    ledger_dir.mkdir(parents=True, exist_ok=True)
    context = multiprocessing.get_context("spawn")
    barrier = context.Barrier(config.processes)
    tasks = [
        WorkerTask(
            index=i,
            url=urls[i % len(urls)],
            study_id=study.id,
            cycles=config.cycles,
            abandoned=frozenset(c for p, c in abandoned if p == i),
            repeated=frozenset(c for p, c in repeated if p == i),
            ledger_path=str(ledger_dir / f"{name}-p{i}.json"),
            seed=seed * 1000 + i,
        )
        for i in range(config.processes)
    ]
    for task in tasks:
        Path(task.ledger_path).unlink(missing_ok=True)
    processes = [
        context.Process(target=concurrency_worker, args=(task, barrier), daemon=True)
        for task in tasks
    ]
    total = config.processes * config.cycles
    bar = progress.add_task(f"concurrency {name}: asks", total=total)
    started = time.perf_counter()
    for process in processes:
        process.start()
    with Client(urls[0], timeout=REQUEST_TIMEOUT_SECONDS) as client:
        while any(p.is_alive() for p in processes):
            with contextlib.suppress(GmmboClientError):
                progress.update(bar, completed=client.get_study(study.id).n_trials)
            time.sleep(0.5)
        for process in processes:
            process.join()
        seconds = time.perf_counter() - started
        progress.update(bar, completed=client.get_study(study.id).n_trials)
        trials = [t.model_dump(mode="json") for t in client.trials(study.id)]
        stored_study = client.get_study(study.id).model_dump(mode="json")
    failed = [i for i, p in enumerate(processes) if p.exitcode != 0]
    ledgers = [json.loads(Path(t.ledger_path).read_text()) for t in tasks if t.index not in failed]
    result = check_concurrency(ledgers, trials, stored_study)
    result |= {
        "config": name,
        "replicas": len(urls),
        "processes": config.processes,
        "cycles": config.cycles,
        "study_id": study.id,
        "seconds": round(seconds, 2),
        "worker_processes_failed": failed,
        "asks_planned": total,
        "abandoned_planned": len(abandoned),
        "repeated_tells_planned": len(repeated),
    }
    result["passed"] = result["passed"] and not failed
    return result


# --------------------------------------------------------------------------------------------
# Part 2: crash safety
# --------------------------------------------------------------------------------------------


@dataclass
class CrashLedger:
    writes: list[Write] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    requests: int = 0

    def add(self, write: Write) -> Write:
        with self.lock:
            self.writes.append(write)
            self.requests += 1
        return write


def _send(http: httpx.Client, write: Write, path: str, body: Any, ok: int) -> bool:
    """POST ``body``; an acknowledged write is one whose 2xx response arrived whole."""
    try:
        response = http.post(path, json=body)
    except httpx.TransportError as exc:
        write.outcome = type(exc).__name__
        return False
    if response.status_code != ok:
        write.outcome = f"refused {response.status_code}: {response.text[:200]}"
        return False
    write.response = response.json()
    write.acked, write.outcome = True, "acked"
    return True


class Hammer(threading.Thread):
    """One client thread writing to a study as fast as it can until the server dies."""

    def __init__(
        self, url: str, study_id: str, ledger: CrashLedger, round_: int, index: int, seed: int
    ) -> None:
        super().__init__(daemon=True)
        self.http = httpx.Client(base_url=url, timeout=30.0)
        self.study_id, self.ledger, self.round, self.index = study_id, ledger, round_, index
        self.rng = random.Random(seed)
        self.stop = threading.Event()
        self.busy = threading.Event()  # set while a request is out
        self.pending: list[str] = []

    def run(self) -> None:
        try:
            for seq in itertools.count():
                if self.stop.is_set() or not self.step(seq):
                    return
        finally:
            self.http.close()

    def step(self, seq: int) -> bool:
        """One write; ``False`` once the server stopped answering."""
        tag = f"k{self.round}-t{self.index}-{seq}"
        # A value no other write sends: round, thread and step in separate decimal places.
        unique = self.round * 1e8 + self.index * 1e6 + seq + 0.5
        choice = self.rng.random()
        self.busy.set()
        try:
            if choice < 0.4 or not self.pending:
                return self._ask(tag)
            if choice < 0.8:
                return self._tell(unique)
            return self._attach(unique)
        finally:
            self.busy.clear()

    def _answered(self, write: Write, path: str, body: Mapping[str, Any], ok: int) -> bool:
        """Send ``write``; ``False`` on a transport error (a refusal is recorded, not fatal)."""
        return _send(self.http, write, f"/v1/studies/{self.study_id}{path}", body, ok) or (
            write.outcome.startswith("refused")
        )

    def _ask(self, tag: str) -> bool:
        count = self.rng.choice((1, 1, 2, 3))
        write = self.ledger.add(Write("ask", self.round, self.study_id, worker_id=tag, count=count))
        answered = self._answered(write, "/ask", {"count": count, "worker_id": tag}, 200)
        if write.acked:
            self.pending += [trial["id"] for trial in write.response["trials"]]
        return answered

    def _tell(self, unique: float) -> bool:
        trial_id = self.pending.pop(self.rng.randrange(len(self.pending)))
        status = "failed" if self.rng.random() < 0.15 else "completed"
        values = None if status == "failed" else {METRIC: unique}
        body: dict[str, Any] = {"trial_id": trial_id, "status": status}
        if values is not None:
            body["values"] = values
        for _ in range(2 if self.rng.random() < 0.1 else 1):  # some are sent twice
            write = Write(
                "tell", self.round, self.study_id, trial_id=trial_id, status=status, values=values
            )
            if not self._answered(self.ledger.add(write), "/tell", body, 200):
                return False
        return True

    def _attach(self, unique: float) -> bool:
        policy, values = random_policy(self.rng), {METRIC: unique}
        write = Write("attach", self.round, self.study_id, policy=policy, values=values)
        body = {"policy": policy, "values": values}
        return self._answered(self.ledger.add(write), "/trials", body, 201)


def run_crash(
    name: str,
    database: Database,
    server: LocalService,
    config: StressConfig,
    seed: int,
    progress: Progress,
) -> dict[str, Any]:
    """``config.crash_rounds`` rounds of hammer -> kill -9 -> check -> restart -> check."""
    rng = random.Random(seed)
    ledger = CrashLedger()
    rounds: list[dict[str, Any]] = []
    bar = progress.add_task(f"crash {name}: kill rounds", total=config.crash_rounds)
    for round_ in range(config.crash_rounds):
        with httpx.Client(base_url=server.url, timeout=60.0) as http:
            create = ledger.add(Write("create", round_, ""))
            body = {
                "name": f"crash-{round_}",
                "space": SPACE,
                "objective": {"metric": METRIC},
                "n_initial": 1000,  # Sobol asks: short requests, many in flight
                "seed": round_,
            }
            if not _send(http, create, "/v1/studies", body, 201):
                raise RuntimeError(f"creating the round's study failed: {create.outcome}")
            create.study_id = create.response["id"]
        hammers = [
            Hammer(server.url, create.study_id, ledger, round_, i, rng.randrange(2**31))
            for i in range(config.crash_threads)
        ]
        for hammer in hammers:
            hammer.start()
        time.sleep(rng.uniform(*config.kill_window))
        in_flight = sum(h.busy.is_set() for h in hammers)
        status = server.kill()
        for hammer in hammers:
            hammer.stop.set()
        for hammer in hammers:
            hammer.join(timeout=60)
        round_writes = [w for w in ledger.writes if w.round == round_]
        # The database exactly as the crash left it (the server is dead).
        tables = dump_database(database.url)
        integrity = integrity_problems(database.url, database.kind)
        consistency = consistency_problems(tables)
        ledger_problems = check_crash_ledger(tables, ledger.writes, METRIC)
        unanswered = unacknowledged_outcomes(tables, round_writes)
        n_before = sum(t["study_id"] == create.study_id for t in tables["trials"])
        server.start()
        with httpx.Client(base_url=server.url, timeout=60.0) as http:
            ask = ledger.add(
                Write("ask", round_, create.study_id, worker_id=f"k{round_}-after", count=1)
            )
            path = f"/v1/studies/{create.study_id}/ask"
            _send(http, ask, path, {"count": 1, "worker_id": ask.worker_id}, 200)
        continued = ask.acked and ask.response["trials"][0]["number"] == n_before
        rounds.append(
            {
                "round": round_,
                "kill_exit_status": status,
                "requests": len(round_writes),
                "acknowledged": sum(w.acked for w in round_writes),
                "in_flight_at_kill": in_flight,
                "unanswered_stored": unanswered["stored"],
                "unanswered_not_stored": unanswered["not stored"],
                "trials_in_study_at_kill": n_before,
                "integrity": integrity,
                "consistency": consistency,
                **ledger_problems,
                "numbering_continued": continued,
            }
        )
        progress.advance(bar)
    final = dump_database(database.url)
    problems = {
        key: sum(len(r[key]) for r in rounds)
        for key in ("integrity", "consistency", "lost", "duplicated", "half_written")
    }
    writes = ledger.writes
    return {
        "backend": name,
        "rounds": len(rounds),
        "kills": sum(r["kill_exit_status"] == -signal.SIGKILL for r in rounds),
        "requests": ledger.requests,
        "writes_acknowledged": sum(w.acked for w in writes),
        "acknowledged_by_kind": dict(Counter(w.kind for w in writes if w.acked)),
        "unacknowledged": sum(not w.acked for w in writes),
        "refused": [w.outcome for w in writes if w.outcome.startswith("refused")],
        "in_flight_at_kills": sum(r["in_flight_at_kill"] for r in rounds),
        "unanswered_stored": sum(r["unanswered_stored"] for r in rounds),
        "unanswered_not_stored": sum(r["unanswered_not_stored"] for r in rounds),
        "numbering_continued": sum(r["numbering_continued"] for r in rounds),
        "trials_at_end": len(final.get("trials", [])),
        "studies_at_end": len(final.get("studies", [])),
        **{f"{key}_count": value for key, value in problems.items()},
        "lost": problems["lost"],
        "duplicated": problems["duplicated"],
        "passed": not any(problems.values())
        and all(r["numbering_continued"] for r in rounds)
        and all(r["kill_exit_status"] == -signal.SIGKILL for r in rounds)
        and not any(w.outcome.startswith("refused") for w in writes),
        "rounds_detail": rounds,
    }


# --------------------------------------------------------------------------------------------
# Part 3: PostgreSQL goes away (--postgres-outage)
# --------------------------------------------------------------------------------------------


def outage_worker(index: int, url: str, study_id: str, stop: Any, ledger_path: str) -> None:
    """One worker process of the outage: ``fault_worker``'s cycles, its ledger to a file."""
    Path(ledger_path).write_text(json.dumps(fault_worker(index, url, study_id, stop)))


def run_outage(
    postgres: URL, out: Path, *, kind: str, processes: int, outage_seconds: float, seed: int
) -> dict[str, Any]:
    """``processes`` workers ask and tell on a fresh PostgreSQL database that goes away for
    ``outage_seconds``, then comes back. The workers use the SDK's default retries.

    Args:
        kind: ``"restart"``: the database is on a private cluster (``PrivateCluster``),
            stopped (``pg_ctl stop -m fast``) and started again, a real restart;
            ``"proxy"``: the database is on ``postgres``, reached through a ``TcpProxy``
            that is cut (connections reset, then refused) and restored.
    """
    logs = out / "logs"
    ledger_dir = out / "ledgers"
    ledger_dir.mkdir(parents=True, exist_ok=True)
    with contextlib.ExitStack() as stack:
        outage: TcpProxy | PrivateCluster
        if kind == "restart":
            directory = Path(tempfile.mkdtemp(prefix="gmmbo-stress-pg-"))
            stack.callback(shutil.rmtree, directory, True)
            outage = stack.enter_context(PrivateCluster(directory))
            database_server = normalise_database_url(outage.url)
        else:
            outage = stack.enter_context(TcpProxy(postgres.port or 5432))
            database_server = postgres
        databases, servers = stack.enter_context(cleaned_up())
        database = Database.postgres(database_server, f"outage_{kind}")
        databases.append(database)
        served = make_url(database.url)
        if isinstance(outage, TcpProxy):
            served = served.set(host="127.0.0.1", port=outage.port)
        log = logs / f"outage-{kind}.log"
        server = new_server(served.render_as_string(False), log, "process")
        servers.append(server)
        server.start()
        with Client(server.url, timeout=REQUEST_TIMEOUT_SECONDS) as admin:
            study = admin.create_study("outage", SPACE, metric=METRIC, seed=seed, n_initial=1000)
            # A GP study whose first GP ask starts the fit worker processes before the cut.
            gp_study = admin.create_study("outage-gp", SPACE, metric=METRIC, n_initial=2)
            for trial in admin.ask(gp_study.id, 2, worker_id="gp-before"):
                admin.tell(gp_study.id, trial.id, {METRIC: float(trial.number)})
            (gp_trial,) = admin.ask(gp_study.id, 1, worker_id="gp-before-2")
            admin.tell(gp_study.id, gp_trial.id, {METRIC: 2.0})
            group_before = process_group(server.pid)

            context = multiprocessing.get_context("spawn")
            stop = context.Event()
            paths = [ledger_dir / f"outage-p{i}.json" for i in range(processes)]
            workers = [
                context.Process(
                    target=outage_worker,
                    args=(i, server.url, study.id, stop, str(paths[i])),
                    daemon=True,
                )
                for i in range(processes)
            ]
            for path in paths:
                path.unlink(missing_ok=True)
            for worker in workers:
                worker.start()
            cut_at, restored_at = cut_while_working(
                outage, outage_seconds, lambda: admin.get_study(study.id).n_completed, 3 * processes
            )
            stop.set()
            for worker in workers:
                worker.join(timeout=300)
            gp_start = time.perf_counter()
            (gp_after,) = admin.ask(gp_study.id, 1, worker_id="gp-after")
            gp_ask_seconds = time.perf_counter() - gp_start
            group_after = process_group(server.pid)
            trials = [t.model_dump(mode="json") for t in admin.trials(study.id)]
            stored = admin.get_study(study.id).model_dump(mode="json")
            gp_asks = httpx.get(f"{server.url}/metrics", timeout=60).text
        service_restarted = (
            server.starts != 1 or server.process is None or (server.process.poll() is not None)
        )
        failed = [i for i, w in enumerate(workers) if w.exitcode != 0]
        ledgers = [json.loads(p.read_text()) for i, p in enumerate(paths) if i not in failed]
        result = check_concurrency(ledgers, trials, stored)
        summary = outage_summary(ledgers, cut_at, restored_at)
        integrity = integrity_problems(database.url, database.kind)
        consistency = consistency_problems(dump_database(database.url))
    gp_line = 'gmmbo_ask_seconds_count{source="gp"}'
    gp_count = next(
        (float(line.split()[-1]) for line in gp_asks.splitlines() if line.startswith(gp_line)), 0
    )
    tells_found = sum(t["status"] == "completed" for t in trials)
    return summary | {
        "kind": kind,
        "processes": processes,
        "outage_seconds_planned": outage_seconds,
        "connections_reset": outage.reset if isinstance(outage, TcpProxy) else None,
        "service_restarted": service_restarted,
        "service_processes_before": len(group_before),
        "service_processes_same_after": group_before == group_after,
        "gp_ask_after_outage": {"number": gp_after.number, "seconds": round(gp_ask_seconds, 2)},
        "gp_asks_served": gp_count,
        "trials_stored": len(trials),
        "tells_found": tells_found,
        "checks": result["checks"],
        "lost": result["lost"],
        "duplicated": result["duplicated"],
        "mismatched": result["mismatched"],
        "integrity": integrity,
        "consistency": consistency,
        "worker_processes_failed": failed,
        "passed": result["passed"]
        and not failed
        and not integrity
        and not consistency
        and summary["calls_failed"] == 0
        and summary["503_without_retry_after"] == 0
        and set(summary["failed_by_status"]) <= {"503 unavailable"}
        and not service_restarted
        and group_before == group_after
        and gp_count >= 2,
    }


def outage_markdown(results: Sequence[Mapping[str, Any]]) -> str:
    lines = [
        "| outage | seconds | workers | attempts during it (statuses) | failed attempts | "
        "retries | calls failed | calls spanning it: p50 / max s | first success after | "
        "asks / tells acked | trials / completed stored | lost | duplicated | checks |",
        "|---|---:|---:|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    notes = [""]
    for r in results:
        spanning = r["call_seconds_spanning_fault"]
        failed = [name for name, ok in r["checks"].items() if not ok]
        checks = "all passed" if not failed else "FAILED: " + "; ".join(failed)
        lines.append(
            f"| {r['kind']} | {r['fault_seconds']:.1f} | {r['processes']} | "
            f"{r['attempts_during_fault']} ({r['statuses_during_fault']}) | "
            f"{r['failed_attempts']} ({r['failed_by_status']}) | {r['retries']} | "
            f"{r['calls_failed']} | {spanning['p50'] or 0:.2f} / {spanning['max'] or 0:.2f} | "
            f"{r['first_success_after_fault_s']} s | "
            f"{r['asks_acknowledged']} / {r['tells_acknowledged']} | "
            f"{r['trials_stored']} / {r['tells_found']} | {r['lost']} | {r['duplicated']} | "
            f"{checks} |"
        )
        gp = r["gp_ask_after_outage"]
        notes.append(
            f"{r['kind']}: service restarted {r['service_restarted']}; its processes "
            f"({r['service_processes_before']}) the same after: "
            f"{r['service_processes_same_after']}; GP ask after the outage: trial "
            f"{gp['number']} in {gp['seconds']} s; connections reset by the cut: "
            f"{r['connections_reset']}; integrity / consistency problems: "
            f"{len(r['integrity'])} / {len(r['consistency'])}; "
            f"{'passed' if r['passed'] else 'FAILED'}."
        )
    return "\n".join(lines + notes) + "\n"


# --------------------------------------------------------------------------------------------
# The run and its report
# --------------------------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    return describe(gmmbo_revision=git_revision())


@contextlib.contextmanager
def cleaned_up() -> Iterator[tuple[list[Database], list[LocalService]]]:
    """Lists to put the run's databases and servers in: on exit, whatever happened, every
    server is stopped and every database dropped."""
    databases: list[Database] = []
    servers: list[LocalService] = []
    try:
        yield databases, servers
    finally:
        for replica in servers:
            replica.stop()
        for database in databases:
            with contextlib.suppress(Exception):
                database.drop()


def run(
    config: StressConfig, out: Path, postgres: URL | None, seed: int, console: Console
) -> dict[str, Any]:
    started = dt.datetime.now(dt.UTC)
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    logs.mkdir(exist_ok=True)
    report: dict[str, Any] = {
        "started_at": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "config": asdict(config),
        "seed": seed,
        "postgres": postgres.render_as_string(hide_password=True) if postgres else None,
        "concurrency": [],
        "crash": [],
    }
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )
    with progress, cleaned_up() as (databases, servers):
        plans: list[tuple[str, Database, int]] = [
            ("sqlite", Database.sqlite(out / "stress-sqlite.db"), 1)
        ]
        if postgres is not None:
            plans.append(("postgresql", Database.postgres(postgres, "single"), 1))
            plans.append(("postgresql-2-replicas", Database.postgres(postgres, "replicas"), 2))
        groups = []
        for name, database, replicas in plans:
            databases.append(database)
            group = [
                new_server(
                    database.url,
                    logs / f"{name}-replica{i}.log",
                    config.gp_fit_mode,
                    config.acquisition_effort,
                    config.prepared_max_lag,
                    config.server_log_level,
                )
                for i in range(replicas)
            ]
            servers.extend(group)
            groups.append(group)
        start_all(servers)  # all at once: start-up is mostly importing torch
        for (name, database, replicas), group in zip(plans, groups, strict=True):
            urls = [replica.url for replica in group]
            result = run_concurrency(name, urls, config, out, seed, progress)
            result["ask_phases"] = [scraped_phases(url) for url in urls]
            if config.server_log_level in ("debug", "info"):
                result["ask_phases_logged"] = [
                    logged_phases(logs / f"{name}-replica{i}.log", result["study_id"])
                    for i in range(replicas)
                ]
            result["integrity"] = integrity_problems(database.url, database.kind)
            result["consistency"] = consistency_problems(dump_database(database.url))
            result["passed"] = result["passed"] and not result["integrity"]
            result["passed"] = result["passed"] and not result["consistency"]
            report["concurrency"].append(result)
            if replicas == 1:  # crash rounds on the same database and server
                report["crash"].append(
                    run_crash(database.kind, database, group[0], config, seed, progress)
                )
            for replica in group:
                replica.stop()
    report["duration_s"] = round((dt.datetime.now(dt.UTC) - started).total_seconds(), 1)
    report["machine"]["load_average_at_end"] = load_average()
    report["totals"] = {
        "lost": sum(r["lost"] for r in report["concurrency"] + report["crash"]),
        "duplicated": sum(r["duplicated"] for r in report["concurrency"] + report["crash"]),
        "kills": sum(r["kills"] for r in report["crash"]),
        "crash_rounds": sum(r["rounds"] for r in report["crash"]),
        "crash_requests": sum(r["requests"] for r in report["crash"]),
        "passed": all(r["passed"] for r in report["concurrency"] + report["crash"]),
    }
    write_json(out / "stress.json", report)
    write_text(out / "stress.md", markdown(report))
    return report


def phase_lines(results: Sequence[Mapping[str, Any]]) -> list[str]:
    """The asks' latency (the workers' clocks) and where it went (the servers' phases: the
    sum over asks from ``/metrics``, and p50 / p95 per ask from the logs when logged)."""
    lines = [
        "| configuration | ask p50 / p95 / max (s) | phase | seconds (sum over asks) | "
        "p50 / p95 per ask (s) |",
        "|---|---|---|---:|---|",
    ]
    for r in results:
        latency = r["ask_seconds"]
        shown = "/".join("-" if latency[q] is None else f"{latency[q]:.2f}" for q in latency)
        totals: Counter[str] = Counter()
        for replica in r.get("ask_phases", []):
            totals.update(replica["seconds"])
        logged = r.get("ask_phases_logged") or [{}]
        per_ask = logged[0].get("per_ask", {})  # the first replica's asks
        for phase, seconds in sorted(totals.items(), key=lambda item: -item[1]):
            spread = per_ask.get(phase)
            quantiles = f"{spread['p50']} / {spread['p95']}" if spread else "-"
            lines.append(f"| {r['config']} | {shown} | {phase} | {seconds:.1f} | {quantiles} |")
    return lines


def markdown(report: Mapping[str, Any]) -> str:
    lines = [
        "| configuration | processes x cycles | asks acked | trials | tells acked "
        "(sent twice) | abandoned | lost | duplicated | checks | seconds |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|---:|",
    ]
    for r in report["concurrency"]:
        failed = [name for name, ok in r["checks"].items() if not ok]
        failed += ["integrity"] * bool(r["integrity"]) + ["consistency"] * bool(r["consistency"])
        lines.append(
            f"| {r['config']} | {r['processes']} x {r['cycles']} | {r['asks_acknowledged']} | "
            f"{r['trials_stored']} | {r['tells_acknowledged']} ({r['tells_sent_twice']}) | "
            f"{r['abandoned']} | {r['lost']} | {r['duplicated']} | "
            f"{'all passed' if not failed else 'FAILED: ' + '; '.join(failed)} | "
            f"{r['seconds']:.0f} |"
        )
    lines += ["", *phase_lines(report["concurrency"])]
    lines += [
        "",
        "| backend | rounds | kills | requests | writes acked | unanswered at kills "
        "(stored whole / not stored) | "
        "lost | duplicated | half-written | integrity / consistency problems | "
        "numbering continued |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in report["crash"]:
        lines.append(
            f"| {r['backend']} | {r['rounds']} | {r['kills']} | {r['requests']} | "
            f"{r['writes_acknowledged']} | {r['unacknowledged']} "
            f"({r['unanswered_stored']} / {r['unanswered_not_stored']}) | {r['lost']} | "
            f"{r['duplicated']} | {r['half_written_count']} | "
            f"{r['integrity_count']} / {r['consistency_count']} | "
            f"{r['numbering_continued']} of {r['rounds']} |"
        )
    totals = report["totals"]
    lines += [
        "",
        f"Totals: lost {totals['lost']}, duplicated {totals['duplicated']}, "
        f"{totals['kills']} kills in {totals['crash_rounds']} rounds, "
        f"{totals['crash_requests']} crash-test requests; "
        f"{'every check passed' if totals['passed'] else 'SOME CHECKS FAILED'}.",
        f"PostgreSQL: {report['postgres'] or 'not run'}. Duration {report['duration_s']:.0f} s.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true", help="a small version (for the tests)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="directory for the results")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--postgres-url",
        default=os.environ.get(POSTGRES_URL_VARIABLE) or DEFAULT_POSTGRES_URL,
        help=f"PostgreSQL server (default ${POSTGRES_URL_VARIABLE}, else "
        f"{DEFAULT_POSTGRES_URL}); fresh databases are created on it and dropped",
    )
    parser.add_argument("--no-postgres", action="store_true", help="SQLite only")
    parser.add_argument(
        "--require-postgres", action="store_true", help="fail if PostgreSQL does not answer"
    )
    parser.add_argument("--processes", type=int, help="worker processes (concurrency)")
    parser.add_argument("--cycles", type=int, help="ask -> tell cycles per worker")
    parser.add_argument("--rounds", type=int, help="kill -9 rounds per backend")
    parser.add_argument(
        "--prepared-max-lag",
        type=int,
        help="the concurrency servers' GMMBO_PREPARED_MAX_LAG (0: no prepared suggestions)",
    )
    parser.add_argument(
        "--server-log-level",
        choices=("warning", "info", "debug"),
        help="the servers' log level (info: each ask computation's phases, debug: each "
        "ask's too; the report breaks them down)",
    )
    parser.add_argument(
        "--postgres-outage",
        action="store_true",
        help="only part 3: PostgreSQL unreachable while workers ask and tell",
    )
    parser.add_argument(
        "--outage-seconds", type=float, default=10.0, help="how long the outage lasts"
    )
    parser.add_argument(
        "--outage-kind",
        choices=("both", "restart", "proxy"),
        default="both",
        help="restart: a private cluster stopped and started (needs initdb, pg_ctl); "
        "proxy: a TCP proxy in front of --postgres-url cut and restored",
    )
    args = parser.parse_args(argv)
    if args.postgres_outage:
        return outage_main(args)
    config = QUICK if args.quick else FULL
    overrides = {
        "processes": args.processes,
        "cycles": args.cycles,
        "crash_rounds": args.rounds,
        "prepared_max_lag": args.prepared_max_lag,
        "server_log_level": args.server_log_level,
    }
    config = StressConfig(
        **(asdict(config) | {k: v for k, v in overrides.items() if v is not None})
    )
    console = Console(stderr=True)
    postgres = None
    if not args.no_postgres:
        postgres, why = postgres_server(args.postgres_url)
        if postgres is None:
            if args.require_postgres:
                print(f"stress: PostgreSQL does not answer: {why}", file=sys.stderr)
                return 2
            console.print(f"PostgreSQL does not answer ({why}): SQLite only")
    report = run(config, args.out, postgres, args.seed, console)
    info = report["machine"]
    print(
        f"{info['cpu_model']}, {info['cores']} cores, load average at start "
        f"{info['load_average_at_start']}, at end {info['load_average_at_end']}\n"
    )
    print(markdown(report))
    print(f"wrote {args.out / 'stress.json'} and {args.out / 'stress.md'}")
    return 0 if report["totals"]["passed"] else 1


def outage_main(args: argparse.Namespace) -> int:
    """``--postgres-outage``: part 3 alone, into ``stress.json`` and ``stress.md``."""
    postgres, why = postgres_server(args.postgres_url)
    if postgres is None:
        print(f"stress: PostgreSQL does not answer: {why}", file=sys.stderr)
        return 2
    started = dt.datetime.now(dt.UTC)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "logs").mkdir(exist_ok=True)
    report: dict[str, Any] = {
        "started_at": started.isoformat(timespec="seconds"),
        "machine": machine(),
        "seed": args.seed,
        "postgres": postgres.render_as_string(hide_password=True),
    }
    kinds = ["restart", "proxy"] if args.outage_kind == "both" else [args.outage_kind]
    if "restart" in kinds and (why := PrivateCluster.available()) is not None:
        print(f"stress: no private PostgreSQL cluster to restart: {why}", file=sys.stderr)
        return 2
    results = [
        run_outage(
            postgres,
            args.out,
            kind=kind,
            processes=args.processes or 4,
            outage_seconds=args.outage_seconds,
            seed=args.seed,
        )
        for kind in kinds
    ]
    report["postgres_outage"] = results
    report["duration_s"] = round((dt.datetime.now(dt.UTC) - started).total_seconds(), 1)
    report["machine"]["load_average_at_end"] = load_average()
    report["totals"] = {
        "lost": sum(r["lost"] for r in results),
        "passed": all(r["passed"] for r in results),
    }
    text = outage_markdown(results)
    write_json(args.out / "stress.json", report)
    write_text(args.out / "stress.md", text)
    print(text)
    print(f"wrote {args.out / 'stress.json'} and {args.out / 'stress.md'}")
    return 0 if report["totals"]["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
