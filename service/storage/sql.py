"""``Storage`` on SQLite or PostgreSQL, from the same code, chosen by URL.

Every public method runs one short transaction through one of two session factories:

* reads: SQLite ``BEGIN`` (in WAL mode a reader sees one consistent snapshot and never
  blocks or is blocked by the writer); PostgreSQL ``REPEATABLE READ, READ ONLY``, so the
  statements of one call all see the same snapshot.
* writes: SQLite ``BEGIN IMMEDIATE``, which takes the database's single write lock before
  the first read, so read-then-write is serialised across threads and processes (others
  wait up to ``busy_timeout``); PostgreSQL ``READ COMMITTED`` with ``SELECT ... FOR UPDATE``
  on the study row, which serialises the writers of one study while other studies proceed.
  After the lock is granted each statement sees everything committed before it, so the
  study's ``next_trial_number`` and ``version`` are current.

The same SQLAlchemy statements serve both: ``with_for_update()`` renders ``FOR UPDATE`` on
PostgreSQL and nothing on SQLite, where the lock is already held.
"""

from __future__ import annotations

import re
import uuid
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import ColumnElement, Engine, func, select
from sqlalchemy.engine import URL
from sqlalchemy.exc import DataError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from client.schema import StudyCreate, TrialStatus
from service.errors import (
    ConflictError,
    InvalidInputError,
    NotFoundError,
    StaleStateError,
    UnavailableError,
)
from service.storage.base import FinishStatus, Storage
from service.storage.engine import (
    DEFAULT_SQLITE_BUSY_TIMEOUT_MS,
    WRITE_TRANSACTION_OPTION,
    create_storage_engine,
    is_sqlite,
)
from service.storage.migrations import upgrade_database
from service.storage.models import OWNER_LENGTH, WORKER_ID_LENGTH, StudyRow, TrialRow
from service.storage.records import (
    AskedTrials,
    StudyRecord,
    StudySnapshot,
    TrialRecord,
    TrialSource,
    freeze_json,
    json_copy,
)

if TYPE_CHECKING:
    from service.settings import Settings

__all__ = ["SQLStorage"]


def _new_id() -> str:
    return uuid.uuid4().hex


def _now() -> datetime:
    return datetime.now(UTC)


class SQLStorage(Storage):
    """``Storage`` in a SQL database (SQLite file or PostgreSQL).

    The instance owns its engine and connection pool; ``close()`` releases them. The schema
    must be migrated first (``upgrade_schema()``, or ``migrations.upgrade_database``).

    Args:
        url: ``sqlite:///path/to/file.db`` or ``postgresql[+psycopg]://user@host/db``.
        sqlite_busy_timeout_ms: How long a SQLite writer waits for the write lock.

    Example:
        >>> with SQLStorage("sqlite:///./gmmbo.db") as storage:  # doctest: +SKIP
        ...     storage.upgrade_schema()
        ...     study = storage.create_study(spec)
    """

    def __init__(
        self,
        url: str | URL,
        *,
        sqlite_busy_timeout_ms: int = DEFAULT_SQLITE_BUSY_TIMEOUT_MS,
    ) -> None:
        self._engine = create_storage_engine(url, sqlite_busy_timeout_ms=sqlite_busy_timeout_ms)
        write_engine = self._engine.execution_options(**{WRITE_TRANSACTION_OPTION: True})
        if is_sqlite(self._engine):
            read_engine = self._engine
        else:
            read_engine = self._engine.execution_options(
                isolation_level="REPEATABLE READ", postgresql_readonly=True
            )
        self._read_sessions = sessionmaker(read_engine, expire_on_commit=False)
        self._write_sessions = sessionmaker(write_engine, expire_on_commit=False)

    @classmethod
    def from_settings(cls, settings: Settings) -> SQLStorage:
        """A storage for ``settings.database_url``."""
        return cls(settings.database_url, sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms)

    @property
    def engine(self) -> Engine:
        """The engine (for migrations and diagnostics; the storage keeps owning it)."""
        return self._engine

    def __repr__(self) -> str:
        return f"SQLStorage({self._engine.url.render_as_string(hide_password=True)!r})"

    def upgrade_schema(self) -> None:
        """Migrate the database to the newest schema (harmless when it is already there)."""
        with self._unavailable_on_operational_error():
            upgrade_database(self._engine)

    def close(self) -> None:
        self._engine.dispose()

    # ------------------------------------------------------------------------ transactions

    @contextmanager
    def _unavailable_on_operational_error(self) -> Iterator[None]:
        try:
            yield
        except OperationalError as exc:
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else type(exc).__name__
            raise UnavailableError(f"the database is unavailable ({reason}); retry later") from exc
        except DataError as exc:  # a value the database cannot store (e.g. NUL on PostgreSQL)
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else type(exc).__name__
            raise InvalidInputError(f"a value cannot be stored: {reason}") from exc

    @contextmanager
    def _reading(self) -> Iterator[Session]:
        with self._unavailable_on_operational_error(), self._read_sessions.begin() as session:
            yield session

    @contextmanager
    def _writing(self) -> Iterator[Session]:
        with self._unavailable_on_operational_error(), self._write_sessions.begin() as session:
            yield session

    # ------------------------------------------------------------------------------ studies

    def create_study(self, spec: StudyCreate, owner: str | None = None) -> StudyRecord:
        _check_length(owner, OWNER_LENGTH, "owner")
        spec_json = json_copy(spec.model_dump(mode="json", exclude={"name"}), field="spec")
        row = StudyRow(
            id=_new_id(),
            name=spec.name,
            owner=owner,
            spec=spec_json,
            created_at=_now(),
            version=0,
            next_trial_number=0,
            model_state=None,
            model_state_version=None,
        )
        with self._writing() as session:
            session.add(row)
            session.flush()
            return _study_record(row, Counter())

    def get_study(self, study_id: str, owner: str | None = None) -> StudyRecord:
        with self._reading() as session:
            row = _find_study(session, study_id, owner)
            return _study_record(row, _status_counts(session, study_id))

    def list_studies(self, owner: str | None = None) -> tuple[StudyRecord, ...]:
        with self._reading() as session:
            rows = session.scalars(
                select(StudyRow)
                .where(*_visible_to(owner))
                .order_by(StudyRow.created_at, StudyRow.id)
            ).all()
            counts_query = (
                select(TrialRow.study_id, TrialRow.status, func.count())
                .join(StudyRow, StudyRow.id == TrialRow.study_id)
                .where(*_visible_to(owner))
                .group_by(TrialRow.study_id, TrialRow.status)
            )
            counts: dict[str, Counter[str]] = {}
            for study_id, status, count in session.execute(counts_query):
                counts.setdefault(study_id, Counter())[status] = count
            return tuple(_study_record(row, counts.get(row.id, Counter())) for row in rows)

    def delete_study(self, study_id: str, owner: str | None = None) -> None:
        with self._writing() as session:
            row = _find_study(session, study_id, owner, for_update=True)
            # The trials go with it: ON DELETE CASCADE (SQLite: foreign_keys is on).
            session.delete(row)

    def save_model_state(self, study_id: str, state: Mapping[str, Any], data_version: int) -> bool:
        state_json = json_copy(dict(state), field="state")
        with self._writing() as session:
            row = _find_study(session, study_id, None, for_update=True)
            if not 0 <= data_version <= row.version:
                raise InvalidInputError(
                    f"data_version: {data_version} is not a version of study {study_id} "
                    f"(0..{row.version})",
                    field="data_version",
                )
            if row.model_state_version is not None and data_version < row.model_state_version:
                return False
            row.model_state = state_json
            row.model_state_version = data_version
            return True

    # ------------------------------------------------------------------------------- trials

    def list_trials(self, study_id: str) -> tuple[TrialRecord, ...]:
        with self._reading() as session:
            _find_study(session, study_id, None)
            return _trials_of(session, study_id)

    def get_trial(self, study_id: str, trial_id: str) -> TrialRecord:
        with self._reading() as session:
            return _trial_record(_find_trial(session, study_id, trial_id))

    def snapshot(self, study_id: str) -> StudySnapshot:
        with self._reading() as session:
            row = _find_study(session, study_id, None)
            trials = _trials_of(session, study_id)
            counts = Counter[str](trial.status for trial in trials)
            return StudySnapshot(_study_record(row, counts), trials)

    def pending_trials_of(self, study_id: str, worker_id: str) -> tuple[TrialRecord, ...]:
        with self._reading() as session:
            _find_study(session, study_id, None)
            return _pending_trials_of(session, study_id, worker_id)

    def insert_asked_trials(
        self,
        study_id: str,
        policies: Sequence[Mapping[str, Any]],
        worker_id: str | None,
        expected_version: int | None,
        *,
        expected_n_trials: int | None = None,
    ) -> AskedTrials:
        if not policies:
            raise InvalidInputError("policies: at least one policy is needed", field="policies")
        _check_length(worker_id, WORKER_ID_LENGTH, "worker_id")
        policy_jsons = [
            json_copy(dict(policy), field=f"policies[{index}]")
            for index, policy in enumerate(policies)
        ]
        with self._writing() as session:
            study = _find_study(session, study_id, None, for_update=True)
            if worker_id is not None:
                pending = _pending_trials_of(session, study_id, worker_id)
                if pending:
                    return AskedTrials(pending, created=False)
            if expected_version is not None and expected_version != study.version:
                raise StaleStateError(
                    f"study {study_id} changed: version {study.version}, "
                    f"expected {expected_version}",
                    expected_version=expected_version,
                    current_version=study.version,
                )
            if expected_n_trials is not None and expected_n_trials != study.next_trial_number:
                raise StaleStateError(
                    f"study {study_id} has {study.next_trial_number} trials, "
                    f"expected {expected_n_trials}",
                    expected_version=expected_version,
                    current_version=study.version,
                )
            now = _now()
            rows = [
                TrialRow(
                    id=_new_id(),
                    study_id=study_id,
                    number=study.next_trial_number + offset,
                    status="pending",
                    worker_id=worker_id,
                    policy=policy_json,
                    values=None,
                    source="ask",
                    created_at=now,
                    finished_at=None,
                    heartbeat_at=now,
                )
                for offset, policy_json in enumerate(policy_jsons)
            ]
            study.next_trial_number += len(rows)
            study.version += 1
            session.add_all(rows)
            session.flush()
            return AskedTrials(tuple(_trial_record(row) for row in rows), created=True)

    def attach_trial(
        self, study_id: str, policy: Mapping[str, Any], values: Mapping[str, float]
    ) -> TrialRecord:
        policy_json = json_copy(dict(policy), field="policy")
        values_json = _checked_values(values)
        with self._writing() as session:
            study = _find_study(session, study_id, None, for_update=True)
            now = _now()
            row = TrialRow(
                id=_new_id(),
                study_id=study_id,
                number=study.next_trial_number,
                status="completed",
                worker_id=None,
                policy=policy_json,
                values=values_json,
                source="attach",
                created_at=now,
                finished_at=now,
                heartbeat_at=None,
            )
            study.next_trial_number += 1
            study.version += 1
            session.add(row)
            session.flush()
            return _trial_record(row)

    def finish_trial(
        self,
        study_id: str,
        trial_id: str,
        status: FinishStatus,
        values: Mapping[str, float] | None,
    ) -> TrialRecord:
        if status == "completed":
            if values is None:
                raise InvalidInputError(
                    "values: required to complete a trial (or fail it)", field="values"
                )
            values_json: dict[str, float] | None = _checked_values(values)
        elif status == "failed":
            if values is not None:
                raise InvalidInputError("values: a failed trial carries no values", field="values")
            values_json = None
        else:
            raise InvalidInputError(
                f"status: must be 'completed' or 'failed', got {status!r}", field="status"
            )
        with self._writing() as session:
            study = _find_study(session, study_id, None, for_update=True)
            trial = _find_trial(session, study_id, trial_id)
            if trial.status != "pending":
                if trial.status == status and trial.values == values_json:
                    return _trial_record(trial)
                raise ConflictError(
                    f"trial {trial_id} (number {trial.number}) is already {trial.status}"
                    + (f" with values {trial.values}" if trial.values is not None else "")
                    + "; a finished trial cannot change",
                    code="trial_finished",
                )
            trial.status = status
            trial.values = values_json
            trial.finished_at = _now()
            study.version += 1
            session.flush()
            return _trial_record(trial)


# ---------------------------------------------------------------------------------- queries


def _visible_to(owner: str | None) -> tuple[ColumnElement[bool], ...]:
    """Where-clauses that keep the studies ``owner`` may see (all of them for ``None``)."""
    return () if owner is None else (StudyRow.owner == owner,)


#: Study and trial ids are uuid4 hex strings (``_new_id``).
_ID = re.compile(r"[0-9a-f]{32}")


def _find_study(
    session: Session, study_id: str, owner: str | None, *, for_update: bool = False
) -> StudyRow:
    if not _ID.fullmatch(study_id):  # not an id we hand out: no need to ask the database
        raise NotFoundError(
            f"no study with id {study_id!r}", resource="study", resource_id=study_id
        )
    statement = select(StudyRow).where(StudyRow.id == study_id, *_visible_to(owner))
    if for_update:
        statement = statement.with_for_update()
    row = session.scalars(statement).one_or_none()
    if row is None:
        raise NotFoundError(
            f"no study with id {study_id!r}", resource="study", resource_id=study_id
        )
    return row


def _find_trial(session: Session, study_id: str, trial_id: str) -> TrialRow:
    row = None
    if _ID.fullmatch(trial_id):
        row = session.scalars(
            select(TrialRow).where(TrialRow.id == trial_id, TrialRow.study_id == study_id)
        ).one_or_none()
    if row is None:
        _find_study(session, study_id, None)  # a missing study is the better message
        raise NotFoundError(
            f"no trial with id {trial_id!r} in study {study_id!r}",
            resource="trial",
            resource_id=trial_id,
        )
    return row


def _trials_of(session: Session, study_id: str) -> tuple[TrialRecord, ...]:
    rows = session.scalars(
        select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number)
    ).all()
    return tuple(_trial_record(row) for row in rows)


def _pending_trials_of(session: Session, study_id: str, worker_id: str) -> tuple[TrialRecord, ...]:
    rows = session.scalars(
        select(TrialRow)
        .where(
            TrialRow.study_id == study_id,
            TrialRow.status == "pending",
            TrialRow.worker_id == worker_id,
        )
        .order_by(TrialRow.number)
    ).all()
    return tuple(_trial_record(row) for row in rows)


def _status_counts(session: Session, study_id: str) -> Counter[str]:
    rows = session.execute(
        select(TrialRow.status, func.count())
        .where(TrialRow.study_id == study_id)
        .group_by(TrialRow.status)
    )
    return Counter({status: count for status, count in rows})


# ---------------------------------------------------------------------------- conversions


def _study_record(row: StudyRow, status_counts: Counter[str]) -> StudyRecord:
    return StudyRecord(
        id=row.id,
        name=row.name,
        owner=row.owner,
        spec=freeze_json(row.spec),
        created_at=row.created_at,
        version=row.version,
        n_trials=row.next_trial_number,
        n_completed=status_counts["completed"],
        n_pending=status_counts["pending"],
        model_state=freeze_json(row.model_state) if row.model_state is not None else None,
        model_state_version=row.model_state_version,
    )


def _trial_record(row: TrialRow) -> TrialRecord:
    return TrialRecord(
        id=row.id,
        study_id=row.study_id,
        number=row.number,
        status=cast(TrialStatus, row.status),
        worker_id=row.worker_id,
        policy=freeze_json(row.policy),
        values=freeze_json(row.values) if row.values is not None else None,
        source=cast(TrialSource, row.source),
        created_at=row.created_at,
        finished_at=row.finished_at,
        heartbeat_at=row.heartbeat_at,
    )


# ------------------------------------------------------------------------------- validation


def _check_length(value: str | None, limit: int, field: str) -> None:
    # PostgreSQL refuses over-long strings and SQLite keeps them; refuse them on both.
    if value is not None and not 1 <= len(value) <= limit:
        raise InvalidInputError(f"{field}: must be 1 to {limit} characters", field=field)


def _checked_values(values: Mapping[str, float]) -> dict[str, float]:
    if not isinstance(values, Mapping) or not values:
        raise InvalidInputError("values: at least one metric is needed", field="values")
    for name, value in values.items():
        is_number = isinstance(value, int | float) and not isinstance(value, bool)
        if not isinstance(name, str) or not is_number:
            raise InvalidInputError(
                f"values: {name!r} must map a metric name to a number", field="values"
            )
    return cast(dict[str, float], json_copy(dict(values), field="values"))
