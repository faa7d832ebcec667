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

**Leases** are enforced where the study's writers are already serialised: every write
transaction on a study first fails its pending trials whose heartbeat is older than the
lease (one ``UPDATE ... WHERE status = 'pending' AND heartbeat_at < now - lease``), so two
replicas can never disagree about an expiry, and a tell or heartbeat that finds its trial
expired commits that expiry before it answers 409. ``now`` is the database's clock
(``_db_now``), for heartbeats and expiries alike.

**Idempotency keys** are read and written under the same study lock as the effect they
guard, in its transaction: a retry either finds the key with the trial it wrote, or runs
after the first attempt rolled back and finds neither.
"""

from __future__ import annotations

import hashlib
import re
import uuid
from collections import Counter
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from typing import TYPE_CHECKING, Any, cast

from sqlalchemy import (
    ColumnElement,
    CursorResult,
    Engine,
    delete,
    func,
    literal,
    select,
    text,
    union_all,
    update,
)
from sqlalchemy.engine import URL
from sqlalchemy.exc import DataError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from sqlalchemy.orm import Session, sessionmaker

from gmmbo.client.schema import FailureReason, FittedKernelName, StudyCreate, TrialStatus
from gmmbo.service.errors import (
    ConflictError,
    GmmboError,
    InvalidInputError,
    NotFoundError,
    StaleStateError,
    UnavailableError,
)
from gmmbo.service.storage.base import (
    DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS,
    FinishStatus,
    Storage,
)
from gmmbo.service.storage.engine import (
    DEFAULT_POOL_TIMEOUT_SECONDS,
    DEFAULT_SQLITE_BUSY_TIMEOUT_MS,
    WRITE_TRANSACTION_OPTION,
    create_storage_engine,
    is_disk_full,
    is_sqlite,
    unfixable_by_retrying,
)
from gmmbo.service.storage.migrations import upgrade_database
from gmmbo.service.storage.models import (
    DIGEST_LENGTH,
    IDEMPOTENCY_KEY_LENGTH,
    LABEL_LENGTH,
    OWNER_LENGTH,
    TRIAL_STATUSES,
    WORKER_ID_LENGTH,
    ApiKeyRow,
    IdempotencyKeyRow,
    StudyRow,
    TrialRow,
)
from gmmbo.service.storage.records import (
    ApiKeyRecord,
    AskedTrials,
    IdempotencyKey,
    StorageTotals,
    StudyRecord,
    StudySnapshot,
    StudyStates,
    Suggester,
    TrialRecord,
    TrialSource,
    TrialState,
    TrialWrite,
    freeze_json,
    json_copy,
)

if TYPE_CHECKING:
    from gmmbo.service.settings import Settings

__all__ = ["SQLStorage"]


def _new_id() -> str:
    return uuid.uuid4().hex


def _db_now(session: Session) -> datetime:
    """The database's clock: every timestamp the storage writes or compares comes from it.

    PostgreSQL: the server's ``clock_timestamp()``, so that replicas on machines whose
    clocks disagree still agree on when a lease runs out. SQLite: the clock of the machine
    the file is on, which is this process's (every process writing a SQLite file runs on
    its machine), read in Python because SQLite's own has one-second resolution.
    """
    if session.get_bind().dialect.name == "postgresql":
        now: datetime = session.execute(select(func.clock_timestamp())).scalar_one()
        return now.astimezone(UTC)
    return datetime.now(UTC)


class SQLStorage(Storage):
    """``Storage`` in a SQL database (SQLite file or PostgreSQL).

    The instance owns its engine and connection pool; ``close()`` releases them. The schema
    must be migrated first (``upgrade_schema()``, or ``migrations.upgrade_database``).

    Args:
        url: ``sqlite:///path/to/file.db`` or ``postgresql[+psycopg]://user@host/db``.
        sqlite_busy_timeout_ms: How long a SQLite writer waits for the write lock.
        trial_lease_seconds: A pending trial without a heartbeat for this long expires
            (``None``: never).
        idempotency_key_retention_seconds: How long a stored ``Idempotency-Key`` response
            answers retries.
        pool_timeout: Seconds a call waits for a pooled connection when every one is in use
            (stuck on a database that stopped answering, say); then ``UnavailableError``
            ``database_busy``.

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
        trial_lease_seconds: float | None = None,
        idempotency_key_retention_seconds: float = DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS,
        pool_timeout: float = DEFAULT_POOL_TIMEOUT_SECONDS,
    ) -> None:
        if trial_lease_seconds is not None and not trial_lease_seconds > 0:
            raise InvalidInputError(
                "trial_lease_seconds: must be positive (or None: no lease)",
                field="trial_lease_seconds",
            )
        if not idempotency_key_retention_seconds > 0:
            raise InvalidInputError(
                "idempotency_key_retention_seconds: must be positive",
                field="idempotency_key_retention_seconds",
            )
        self._engine = create_storage_engine(
            url, sqlite_busy_timeout_ms=sqlite_busy_timeout_ms, pool_timeout=pool_timeout
        )
        write_engine = self._engine.execution_options(**{WRITE_TRANSACTION_OPTION: True})
        if is_sqlite(self._engine):
            read_engine = self._engine
        else:
            read_engine = self._engine.execution_options(
                isolation_level="REPEATABLE READ", postgresql_readonly=True
            )
        self._read_sessions = sessionmaker(read_engine, expire_on_commit=False)
        self._write_sessions = sessionmaker(write_engine, expire_on_commit=False)
        self._lease = (
            timedelta(seconds=trial_lease_seconds) if trial_lease_seconds is not None else None
        )
        self._key_retention = timedelta(seconds=idempotency_key_retention_seconds)

    @classmethod
    def from_settings(cls, settings: Settings) -> SQLStorage:
        """A storage for ``settings.database_url``, with its lease and key retention."""
        return cls(
            settings.database_url,
            sqlite_busy_timeout_ms=settings.sqlite_busy_timeout_ms,
            trial_lease_seconds=settings.trial_lease_seconds,
            idempotency_key_retention_seconds=settings.idempotency_key_retention_seconds,
        )

    @property
    def engine(self) -> Engine:
        """The engine (for migrations and diagnostics; the storage keeps owning it)."""
        return self._engine

    @property
    def trial_lease_seconds(self) -> float | None:
        return self._lease.total_seconds() if self._lease is not None else None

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
        """Database errors a retry may cure as ``UnavailableError`` (503), each with its
        ``code``; a value the database cannot store as ``InvalidInputError``."""
        try:
            yield
        except OperationalError as exc:
            error = exc.orig or exc
            if is_disk_full(error):
                raise UnavailableError(
                    "the database's disk is full: nothing was written, and writes fail until "
                    "space is freed on it (reads go on); retry later",
                    code="disk_full",
                ) from exc
            unfixable = unfixable_by_retrying(error, self._engine.url)
            if unfixable is not None:
                raise UnavailableError(unfixable, code="database_missing") from exc
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else type(exc).__name__
            raise UnavailableError(f"the database is unavailable ({reason}); retry later") from exc
        except PoolTimeoutError as exc:  # every pooled connection is in use (or stuck)
            raise UnavailableError(
                "all of the service's database connections are in use; retry later",
                code="database_busy",
            ) from exc
        except DataError as exc:  # a value the database cannot store (e.g. NUL on PostgreSQL)
            reason = str(exc.orig).strip().splitlines()[0] if exc.orig else type(exc).__name__
            raise InvalidInputError(f"a value cannot be stored: {reason}") from exc

    @contextmanager
    def _reading(self) -> Iterator[Session]:
        with self._unavailable_on_operational_error(), self._read_sessions.begin() as session:
            yield session

    @contextmanager
    def _writing(self) -> Iterator[Session]:
        """A write transaction; ``_CommitThenRaise(error)`` inside it commits what the
        transaction did (the expiries it found), then raises ``error``."""
        deferred: GmmboError | None = None
        with self._unavailable_on_operational_error(), self._write_sessions.begin() as session:
            try:
                yield session
            except _CommitThenRaise as commit_then_raise:
                deferred = commit_then_raise.error
        if deferred is not None:
            raise deferred

    # ------------------------------------------------------------------------------ leases

    def _record(self, row: TrialRow) -> TrialRecord:
        return _trial_record(row, self._lease)

    def _expire_stale(self, session: Session, study: StudyRow, now: datetime) -> int:
        """Fail the study's pending trials whose heartbeat is older than the lease.

        One UPDATE under the study's write lock, so replicas agree on which trials expired;
        bumps the version once if any did. Returns how many expired.
        """
        if self._lease is None:
            return 0
        result = session.execute(
            update(TrialRow)
            .where(
                TrialRow.study_id == study.id,
                TrialRow.status == "pending",
                TrialRow.heartbeat_at < now - self._lease,
            )
            .values(status="failed", failure_reason="lease_expired", finished_at=now)
            .execution_options(synchronize_session=False)  # no trial row is loaded yet
        )
        expired = cast(CursorResult[Any], result).rowcount
        if expired:
            study.version += 1
        return expired

    def _fresh_pending(self, now: datetime) -> tuple[ColumnElement[bool], ...]:
        """Where-clauses that keep pending trials whose lease has not run out."""
        if self._lease is None:
            return ()
        return (TrialRow.heartbeat_at >= now - self._lease,)

    def expire_trials(self, study_id: str | None = None) -> tuple[TrialRecord, ...]:
        if self._lease is None:
            if study_id is not None:
                with self._reading() as session:
                    _find_study(session, study_id, None)
            return ()
        with self._reading() as session:
            now = _db_now(session)
            if study_id is not None:
                _find_study(session, study_id, None)
            stale = select(TrialRow.study_id).where(
                TrialRow.status == "pending", TrialRow.heartbeat_at < now - self._lease
            )
            if study_id is not None:
                stale = stale.where(TrialRow.study_id == study_id)
            study_ids = sorted(set(session.scalars(stale)))
        # One write transaction per study, only where a stale trial was seen: the common
        # case (nothing stale) takes no write lock.
        expired: list[TrialRecord] = []
        for stale_study_id in study_ids:
            with self._writing() as session:
                try:
                    study = _find_study(session, stale_study_id, None, for_update=True)
                except NotFoundError:
                    continue  # deleted meanwhile
                now = _db_now(session)
                before = {
                    row.id
                    for row in session.scalars(
                        select(TrialRow).where(
                            TrialRow.study_id == stale_study_id,
                            TrialRow.status == "pending",
                            TrialRow.heartbeat_at < now - self._lease,
                        )
                    )
                }
                if not before:
                    continue  # another replica (or a heartbeat) got there first
                self._expire_stale(session, study, now)
                session.flush()  # the version, before the trials are read again
                session.expire_all()
                rows = session.scalars(
                    select(TrialRow).where(TrialRow.id.in_(before)).order_by(TrialRow.number)
                )
                expired.extend(self._record(row) for row in rows)
        return tuple(expired)

    def heartbeat_trial(self, study_id: str, trial_id: str) -> TrialRecord:
        with self._writing() as session:
            study = _find_study(session, study_id, None, for_update=True)
            now = _db_now(session)
            self._expire_stale(session, study, now)
            trial = _find_trial(session, study_id, trial_id)
            if trial.status != "pending":
                raise _CommitThenRaise(self._not_pending(trial, "takes no heartbeat"))
            trial.heartbeat_at = now
            session.flush()
            return self._record(trial)

    def _not_pending(self, trial: TrialRow, what: str) -> ConflictError:
        """The conflict of a call that needs a pending trial and found a finished one."""
        if trial.failure_reason == "lease_expired":
            lease = (
                f" within the lease of {self._lease.total_seconds():g} s"
                if self._lease is not None
                else ""
            )
            return ConflictError(
                f"trial {trial.id} (number {trial.number}) expired: no heartbeat came{lease}, "
                f"so it was marked failed at {trial.finished_at:%Y-%m-%dT%H:%M:%S}Z and "
                f"{what}; ask for a new trial",
                code="trial_expired",
            )
        return ConflictError(
            f"trial {trial.id} (number {trial.number}) is already {trial.status}"
            + (f" with values {_metric_list(trial.values)}" if trial.values is not None else "")
            + f" and {what}; a finished trial cannot change",
            code="trial_finished",
        )

    # ------------------------------------------------------------------------------ studies

    def create_study(self, spec: StudyCreate, owner: str | None = None) -> StudyRecord:
        _check_length(owner, OWNER_LENGTH, "owner")
        with self._writing() as session:
            return _insert_study(session, spec, owner)

    def create_or_load_study(
        self, spec: StudyCreate, owner: str | None = None
    ) -> tuple[StudyRecord, bool]:
        _check_length(owner, OWNER_LENGTH, "owner")
        with self._writing() as session:
            _lock_study_name(session, owner, spec.name)
            row = session.scalars(
                select(StudyRow)
                .where(StudyRow.name == spec.name, *_visible_to(owner))
                .order_by(StudyRow.created_at, StudyRow.id)
                .limit(1)
            ).first()
            if row is not None:
                return _study_record(row, _status_counts(session, row.id)), False
            return _insert_study(session, spec, owner), True

    def get_study(self, study_id: str, owner: str | None = None) -> StudyRecord:
        with self._reading() as session:
            row = _find_study(session, study_id, owner)
            return _study_record(row, _status_counts(session, study_id))

    def list_studies(
        self, owner: str | None = None, *, name: str | None = None
    ) -> tuple[StudyRecord, ...]:
        where = (*_visible_to(owner), *(() if name is None else (StudyRow.name == name,)))
        with self._reading() as session:
            rows = session.scalars(
                select(StudyRow).where(*where).order_by(StudyRow.created_at, StudyRow.id)
            ).all()
            counts_query = (
                select(TrialRow.study_id, TrialRow.status, func.count())
                .join(StudyRow, StudyRow.id == TrialRow.study_id)
                .where(*where)
                .group_by(TrialRow.study_id, TrialRow.status)
            )
            counts: dict[str, Counter[str]] = {}
            for study_id, status, count in session.execute(counts_query):
                counts.setdefault(study_id, Counter())[status] = count
            return tuple(_study_record(row, counts.get(row.id, Counter())) for row in rows)

    def totals(self) -> StorageTotals:
        # One statement, a row per status plus one: no study's spec is read.
        studies = select(literal("studies"), func.count()).select_from(StudyRow)
        trials = select(TrialRow.status, func.count()).group_by(TrialRow.status)
        with self._reading() as session:
            rows: dict[str, int] = {
                label: count for label, count in session.execute(union_all(studies, trials))
            }
        n_studies = rows.pop("studies", 0)
        by_status = {status: rows.get(status, 0) for status in TRIAL_STATUSES}
        return StorageTotals(n_studies, cast(dict[TrialStatus, int], by_status))

    def delete_study(self, study_id: str, owner: str | None = None) -> None:
        with self._writing() as session:
            row = _find_study(session, study_id, owner, for_update=True)
            # Trials and idempotency keys go with it: ON DELETE CASCADE (SQLite: foreign_keys
            # is on).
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
            return _trials_of(session, study_id, self._lease)

    def get_trial(self, study_id: str, trial_id: str) -> TrialRecord:
        with self._reading() as session:
            return self._record(_find_trial(session, study_id, trial_id))

    def snapshot(self, study_id: str) -> StudySnapshot:
        with self._reading() as session:
            row = _find_study(session, study_id, None)
            trials = _trials_of(session, study_id, self._lease)
            counts = Counter[str](trial.status for trial in trials)
            return StudySnapshot(_study_record(row, counts), trials)

    def trial_states(self, study_id: str) -> StudyStates:
        with self._reading() as session:
            row = _find_study(session, study_id, None)
            rows = session.execute(
                select(TrialRow.id, TrialRow.status)
                .where(TrialRow.study_id == study_id)
                .order_by(TrialRow.number)
            ).all()
            states = tuple(TrialState(id, cast(TrialStatus, status)) for id, status in rows)
            counts = Counter[str](state.status for state in states)
            return StudyStates(_study_record(row, counts), states)

    def pending_trials_of(
        self, study_id: str, worker_id: str, *, renew: bool = False
    ) -> tuple[TrialRecord, ...]:
        if renew and self._lease is not None:
            with self._writing() as session:
                study = _find_study(session, study_id, None, for_update=True)
                now = _db_now(session)
                self._expire_stale(session, study, now)
                return self._renewed(session, study_id, worker_id, now)
        with self._reading() as session:
            _find_study(session, study_id, None)
            # A trial whose lease ran out is not returned, marked failed or not yet.
            fresh = self._fresh_pending(_db_now(session)) if self._lease is not None else ()
            return _pending_trials_of(session, study_id, worker_id, self._lease, fresh)

    def _renewed(
        self, session: Session, study_id: str, worker_id: str, now: datetime
    ) -> tuple[TrialRecord, ...]:
        """The worker's pending trials with their heartbeats set to ``now`` (under the
        study's write lock, after expiring stale trials)."""
        rows = session.scalars(
            select(TrialRow)
            .where(
                TrialRow.study_id == study_id,
                TrialRow.status == "pending",
                TrialRow.worker_id == worker_id,
            )
            .order_by(TrialRow.number)
        ).all()
        for row in rows:
            row.heartbeat_at = now
        session.flush()
        return tuple(self._record(row) for row in rows)

    def insert_asked_trials(
        self,
        study_id: str,
        policies: Sequence[Mapping[str, Any]],
        worker_id: str | None,
        expected_version: int | None,
        *,
        expected_n_trials: int | None = None,
        suggested_by: Suggester | None = None,
        suggested_kernel: FittedKernelName | None = None,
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
            now = _db_now(session)
            self._expire_stale(session, study, now)
            if worker_id is not None:
                # A worker that asks again is alive: its pending trials' leases start over.
                if self._lease is not None:
                    pending = self._renewed(session, study_id, worker_id, now)
                else:
                    pending = _pending_trials_of(session, study_id, worker_id, self._lease)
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
                    failure_reason=None,
                    suggested_by=suggested_by,
                    suggested_kernel=suggested_kernel,
                )
                for offset, policy_json in enumerate(policy_jsons)
            ]
            study.next_trial_number += len(rows)
            study.version += 1
            session.add_all(rows)
            session.flush()
            return AskedTrials(tuple(self._record(row) for row in rows), created=True)

    def attach_trial(
        self,
        study_id: str,
        policy: Mapping[str, Any],
        values: Mapping[str, float],
        *,
        idempotency_key: IdempotencyKey | None = None,
    ) -> TrialWrite:
        policy_json = json_copy(dict(policy), field="policy")
        values_json = _checked_values(values)
        _check_idempotency_key(idempotency_key)
        with self._writing() as session:
            study, now, replayed = self._keyed_write(session, study_id, idempotency_key)
            if replayed is not None:
                return replayed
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
                failure_reason=None,
            )
            study.next_trial_number += 1
            study.version += 1
            session.add(row)
            session.flush()
            self._remember(session, study_id, idempotency_key, row.id, now)
            return TrialWrite(self._record(row), replayed=False)

    def finish_trial(
        self,
        study_id: str,
        trial_id: str,
        status: FinishStatus,
        values: Mapping[str, float] | None,
        *,
        idempotency_key: IdempotencyKey | None = None,
        sems: Mapping[str, float] | None = None,
        episodes: Mapping[str, Sequence[float]] | None = None,
    ) -> TrialWrite:
        values_json = _checked_finish(status, values)
        sems_json, episodes_json = _checked_noise(values_json, sems, episodes)
        _check_idempotency_key(idempotency_key)
        with self._writing() as session:
            study, now, replayed = self._keyed_write(session, study_id, idempotency_key)
            if replayed is not None:
                return replayed
            trial = _find_trial(session, study_id, trial_id)
            if trial.status != "pending":
                same = (trial.status, trial.values, trial.sems, trial.episodes) == (
                    status,
                    values_json,
                    sems_json,
                    episodes_json,
                )
                if not same or trial.failure_reason == "lease_expired":
                    # Committed first: the expiry this transaction found is kept.
                    raise _CommitThenRaise(self._not_pending(trial, "takes no other result"))
                # A retried tell: nothing changes (a key sent with it is stored).
            else:
                trial.status = status
                trial.values = values_json
                trial.sems, trial.episodes = sems_json, episodes_json
                trial.finished_at = now
                trial.failure_reason = "reported" if status == "failed" else None
                study.version += 1
                session.flush()
            self._remember(session, study_id, idempotency_key, trial.id, now)
            return TrialWrite(self._record(trial), replayed=False)

    # ---------------------------------------------------------------------- idempotency

    def _keyed_write(
        self, session: Session, study_id: str, idempotency: IdempotencyKey | None
    ) -> tuple[StudyRow, datetime, TrialWrite | None]:
        """Start a tell or attach: lock the study, expire its stale trials, and find the
        trial an earlier request with this key wrote (then there is nothing to do)."""
        study = _find_study(session, study_id, None, for_update=True)
        now = _db_now(session)
        self._expire_stale(session, study, now)
        return study, now, self._replay(session, study_id, idempotency, now)

    def _replay(
        self,
        session: Session,
        study_id: str,
        idempotency: IdempotencyKey | None,
        now: datetime,
    ) -> TrialWrite | None:
        """The trial an earlier request with this key wrote, if there was one.

        Raises:
            InvalidInputError: The key was first sent with a different request.
        """
        if idempotency is None:
            return None
        row = session.get(IdempotencyKeyRow, (study_id, idempotency.owner or "", idempotency.key))
        if row is None:
            return None
        if row.created_at < now - self._key_retention:
            session.delete(row)  # retention is over: the key counts as new
            session.flush()
            return None
        if row.fingerprint != idempotency.fingerprint:
            raise InvalidInputError(
                f"Idempotency-Key: {idempotency.key!r} was first sent with a different "
                f"request ({row.route} with other content); a retry must repeat its request "
                "exactly, and a new request needs a new key",
                field="Idempotency-Key",
                code="idempotency_key_reused",
            )
        # The trial is finished, so exactly as the first request left it.
        return TrialWrite(self._record(_find_trial(session, study_id, row.trial_id)), True)

    def _remember(
        self,
        session: Session,
        study_id: str,
        idempotency: IdempotencyKey | None,
        trial_id: str,
        now: datetime,
    ) -> None:
        """Store a keyed request's key, fingerprint and trial, in the transaction of its
        effect."""
        if idempotency is None:
            return
        session.add(
            IdempotencyKeyRow(
                study_id=study_id,
                owner=idempotency.owner or "",
                key=idempotency.key,
                route=idempotency.route,
                fingerprint=idempotency.fingerprint,
                trial_id=trial_id,
                created_at=now,
            )
        )
        session.flush()

    # -------------------------------------------------------------------------- api keys

    def add_api_key(
        self, owner: str, digest: str, *, label: str | None = None, exist_ok: bool = False
    ) -> ApiKeyRecord:
        _check_length(owner, OWNER_LENGTH, "owner")
        _check_length(label, LABEL_LENGTH, "label")
        if not _DIGEST.fullmatch(digest):
            raise InvalidInputError(
                f"digest: must be {DIGEST_LENGTH} lowercase hex digits (SHA-256)", field="digest"
            )
        with self._writing() as session:
            _advisory_lock(session, "gmmbo-api-key", digest)
            row = session.scalars(select(ApiKeyRow).where(ApiKeyRow.digest == digest)).one_or_none()
            if row is not None:
                if exist_ok:
                    return _api_key_record(row)
                raise ConflictError(
                    f"this key is stored already (id {row.id}, owner {row.owner})",
                    code="api_key_exists",
                )
            row = ApiKeyRow(
                id=_new_id(),
                owner=owner,
                digest=digest,
                label=label,
                created_at=_db_now(session),
                revoked_at=None,
            )
            session.add(row)
            session.flush()
            return _api_key_record(row)

    def find_api_key(self, digest: str) -> ApiKeyRecord | None:
        with self._reading() as session:
            row = session.scalars(select(ApiKeyRow).where(ApiKeyRow.digest == digest)).one_or_none()
            return _api_key_record(row) if row is not None else None

    def list_api_keys(self, owner: str | None = None) -> tuple[ApiKeyRecord, ...]:
        where = () if owner is None else (ApiKeyRow.owner == owner,)
        with self._reading() as session:
            rows = session.scalars(
                select(ApiKeyRow).where(*where).order_by(ApiKeyRow.created_at, ApiKeyRow.id)
            ).all()
            return tuple(_api_key_record(row) for row in rows)

    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        with self._writing() as session:
            row = session.get(ApiKeyRow, key_id) if _ID.fullmatch(key_id) else None
            if row is None:
                raise NotFoundError(
                    f"no API key with id {key_id!r}", resource="api_key", resource_id=key_id
                )
            if row.revoked_at is None:
                row.revoked_at = _db_now(session)
            session.flush()
            return _api_key_record(row)

    def prune_idempotency_keys(self) -> int:
        with self._writing() as session:
            result = session.execute(
                delete(IdempotencyKeyRow)
                .where(IdempotencyKeyRow.created_at < _db_now(session) - self._key_retention)
                .execution_options(synchronize_session=False)
            )
            return cast(CursorResult[Any], result).rowcount


class _CommitThenRaise(Exception):
    """Raised inside ``SQLStorage._writing``: commit the transaction, then raise ``error``."""

    def __init__(self, error: GmmboError) -> None:
        super().__init__(error.message)
        self.error = error


# ---------------------------------------------------------------------------------- queries


def _insert_study(session: Session, spec: StudyCreate, owner: str | None) -> StudyRecord:
    spec_json = json_copy(spec.model_dump(mode="json", exclude={"name"}), field="spec")
    row = StudyRow(
        id=_new_id(),
        name=spec.name,
        owner=owner,
        spec=spec_json,
        created_at=_db_now(session),
        version=0,
        next_trial_number=0,
        model_state=None,
        model_state_version=None,
    )
    session.add(row)
    session.flush()
    return _study_record(row, Counter())


def _lock_study_name(session: Session, owner: str | None, name: str) -> None:
    """Serialise the transactions that look a study up by (owner, name) to create it."""
    _advisory_lock(session, "gmmbo-study-name", owner or "", name)


def _advisory_lock(session: Session, *parts: str) -> None:
    """Serialise the write transactions about ``parts``, where there is no row to lock yet.

    PostgreSQL: a transaction-level advisory lock on a 64-bit digest of the parts. SQLite:
    the write transaction's ``BEGIN IMMEDIATE`` already holds the database's only write
    lock.
    """
    if session.get_bind().dialect.name != "postgresql":
        return
    digest = hashlib.sha256("\0".join(parts).encode()).digest()
    key = int.from_bytes(digest[:8], "big", signed=True)
    session.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": key})


def _visible_to(owner: str | None) -> tuple[ColumnElement[bool], ...]:
    """Where-clauses that keep the studies ``owner`` may see (all of them for ``None``)."""
    return () if owner is None else (StudyRow.owner == owner,)


#: Study, trial and key ids are uuid4 hex strings (``_new_id``).
_ID = re.compile(r"[0-9a-f]{32}")
#: A key's SHA-256, as stored.
_DIGEST = re.compile(r"[0-9a-f]{64}")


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


def _trials_of(session: Session, study_id: str, lease: timedelta | None) -> tuple[TrialRecord, ...]:
    rows = session.scalars(
        select(TrialRow).where(TrialRow.study_id == study_id).order_by(TrialRow.number)
    ).all()
    return tuple(_trial_record(row, lease) for row in rows)


def _pending_trials_of(
    session: Session,
    study_id: str,
    worker_id: str,
    lease: timedelta | None,
    where: tuple[ColumnElement[bool], ...] = (),
) -> tuple[TrialRecord, ...]:
    rows = session.scalars(
        select(TrialRow)
        .where(
            TrialRow.study_id == study_id,
            TrialRow.status == "pending",
            TrialRow.worker_id == worker_id,
            *where,
        )
        .order_by(TrialRow.number)
    ).all()
    return tuple(_trial_record(row, lease) for row in rows)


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


def _api_key_record(row: ApiKeyRow) -> ApiKeyRecord:
    return ApiKeyRecord(
        id=row.id,
        owner=row.owner,
        label=row.label,
        created_at=row.created_at,
        revoked_at=row.revoked_at,
    )


#: The optional columns' types, built once: a ``cast`` to ``X | None`` written in the call
#: builds the union on every trial read (a third of a 200-trial snapshot's time).
_OptionalFailureReason = FailureReason | None
_OptionalSuggester = Suggester | None
_OptionalKernel = FittedKernelName | None


def _trial_record(row: TrialRow, lease: timedelta | None) -> TrialRecord:
    expires = (
        row.heartbeat_at + lease
        if lease is not None and row.status == "pending" and row.heartbeat_at is not None
        else None
    )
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
        failure_reason=cast(_OptionalFailureReason, row.failure_reason),
        lease_expires_at=expires,
        suggested_by=cast(_OptionalSuggester, row.suggested_by),
        suggested_kernel=cast(_OptionalKernel, row.suggested_kernel),
        sems=freeze_json(row.sems) if row.sems is not None else None,
        episodes=freeze_json(row.episodes) if row.episodes is not None else None,
    )


# ------------------------------------------------------------------------------- validation


def _check_length(value: str | None, limit: int, field: str) -> None:
    # PostgreSQL refuses over-long strings and SQLite keeps them; refuse them on both.
    if value is not None and not 1 <= len(value) <= limit:
        raise InvalidInputError(f"{field}: must be 1 to {limit} characters", field=field)


def _checked_finish(status: str, values: Mapping[str, float] | None) -> dict[str, float] | None:
    """The values to store for a finish, checked against its status."""
    if status == "completed":
        if values is None:
            raise InvalidInputError(
                "values: required to complete a trial (or fail it)", field="values"
            )
        return _checked_values(values)
    if status == "failed":
        if values is not None:
            raise InvalidInputError("values: a failed trial carries no values", field="values")
        return None
    raise InvalidInputError(
        f"status: must be 'completed' or 'failed', got {status!r}", field="status"
    )


def _checked_noise(
    values: Mapping[str, float] | None,
    sems: Mapping[str, float] | None,
    episodes: Mapping[str, Sequence[float]] | None,
) -> tuple[dict[str, float] | None, dict[str, list[float]] | None]:
    """The standard errors and episodes to store: only of told metrics, sems finite and
    non-negative, at least 2 finite episodes per metric."""
    sems_json = json_copy(dict(sems), field="sems") if sems is not None else None
    for name, sem in (sems_json or {}).items():
        if values is None or name not in values:
            raise InvalidInputError(f"sems.{name}: no value told for it", field=f"sems.{name}")
        if not isinstance(sem, int | float) or isinstance(sem, bool) or sem < 0:
            raise InvalidInputError(
                f"sems.{name}: must be a non-negative number", field=f"sems.{name}"
            )
    if episodes is None:
        return sems_json, None
    episodes_json = json_copy({k: list(v) for k, v in episodes.items()}, field="episodes")
    for name, runs in episodes_json.items():
        if values is None or name not in values or len(runs) < 2:
            raise InvalidInputError(
                f"episodes.{name}: at least 2 values of a told metric", field=f"episodes.{name}"
            )
    return sems_json, episodes_json


def _check_idempotency_key(idempotency: IdempotencyKey | None) -> None:
    if idempotency is None:
        return
    key = idempotency.key
    if not 1 <= len(key) <= IDEMPOTENCY_KEY_LENGTH or not all("!" <= c <= "~" for c in key):
        raise InvalidInputError(
            f"Idempotency-Key: must be 1 to {IDEMPOTENCY_KEY_LENGTH} visible ASCII characters "
            "(no spaces), e.g. a UUID",
            field="Idempotency-Key",
        )
    _check_length(idempotency.owner, OWNER_LENGTH, "owner")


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


def _metric_list(values: Mapping[str, Any]) -> str:
    """``{"f1": 0.03, "f2": 0.1}`` as ``f1 = 0.03, f2 = 0.1``: words in a message, not a
    Python dict (whose quotes a JSON body would have to escape)."""
    return ", ".join(f"{name} = {value!r}" for name, value in values.items())
