"""Typed dependencies: a route reads like its signature."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Request

from gmmbo.service.api.keys import ApiKeys
from gmmbo.service.operations import StudyOperations
from gmmbo.service.settings import Settings


def get_operations(request: Request) -> StudyOperations:
    operations: StudyOperations = request.app.state.operations
    return operations


def get_settings_of_app(request: Request) -> Settings:
    settings: Settings = request.app.state.settings
    return settings


def get_api_keys(request: Request) -> ApiKeys:
    keys: ApiKeys = request.app.state.api_keys
    return keys


def get_owner(request: Request) -> str | None:
    """The caller's owner id from ``Authorization: Bearer KEY`` or ``X-API-Key: KEY``.

    ``None`` when the service runs without keys (every study is visible).
    """
    keys = get_api_keys(request)
    if not keys.required:
        return None
    header = request.headers.get("authorization", "")
    key = header[7:].strip() if header.lower().startswith("bearer ") else None
    return keys.owner_of(key or request.headers.get("x-api-key"))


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
