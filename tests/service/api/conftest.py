"""Fixtures of the HTTP tests: a live service on each database backend, and a client.

``server`` serves ``create_app`` with uvicorn on loopback, on the empty database that
``database_url`` (``tests/service/conftest.py``) gives for each backend, with background
fits on (the production configuration). Tests that need other settings build their own
``live_server(service_settings(database_url, ...))``.
"""

from __future__ import annotations

from collections.abc import Iterator

import httpx
import pytest

from tests.service.api.live_server import LiveServer, live_server, service_settings


@pytest.fixture
def server(database_url: str) -> Iterator[LiveServer]:
    """The service on this backend's empty database."""
    with live_server(service_settings(database_url), background_fits=True) as running:
        yield running


@pytest.fixture
def client(server: LiveServer) -> Iterator[httpx.Client]:
    with server.client() as opened:
        yield opened
