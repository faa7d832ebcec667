"""``gmmbo serve`` as a real process on loopback (through ``LocalService``, the one launcher
of the tests, benchmarks and commands): a round trip, then a restart on the same database
(SQLite file and PostgreSQL) that loses nothing; and the launcher's SIGKILL fallback takes
the service's GP-fit worker down with it."""

from __future__ import annotations

import signal
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from gmmbo.commands.local_service import LocalService
from tests.conftest import SERVE_EFFORT
from tests.service.api.bodies import asks_by_source, assert_inside_space, policy_distance

STARTUP_TIMEOUT_SECONDS = 90.0
SHUTDOWN_TIMEOUT_SECONDS = 60.0

SPACE = {
    "n_components": 2,
    "n_dims": 2,
    "mean_bounds": [[0.0, 1.0], [-1.0, 1.0]],
    "std_bounds": [0.05, 0.3],
}


@contextmanager
def serve(database_url: str, log_path: Path, **settings: str) -> Iterator[LocalService]:
    """One ``gmmbo serve`` with only this test's settings (no ``GMMBO_*`` variable of the
    environment leaks in), stopped (SIGKILL to its group at the latest) on the way out."""
    service = LocalService(
        log_path.parent,
        database_url=database_url,
        env={**SERVE_EFFORT, **settings},
        inherit_settings=False,
        log_level="info",
        log_path=log_path,
        startup_timeout=STARTUP_TIMEOUT_SECONDS,
        stop_timeout=SHUTDOWN_TIMEOUT_SECONDS,
    )
    service.start()
    try:
        yield service
    finally:
        service.stop()


def terminate(service: LocalService) -> None:
    """SIGTERM; the service must shut down gracefully (its lifespan runs to the end).

    uvicorn re-raises the signal once it has shut down, so the exit status is -SIGTERM
    (or 0), which is what a supervisor expects of a process it stopped.
    """
    status = service.stop()
    log = service.log_path.read_text(errors="replace")
    assert status in (0, -signal.SIGTERM), f"exit status {status}\n{log[-4000:]}"
    assert '"message": "service stopped"' in log, log[-4000:]


def tell(client: httpx.Client, study_id: str, trial: dict[str, Any], cost: float) -> dict[str, Any]:
    response = client.post(
        f"/v1/studies/{study_id}/tell", json={"trial_id": trial["id"], "values": {"cost": cost}}
    )
    assert response.status_code == 200, response.text
    told: dict[str, Any] = response.json()
    return told


def ask_one(client: httpx.Client, study_id: str, worker_id: str) -> dict[str, Any]:
    response = client.post(f"/v1/studies/{study_id}/ask", json={"worker_id": worker_id})
    assert response.status_code == 200, response.text
    trial: dict[str, Any]
    (trial,) = response.json()["trials"]
    return trial


def cost_of(trial: dict[str, Any]) -> float:
    (x0, _), (x1, y1) = trial["policy"]["means"]
    return (x1 - 0.7) ** 2 + (y1 + 0.2) ** 2 + 0.1 * (x0 - 0.3) ** 2


def test_serve_round_trip_then_restart_keeps_the_study(database_url: str, tmp_path: Path) -> None:
    body = {
        "name": "restart",
        "space": SPACE,
        "objective": {"metric": "cost"},
        "n_initial": 2,
        "seed": 4,
    }
    with serve(database_url, tmp_path / "first.log") as first:
        shown = f"dashboard at {first.url}/ui/"
        assert shown in (tmp_path / "first.log").read_text(), "serve names the dashboard's URL"
        with httpx.Client(base_url=first.url, timeout=120.0) as client:
            assert client.get("/", follow_redirects=True).url.path == "/ui/"
            created = client.post("/v1/studies", json=body)
            assert created.status_code == 201, created.text
            study_id = created.json()["id"]
            told = []
            for number in range(2):  # the initial design
                trial = ask_one(client, study_id, "robot")
                assert trial["number"] == number and trial["status"] == "pending"
                assert_inside_space(trial["policy"], SPACE)
                result = tell(client, study_id, trial, cost_of(trial))
                expected = ("completed", {"cost": cost_of(trial)})
                assert (result["status"], result["values"]) == expected
                told.append(result)
            pending = ask_one(client, study_id, "robot")  # from the GP, left pending
            assert asks_by_source(client) == {"sobol": 2, "gp": 1}
            trials_before = client.get(f"/v1/studies/{study_id}/trials").json()
            study_before = client.get(f"/v1/studies/{study_id}").json()
        terminate(first)

    with serve(database_url, tmp_path / "second.log") as second:
        with httpx.Client(base_url=second.url, timeout=120.0) as client:
            assert client.get(f"/v1/studies/{study_id}").json() == study_before
            assert client.get(f"/v1/studies/{study_id}/trials").json() == trials_before
            assert study_before["n_trials"] == 3 and study_before["n_completed"] == 2
            # The worker's pending trial survived the restart: its retried ask gets it back.
            assert ask_one(client, study_id, "robot")["id"] == pending["id"]
            tell(client, study_id, pending, cost_of(pending))
            # Numbering continues, and the GP is rebuilt from the database.
            following = ask_one(client, study_id, "robot")
            assert following["number"] == 3
            assert asks_by_source(client) == {"gp": 1}
            assert_inside_space(following["policy"], SPACE)
            earlier = [t["policy"] for t in trials_before["trials"]]
            assert min(policy_distance(following["policy"], p) for p in earlier) > 1e-6
            model = client.get(f"/v1/studies/{study_id}/model")
            assert model.status_code == 200 and model.json()["n_observations"] == 3
            best = client.get(f"/v1/studies/{study_id}/best").json()
            costs = [cost_of(t) for t in [*told, pending]]
            assert best["values"]["cost"] == min(costs)
        terminate(second)


def living_members(group: int) -> list[int]:
    """The processes of process group ``group`` that have not ended (zombies have)."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # ended while we looked
        state, pgrp = fields[0], int(fields[2])
        if pgrp == group and state not in ("Z", "X"):
            members.append(int(entry.name))
    return members


def wait_for(condition: Any, seconds: float) -> bool:
    """Poll ``condition`` until it holds or ``seconds`` have passed (a deadline, not a
    measurement: processes end asynchronously)."""
    deadline = time.monotonic() + seconds
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


def test_the_sigkill_fallback_leaves_no_process_of_the_service(tmp_path: Path) -> None:
    """A service that does not stop in time is killed with its GP-fit worker: SIGKILL goes
    to its process group, not to the ``gmmbo serve`` process alone."""
    database_url = f"sqlite:///{tmp_path / 'gmmbo.db'}"
    with serve(database_url, tmp_path / "kill.log", GMMBO_GP_FIT_MODE="process") as service:
        with httpx.Client(base_url=service.url, timeout=120.0) as client:
            body = {"name": "k", "space": SPACE, "objective": {"metric": "cost"}, "n_initial": 2}
            created = client.post("/v1/studies", json=body)
            assert created.status_code == 201, created.text
            study_id = created.json()["id"]
            for _ in range(3):  # past the initial design: the GP is fitted in the worker
                trial = ask_one(client, study_id, "robot")
                tell(client, study_id, trial, cost_of(trial))
            ask_one(client, study_id, "robot")
        group = service.pid
        assert wait_for(lambda: len(living_members(group)) > 1, 120.0), service.log_tail()
        spawned = set(living_members(group)) - {group}

        status = service.stop(timeout=0.0)  # no time to shut down: the fallback

        assert status == -signal.SIGKILL
        assert wait_for(lambda: not living_members(group), 30.0), (
            f"still running of {spawned}: {living_members(group)}"
        )


def test_a_killed_service_restarts_on_its_port_with_its_data_and_only_its_settings(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``kill()`` is a crash (SIGKILL, no shutdown), ``start()`` brings the service back on
    the same port and database; ``inherit_settings=False`` keeps the caller's ``GMMBO_*``
    variables out, and ``args`` reach ``gmmbo serve`` (the last ``--log-level`` wins)."""
    monkeypatch.setenv("GMMBO_MAX_BODY_BYTES", "64")  # would refuse every study's body
    service = LocalService(
        tmp_path,
        inherit_settings=False,
        args=["--log-level", "info"],
        startup_timeout=STARTUP_TIMEOUT_SECONDS,
    )
    body = {"name": "kept", "space": SPACE, "objective": {"metric": "cost"}}
    try:
        service.start()
        port = service.port
        created = httpx.post(f"{service.url}/v1/studies", json=body, timeout=60.0)
        assert created.status_code == 201, created.text

        assert service.kill() == -signal.SIGKILL

        service.start()
        assert service.port == port
        study = httpx.get(f"{service.url}/v1/studies/{created.json()['id']}", timeout=60.0)
        assert study.status_code == 200 and study.json()["name"] == "kept"
    finally:
        status = service.stop()
    assert status in (0, -signal.SIGTERM)
    log = service.log_path.read_text(errors="replace")
    assert "--- start 1 at" in log and "--- start 2 at" in log
    assert log.count('"message": "service started"') == 2  # info level: the args won
    assert log.count('"message": "service stopped"') == 1  # the killed one never said it
