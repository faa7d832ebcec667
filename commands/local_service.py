"""``LocalService``: ``gmmbo serve`` as a child process on loopback, for one run.

``gmmbo optimize`` and ``gmmbo demo`` use it when no ``--server`` is given, and the tests
use it as their server. It picks a free port, starts::

    python -m gmmbo.commands.cli serve --host 127.0.0.1 --port PORT --database-url sqlite:///DIR/gmmbo.db

in its own session (so a Ctrl-C in the terminal reaches the parent only, which then stops
the child in order), waits until ``/healthz`` answers, and on exit sends SIGTERM (uvicorn
shuts down gracefully: running requests finish, the GP-fit worker stops) and waits for it.
Needs the ``service`` extra in the same interpreter.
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
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import IO

import httpx

__all__ = ["LocalService", "LocalServiceError"]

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
            e.g. a PostgreSQL URL to run several services on one database.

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
    ) -> None:
        self._tempdir: tempfile.TemporaryDirectory[str] | None = None
        if directory is None:
            self._tempdir = tempfile.TemporaryDirectory(prefix="gmmbo-service-")
            directory = Path(self._tempdir.name)
        self.directory = directory
        self.database_url = database_url or f"sqlite:///{directory / 'gmmbo.db'}"
        self.log_path = directory / "service.log"
        self.startup_timeout = startup_timeout
        self.log_level = log_level
        self._env = {k: v for k, v in os.environ.items() if k not in _NOT_INHERITED}
        self._env.update(env or {})
        self.port = 0
        self.process: subprocess.Popen[bytes] | None = None
        self._log: IO[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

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
        """Start the child and wait until it answers (``LocalServiceError`` if it does not)."""
        try:
            for _ in range(3):  # another process may take the free port before the child does
                self._spawn()
                if self._wait_ready():
                    return
                if "address already in use" not in self.log_tail().lower():
                    break
            raise LocalServiceError(
                f"gmmbo serve did not start on {self.url}; its log says:\n{self.log_tail()}"
            )
        except BaseException:
            self.stop()
            raise

    def _spawn(self) -> None:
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
        ]
        if self._log is None:
            self._log = self.log_path.open("ab")
        self.process = subprocess.Popen(
            command,
            env=self._env,
            stdin=subprocess.DEVNULL,
            stdout=self._log,
            stderr=subprocess.STDOUT,
            start_new_session=os.name == "posix",
        )

    def _wait_ready(self) -> bool:
        assert self.process is not None
        deadline = time.monotonic() + self.startup_timeout
        with httpx.Client(base_url=self.url, timeout=5.0) as http:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    return False
                with contextlib.suppress(httpx.TransportError):
                    if http.get("/healthz").status_code == 200:
                        return True
                time.sleep(0.1)
        self._terminate()
        return False

    def log_tail(self, chars: int = 3000) -> str:
        """The end of the child's log."""
        if self._log is not None:
            self._log.flush()
        try:
            return self.log_path.read_text(errors="replace")[-chars:]
        except OSError:
            return ""

    def _terminate(self, timeout: float = 30.0) -> None:
        process = self.process
        if process is None or process.poll() is not None:
            return
        process.send_signal(signal.SIGTERM)
        try:
            process.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        except BaseException:  # a second Ctrl-C while it shuts down: do not leave it behind
            process.kill()
            process.wait()
            raise

    def stop(self) -> None:
        """Stop the child (SIGTERM, then SIGKILL after 30 s) and remove the temporary
        directory. Harmless when already stopped."""
        try:
            self._terminate()
        finally:
            if self._log is not None:
                self._log.close()
                self._log = None
            if self._tempdir is not None:
                self._tempdir.cleanup()
                self._tempdir = None
