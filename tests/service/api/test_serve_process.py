"""``gmmbo serve`` as a real process on loopback: a round trip, then a restart on the same
database (SQLite file and PostgreSQL) that loses nothing."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from tests.service.api.bodies import asks_by_source, assert_inside_space, policy_distance

REPO = Path(__file__).resolve().parents[3]
STARTUP_TIMEOUT_SECONDS = 90.0
SHUTDOWN_TIMEOUT_SECONDS = 60.0
LOG_TAIL_CHARS = 4000

SPACE = {
    "n_components": 2,
    "n_dims": 2,
    "mean_bounds": [[0.0, 1.0], [-1.0, 1.0]],
    "std_bounds": [0.05, 0.3],
}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


class ServeProcess:
    """One ``gmmbo serve`` process; its output goes to a file shown when something fails."""

    def __init__(self, database_url: str, log_path: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log_path = log_path
        # Only this test's settings: no GMMBO_* variable of the environment leaks in.
        env = {k: v for k, v in os.environ.items() if not k.startswith("GMMBO_")}
        command = [sys.executable, "-m", "gmmbo.commands.cli", "serve", "--port", str(self.port)]
        command += ["--database-url", database_url, "--log-level", "info"]
        self._log = log_path.open("wb")
        self.process = subprocess.Popen(
            command, cwd=REPO, env=env, stdout=self._log, stderr=subprocess.STDOUT
        )

    def log(self) -> str:
        """The end of the process's output (its traceback, if it has one)."""
        return self.log_path.read_text(errors="replace")[-LOG_TAIL_CHARS:]

    def wait_until_healthy(self) -> None:
        deadline = time.monotonic() + STARTUP_TIMEOUT_SECONDS
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise AssertionError(
                    f"gmmbo serve exited with {self.process.returncode}:\n{self.log()}"
                )
            try:
                response = httpx.get(f"{self.url}/healthz", timeout=2.0)
            except httpx.TransportError:
                time.sleep(0.2)
                continue  # not listening yet
            if response.status_code == 200:
                return
            if response.status_code != 503:  # up, and broken: waiting will not help
                raise AssertionError(
                    f"/healthz answered {response.status_code} {response.text}\n{self.log()}"
                )
            time.sleep(0.2)
        raise AssertionError(f"gmmbo serve was not healthy in time:\n{self.log()}")

    def terminate(self) -> None:
        """SIGTERM; the service must shut down gracefully (its lifespan runs to the end).

        uvicorn re-raises the signal once it has shut down, so the exit status is -SIGTERM
        (or 0), which is what a supervisor expects of a process it stopped.
        """
        self.process.send_signal(signal.SIGTERM)
        try:
            status = self.process.wait(timeout=SHUTDOWN_TIMEOUT_SECONDS)
        finally:
            self.kill()
        assert status in (0, -signal.SIGTERM), f"exit status {status}\n{self.log()}"
        assert '"message": "service stopped"' in self.log(), self.log()

    def kill(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=SHUTDOWN_TIMEOUT_SECONDS)
        self._log.close()


@contextmanager
def serve(database_url: str, log_path: Path) -> Iterator[ServeProcess]:
    process = ServeProcess(database_url, log_path)
    try:
        process.wait_until_healthy()
        yield process
    finally:
        process.kill()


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
        with httpx.Client(base_url=first.url, timeout=120.0) as client:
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
        first.terminate()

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
        second.terminate()
