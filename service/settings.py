"""The service's settings, one class fed by ``GMMBO_*`` environment variables and flags.

``Settings()`` reads the environment (``GMMBO_DATABASE_URL``, ``GMMBO_PORT``, ...);
keyword arguments override it, which is how ``gmmbo serve --port 9000`` and tests pass
values. There is no module-level instance: the application reads its settings once at
start-up (``get_settings()``) and hands them down.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from gmmbo.client.schema import AskRequest
from gmmbo.service.errors import InvalidInputError
from gmmbo.service.storage.base import DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS
from gmmbo.service.storage.engine import DEFAULT_SQLITE_BUSY_TIMEOUT_MS, normalise_database_url

__all__ = ["MIN_API_KEY_LENGTH", "Settings", "get_settings"]

LogLevel = Literal["debug", "info", "warning", "error", "critical"]

#: Shorter API keys are refused: they can be guessed.
MIN_API_KEY_LENGTH = 16


def _wire_max_ask_count() -> int:
    """The largest ``count`` the wire schema lets an ask request."""
    for constraint in AskRequest.model_fields["count"].metadata:
        limit = getattr(constraint, "le", None)
        if isinstance(limit, int):
            return limit
    raise RuntimeError("AskRequest.count has no upper bound")  # pragma: no cover


class Settings(BaseSettings):
    """Everything the service can be configured with.

    Attributes:
        environment: ``"production"`` refuses to start without API keys.
        database_url: ``sqlite:///path/to/file.db`` (embedded, one process writing at a
            time) or ``postgresql://user:password@host/db`` (several replicas).
            ``postgresql://`` is normalised to the psycopg 3 driver.
        host: Interface to listen on.
        port: TCP port (0: let the operating system pick one).
        log_level: Logging level of the service.
        max_body_bytes: Largest request body accepted.
        max_ask_count: Most trials one ask may request (at most the wire schema's limit).
        max_pending_per_study: Most pending trials a study may have at once.
        trial_lease_seconds: A pending trial without a heartbeat for this long expires:
            it is marked failed (``failure_reason`` ``"lease_expired"``) and a late tell
            gets 409 ``trial_expired``. ``None``: pending trials never expire.
        idempotency_key_retention_seconds: How long a request's ``Idempotency-Key``
            answers its retries with the trial it wrote (default 24 h); older keys are
            pruned and count as new.
        gp_cache_size: How many studies' fitted GPs are kept in memory (0: none; every ask
            then fits its study's GP, warm-started from the hyperparameters saved in the
            database, and no background refits run, since nothing would keep them).
        torch_threads: Threads torch may use per process.
        gp_fit_mode: Where background GP fits run: ``"process"`` (a worker process, so a
            fit never competes with asks for the interpreter lock) or ``"thread"``.
        api_keys: Keys accepted in requests, imported at start-up into the database's
            keys (each as a key of the owner its studies were created under; one revoked
            with ``gmmbo keys revoke`` stays revoked). ``None``: no keys besides those
            ``gmmbo keys add`` stored; without any, no authentication. From the
            environment either a JSON list or a comma-separated string.
        sqlite_busy_timeout_ms: How long a SQLite writer waits for the write lock held by
            another connection or process before the request fails as unavailable.
        acquisition_effort: How hard each ask optimises the acquisition function and each
            fit the GP's hyperparameters: ``"default"``, or ``"fast"`` (2 restarts, 32 raw
            samples, 15 iterations, 1 fit restart: for test and ``--quick`` benchmark
            servers, where the suggestions' quality is not what is measured).
        prepared_max_lag: Prepared suggestions (``gmmbo.service.prepared``): while several
            trials are pending, the next asks are computed in the background and served
            as long as at most this many of the trials they treated as pending have
            finished since (their real values then replace the GP's belief at the next
            computation). ``0``: nothing is prepared; every ask computes its own.
        parallel_fit_lag: With two or more trials pending (several workers), the share of
            the observations the hyperparameters an ask carries over may not have seen
            before the ask waits for a fit (``gmmbo.service.model_cache.allowed_fit_lag``).
            The default, 0.1, a single worker's, is off; 0.5 cut the 8-worker stress run's
            model waits (docs/stress-phases) but its cost in rollouts is not yet measured.
    """

    model_config = SettingsConfigDict(
        env_prefix="GMMBO_",
        extra="forbid",
        validate_default=True,
        hide_input_in_errors=True,
    )

    environment: Literal["development", "production"] = "development"
    database_url: str = "sqlite:///./gmmbo.db"
    host: str = Field(default="127.0.0.1", min_length=1)
    port: int = Field(default=8000, ge=0, le=65535)
    log_level: LogLevel = "info"
    max_body_bytes: int = Field(default=1024 * 1024, ge=1024, le=256 * 1024 * 1024)
    max_ask_count: int = Field(default=64, ge=1)
    max_pending_per_study: int = Field(default=256, ge=1)
    trial_lease_seconds: float | None = Field(default=None, gt=0)
    idempotency_key_retention_seconds: float = Field(
        default=DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS, gt=0
    )
    gp_cache_size: int = Field(default=64, ge=0)
    torch_threads: int = Field(default=1, ge=1)
    gp_fit_mode: Literal["process", "thread"] = "process"
    api_keys: Annotated[list[SecretStr] | None, NoDecode] = None
    sqlite_busy_timeout_ms: int = Field(default=DEFAULT_SQLITE_BUSY_TIMEOUT_MS, ge=0)
    acquisition_effort: Literal["default", "fast"] = "default"
    prepared_max_lag: int = Field(default=4, ge=0, le=64)
    parallel_fit_lag: float = Field(default=0.1, ge=0.0, lt=1.0)

    @field_validator("database_url")
    @classmethod
    def _normalise_database_url(cls, value: str) -> str:
        try:
            url = normalise_database_url(value)
        except InvalidInputError as exc:
            raise ValueError(exc.message.removeprefix("database_url: ")) from None
        return url.render_as_string(hide_password=False)

    @field_validator("log_level", mode="before")
    @classmethod
    def _lowercase_log_level(cls, value: Any) -> Any:
        return value.lower() if isinstance(value, str) else value

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_api_keys(cls, value: Any) -> Any:
        # From the environment: '["k1", "k2"]' or "k1,k2"; an empty string means none.
        if isinstance(value, str):
            text = value.strip()
            if not text:
                return None
            if text.startswith("["):
                return json.loads(text)
            return [key.strip() for key in text.split(",") if key.strip()]
        return value

    @field_validator("api_keys")
    @classmethod
    def _check_api_keys(cls, value: list[SecretStr] | None) -> list[SecretStr] | None:
        if value is None:
            return None
        if not value:
            raise ValueError("give at least one key, or leave GMMBO_API_KEYS unset")
        for index, key in enumerate(value):
            if len(key.get_secret_value()) < MIN_API_KEY_LENGTH:
                raise ValueError(
                    f"key {index} is shorter than {MIN_API_KEY_LENGTH} characters; "
                    "use a random key, e.g. `python -c 'import secrets; "
                    "print(secrets.token_urlsafe(32))'`"
                )
        return value

    @field_validator("max_ask_count")
    @classmethod
    def _check_max_ask_count(cls, value: int) -> int:
        wire_limit = _wire_max_ask_count()
        if value > wire_limit:
            raise ValueError(
                f"must be at most {wire_limit}, the largest count the API accepts in an ask"
            )
        return value

    @model_validator(mode="after")
    def _refuse_insecure_production(self) -> Settings:
        if self.environment == "production" and self.api_keys is None:
            raise ValueError(
                "GMMBO_API_KEYS must be set when GMMBO_ENVIRONMENT is production "
                "(the API would otherwise be open to anyone who can reach it)"
            )
        return self

    @property
    def database_url_for_logs(self) -> str:
        """``database_url`` with any password masked."""
        return normalise_database_url(self.database_url).render_as_string(hide_password=True)

    @property
    def is_sqlite(self) -> bool:
        """Whether the database is a SQLite file."""
        return self.database_url.startswith("sqlite")


def get_settings(**overrides: Any) -> Settings:
    """Read the settings from the environment, with ``overrides`` taking precedence.

    Reads anew on every call (nothing is cached), so tests can change the environment or
    pass overrides freely.
    """
    return Settings(**overrides)
