"""``LocalService``: ``gmmbo serve`` as a child process on loopback, for one run.

``gmmbo optimize`` and ``gmmbo demo`` use it when no ``--server`` is given, and the tests and
benchmarks use it as their server (one launcher for all of them). It picks a free port,
starts::

    python -m gmmbo.commands.cli serve --host 127.0.0.1 --port PORT --database-url sqlite:///DIR/gmmbo.db

in its own session and process group (so a Ctrl-C in the terminal reaches the parent only,
which then stops the child in order, and so that the child's GP-fit worker can be stopped
with it), waits until ``/healthz`` answers, and on exit sends SIGTERM (uvicorn shuts down
gracefully: running requests finish, the GP-fit worker stops), waits for it, and sends
SIGKILL to whatever is left of its process group. :meth:`LocalService.kill` is a crash
instead (SIGKILL to the group at once), after which :meth:`LocalService.start` restarts it on
the same port and database. Needs the ``service`` extra in the same interpreter.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import IO

import httpx

__all__ = ["LocalService", "LocalServiceError", "free_port", "start_all"]

#: Settings a local service must not inherit from the caller's environment: it listens on
#: loopback without keys, on its own database (the flags win over the others anyway).
_NOT_INHERITED = (
    "GMMBO_API_KEYS",
    "GMMBO_ENVIRONMENT",
    "GMMBO_HOST",
    "GMMBO_PORT",
    "GMMBO_DATABASE_URL",
)


class LocalServiceError(RuntimeError):
    """The local service did not start (the message ends with the tail of its log)."""


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class LocalService:
    """A ``gmmbo serve`` child process on ``127.0.0.1`` with a SQLite database.

    Args:
        directory: Where the database and the log go (default: a temporary directory,
            removed on :meth:`stop`).
        env: Environment variables for the child on top of the caller's (minus the
            ``GMMBO_*`` settings of another service: keys, host, port, database), e.g.
            ``{"GMMBO_API_KEYS": "..."}``.
        startup_timeout: Seconds to wait for ``/healthz`` (importing torch is slow).
        log_level: The child's log level.
        database_url: The database to serve (default: ``sqlite:///DIRECTORY/gmmbo.db``),
            e.g. a PostgreSQL URL to run several services (replicas) on one database.
        inherit_settings: Whether the caller's other ``GMMBO_*`` variables reach the child
            (``False``: only ``env``'s, as a test or benchmark that states every setting
            wants).
        args: More ``gmmbo serve`` arguments, after the ones above.
        log_path: The child's log (default: ``DIRECTORY/service.log``); each start appends
            to it after a ``--- start N at T`` line.
        stop_timeout: Seconds :meth:`stop` waits after SIGTERM before the SIGKILL.

    Use it as a context manager::

        with LocalService() as service:
            client = Client(service.url)
    """

    def __init__(
        self,
        directory: Path | None = None,
        *,
        env: Mapping[str, str] | None = None,
        startup_timeout: float = 180.0,
        log_level: str = "warning",
        database_url: str | None = None,
        inherit_settings: bool = True,
        args: Sequence[str] = (),
        log_path: Path | None = None,
        stop_timeout: float = 30.0,
    ) -> None:
        self._tempdir: tempfile.TemporaryDirectory[str] | None = None
        if directory is None:
            self._tempdir = tempfile.TemporaryDirectory(prefix="gmmbo-service-")
            directory = Path(self._tempdir.name)
        self.directory = directory
        self.database_url = database_url or f"sqlite:///{directory / 'gmmbo.db'}"
        self.log_path = log_path or directory / "service.log"
        self.startup_timeout = startup_timeout
        self.stop_timeout = stop_timeout
        self.log_level = log_level
        self.args = list(args)
        self._env = {
            k: v
            for k, v in os.environ.items()
            if k not in _NOT_INHERITED and (inherit_settings or not k.startswith("GMMBO_"))
        }
        self._env.update(env or {})
        self.port = 0
        self.starts = 0
        self.process: subprocess.Popen[bytes] | None = None
        #: Whether the group got its SIGKILL after the child ended (then its id may be
        #: reused by now: no second one).
        self._group_cleared = False
        self._log: IO[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def pid(self) -> int:
        """The ``gmmbo serve`` process's id (also its process group's)."""
        if self.process is None:
            raise LocalServiceError("the local service has not been started")
        return self.process.pid

    def __enter__(self) -> LocalService:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Start the child and wait until it answers (``LocalServiceError`` if it does not).

        A restart (after :meth:`kill`) keeps the port, unless another process took it.
        """
        try:
            for _ in range(3):  # another process may take the free port before the child does
                self.spawn()
                if self._wait_ready():
                    return
                if not self._port_was_taken():
                    break
                self.port = 0
            self._not_started()
        except BaseException:
            self.stop()
            raise

    def spawn(self) -> None:
        """Start the child without waiting for it (:meth:`wait_ready` waits)."""
        if self.process is not None and self.process.poll() is None:
            raise LocalServiceError(f"the local service is running already (pid {self.pid})")
        if not self.port:
            self.port = free_port()
        command = [
            sys.executable,
            "-m",
            "gmmbo.commands.cli",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(self.port),
            "--database-url",
            self.database_url,
            "--log-level",
            self.log_level,
            # A launcher killed with SIGKILL (a test or benchmark run cut short) must not
            # leave its server running: it shuts down once this process is gone.
            "--exit-with-parent",
            *self.args,
        ]
        if self._log is None:
            self._log = self.log_path.open("ab")
        self.starts += 1
        self._group_cleared = False
        self._log.write(f"\n--- start {self.starts} at {time.time():.3f}\n".encode())
        self._log.flush()
        self.process = subprocess.Popen(
            command,
            env=self._env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=os.name == "posix",
        )

    def wait_ready(self) -> None:
        """Wait until the spawned child answers ``/healthz`` (``LocalServiceError`` if it
        exits, answers a status that waiting will not change, or takes too long)."""
        if not self._wait_ready():
            self._not_started()

    def _wait_ready(self) -> bool:
        assert self.process is not None
        deadline = time.monotonic() + self.startup_timeout
        with httpx.Client(base_url=self.url, timeout=5.0) as http:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    return False
                with contextlib.suppress(httpx.TransportError):
                    status = http.get("/healthz").status_code
                    if status == 200:
                        return True
                    if status != 503:  # up, and broken: waiting will not help
                        break
                time.sleep(0.1)
        self._terminate()
        return False

    def _port_was_taken(self) -> bool:
        """Whether the last start failed because another process has the port."""
        last_start = self.log_tail(20000).rsplit(f"--- start {self.starts} at", 1)[-1]
        return "address already in use" in last_start.lower()

    def _not_started(self) -> None:
        raise LocalServiceError(
            f"gmmbo serve did not start on {self.url}; its log says:\n{self.log_tail()}"
        )

    def log_tail(self, chars: int = 3000) -> str:
        """The end of the child's log."""
        if self._log is not None:
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def kill(self) -> int:
        """SIGKILL to the child's process group at once (a crash: nothing shuts down); the
        child's exit status (``-SIGKILL``). :meth:`start` restarts it."""
        process = self.process
        if process is None:
            raise LocalServiceError("the local service has not been started")
        self._kill_group()
        status = process.wait()
        self._group_cleared = True
        return status

    def _kill_group(self) -> None:
        """SIGKILL to every process of the child's group: the child and what it spawned (a
        GP-fit worker, multiprocessing's resource tracker), which a SIGKILL to the child
        alone would leave running."""
        assert self.process is not None
        if os.name != "posix":  # pragma: no cover - no process groups
            self.process.kill()
            return
        with contextlib.suppress(ProcessLookupError):  # the group is empty: all gone
            os.killpg(self.process.pid, signal.SIGKILL)

    def _terminate(self, timeout: float | None = None) -> int | None:
        process = self.process
        if process is None:
            return None
        if self._group_cleared:
            return process.returncode
        try:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
                with contextlib.suppress(subprocess.TimeoutExpired):
                    process.wait(timeout=self.stop_timeout if timeout is None else timeout)
        finally:  # also after a second Ctrl-C while it shuts down: leave nothing behind
            self._kill_group()  # the child if it did not stop in time, and what it left
            status = process.wait()
            self._group_cleared = True
        return status

    def stop(self, timeout: float | None = None) -> int | None:
        """Stop the child (SIGTERM, then SIGKILL to its process group after ``timeout``
        seconds, default ``stop_timeout``) and remove the temporary directory; the child's
        exit status (``None`` if it never started). Harmless when already stopped."""
        try:
            return self._terminate(timeout)
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None
            if self._tempdir is not None:
                self._tempdir.cleanup()
                self._tempdir = None


def start_all(services: Iterable[LocalService]) -> None:
    """Start several services at once and wait until each answers: start-up is mostly
    importing torch, so spawned together they are ready in the time of one. On a failure
    every one of them is stopped."""
    started = list(services)
    try:
        for service in started:
            service.spawn()
        for service in started:
            if not service._wait_ready():
                if not service._port_was_taken():
                    service._not_started()
                service.port = 0
                service.start()  # on another port, with start's retries
    except BaseException:
        for service in started:
            service.stop()
        raise
