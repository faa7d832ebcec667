"""The database tables of the gmmbo service, as SQLAlchemy 2 typed declarative models.

``studies``
    One row per study: its creation spec as JSON, a ``version`` bumped on every change to
    its trials, the number the next trial gets, and an optional GP ``model_state`` (warm
    start) tagged with the version of the data it was fitted to.
``trials``
    One row per trial, numbered ``0..n-1`` within its study.
``api_keys``
    The API keys of the owners of studies, by SHA-256 digest (a key itself is never
    stored): an owner is an id that keys are attached to, so a key can be rotated (a new
    one added, the old one revoked) without the owner losing its studies.
``idempotency_keys``
    A tell or attach sent with an ``Idempotency-Key`` header, per (study, owner, key): the
    request's fingerprint and the trial it wrote, in the transaction of the effect itself.

The Alembic migrations in ``migrations/versions`` create exactly these tables; a test
compares the migrated database with this metadata. Change both together: edit the models,
then add a migration (the next ``versions/NNNN_...``).
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, ClassVar, Final

from sqlalchemy import (
    JSON,
    CheckConstraint,
    DateTime,
    Dialect,
    ForeignKey,
    Index,
    Integer,
    MetaData,
    String,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

__all__ = [
    "FAILURE_REASONS",
    "TRIAL_SOURCES",
    "TRIAL_STATUSES",
    "ApiKeyRow",
    "Base",
    "IdempotencyKeyRow",
    "StudyRow",
    "TrialRow",
    "UTCDateTime",
]

#: Deterministic constraint names, so that migrations can refer to them on every backend.
NAMING_CONVENTION: Final = {
    "ix": "ix_%(table_name)s_%(column_0_N_name)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

TRIAL_STATUSES: Final = ("pending", "completed", "failed")
TRIAL_SOURCES: Final = ("ask", "attach")
#: Why a trial failed: its worker told so, or its lease ran out without a heartbeat.
FAILURE_REASONS: Final = ("reported", "lease_expired")

ID_LENGTH: Final = 32  # uuid4().hex
NAME_LENGTH: Final = 200
OWNER_LENGTH: Final = 128
WORKER_ID_LENGTH: Final = 128
IDEMPOTENCY_KEY_LENGTH: Final = 255
DIGEST_LENGTH: Final = 64  # SHA-256 hex
LABEL_LENGTH: Final = 200


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime on every backend.

    SQLite has no timezone type and returns naive datetimes; PostgreSQL returns them in the
    session's time zone. Both come back as aware UTC datetimes.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("UTCDateTime: refusing a naive datetime; pass an aware one")
        return value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base of the service's tables."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map: ClassVar[dict[Any, Any]] = {
        dict[str, Any]: JSON,
        datetime: UTCDateTime,
    }


class StudyRow(Base):
    """A study: what is optimised over (``spec``) and the state shared by its trials."""

    __tablename__ = "studies"

    id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    name: Mapped[str] = mapped_column(String(NAME_LENGTH))
    owner: Mapped[str | None] = mapped_column(String(OWNER_LENGTH), index=True)
    #: ``StudyCreate`` minus ``name``: space, objective, kernel, n_initial, seed.
    spec: Mapped[dict[str, Any]]
    created_at: Mapped[datetime]
    #: Bumped on every change to the study's trials (insert, finish); starts at 0.
    version: Mapped[int] = mapped_column(Integer, default=0)
    #: The number the next trial gets; also the number of trials so far.
    next_trial_number: Mapped[int] = mapped_column(Integer, default=0)
    #: GP hyperparameters for a warm start, fitted to the data at ``model_state_version``.
    model_state: Mapped[dict[str, Any] | None]
    model_state_version: Mapped[int | None] = mapped_column(Integer)


class TrialRow(Base):
    """A trial: one policy proposed by an ask (or attached), and its result once told."""

    __tablename__ = "trials"
    __table_args__ = (
        UniqueConstraint("study_id", "number"),
        Index(None, "study_id", "status", "worker_id"),
        Index(None, "status", "heartbeat_at"),  # the lease sweep over every study
        CheckConstraint(f"status IN {TRIAL_STATUSES!r}", name="status"),
        CheckConstraint(f"source IN {TRIAL_SOURCES!r}", name="source"),
    )

    id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    study_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("studies.id", ondelete="CASCADE")
    )
    number: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16))
    worker_id: Mapped[str | None] = mapped_column(String(WORKER_ID_LENGTH))
    policy: Mapped[dict[str, Any]]
    values: Mapped[dict[str, Any] | None]
    source: Mapped[str] = mapped_column(String(16))
    created_at: Mapped[datetime]
    finished_at: Mapped[datetime | None]
    #: Last sign of life from the worker evaluating a pending trial (for leases).
    heartbeat_at: Mapped[datetime | None]
    #: Of a failed trial: ``"reported"`` (told) or ``"lease_expired"``; else ``None``.
    failure_reason: Mapped[str | None] = mapped_column(String(16))
    #: Of an asked trial: what suggested it, ``"sobol"`` (the initial design) or ``"gp"``;
    #: ``None`` for attached trials and for trials asked before migration 0005.
    suggested_by: Mapped[str | None] = mapped_column(String(16))
    #: Of a trial the GP suggested: the fitted kernel of the model the ask used (for
    #: ``auto``, the one chosen then); ``None`` otherwise and before migration 0006.
    suggested_kernel: Mapped[str | None] = mapped_column(String(16))
    #: Of a completed trial told with standard errors (or episodes): metric -> standard
    #: error of its value; else ``None`` (and before migration 0007).
    sems: Mapped[dict[str, Any] | None]
    #: Of a completed trial told with episodes: metric -> the episodes' values (``values``
    #: holds their mean); else ``None``.
    episodes: Mapped[dict[str, Any] | None]


class IdempotencyKeyRow(Base):
    """A request sent with an ``Idempotency-Key``, and the trial it wrote.

    ``owner`` is ``""`` when the service runs without API keys (a primary-key column cannot
    be NULL). ``fingerprint`` is the SHA-256 of the canonical request (route and parsed
    body), so that a retry can be told from a different request reusing the key. No HTTP
    response is kept: the trial is finished, so rendering it again gives the first answer.
    """

    __tablename__ = "idempotency_keys"
    __table_args__ = (
        Index(None, "created_at"),  # pruning by age
        Index(None, "trial_id"),  # PostgreSQL checks the foreign key per deleted trial
    )

    study_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("studies.id", ondelete="CASCADE"), primary_key=True
    )
    owner: Mapped[str] = mapped_column(String(OWNER_LENGTH), primary_key=True)
    key: Mapped[str] = mapped_column(String(IDEMPOTENCY_KEY_LENGTH), primary_key=True)
    route: Mapped[str] = mapped_column(String(16))
    fingerprint: Mapped[str] = mapped_column(String(64))
    trial_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("trials.id", ondelete="CASCADE")
    )
    created_at: Mapped[datetime]


class ApiKeyRow(Base):
    """An API key of an owner: its SHA-256 ``digest``, and when it was revoked, if it was.

    ``owner`` is the id stored with the owner's studies (``studies.owner``). Rows are never
    deleted: a revoked key stays, so that it keeps answering 401 and is never re-imported
    from ``GMMBO_API_KEYS``.
    """

    __tablename__ = "api_keys"
    __table_args__ = (UniqueConstraint("digest"),)

    id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    owner: Mapped[str] = mapped_column(String(OWNER_LENGTH), index=True)
    digest: Mapped[str] = mapped_column(String(DIGEST_LENGTH))
    #: Whose key it is, in words (``gmmbo keys add --label``), or where it came from.
    label: Mapped[str | None] = mapped_column(String(LABEL_LENGTH))
    created_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]
