"""Graceful shutdown: SIGTERM while asks and tells are in flight loses nothing.

A real ``gmmbo serve`` child (SQLite file or PostgreSQL) gets SIGTERM while several client
threads are asking and telling as fast as they can. Every request that got a response got a
clean one (2xx, or 503), the service finishes its lifespan shutdown, and a service restarted
on the same database holds every acknowledged ask and tell — and nothing twice: a worker
that retries its ask gets the trial created for it, not a new one.
"""

from __future__ import annotations

import signal
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from gmmbo.commands.local_service import LocalService

SPEC: dict[str, Any] = {
    "name": "shutdown",
    "space": {
        "n_components": 2,
        "n_dims": 2,
        "mean_bounds": [[0.0, 1.0], [0.0, 1.0]],
        "std_bounds": [0.05, 0.5],
    },
    "objective": {"metric": "f"},
    "n_initial": 2,
}
N_THREADS = 4
ACKNOWLEDGED_BEFORE_SIGTERM = 6  # so that GP asks (not only Sobol ones) are in flight
# Tells acknowledged so far, over all threads of the running test.
_TOLD_LOCK = threading.Lock()
_TOLD_COUNT = [0]


@dataclass
class Ledger:
    """What the service acknowledged to one client thread."""

    asked: dict[str, dict[str, Any]] = field(default_factory=dict)  # worker -> trial
    told: dict[str, float] = field(default_factory=dict)  # trial id -> value
    unanswered: list[str] = field(default_factory=list)  # workers whose ask got no response
    statuses: list[int] = field(default_factory=list)


def _hammer(url: str, study: str, thread: int, ledger: Ledger, enough: threading.Event) -> None:
    """Ask and tell with a new worker id each cycle until the service goes away."""
    with httpx.Client(base_url=url, timeout=60.0) as http:
        for cycle in range(1000):
            worker = f"t{thread}-c{cycle}"
            try:
                response = http.post(f"/v1/studies/{study}/ask", json={"worker_id": worker})
            except httpx.TransportError:
                ledger.unanswered.append(worker)
                return
            ledger.statuses.append(response.status_code)
            if response.status_code != 200:
                return
            trial = response.json()["trials"][0]
            ledger.asked[worker] = trial
            value = float(thread * 1000 + cycle) / 1000.0
            try:
                told = http.post(
                    f"/v1/studies/{study}/tell",
                    json={"trial_id": trial["id"], "values": {"f": value}},
                )
            except httpx.TransportError:
                return
            ledger.statuses.append(told.status_code)
            if told.status_code != 200:
                return
            ledger.told[trial["id"]] = value
            with _TOLD_LOCK:
                _TOLD_COUNT[0] += 1
                if _TOLD_COUNT[0] >= ACKNOWLEDGED_BEFORE_SIGTERM:
                    enough.set()


def test_sigterm_during_asks_loses_nothing(database_url: str, tmp_path: Path) -> None:
    service = LocalService(tmp_path / "service", database_url=database_url, log_level="info")
    service.directory.mkdir()
    service.start()
    try:
        study = httpx.post(f"{service.url}/v1/studies", json=SPEC, timeout=30).json()["id"]
        ledgers = [Ledger() for _ in range(N_THREADS)]
        enough = threading.Event()
        with _TOLD_LOCK:
            _TOLD_COUNT[0] = 0
        threads = [
            threading.Thread(target=_hammer, args=(service.url, study, i, ledgers[i], enough))
            for i in range(N_THREADS)
        ]
        for thread in threads:
            thread.start()
        assert enough.wait(timeout=300), service.log_tail()
        assert service.process is not None
        service.process.send_signal(signal.SIGTERM)
        for thread in threads:
            thread.join(timeout=120)
        returncode = service.process.wait(timeout=60)
    finally:
        service.stop()

    log = service.log_tail(20000)
    # uvicorn re-raises SIGTERM after a clean shutdown, so the exit status is -15.
    assert returncode in (0, -signal.SIGTERM), log
    assert "Application shutdown complete" in log and "service stopped" in log, log
    assert "Traceback" not in log, log
    statuses = [s for ledger in ledgers for s in ledger.statuses]
    assert statuses and all(s in (200, 503) for s in statuses), statuses

    asked = {w: t for ledger in ledgers for w, t in ledger.asked.items()}
    told = {t: v for ledger in ledgers for t, v in ledger.told.items()}
    unanswered = [w for ledger in ledgers for w in ledger.unanswered]
    assert len(asked) >= ACKNOWLEDGED_BEFORE_SIGTERM

    restarted = LocalService(tmp_path / "service", database_url=database_url)
    with restarted, httpx.Client(base_url=restarted.url, timeout=60.0) as http:
        stored = {t["id"]: t for t in http.get(f"/v1/studies/{study}/trials").json()["trials"]}
        # A worker whose ask got no response retries it: it gets the trial made for it
        # (if the ask got that far), never a second one.
        retried = {
            w: http.post(f"/v1/studies/{study}/ask", json={"worker_id": w}).json()["trials"]
            for w in unanswered
        }
        after = http.get(f"/v1/studies/{study}/trials").json()["trials"]

    for worker, trial in asked.items():
        assert stored[trial["id"]]["worker_id"] == worker
        assert stored[trial["id"]]["policy"] == trial["policy"]
    for trial_id, value in told.items():
        assert stored[trial_id]["status"] == "completed"
        assert stored[trial_id]["values"] == {"f": value}
    numbers = sorted(t["number"] for t in after)
    assert numbers == list(range(len(after)))
    per_worker: dict[str, int] = {}
    for trial in after:
        per_worker[trial["worker_id"]] = per_worker.get(trial["worker_id"], 0) + 1
    assert all(count == 1 for count in per_worker.values()), per_worker
    assert all(len(trials) == 1 for trials in retried.values())


LAUNCHER = """
import sys, time
from gmmbo.commands.local_service import LocalService

service = LocalService(log_level="warning")
service.start()
print(service.pid, service.url, flush=True)
time.sleep(600)
"""


def test_a_server_whose_launcher_was_killed_shuts_down(tmp_path: Path) -> None:
    """``LocalService`` starts ``gmmbo serve --exit-with-parent``: when the process that
    launched it dies by SIGKILL (a test or benchmark run cut short, which cannot stop its
    children), the server notices it was orphaned and shuts down instead of running on."""
    import os
    import subprocess
    import sys
    import time

    launcher = subprocess.Popen(
        [sys.executable, "-c", LAUNCHER], stdout=subprocess.PIPE, text=True, cwd=tmp_path
    )
    try:
        assert launcher.stdout is not None
        pid_text, url = launcher.stdout.readline().split()
        pid = int(pid_text)
        assert httpx.get(f"{url}/healthz", timeout=10).status_code == 200
    finally:
        launcher.kill()
        launcher.wait()
        if launcher.stdout is not None:
            launcher.stdout.close()

    def alive() -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        # A zombie (no parent reaped it yet) has exited too.
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().split(")")[-1].split()[0] != "Z"

    deadline = time.monotonic() + 120  # a bound on waiting, not a timing assertion
    while alive() and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not alive(), f"the orphaned server (pid {pid}) is still running"
