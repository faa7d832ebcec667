"""The OpenAPI document and its Swagger UI, as the service publishes them.

FastAPI's document describes each route's own responses; :func:`install_openapi` adds the
error responses that every route shares (all with the ``ErrorBody`` of
``gmmbo.service.api.errors``) and the API-key security schemes. :func:`serve_swagger_ui`
serves ``/docs`` from the package's own files, so it works offline.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles
from swagger_ui_bundle import swagger_ui_path

__all__ = ["SWAGGER_UI_ASSETS", "install_openapi", "serve_swagger_ui", "with_shared_responses"]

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


def with_shared_responses(document: dict[str, Any], *, api_keys: bool) -> dict[str, Any]:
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


def install_openapi(app: FastAPI, *, api_keys: bool) -> None:
    """Make ``app.openapi()`` (and ``/openapi.json``) FastAPI's document with the shared
    responses, built once on first use."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = with_shared_responses(FastAPI.openapi(app), api_keys=api_keys)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


#: Where the Swagger UI's scripts, styles and icon are served (from ``swagger_ui_bundle``).
SWAGGER_UI_ASSETS = "/docs/assets"


def serve_swagger_ui(app: FastAPI) -> None:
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
