"""Faults at the service's boundaries, for the system tests and ``benchmarks.stress``.

* ``TcpProxy``: a TCP proxy in front of PostgreSQL that can be cut, a real network fault
  between the service and its database. :meth:`TcpProxy.cut` is what the service sees when
  its database server restarts: the listener closes (new connections are refused) and every
  live connection is reset; :meth:`TcpProxy.restore` listens again on the same port. The
  database server itself is never touched, so other users of a shared server are not
  disturbed.
* ``PrivateCluster``: a PostgreSQL cluster of its own (``initdb`` in a temporary
  directory), which can be stopped and started for real: a true server restart.
* ``Recording``: an httpx transport (a real ``HTTPTransport`` underneath) that notes every
  attempt's status, ``Retry-After`` and error code, so that the retries the SDK made are
  counted where they happen.
* ``fault_worker``: one worker's ask -> tell cycles with the SDK's default retries until told
  to stop, writing the ledger ``tests.system.oracles.check_concurrency`` reads, plus every
  attempt.
* ``outage_summary``: what the attempts saw before, during and after a fault.
* ``cut_while_working``: the outage itself, between two stretches of work.
* ``process_group``: the service's processes (to see that none died in a fault).
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import socket
import struct
import subprocess
import threading
import time
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import httpx

from gmmbo.client import Client
from gmmbo.client.exceptions import GmmboClientError
from gmmbo.commands.local_service import free_port

__all__ = [
    "METRIC",
    "Outage",
    "PrivateCluster",
    "Recording",
    "TcpProxy",
    "cut_while_working",
    "fault_worker",
    "outage_summary",
    "process_group",
]

METRIC = "cost"

#: SO_LINGER with a zero timeout: close() sends a RST, as a server that died would.
_RESET = struct.pack("ii", 1, 0)


class TcpProxy:
    """Forwards ``127.0.0.1:port`` to ``upstream_host:upstream_port`` until cut.

    Args:
        upstream_port: Where connections go (e.g. 5432).
        upstream_host: The upstream host.
        port: The port to listen on (0: a free one, kept across :meth:`cut` and
            :meth:`restore`).

    Attributes:
        accepted: Connections accepted so far.
        reset: Live connections cut by :meth:`cut` so far.
    """

    def __init__(self, upstream_port: int, upstream_host: str = "127.0.0.1", port: int = 0):
        self.upstream = (upstream_host, upstream_port)
        self.port = port
        self.accepted = 0
        self.reset = 0
        self._lock = threading.Lock()
        self._sockets: set[socket.socket] = set()
        self._listener: socket.socket | None = None
        self._acceptor: threading.Thread | None = None

    def __enter__(self) -> TcpProxy:
        self.restore()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.cut()

    @property
    def listening(self) -> bool:
        return self._listener is not None

    def restore(self) -> None:
        """Listen (again) and forward new connections."""
        if self._listener is not None:
            return
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", self.port))
        listener.listen(64)
        self.port = listener.getsockname()[1]
        self._listener = listener
        self._acceptor = threading.Thread(
            target=self._accept, args=(listener,), name="proxy-accept", daemon=True
        )
        self._acceptor.start()

    def cut(self) -> None:
        """Stop listening (connections are refused) and reset every live connection."""
        listener, self._listener = self._listener, None
        if listener is not None:
            with contextlib.suppress(OSError):
                listener.shutdown(socket.SHUT_RDWR)  # wakes the blocked accept()
            listener.close()
        if self._acceptor is not None:
            self._acceptor.join(timeout=5)
            self._acceptor = None
        with self._lock:
            live, self._sockets = self._sockets, set()
        for sock in live:
            with contextlib.suppress(OSError):
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, _RESET)
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        self.reset += len(live) // 2

    def _accept(self, listener: socket.socket) -> None:
        while True:
            try:
                client, _ = listener.accept()
            except OSError:
                return  # cut
            try:
                upstream = socket.create_connection(self.upstream, timeout=5)
            except OSError:
                client.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                if self._listener is not listener:  # cut while connecting
                    client.close()
                    upstream.close()
                    return
                self._sockets |= {client, upstream}
                self.accepted += 1
            pumps = [2]  # pumps of this pair still running; the last one closes both
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(
                    target=self._pump, args=(source, sink, pumps), name="proxy-pump", daemon=True
                ).start()

    def _pump(self, source: socket.socket, sink: socket.socket, pumps: list[int]) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
            sink.shutdown(socket.SHUT_WR)  # pass the EOF on
        except OSError:  # cut, or one side went away: wake the other pump too
            for sock in (source, sink):
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
        with self._lock:
            pumps[0] -= 1
            last = pumps[0] == 0
            if last:
                self._sockets -= {source, sink}
        if last:
            source.close()
            sink.close()


# --------------------------------------------------------------------------------------------
# The SDK's attempts, as they happen
# --------------------------------------------------------------------------------------------


class Recording(httpx.BaseTransport):
    """A real ``httpx.HTTPTransport`` that notes every attempt (the SDK's retries included).

    Attributes:
        attempts: One dict per attempt: ``start`` and ``end`` (``time.time()``),
            ``method``, ``path``, ``status`` (``None`` for a transport error), ``error``
            (the body's ``error`` code, or the transport error's class name) and
            ``retry_after`` (the header, or ``None``).
    """

    def __init__(self) -> None:
        self.inner = httpx.HTTPTransport()
        self.attempts: list[dict[str, Any]] = []

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        entry: dict[str, Any] = {
            "start": time.time(),
            "method": request.method,
            "path": request.url.path,
            "status": None,
            "error": None,
            "retry_after": None,
        }
        self.attempts.append(entry)
        try:
            response = self.inner.handle_request(request)
            response.read()
        except httpx.TransportError as exc:
            entry["error"] = type(exc).__name__
            raise
        finally:
            entry["end"] = time.time()
        entry["status"] = response.status_code
        entry["retry_after"] = response.headers.get("Retry-After")
        if response.status_code >= 400:
            with contextlib.suppress(ValueError, AttributeError):
                entry["error"] = response.json().get("error")
        return response

    def close(self) -> None:
        self.inner.close()


class _Flag(Protocol):
    def is_set(self) -> bool: ...


def objective(policy: Mapping[str, Any]) -> float:
    """A cheap synthetic cost of a policy: the sum of its first component's mean."""
    return float(sum(policy["means"][0]))


def fault_worker(index: int, url: str, study_id: str, stop: _Flag) -> dict[str, Any]:
    """ask -> tell cycles on one study until ``stop`` is set, with the SDK's default retries.

    Each cycle has its own ``worker_id`` (so a retried ask returns the trial of the first)
    and each tell its ``Idempotency-Key`` (the SDK's), so every retry is safe.

    Returns:
        The ledger of ``check_concurrency`` (``asks``, ``tells``, ``errors``), with each
        call's ``start``/``end`` and ``attempts`` (see ``Recording``).
    """
    recording = Recording()
    ledger: dict[str, Any] = {"index": index, "asks": [], "tells": [], "errors": []}
    with Client(url, transport=recording) as client:
        cycle = 0
        while not stop.is_set():
            worker_id = f"w{index}-c{cycle}"
            start = time.time()
            try:
                (trial,) = client.ask(study_id, worker_id=worker_id)
            except GmmboClientError as exc:
                ledger["errors"].append({"cycle": cycle, "call": "ask", "error": repr(exc)})
                cycle += 1
                continue
            policy = trial.policy.model_dump(mode="json")
            ledger["asks"].append(
                {
                    "cycle": cycle,
                    "worker_id": worker_id,
                    "trial_id": trial.id,
                    "number": trial.number,
                    "policy": policy,
                    "abandoned": False,
                    "seconds": time.time() - start,
                    "start": start,
                    "end": time.time(),
                }
            )
            values = {METRIC: objective(policy), "cycle": float(cycle)}
            start = time.time()
            try:
                told = client.tell(study_id, trial.id, values)
            except GmmboClientError as exc:
                ledger["errors"].append({"cycle": cycle, "call": "tell", "error": repr(exc)})
            else:
                ledger["tells"].append(
                    {
                        "trial_id": trial.id,
                        "values": values,
                        "responses": [{"id": told.id, "status": told.status}],
                        "start": start,
                        "end": time.time(),
                    }
                )
            cycle += 1
    ledger["attempts"] = recording.attempts
    return ledger


# --------------------------------------------------------------------------------------------
# What the attempts saw
# --------------------------------------------------------------------------------------------


def _quantile(values: Sequence[float], q: float) -> float | None:
    ordered = sorted(values)
    if not ordered:
        return None
    return ordered[min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))]


def outage_summary(
    ledgers: Sequence[Mapping[str, Any]], fault_start: float, fault_end: float
) -> dict[str, Any]:
    """The workers' attempts and calls around a fault from ``fault_start`` to ``fault_end``.

    A call "spans the fault" when it started before the fault ended and ended after it
    began; its seconds include its retries' waits.
    """
    attempts = [a for ledger in ledgers for a in ledger["attempts"]]
    during = [a for a in attempts if fault_start <= a["start"] <= fault_end]
    failed = [a for a in attempts if a["status"] is None or a["status"] >= 400]
    calls = [c for ledger in ledgers for c in (*ledger["asks"], *ledger["tells"])]
    spanning = [c["end"] - c["start"] for c in calls if c["start"] <= fault_end < c["end"]]
    spanning += [
        c["end"] - c["start"]
        for c in calls
        if fault_start < c["end"] <= fault_end  # began and ended inside
    ]
    after = [a["end"] for a in attempts if a["start"] >= fault_end and a["status"] in (200, 201)]
    return {
        "fault_seconds": round(fault_end - fault_start, 3),
        "attempts": len(attempts),
        "attempts_during_fault": len(during),
        "statuses_during_fault": dict(Counter(str(a["status"]) for a in during)),
        "failed_attempts": len(failed),
        "failed_by_status": dict(Counter(f"{a['status']} {a['error']}" for a in failed)),
        "503_without_retry_after": sum(a["status"] == 503 and not a["retry_after"] for a in failed),
        "retries": len(failed) - sum(len(ledger["errors"]) for ledger in ledgers),
        "calls_spanning_fault": len(spanning),
        "call_seconds_spanning_fault": {
            "p50": _quantile(spanning, 0.5),
            "max": max(spanning, default=None),
        },
        "first_success_after_fault_s": round(min(after) - fault_end, 3) if after else None,
        "asks_acknowledged": sum(len(ledger["asks"]) for ledger in ledgers),
        "tells_acknowledged": sum(len(ledger["tells"]) for ledger in ledgers),
        "calls_failed": sum(len(ledger["errors"]) for ledger in ledgers),
    }


def process_group(pgid: int) -> set[int]:
    """The ids of the live processes in process group ``pgid`` (Linux: from ``/proc``).

    ``LocalService`` runs ``gmmbo serve`` as a group leader, so this is the service and its
    GP-fit worker processes: the same set before and after a fault means none died.
    """
    members = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        with contextlib.suppress(OSError):
            # pid (comm) state ppid pgrp ...: comm may hold spaces, so split after ')'.
            fields = stat.read_text().rsplit(")", 1)[1].split()
            if int(fields[2]) == pgid and fields[0] != "Z":
                members.add(int(stat.parent.name))
    return members


class Outage(Protocol):
    """What ``cut_while_working`` cuts: a ``TcpProxy`` or a ``PrivateCluster``."""

    def cut(self) -> None: ...

    def restore(self) -> None: ...


def cut_while_working(
    proxy: Outage, seconds: float, completed: Callable[[], int], cycles: int
) -> tuple[float, float]:
    """Wait for ``cycles`` completed trials, cut ``proxy`` for ``seconds``, restore it and
    wait for ``cycles`` more (``completed()`` counts them; a client's call, which retries
    through the outage too).

    Returns:
        When the cut began and when the database could be reached again (``time.time()``).
    """
    _wait_for(lambda: completed() >= cycles, "the workers to get going")
    cut_at = time.time()
    proxy.cut()
    time.sleep(seconds)
    proxy.restore()
    restored_at = time.time()
    after = completed()
    _wait_for(lambda: completed() >= after + cycles, "the workers to recover")
    return cut_at, restored_at


def _wait_for(condition: Callable[[], bool], what: str, timeout: float = 300.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out waiting for {what}")
        time.sleep(0.05)


class PrivateCluster:
    """A PostgreSQL cluster of its own (``initdb`` in ``directory``), to restart for real.

    Needs PostgreSQL's server programs on ``PATH``; as root they run as the ``postgres``
    user (the server refuses root). :meth:`cut` is ``pg_ctl stop -m fast`` (every session
    is told the server is shutting down, then new connections are refused), :meth:`restore`
    ``pg_ctl start``. No other user's server is touched.

    Args:
        directory: An empty directory for the cluster, its socket and its log.
        port: The TCP port on 127.0.0.1 (0: a free one).
    """

    def __init__(self, directory: Path, port: int = 0) -> None:
        self.directory = directory
        self.data = directory / "data"
        self.port = port or free_port()
        self._as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []

    @staticmethod
    def available() -> str | None:
        """Why a private cluster cannot run here, or ``None`` if it can."""
        missing = [name for name in ("initdb", "pg_ctl") if shutil.which(name) is None]
        if missing:
            return f"{' and '.join(missing)} not on PATH"
        if os.geteuid() == 0 and shutil.which("runuser") is None:
            return "running as root without runuser (the server refuses root)"
        return None

    @property
    def url(self) -> str:
        """The cluster's maintenance database (``postgres``), over TCP."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def _run(self, *command: str) -> None:
        subprocess.run([*self._as, *command], check=True, capture_output=True, timeout=120)

    def __enter__(self) -> PrivateCluster:
        if self._as:
            shutil.chown(self.directory, "postgres")
        self._run("initdb", "-D", str(self.data), "-U", "postgres", "-A", "trust", "--no-sync")
        self.restore()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        with contextlib.suppress(subprocess.SubprocessError):
            self.cut()
        shutil.rmtree(self.data, ignore_errors=True)

    def restore(self) -> None:
        """``pg_ctl start`` (waits until the server accepts connections)."""
        options = f"-p {self.port} -k {self.directory} -c listen_addresses=127.0.0.1 -c fsync=off"
        log = str(self.directory / "postgres.log")
        self._run("pg_ctl", "-D", str(self.data), "-o", options, "-l", log, "-w", "start")

    def cut(self) -> None:
        """``pg_ctl stop -m fast``: sessions are ended, the server exits."""
        self._run("pg_ctl", "-D", str(self.data), "-m", "fast", "-w", "stop")
