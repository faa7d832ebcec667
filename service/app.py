"""The FastAPI application: ``create_app(settings)`` wires settings, storage and routes."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any

import torch
from fastapi import FastAPI, Request, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.api.errors import error_response, install_error_handlers
from service.api.routes import health, studies, trials
from service.bo.suggest import AcquisitionSettings
from service.metrics import ServiceMetrics
from service.operations import StudyOperations
from service.settings import Settings
from service.storage import SQLStorage
from service.structured_logging import configure_logging

logger = logging.getLogger("gmmbo.app")


class BodySizeLimit:
    """Refuse bodies over ``limit`` bytes with 413, before the route reads them whole.

    Checks ``Content-Length`` up front; a chunked body is read (up to the limit) and replayed.
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._refuse(scope, receive, send)
            return
        if declared is not None:
            await self.app(scope, receive, send)
            return
        # No Content-Length (chunked): read the body here, up to the limit, and replay it.
        # Raising from inside the route's body read would surface as FastAPI's 400.
        chunks: list[bytes] = []
        received = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                break
            received += len(message.get("body", b""))
            if received > self.limit:
                await self._refuse(scope, receive, send)
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _refuse(self, scope: Scope, receive: Receive, send: Send) -> None:
        response = error_response(
            413, "payload_too_large", f"request body is over the limit of {self.limit} bytes"
        )
        await response(scope, receive, send)


def _set_torch_threads(threads: int) -> None:
    # GP tensors here are small: more intra-op threads than cores only adds synchronisation
    # (measured 3 ms vs 43 ms per marginal-likelihood step with 1 vs 2 threads on 2 cores).
    torch.set_num_threads(threads)
    # Raises when already set, or once parallel work has run in this process.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)


def create_app(
    settings: Settings | None = None,
    *,
    acquisition: AcquisitionSettings | None = None,
    background_fits: bool = True,
) -> FastAPI:
    """The service as an ASGI app.

    Args:
        settings: configuration (default: from ``GMMBO_*`` environment variables).
        acquisition: the acquisition optimiser's effort (tests turn it down).
        background_fits: refit GPs after tells on a background thread.
    """
    settings = settings or Settings()
    configure_logging(settings.log_level)
    _set_torch_threads(settings.torch_threads)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        storage = SQLStorage.from_settings(settings)
        storage.upgrade_schema()
        app.state.operations = StudyOperations(
            storage, settings, acquisition=acquisition, background_fits=background_fits
        )
        app.state.operations.on_fit = app.state.metrics.fit_seconds.observe
        logger.info("service started", extra={"database": settings.database_url_for_logs})
        try:
            yield
        finally:
            app.state.operations.close()
            storage.close()
            logger.info("service stopped")

    app = FastAPI(
        title="gmmbo",
        version="0.1.0",
        summary="Bayesian optimisation of Gaussian-mixture-model robot policies",
        description=(
            "Create a study with a GMM policy space, then ask for policies, evaluate them "
            "(rollouts), and tell the results. The GP compares policies with the probability "
            "product kernel."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = ServiceMetrics()
    install_error_handlers(app)
    for router in (studies.router, trials.router, health.router):
        app.include_router(router)

    @app.middleware("http")
    async def record_latency(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        start = time.perf_counter()
        response = await call_next(request)
        route: Any = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        app.state.metrics.request_seconds.labels(
            request.method, path, str(response.status_code)
        ).observe(time.perf_counter() - start)
        return response

    app.add_middleware(BodySizeLimit, limit=settings.max_body_bytes)
    return app
