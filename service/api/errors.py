"""The one place where errors become HTTP responses.

Every error body is ``client.schema.ErrorBody``: ``{error, detail, field}``.

=================================  ======  ============================================
error                              status  when
=================================  ======  ============================================
``NotFoundError``                  404     no such study or trial (or not yours)
``ConflictError``                  409     contradicts stored state; too many pending
``InvalidInputError``              422     a value is malformed; ``field`` names it
request validation (pydantic)      422     the body does not parse; ``field`` is its path
``PayloadTooLargeError``           413     body over ``max_body_bytes``
``UnauthorizedError``              401     missing or unknown API key
``UnavailableError``               503     database unreachable or locked; retry
``ModelFittingError``              503     no GP fit converged; retry after more data
anything else                      500     a bug: logged with its traceback
=================================  ======  ============================================
"""

from __future__ import annotations

import logging
import re

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from client.schema import ErrorBody
from service.bo.errors import BOError, InvalidPolicyError, ModelFittingError
from service.errors import (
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


STATUS_OF: dict[type[Exception], int] = {
    NotFoundError: 404,
    ConflictError: 409,
    InvalidInputError: 422,
    InvalidPolicyError: 422,
    PayloadTooLargeError: 413,
    UnauthorizedError: 401,
    UnavailableError: 503,
    ModelFittingError: 503,
}


def status_of(error: Exception) -> int:
    for cls in type(error).__mro__:
        if cls in STATUS_OF:
            return STATUS_OF[cls]
    return 500


def error_response(status: int, code: str, detail: str, field: str | None = None) -> JSONResponse:
    body = ErrorBody(error=code, detail=detail, field=field).model_dump()
    headers = {"WWW-Authenticate": 'Bearer realm="gmmbo"'} if status == 401 else None
    if status == 503:
        headers = {"Retry-After": "1"}
    return JSONResponse(body, status_code=status, headers=headers)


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


_NAMED_FIELD = re.compile(r"[A-Za-z_]\w*(\[[^\]]*\])*")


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
        field = _location(tuple(first.get("loc", ()))) or None
        message = str(first.get("msg", "invalid request")).removeprefix("Value error, ")
        field, detail = _field_and_detail(field, message)
        if len(errors) > 1:
            detail += f" (and {len(errors) - 1} more problem{'s' if len(errors) > 2 else ''})"
        return error_response(422, "invalid_input", detail, field)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed", 415: "unsupported_media_type"}.get(
            exc.status_code, "http_error"
        )
        return error_response(exc.status_code, code, str(exc.detail))

    @app.exception_handler(Exception)
    async def unexpected_error(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error", extra={"path": request.url.path})
        return error_response(500, "internal_error", "internal error; it has been logged")
