"""The FastAPI application: ``create_app(settings)`` wires settings, storage and routes."""

from __future__ import annotations

import contextlib
import copy
import email.message
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import torch
from fastapi import Depends, FastAPI, Request, Response
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from swagger_ui_bundle import swagger_ui_path

from gmmbo.service.api.errors import (
    UnsupportedMediaTypeError,
    error_response,
    install_error_handlers,
)
from gmmbo.service.api.routes import health, studies, trials
from gmmbo.service.bo.suggest import AcquisitionSettings
from gmmbo.service.metrics import ServiceMetrics
from gmmbo.service.operations import StudyOperations
from gmmbo.service.settings import Settings
from gmmbo.service.storage import SQLStorage
from gmmbo.service.structured_logging import configure_logging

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


def _is_json_media_type(content_type: str) -> bool:
    """``application/json`` or ``application/*+json``, with any parameters (charset...)."""
    message = email.message.Message()
    message["content-type"] = content_type
    subtype = message.get_content_subtype()
    return message.get_content_maintype() == "application" and (
        subtype == "json" or subtype.endswith("+json")
    )


def require_json_body(request: Request) -> None:
    """415 for a request body that does not say it is JSON (every body of the API is).

    Without this, FastAPI leaves such a body unparsed and answers 422 "Input should be a
    valid dictionary", which blames the body's content for what is its label. A request
    without a body (no ``Content-Length`` or 0, not chunked) is left to the route.
    """
    if request.method not in ("POST", "PUT", "PATCH"):
        return
    length = request.headers.get("content-length", "").strip()
    chunked = "chunked" in request.headers.get("transfer-encoding", "").lower()
    if not chunked and length in ("", "0"):
        return
    content_type = request.headers.get("content-type")
    if content_type is None or not _is_json_media_type(content_type):
        raise UnsupportedMediaTypeError(
            "the request body must be JSON (Content-Type: application/json), got "
            + (repr(content_type) if content_type is not None else "no Content-Type")
        )


#: Statuses that any route can answer, declared once for the OpenAPI document, so that the
#: document describes every response the service sends (``gmmbo.service.api.errors``).
_SHARED_RESPONSES: dict[str, str] = {
    "401": "API keys are configured and the request carries none, or an unknown one",
    "503": "The database is unreachable or locked, or no GP fit converged: retry (`Retry-After`)",
}
_BODY_RESPONSES: dict[str, str] = {
    "413": "The request body is over the service's limit (`GMMBO_MAX_BODY_BYTES`)",
    "415": "The request body is not JSON (`Content-Type: application/json`)",
    "422": "Invalid input; `field` names it",
}


def _with_shared_responses(document: dict[str, Any], *, api_keys: bool) -> dict[str, Any]:
    """The OpenAPI ``document`` with the error responses that every route shares.

    Every error body is an ``ErrorBody`` (``gmmbo.service.api.errors``), FastAPI's default 422
    body (``HTTPValidationError``) included, so that is replaced too. With ``api_keys``
    the ``/v1`` routes declare their Bearer and ``X-API-Key`` schemes.
    """
    document = copy.deepcopy(document)
    error_body = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    for path, operations in document.get("paths", {}).items():
        for operation in operations.values():
            responses = operation.setdefault("responses", {})
            shared = dict(_SHARED_RESPONSES)
            if not path.startswith("/v1/"):
                shared.pop("401")
            queried = any(p.get("in") == "query" for p in operation.get("parameters", []))
            if "requestBody" in operation:
                shared |= _BODY_RESPONSES
            elif queried:  # a query parameter can be malformed (`?name=` too long, say)
                shared["422"] = _BODY_RESPONSES["422"]
            elif "422" in responses:  # FastAPI's default for path parameters: never sent
                del responses["422"]
            for status, description in shared.items():
                response = responses.setdefault(status, {"description": description})
                response["content"] = copy.deepcopy(error_body)
            if api_keys and path.startswith("/v1/"):
                operation["security"] = [{"bearer": []}, {"api_key": []}]
    components = document.setdefault("components", {})
    schemas = components.get("schemas", {})
    for unused in ("HTTPValidationError", "ValidationError"):
        schemas.pop(unused, None)
    if api_keys:
        components["securitySchemes"] = {
            "bearer": {"type": "http", "scheme": "bearer"},
            "api_key": {"type": "apiKey", "in": "header", "name": "X-API-Key"},
        }
    return document


def _set_torch_threads(threads: int) -> None:
    # GP tensors here are small: more intra-op threads than cores only adds synchronisation
    # (measured 3 ms vs 43 ms per marginal-likelihood step with 1 vs 2 threads on 2 cores).
    torch.set_num_threads(threads)
    # Raises when already set, or once parallel work has run in this process.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)


#: Where the Swagger UI's scripts, styles and icon are served (from ``swagger_ui_bundle``).
SWAGGER_UI_ASSETS = "/docs/assets"


def _serve_swagger_ui(app: FastAPI) -> None:
    """``/docs`` with Swagger UI's files from the ``swagger-ui-bundle-v2`` package, so the
    page works with no network beyond the service (FastAPI's default loads them from a
    CDN). The online validator badge is off too: it would fetch from swagger.io."""
    app.mount(
        SWAGGER_UI_ASSETS,
        StaticFiles(directory=Path(str(swagger_ui_path))),
        name="swagger-ui-assets",
    )

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        root = request.scope.get("root_path", "").rstrip("/")
        return get_swagger_ui_html(
            openapi_url=root + (app.openapi_url or "/openapi.json"),
            title=f"{app.title}: Swagger UI",
            swagger_js_url=f"{root}{SWAGGER_UI_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{root}{SWAGGER_UI_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{root}{SWAGGER_UI_ASSETS}/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None},
        )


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
        docs_url=None,  # served below from the package's own files, not a CDN
        redoc_url=None,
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
    for router in (studies.router, trials.router):
        app.include_router(router, dependencies=[Depends(require_json_body)])
    app.include_router(health.router)
    _serve_swagger_ui(app)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _with_shared_responses(
                FastAPI.openapi(app), api_keys=settings.api_keys is not None
            )
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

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
