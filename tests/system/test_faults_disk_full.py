"""The SQLite file's disk fills up under a running service (issue 12, "faults not yet tried").

The database lives on a 2 MiB tmpfs mounted for the test (``mount -t tmpfs``: root, or a
container allowed to mount; the test is skipped, saying why, where that is refused, unless
``GMMBO_REQUIRE_TMPFS=1``, as in CI, where it fails instead). A real
``gmmbo serve`` (``LocalService``) serves it; a filler file takes the rest of the space, a
mix of writes runs against the full disk, then the filler is deleted and the writes go on.

What must hold: a write on the full disk is refused with 503 ``disk_full`` naming the
cause (with ``Retry-After``), never a 500; reads go on being served; nothing is
half-written (SQLite's ``integrity_check``, the counters against the rows, and every
refused write stored not at all, by ``tests.system.oracles``); once space is freed the
same service, not restarted, writes again.
"""

from __future__ import annotations

import errno
import os
import random
import shutil
import sqlite3
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from psycopg import errors

from benchmarks.stress import SPACE, random_policy
from gmmbo.client import Client
from gmmbo.client.exceptions import APIError
from gmmbo.commands.local_service import LocalService
from gmmbo.service.storage.engine import is_disk_full
from tests.system.faults import METRIC, Recording
from tests.system.oracles import (
    Write,
    check_crash_ledger,
    consistency_problems,
    dump_database,
    integrity_problems,
    unacknowledged_outcomes,
)

DISK_BYTES = 2 * 1024 * 1024
REQUIRE_TMPFS_VARIABLE = "GMMBO_REQUIRE_TMPFS"


def _cannot_mount(why: str) -> None:
    """Skip, or fail where the small disk is required (CI runs as root: it can mount)."""
    if os.environ.get(REQUIRE_TMPFS_VARIABLE) == "1":
        pytest.fail(f"{REQUIRE_TMPFS_VARIABLE}=1 but {why}", pytrace=False)
    pytest.skip(why)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    """A 2 MiB tmpfs, mounted for the test and unmounted after it."""
    mountpoint = tmp_path / "disk"
    mountpoint.mkdir()
    if shutil.which("mount") is None:
        _cannot_mount("no `mount` command: cannot make a small disk")
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={DISK_BYTES}", "tmpfs", str(mountpoint)],
        capture_output=True,
        text=True,
    )
    if mounted.returncode != 0:
        _cannot_mount(f"cannot mount a small tmpfs here ({mounted.stderr.strip()}): needs root")
    try:
        yield mountpoint
    finally:
        subprocess.run(["umount", "-l", str(mountpoint)], check=False)


def fill(directory: Path) -> Path:
    """A file that takes every free byte of ``directory``'s file system."""
    filler = directory / "filler"
    descriptor = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for size in (1 << 16, 1 << 12, 1 << 9, 1):
            try:
                while os.write(descriptor, b"\0" * size):
                    pass
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
    finally:
        os.close(descriptor)
    return filler


class Writer:
    """Writes of every kind on one study, each noted as a ``Write`` with what came back."""

    def __init__(self, client: Client, study_id: str, rng: random.Random) -> None:
        self.client = client
        self.study_id = study_id
        self.rng = rng
        self.writes: list[Write] = []
        self.pending: list[str] = []
        self.created: list[str] = []
        self.refusals: list[APIError] = []
        self._n = 0

    def _do(self, write: Write, call: Any) -> None:
        self.writes.append(write)
        try:
            write.response = call()
        except APIError as exc:
            write.outcome = f"refused {exc.status}"
            self.refusals.append(exc)
            return
        write.acked, write.outcome = True, "acked"

    def one(self, phase: int) -> None:
        self._n += 1
        n, sid = self._n, self.study_id
        kind = self.rng.choice(["ask", "ask", "tell", "attach", "create"])
        if kind == "tell" and not self.pending:
            kind = "ask"
        if kind == "ask":
            count = self.rng.randint(1, 3)
            write = Write("ask", phase, sid, worker_id=f"w{n}", count=count)

            def ask() -> dict[str, Any]:
                trials = self.client.ask(sid, count, worker_id=f"w{n}")
                self.pending += [t.id for t in trials]
                return {"trials": [t.model_dump(mode="json") for t in trials]}

            self._do(write, ask)
        elif kind == "tell":
            trial_id = self.pending[0]
            values = {METRIC: float(n)}
            write = Write("tell", phase, sid, trial_id=trial_id, status="completed", values=values)

            def tell() -> Any:
                told = self.client.tell(sid, trial_id, values)
                self.pending.remove(trial_id)
                return told

            self._do(write, tell)
        elif kind == "attach":
            policy = random_policy(self.rng)
            values = {METRIC: float(n)}
            write = Write("attach", phase, sid, values=values, policy=policy)
            self._do(write, lambda: self.client.attach(sid, policy, values))
        else:
            write = Write("create", phase, sid)

            def create() -> Any:
                study = self.client.create_study(f"full-{n}", SPACE, metric=METRIC)
                write.study_id = study.id
                self.created.append(study.id)
                return study

            self._do(write, create)


def test_a_full_disk_refuses_writes_keeps_reads_and_recovers(
    small_disk: Path, tmp_path: Path
) -> None:
    url = f"sqlite:///{small_disk / 'gmmbo.db'}"
    recording = Recording()
    service = LocalService(
        tmp_path / "service",
        database_url=url,
        env={"GMMBO_GP_FIT_MODE": "thread", "GMMBO_TORCH_THREADS": "1"},
        inherit_settings=False,
    )
    (tmp_path / "service").mkdir()
    with service, Client(service.url, retries=0, transport=recording) as client:
        study = client.create_study("disk-full", SPACE, metric=METRIC, n_initial=1000)
        writer = Writer(client, study.id, random.Random(0))
        for _ in range(6):
            writer.one(phase=0)
        assert all(w.acked for w in writer.writes), [w.outcome for w in writer.writes]
        # A completed trial, so that /best has one to show while the disk is full.
        (first,) = client.ask(study.id, 1, worker_id="first")
        client.tell(study.id, first.id, {METRIC: -1.0})
        before = len(writer.writes)

        filler = fill(small_disk)
        for _ in range(12):
            writer.one(phase=1)
        full = writer.writes[before:]
        # Reads go on while the disk is full.
        assert client.get_study(study.id).n_completed >= 1
        assert len(client.trials(study.id)) >= 1
        assert client.best(study.id).id is not None
        assert httpx.get(f"{service.url}/healthz", timeout=30).status_code == 200

        filler.unlink()
        after = len(writer.writes)
        for _ in range(8):
            writer.one(phase=2)
        recovered = writer.writes[after:]
        studies = {s.id for s in client.list_studies()}
        assert service.starts == 1 and service.process is not None
        assert service.process.poll() is None

    # The full disk refused writes, each with a 503 that names the cause.
    assert writer.refusals, [w.outcome for w in full]
    assert {(e.status, e.code) for e in writer.refusals} == {(503, "disk_full")}
    assert all("disk is full" in e.detail for e in writer.refusals)
    assert all(e.response.headers.get("Retry-After") for e in writer.refusals)
    assert [a for a in recording.attempts if a["status"] >= 500] == [
        a for a in recording.attempts if a["status"] == 503 and a["error"] == "disk_full"
    ]
    # ... and once space was freed the same service wrote again.
    assert all(w.acked for w in recovered), [w.outcome for w in recovered]
    # Nothing half-written: the file is sound, counters match rows, every acknowledged
    # write is stored as acknowledged and every refused one not at all.
    assert integrity_problems(url, "sqlite") == []
    tables = dump_database(url)
    assert consistency_problems(tables) == []
    assert check_crash_ledger(tables, writer.writes, METRIC) == {
        "lost": [],
        "duplicated": [],
        "half_written": [],
    }
    refused = [w for w in writer.writes if not w.acked]
    refused_trials = [w for w in refused if w.kind != "create"]
    assert unacknowledged_outcomes(tables, writer.writes) == (
        {"not stored": len(refused_trials)} if refused_trials else {}
    )
    assert studies == {study.id, *writer.created}


def test_postgres_disk_full_is_named_the_same() -> None:
    """PostgreSQL's SQLSTATE 53100 is the same ``disk_full`` as SQLite's ``SQLITE_FULL``."""
    assert is_disk_full(errors.DiskFull("could not extend file: No space left on device"))
    assert not is_disk_full(errors.OperationalError("connection refused"))
    assert is_disk_full(sqlite3.OperationalError("database or disk is full"))
    assert not is_disk_full(sqlite3.OperationalError("database is locked"))
