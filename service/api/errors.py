"""The one place where errors become HTTP responses.

Every error body is ``gmmbo.client.schema.ErrorBody``: ``{error, detail, field}``.

=================================  ======  ============================================
error                              status  when
=================================  ======  ============================================
``NotFoundError``                  404     no such study or trial (or not yours)
``ConflictError``                  409     contradicts stored state; too many pending
``InvalidInputError``              422     a value is malformed; ``field`` names it
request validation (pydantic)      422     the body does not parse; ``field`` is its path
``PayloadTooLargeError``           413     body over ``max_body_bytes``
``UnsupportedMediaTypeError``      415     a body whose ``Content-Type`` is not JSON
a body JSON cannot decode          422     ``invalid_json`` (FastAPI would say 400)
``UnauthorizedError``              401     missing or unknown API key
``UnavailableError``               503     database unreachable or locked; retry
``ModelFittingError``              503     no GP fit converged; retry after more data
anything else                      500     a bug: logged with its traceback
=================================  ======  ============================================

``gmmbo.service.api.openapi`` declares the statuses every route shares (401, 413, 415, 503)
in the OpenAPI document, and this module's ``ErrorBody`` for each of them.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from gmmbo.client.schema import ErrorBody
from gmmbo.service.bo.errors import BOError, InvalidPolicyError, ModelFittingError
from gmmbo.service.errors import (
    ConflictError,
    GmmboError,
    InvalidInputError,
    NotFoundError,
    PayloadTooLargeError,
    UnavailableError,
)

logger = logging.getLogger("gmmbo.api")


class UnauthorizedError(GmmboError):
    """No API key, or one the service does not know."""

    default_code = "unauthorized"


class UnsupportedMediaTypeError(GmmboError):
    """A request body that is not declared as JSON (``Content-Type``)."""

    default_code = "unsupported_media_type"


STATUS_OF: dict[type[Exception], int] = {
    NotFoundError: 404,
    ConflictError: 409,
    InvalidInputError: 422,
    InvalidPolicyError: 422,
    PayloadTooLargeError: 413,
    UnsupportedMediaTypeError: 415,
    UnauthorizedError: 401,
    UnavailableError: 503,
    ModelFittingError: 503,
}


def status_of(error: Exception) -> int:
    for cls in type(error).__mro__:
        if cls in STATUS_OF:
            return STATUS_OF[cls]
    return 500


def error_response(
    status: int,
    code: str,
    detail: str,
    field: str | None = None,
    headers: Mapping[str, str] | None = None,
) -> JSONResponse:
    body = ErrorBody(error=code, detail=detail, field=field).model_dump()
    headers = dict(headers or {})
    if status == 401:
        headers.setdefault("WWW-Authenticate", 'Bearer realm="gmmbo"')
    if status == 503:
        headers.setdefault("Retry-After", "1")
    return JSONResponse(body, status_code=status, headers=headers or None)


def _location(loc: tuple[int | str, ...]) -> str:
    """``("body", "policy", "means", 2)`` -> ``"policy.means[2]"``."""
    parts: list[str] = []
    for item in loc:
        if item in ("body", "query", "path", "header"):
            continue
        if isinstance(item, int):
            parts.append(f"[{item}]")
        elif str(item).startswith(("function-after", "function-before", "list[", "dict[")):
            continue  # pydantic's validator and union tags, not fields
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _field_and_detail(field: str | None, message: str) -> tuple[str | None, str]:
    """Join pydantic's location with our validators' messages, which name the field.

    Our validators say e.g. ``"covariances[1]: not positive definite"`` where pydantic's
    location is ``policy.covariances``: the result is the field ``policy.covariances[1]``
    and the detail ``"policy.covariances[1]: not positive definite"``.
    """
    named, sep, rest = message.partition(":")
    if field is None:  # a validator of the whole body
        return (named if sep and _NAMED_FIELD.fullmatch(named) else None), message
    parent, _, last = field.rpartition(".")
    if sep and _NAMED_FIELD.fullmatch(named):
        if named == last or named.startswith(last + "["):  # a field validator: same field
            full = f"{parent}.{named}" if parent else named
        else:  # a model validator: the field names a child of the model at `field`
            full = f"{field}.{named}"
        return full, f"{full}:{rest}"
    return field, f"{field}: {message}"


_NAMED_FIELD = re.compile(r"[A-Za-z_]\w*(\[[^\]]*\])*(\.[A-Za-z_]\w*(\[[^\]]*\])*)*")

#: A 422's detail lists this many of the body's problems, then counts the rest.
MAX_PROBLEMS_SHOWN = 8

_HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})


def _allowed_methods(request: Request) -> str | None:
    """The ``Allow`` header of a 405: every method the OpenAPI document lists for the path.

    Starlette's own names only the methods of the first route whose path matches, so
    ``POST /v1/studies`` (create) hid ``GET /v1/studies`` (list). ``None`` for a path the
    document does not list (``/docs``, say).
    """
    document = request.app.openapi()
    for template, operations in document.get("paths", {}).items():
        pattern = "/".join(
            "[^/]+" if segment.startswith("{") else re.escape(segment)
            for segment in template.split("/")
        )
        if re.fullmatch(pattern, request.url.path):
            methods = {method.upper() for method in operations if method in _HTTP_METHODS}
            if "GET" in methods:
                methods.add("HEAD")  # Starlette answers HEAD wherever it answers GET
            return ", ".join(sorted(methods))
    return None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(GmmboError)
    async def gmmbo_error(_: Request, exc: GmmboError) -> JSONResponse:
        return error_response(status_of(exc), exc.code, exc.message, getattr(exc, "field", None))

    @app.exception_handler(BOError)
    async def bo_error(_: Request, exc: BOError) -> JSONResponse:
        return error_response(status_of(exc), exc.code, exc.message, exc.field)

    @app.exception_handler(RequestValidationError)
    async def validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        if first.get("type") == "json_invalid":
            where = first.get("loc", ())
            position = (
                f" (at character {where[-1]})" if where and isinstance(where[-1], int) else ""
            )
            return error_response(422, "invalid_json", f"the body is not valid JSON{position}")
        if not _location(tuple(first.get("loc", ()))) and first.get("type") == "missing":
            return error_response(422, "invalid_input", "the request needs a JSON body")
        # Every problem, so that one round trip fixes them all (`{}` lacks three fields);
        # `field` is the first one's.
        problems = [
            _field_and_detail(
                _location(tuple(error.get("loc", ()))) or None,
                str(error.get("msg", "invalid request")).removeprefix("Value error, "),
            )
            for error in errors or [first]
        ]
        details = list(dict.fromkeys(detail for _, detail in problems))
        shown = "; ".join(details[:MAX_PROBLEMS_SHOWN])
        if len(details) > MAX_PROBLEMS_SHOWN:
            shown += f" (and {len(details) - MAX_PROBLEMS_SHOWN} more)"
        return error_response(422, "invalid_input", shown, problems[0][0])

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        if exc.status_code == 400 and exc.__cause__ is not None:
            # FastAPI's 400 for a JSON body its decoder choked on (not UTF-8, nested deeper
            # than Python's recursion limit): a body that is not JSON, like any other.
            why = {UnicodeDecodeError: "it is not UTF-8 text", RecursionError: "nested too deeply"}
            reason = why.get(type(exc.__cause__), "it cannot be decoded")
            return error_response(422, "invalid_json", f"the body is not valid JSON ({reason})")
        code = {404: "not_found", 405: "method_not_allowed", 415: "unsupported_media_type"}.get(
            exc.status_code, "http_error"
        )
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            headers["Allow"] = _allowed_methods(request) or headers.get("Allow", "")
        return error_response(exc.status_code, code, str(exc.detail), headers=headers)

    @app.exception_handler(Exception)
    async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error", extra={"path": request.url.path})
        return error_response(500, "internal_error", "internal error; it has been logged")
