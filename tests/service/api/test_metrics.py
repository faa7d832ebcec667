"""``/metrics`` reads aggregate counts: a scrape's SQL and the rows it reads do not grow with
the number of studies."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx
from sqlalchemy import Engine, event

from tests.service.api.bodies import ask, create_study, metric_samples, tell
from tests.service.api.live_server import LiveServer, live_server, service_settings


@contextmanager
def statements_of_requests(engine: Engine) -> Iterator[list[tuple[str, Any]]]:
    """The SQL statements (with their parameters) ``engine`` runs on request threads while
    the block runs (the maintenance thread's sweeps are left out: they run on their own
    clock)."""
    seen: list[tuple[str, Any]] = []

    def record(*args: Any) -> None:
        if threading.current_thread().name != "gmmbo-maintenance":
            seen.append((args[2], args[3]))  # (conn, cursor, statement, parameters, ...)

    event.listen(engine, "before_cursor_execute", record)
    try:
        yield seen
    finally:
        event.remove(engine, "before_cursor_execute", record)


def scrape(server: LiveServer, client: httpx.Client) -> tuple[list[str], int]:
    """One ``GET /metrics``: the statements it ran, and how many rows they read (each
    statement run again, as sent, on a connection of its own)."""
    engine = server.app.state.operations.storage.engine
    with statements_of_requests(engine) as seen:
        assert client.get("/metrics").status_code == 200
    rows = 0
    with engine.connect() as connection:
        for statement, parameters in seen:
            if statement.lstrip().upper().startswith(("SELECT", "WITH")):
                rows += len(connection.exec_driver_sql(statement, parameters).all())
    return [statement for statement, _ in seen], rows


def test_a_scrape_runs_the_same_sql_for_2_studies_as_for_12(database_url: str) -> None:
    with live_server(service_settings(database_url)) as server, server.client() as client:
        first = create_study(client, name="first", n_initial=2)
        ask(client, first, count=2)
        create_study(client, name="second")
        statements_with_two, rows_with_two = scrape(server, client)
        for index in range(10):
            create_study(client, name=f"more-{index}")

        statements_with_twelve, rows_with_twelve = scrape(server, client)

        assert metric_samples(client, "gmmbo_studies") == {(): 12.0}
    assert statements_with_twelve == statements_with_two
    assert rows_with_twelve == rows_with_two <= 4  # the studies' count and one per status
    assert not any("spec" in statement for statement in statements_with_two)


def test_the_totals_count_every_status(database_url: str) -> None:
    with live_server(service_settings(database_url)) as server, server.client() as client:
        study_id = create_study(client, n_initial=3)
        done, failed, _pending = ask(client, study_id, count=3)
        tell(client, study_id, done["id"], 1.0)
        body = {"trial_id": failed["id"], "status": "failed"}
        assert client.post(f"/v1/studies/{study_id}/tell", json=body).status_code == 200
        create_study(client, name="empty")

        trials = {dict(k)["status"]: v for k, v in metric_samples(client, "gmmbo_trials").items()}

        assert trials == {"pending": 1.0, "completed": 1.0, "failed": 1.0}
        assert metric_samples(client, "gmmbo_studies") == {(): 2.0}
        assert server.app.state.operations.storage.totals().trials["failed"] == 1
