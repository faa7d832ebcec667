"""PostgreSQL goes away while 4 workers ask and tell (issue 12, "faults not yet tried").

A real ``gmmbo serve`` (``LocalService``) talks to a fresh PostgreSQL database through a
TCP proxy (``tests.system.faults.TcpProxy``). For a few seconds the database is gone as a
server restart looks from the service: its sessions are terminated by the server (the
message a fast shutdown sends), the proxy resets what is left and refuses new connections;
then the proxy is restored. The shared PostgreSQL server itself is not restarted, and no
other database's session is touched. Four worker threads run ask -> tell
cycles with the SDK's default retries all along.

What must hold: every attempt that failed got 503 ``unavailable`` with ``Retry-After``
(no 500, no hang), the SDK's retries carry every worker through (no call fails), the
service recovers without a restart of its own, and every acknowledged ask and tell is
stored as acknowledged (``tests.system.oracles``). The long version (10 s, 4 processes) is
``python -m benchmarks.stress --postgres-outage``, which also restarts a private cluster
for real.
"""

from __future__ import annotations

import os
import random
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

from benchmarks.stress import SPACE, Database, postgres_server
from gmmbo.client import Client
from gmmbo.commands.local_service import LocalService
from tests.conftest import SERVE_EFFORT
from tests.system.faults import (
    METRIC,
    TcpProxy,
    cut_while_working,
    fault_worker,
    outage_summary,
)
from tests.system.oracles import check_concurrency, consistency_problems, dump_database

POSTGRES_URL_VARIABLE = "GMMBO_TEST_POSTGRES_URL"
REQUIRE_POSTGRES_VARIABLE = "GMMBO_REQUIRE_POSTGRES"
WORKERS = 4
OUTAGE_SECONDS = 3.0


@pytest.fixture
def database() -> Iterator[Database]:
    """A fresh PostgreSQL database on the server of ``GMMBO_TEST_POSTGRES_URL``."""
    raw = os.environ.get(POSTGRES_URL_VARIABLE)
    if not raw:
        message = f"{POSTGRES_URL_VARIABLE} is not set: no PostgreSQL to cut off"
        if os.environ.get(REQUIRE_POSTGRES_VARIABLE) == "1":
            pytest.fail(f"{REQUIRE_POSTGRES_VARIABLE}=1 but {message}", pytrace=False)
        pytest.skip(message)
    server, why = postgres_server(raw)
    if server is None:
        pytest.fail(f"{POSTGRES_URL_VARIABLE} is set but the server does not answer: {why}")
    database = Database.postgres(server, f"outage_{os.urandom(3).hex()}")
    try:
        yield database
    finally:
        database.drop()


def _through(proxy: TcpProxy, url: str) -> str:
    """``url`` with its host and port replaced by the proxy's."""
    return make_url(url).set(host="127.0.0.1", port=proxy.port).render_as_string(False)


class _Restart:
    """A restart of the database's server as the service sees it, on a shared server: the
    database's sessions are terminated (each told so by the server, as in a fast
    shutdown), and the proxy resets what is left and refuses new connections until it is
    restored. Other databases' sessions are not touched."""

    def __init__(self, proxy: TcpProxy, database_url: str) -> None:
        self.proxy = proxy
        url = make_url(database_url)
        self.name = url.database
        self.maintenance = url.set(database="postgres")
        self.terminated = 0

    def cut(self) -> None:
        engine = create_engine(self.maintenance, isolation_level="AUTOCOMMIT", poolclass=NullPool)
        try:
            with engine.connect() as connection:
                self.terminated += connection.execute(
                    text(
                        "SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity "
                        "WHERE datname = :name AND pid <> pg_backend_pid()"
                    ),
                    {"name": self.name},
                ).scalar_one()
        finally:
            engine.dispose()
        self.proxy.cut()

    def restore(self) -> None:
        self.proxy.restore()


@pytest.mark.postgres
def test_workers_ride_out_a_postgres_restart(database: Database, tmp_path: Path) -> None:
    with TcpProxy(make_url(database.url).port or 5432) as proxy:
        service = LocalService(
            tmp_path,
            database_url=_through(proxy, database.url),
            env={"GMMBO_GP_FIT_MODE": "thread", "GMMBO_TORCH_THREADS": "1", **SERVE_EFFORT},
            inherit_settings=False,
        )
        with service, Client(service.url) as admin:
            pid = service.pid
            # Sobol asks only (n_initial far above what is asked): requests stay cheap.
            study = admin.create_study("outage", SPACE, metric=METRIC, n_initial=1000)
            # A second study, to see that GP fits work after the outage.
            gp_study = admin.create_study("outage-gp", SPACE, metric=METRIC, n_initial=2)
            for trial in admin.ask(gp_study.id, 2, worker_id="before"):
                admin.tell(gp_study.id, trial.id, {METRIC: float(trial.number)})

            stop = threading.Event()
            ledgers: list[dict[str, Any]] = [{} for _ in range(WORKERS)]

            def work(i: int) -> None:
                ledgers[i] = fault_worker(i, service.url, study.id, stop)

            threads = [threading.Thread(target=work, args=(i,)) for i in range(WORKERS)]
            for thread in threads:
                thread.start()
            restart = _Restart(proxy, database.url)
            cut_at, restored_at = cut_while_working(
                restart, OUTAGE_SECONDS, lambda: admin.get_study(study.id).n_completed, 2 * WORKERS
            )
            stop.set()
            for thread in threads:
                thread.join(timeout=120)

            (gp_trial,) = admin.ask(gp_study.id, 1, worker_id="after")
            trials = [t.model_dump(mode="json") for t in admin.trials(study.id)]
            stored = admin.get_study(study.id).model_dump(mode="json")
            metrics = httpx.get(f"{service.url}/metrics", timeout=30).text
            assert service.pid == pid and service.process is not None
            assert service.process.poll() is None and service.starts == 1

    assert not any(thread.is_alive() for thread in threads)
    summary = outage_summary(ledgers, cut_at, restored_at)
    assert restart.terminated > 0, "the restart found no session of the service's to end"
    # Every attempt that failed was a 503 naming the database, with Retry-After.
    assert summary["failed_attempts"] > 0, summary
    assert set(summary["failed_by_status"]) == {"503 unavailable"}, summary
    assert summary["503_without_retry_after"] == 0
    # The SDK's default retries carried every call through.
    assert summary["calls_failed"] == 0, [ledger["errors"] for ledger in ledgers]
    result = check_concurrency(ledgers, trials, stored)
    assert result["passed"], result["checks"]
    assert result["lost"] == result["duplicated"] == result["mismatched"] == 0
    assert consistency_problems(dump_database(database.url)) == []
    # The GP study's ask after the outage fitted a GP (the fit machinery survived): computed
    # on the ask, or prepared for the idle study after its refit (that preparation finishes
    # before the cut or fails in the outage, as the timing falls).
    assert gp_trial.number == 2
    assert gp_trial.suggested_kernel is not None  # the GP suggested it, not the Sobol design
    served = [s for s in ("gp", "prepared") if f'ask_seconds_count{{source="{s}"}} 1.0' in metrics]
    assert len(served) == 1, metrics


class _ShortestWaits(random.Random):
    """A random source whose every draw cuts the largest jitter off a wait."""

    def random(self) -> float:
        return 1.0


def test_the_sdk_default_retries_outlast_a_database_restart() -> None:
    """A 503 (``Retry-After: 1``, what the service sends while its database is away) is
    retried for at least 15 s in all by a default client, however the jitter falls: a
    10 s restart of PostgreSQL does not fail the calls that span it."""
    policy = Client("http://127.0.0.1:9").retries
    waits = [policy.delay(n, 1.0, _ShortestWaits()) for n in range(1, policy.max_attempts)]
    assert sum(waits) >= 15.0, waits
