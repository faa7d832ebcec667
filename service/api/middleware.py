"""The service's middleware: request-body limits and labels, and request latency metrics.

``create_app`` (``gmmbo.service.app``) installs them; each is usable on its own.
"""

from __future__ import annotations

import email.message
import time
from collections.abc import Awaitable, Callable
from typing import Any

from fastapi import FastAPI, Request, Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from gmmbo.service.api.errors import UnsupportedMediaTypeError, error_response
from gmmbo.service.metrics import ServiceMetrics

__all__ = ["BodySizeLimit", "record_latency", "require_json_body"]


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

    A route dependency. Without it, FastAPI leaves such a body unparsed and answers 422
    "Input should be a valid dictionary", which blames the body's content for what is its
    label. A request without a body (no ``Content-Length`` or 0, not chunked) is left to
    the route.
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


def record_latency(app: FastAPI, metrics: ServiceMetrics) -> None:
    """Observe every request's duration in ``metrics.request_seconds``, labelled by method,
    route template (``"unmatched"`` for none: ids never become labels) and status."""

    @app.middleware("http")
    async def observe(
        request: Request, call_next: Callable[[Request], Awaitable[Response]]
    ) -> Response:
        start = time.perf_counter()
        response = await call_next(request)
        route: Any = request.scope.get("route")
        path = getattr(route, "path", "unmatched")
        metrics.request_seconds.labels(request.method, path, str(response.status_code)).observe(
            time.perf_counter() - start
        )
        return response
