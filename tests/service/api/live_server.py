"""A real uvicorn server on loopback, in a thread of the test process, for httpx clients.

Starlette's ``TestClient`` warns about its httpx dependency (warnings are errors here), and
a real server also exercises what an in-process transport skips: the socket, HTTP parsing,
chunked bodies, the application's lifespan. ``LiveServer`` binds port 0 itself, so the
operating system picks a free port and no two tests collide.
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import httpx
import uvicorn

from gmmbo.service.app import create_app
from gmmbo.service.bo.suggest import FAST_ACQUISITION, AcquisitionSettings
from gmmbo.service.settings import Settings

STARTUP_TIMEOUT_SECONDS = 30.0


class LiveServer:
    """``create_app(settings)`` served by uvicorn on ``127.0.0.1:<free port>`` in a thread."""

    def __init__(
        self,
        settings: Settings,
        *,
        # Every API test's effort; None: that of settings.acquisition_effort.
        acquisition: AcquisitionSettings | None = FAST_ACQUISITION,
        background_fits: bool = False,
    ) -> None:
        self.settings = settings
        self.app = create_app(settings, acquisition=acquisition, background_fits=background_fits)
        # IPPROTO_TCP, not the default 0: asyncio sets TCP_NODELAY only on sockets that say
        # they are TCP, and without it every response waits out a delayed ACK (~40 ms).
        self._socket = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        self._socket.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._socket.bind(("127.0.0.1", 0))
        self.port: int = self._socket.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(
            self.app, log_level="warning", access_log=False, lifespan="on", ws="none"
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._socket]}, daemon=True
        )

    def start(self) -> None:
        self._thread.start()
        deadline = time.monotonic() + STARTUP_TIMEOUT_SECONDS
        while not self._server.started:
            if not self._thread.is_alive():
                raise RuntimeError("the server thread exited during start-up")
            if time.monotonic() > deadline:
                raise RuntimeError(f"the server did not start in {STARTUP_TIMEOUT_SECONDS} s")
            time.sleep(0.01)

    def stop(self) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=60)
        self._socket.close()
        if self._thread.is_alive():
            raise RuntimeError("the server thread did not stop")

    def client(self, **kwargs: Any) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=120.0, **kwargs)


def service_settings(database_url: str, **overrides: Any) -> Settings:
    """Settings of a test server: no API keys, quiet logs, GP fits on a thread (no worker
    process to spawn per test) unless ``overrides`` say otherwise."""
    values: dict[str, Any] = {"database_url": database_url, "log_level": "warning"}
    values |= {"api_keys": None, "gp_fit_mode": "thread"}
    return Settings(**(values | overrides))


@contextmanager
def live_server(settings: Settings, **kwargs: Any) -> Iterator[LiveServer]:
    """A started ``LiveServer``, stopped on exit."""
    server = LiveServer(settings, **kwargs)
    server.start()
    try:
        yield server
    finally:
        server.stop()
