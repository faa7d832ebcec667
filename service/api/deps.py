"""Typed dependencies: a route reads like its signature."""

from __future__ import annotations

import hashlib
import hmac
from typing import Annotated

from fastapi import Depends, Header, Request

from gmmbo.service.api.errors import UnauthorizedError
from gmmbo.service.operations import StudyOperations
from gmmbo.service.settings import Settings


def get_operations(request: Request) -> StudyOperations:
    operations: StudyOperations = request.app.state.operations
    return operations


def get_settings_of_app(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def owner_of_key(key: str) -> str:
    """The owner id stored with a key's studies: a digest, so the key itself is never stored."""
    return hashlib.sha256(key.encode()).hexdigest()[:32]


def get_owner(request: Request) -> str | None:
    """The caller's owner id from ``Authorization: Bearer KEY`` or ``X-API-Key: KEY``.

    ``None`` when the service runs without keys (every study is visible).
    """
    settings: Settings = request.app.state.settings
    if settings.api_keys is None:
        return None
    header = request.headers.get("authorization", "")
    key = header[7:].strip() if header.lower().startswith("bearer ") else None
    key = key or request.headers.get("x-api-key")
    if not key:
        raise UnauthorizedError("an API key is required: send 'Authorization: Bearer KEY'")
    matched = False
    for known in settings.api_keys:
        # Constant time, and every key is compared, so timing does not tell which one matched.
        matched |= hmac.compare_digest(known.get_secret_value().encode(), key.encode())
    if not matched:
        raise UnauthorizedError("unknown API key")
    return owner_of_key(key)


#: The header that makes a tell or an attach safe to retry.
IDEMPOTENCY_KEY_HEADER = "Idempotency-Key"
IDEMPOTENCY_KEY_PATTERN = r"^[!-~]+$"  # visible ASCII, no spaces

OperationsDep = Annotated[StudyOperations, Depends(get_operations)]
SettingsDep = Annotated[Settings, Depends(get_settings_of_app)]
OwnerDep = Annotated[str | None, Depends(get_owner)]
IdempotencyKeyDep = Annotated[
    str | None,
    Header(
        alias=IDEMPOTENCY_KEY_HEADER,
        min_length=1,
        max_length=255,
        pattern=IDEMPOTENCY_KEY_PATTERN,
        description="A key unique to this request, e.g. a UUID (1 to 255 visible ASCII "
        "characters). A retry with the same key and body stores nothing new and gets the "
        "first response back (with `Idempotent-Replayed: true`); the same key with another "
        "body is 422. Keys are kept for 24 hours (`GMMBO_IDEMPOTENCY_KEY_RETENTION_SECONDS`).",
        examples=["5f0c4a7e-3b8d-4f7e-9a51-0c2d6f1e8b3a"],
    ),
]
