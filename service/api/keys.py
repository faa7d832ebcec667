"""API keys: which owner a request's key belongs to.

An **owner** is an id stored with its studies (``studies.owner``); **keys** are attached to
owners in the storage (``api_keys``, by SHA-256 digest), so that a key can be rotated: add a
new key to the owner (``gmmbo keys add --owner ID``), move the clients over, revoke the old
one (``gmmbo keys revoke KEY_ID``). The owner, and so its studies, stays.

``GMMBO_API_KEYS`` keeps working: each key listed there is added at start-up, if the storage
does not know it yet, as a key of the owner id its studies were created under before keys
had owners (``configured_owner``: the first 32 hex digits of the key's SHA-256). A key
revoked since stays revoked, even while it is still listed.

Authentication is on when ``GMMBO_API_KEYS`` is set or the storage holds any key (revoked
ones too: revoking every key must not open the service); it is decided once, at start-up.
"""

from __future__ import annotations

import hashlib
import secrets
import threading
import uuid

from gmmbo.service.api.errors import UnauthorizedError
from gmmbo.service.settings import Settings
from gmmbo.service.storage import ApiKeyRecord, Storage

__all__ = [
    "ApiKeys",
    "configured_owner",
    "import_configured_keys",
    "key_digest",
    "new_key",
    "new_owner",
]


def key_digest(key: str) -> str:
    """What the storage keeps of a key: its SHA-256, hex (keys are random, so unsalted)."""
    return hashlib.sha256(key.encode()).hexdigest()


def configured_owner(key: str) -> str:
    """The owner id of a ``GMMBO_API_KEYS`` key: the id studies created under it got before
    keys had owners (the first 32 hex digits of its digest), so they stay its owner's."""
    return key_digest(key)[:32]


def new_key() -> str:
    """A fresh random API key (256 bits, URL-safe)."""
    return secrets.token_urlsafe(32)


def new_owner() -> str:
    """A fresh owner id (uuid4 hex, like study ids)."""
    return uuid.uuid4().hex


def import_configured_keys(storage: Storage, settings: Settings) -> None:
    """Add the keys of ``GMMBO_API_KEYS`` the storage does not know yet (see the module)."""
    for index, key in enumerate(settings.api_keys or ()):
        secret = key.get_secret_value()
        storage.add_api_key(
            configured_owner(secret),
            key_digest(secret),
            label=f"GMMBO_API_KEYS #{index + 1}",
            exist_ok=True,
        )


class ApiKeys:
    """The owner of a request's key, looked up in the storage on every request (so that a
    revocation holds at once, on every replica).

    Args:
        storage: Where the keys are.
        settings: Its ``api_keys`` are imported by ``start()``.
    """

    def __init__(self, storage: Storage, settings: Settings) -> None:
        self._storage = storage
        self._settings = settings
        self._required: bool | None = None
        self._lock = threading.Lock()

    def start(self) -> None:
        """Import ``GMMBO_API_KEYS`` and decide whether requests need a key (the service
        calls it at start-up; ``required`` does if nobody did)."""
        with self._lock:
            if self._required is None:
                import_configured_keys(self._storage, self._settings)
                self._required = self._settings.api_keys is not None or bool(
                    self._storage.list_api_keys()
                )

    @property
    def required(self) -> bool:
        """Whether requests need a key (see the module)."""
        if self._required is None:
            self.start()
        return bool(self._required)

    def owner_of(self, key: str | None) -> str | None:
        """The owner id ``key`` authenticates as; ``None`` when no key is required.

        Raises:
            UnauthorizedError: Keys are required and ``key`` is missing, unknown or revoked.
        """
        if not self.required:
            return None
        if not key:
            raise UnauthorizedError("an API key is required: send 'Authorization: Bearer KEY'")
        record: ApiKeyRecord | None = self._storage.find_api_key(key_digest(key))
        if record is None:
            raise UnauthorizedError("unknown API key")
        if record.revoked_at is not None:
            raise UnauthorizedError(
                f"this API key was revoked at {record.revoked_at:%Y-%m-%dT%H:%M:%S}Z; "
                "use the key that replaced it"
            )
        return record.owner
