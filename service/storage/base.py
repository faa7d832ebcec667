"""The storage interface of the gmmbo service.

The study operations (ask, tell, attach) talk to persistence only through ``Storage``; the
BO engine never sees it. ``sql.SQLStorage`` implements it for SQLite and PostgreSQL.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from types import TracebackType
from typing import Any, Final, Self

from gmmbo.client.schema import FinishStatus, FittedKernelName, StudyCreate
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
    TrialWrite,
)

__all__ = ["DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS", "FinishStatus", "Storage"]

#: How long an ``Idempotency-Key`` answers its retries: 24 hours.
DEFAULT_IDEMPOTENCY_KEY_RETENTION_SECONDS: Final = 24 * 3600.0


class Storage(abc.ABC):
    """Persistent studies and trials.

    Invariants every implementation keeps:

    * **Thread-safe.** One instance may be shared by all threads of a process; several
      processes (replicas, or ``gmmbo serve`` workers) may use the same database at once.
    * **One transaction per call.** Every method reads or writes in a single short
      transaction; nothing is held open between calls.
    * **Snapshots.** Methods return immutable records (``StudyRecord``, ``TrialRecord``)
      that never change after they are returned; read again to see later writes.
      ``snapshot()`` reads a study and its trials consistently, as of one moment.
    * **Numbering.** The trials of a study are numbered ``0..n-1`` in creation order, with
      no gap and no duplicate, however many threads and processes write concurrently. A
      study's ``n_trials`` equals the number of its trials.
    * **Versions.** A study's ``version`` starts at 0 and grows by one with every
      transaction that changes its trials (inserting asked trials, attaching, finishing,
      expiring). Saving a model state and heartbeats do not change it.
    * **Finished trials are immutable.** Once completed or failed, a trial never changes:
      repeating the same finish returns it unchanged, a different one is a conflict.
    * **Retried asks are harmless.** If a worker already has pending trials, asking again
      with the same ``worker_id`` returns those and creates nothing.
    * **Leases.** With a trial lease, a pending trial whose ``heartbeat_at`` is older than
      the lease is failed with ``failure_reason`` ``"lease_expired"``, in one UPDATE under
      the study's write lock, at the start of every write transaction on the study (ask,
      attach, tell, heartbeat) and by ``expire_trials`` (a sweep). Reads never write; a
      retried ask (``pending_trials_of``) never returns an expired trial, marked or not.
      All timestamps come from one clock, the database's (see ``sql._db_now``).
    * **Idempotency keys.** ``finish_trial`` and ``attach_trial`` with an
      ``idempotency_key`` store (key, request fingerprint, trial id) in the transaction of
      their effect, so that neither is ever stored without the other; a retry with the
      same key gets that trial back (``replayed``) and changes nothing. The storage keeps
      no HTTP response: a finished trial never changes, so re-rendering it is the answer.
    * **API keys** are attached to owners by their SHA-256 digest (the key itself is never
      stored); a revoked key stays stored, revoked, and is never un-revoked.
    * **Ownership.** A study created with an ``owner`` is visible to calls that pass the
      same owner, or no owner at all (``owner=None`` means the service runs without API
      keys and does not filter). To any other owner it does not exist (``NotFoundError``).
      Trial-level methods do not check owners: the caller checks the study first
      (ownership never changes).

    Errors are those of ``gmmbo.service.errors``: ``NotFoundError``, ``ConflictError``,
    ``InvalidInputError``, ``StaleStateError`` and ``UnavailableError`` (database
    unreachable or locked for longer than the timeout; retrying may succeed).
    """

    # ---------------------------------------------------------------------------- studies

    @abc.abstractmethod
    def create_study(self, spec: StudyCreate, owner: str | None = None) -> StudyRecord:
        """Create a study with no trials, at version 0."""

    @abc.abstractmethod
    def get_study(self, study_id: str, owner: str | None = None) -> StudyRecord:
        """The study with this id.

        Raises:
            NotFoundError: No such study, or it belongs to another owner.
        """

    @abc.abstractmethod
    def create_or_load_study(
        self, spec: StudyCreate, owner: str | None = None
    ) -> tuple[StudyRecord, bool]:
        """The oldest study named ``spec.name`` visible to ``owner``, or a new one.

        Finding and creating happen in one transaction, serialised per (owner, name), so
        workers that start together all get the same study. The found study's spec is
        returned as stored, whatever ``spec`` says besides the name: comparing is the
        caller's job.

        Returns:
            The study, and whether it was created now.
        """

    @abc.abstractmethod
    def list_studies(
        self, owner: str | None = None, *, name: str | None = None
    ) -> tuple[StudyRecord, ...]:
        """All studies visible to ``owner`` (only those called ``name``, if given), oldest
        first."""

    @abc.abstractmethod
    def totals(self) -> StorageTotals:
        """The number of studies and of trials by status, of every owner, in one aggregate
        query: its cost does not grow with the number of studies (``/metrics`` reads it on
        every scrape)."""

    @abc.abstractmethod
    def delete_study(self, study_id: str, owner: str | None = None) -> None:
        """Delete the study and all its trials.

        Raises:
            NotFoundError: No such study, or it belongs to another owner.
        """

    @abc.abstractmethod
    def save_model_state(self, study_id: str, state: Mapping[str, Any], data_version: int) -> bool:
        """Store GP hyperparameters fitted to the study's data at version ``data_version``.

        A state for older data than the one stored is ignored, so that a slow replica never
        overwrites a fresher fit. Read it back through ``get_study().model_state``.

        Returns:
            Whether the state was stored.

        Raises:
            NotFoundError: No such study.
            InvalidInputError: ``data_version`` is negative or newer than the study's
                version, or ``state`` is not JSON.
        """

    # ----------------------------------------------------------------------------- trials

    @abc.abstractmethod
    def list_trials(self, study_id: str) -> tuple[TrialRecord, ...]:
        """The study's trials ordered by number.

        Raises:
            NotFoundError: No such study.
        """

    @abc.abstractmethod
    def get_trial(self, study_id: str, trial_id: str) -> TrialRecord:
        """One trial of the study.

        Raises:
            NotFoundError: No such study, or no such trial in it.
        """

    @abc.abstractmethod
    def snapshot(self, study_id: str) -> StudySnapshot:
        """The study and all its trials, read consistently in one transaction.

        Raises:
            NotFoundError: No such study.
        """

    @abc.abstractmethod
    def trial_states(self, study_id: str) -> StudyStates:
        """The study and its trials' ids and statuses, read in one transaction (what a
        prepared ask checks: much cheaper than ``snapshot`` on a long study).

        Raises:
            NotFoundError: No such study.
        """

    @abc.abstractmethod
    def pending_trials_of(
        self, study_id: str, worker_id: str, *, renew: bool = False
    ) -> tuple[TrialRecord, ...]:
        """The pending trials that ``worker_id`` asked for, ordered by number.

        Args:
            renew: Also restart their leases (a worker that asks again is alive), in a
                write transaction; otherwise a read.

        Raises:
            NotFoundError: No such study.
        """

    @abc.abstractmethod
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
        """Insert pending trials suggested by an ask, with consecutive numbers
        (``suggested_by``: ``"sobol"`` or ``"gp"``, and ``suggested_kernel``: the kernel of
        the GP that suggested them, recorded on each).

        Under the study's write lock, in this order:

        1. If ``worker_id`` is given and already has pending trials, return those with
           ``created=False`` and insert nothing (a retried ask).
        2. If ``expected_version`` is given and differs from the study's version, raise
           ``StaleStateError``: the study changed since the caller computed ``policies``.
           Likewise if ``expected_n_trials`` is given and differs from the study's number
           of trials: a trial was asked or attached since (a finished trial does not count,
           it does not change which policies are taken).
        3. Insert one pending trial per policy and bump the version once.

        Args:
            study_id: The study.
            policies: ``GMMPolicy`` objects as JSON, at least one.
            worker_id: Who asks; ``None`` for an anonymous ask (never treated as a retry).
            expected_version: The study version the policies were computed from, or
                ``None`` to insert regardless.
            expected_n_trials: The number of trials the policies were computed from, or
                ``None``.

        Raises:
            NotFoundError: No such study.
            StaleStateError: ``expected_version`` is not the study's version, or
                ``expected_n_trials`` not its number of trials.
            InvalidInputError: No policies, or a policy is not JSON.
        """

    @abc.abstractmethod
    def attach_trial(
        self,
        study_id: str,
        policy: Mapping[str, Any],
        values: Mapping[str, float],
        *,
        idempotency_key: IdempotencyKey | None = None,
    ) -> TrialWrite:
        """Add a completed trial evaluated elsewhere (source ``"attach"``); bumps the version.

        With ``idempotency_key``, at most once per key (as ``finish_trial``).

        Raises:
            NotFoundError: No such study.
            InvalidInputError: ``policy`` or ``values`` is not JSON; the key, as for
                ``finish_trial``.
        """

    @abc.abstractmethod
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
        """Complete or fail a pending trial; bumps the version.

        Finishing a finished trial the same way again (same status and values) returns it
        unchanged and bumps nothing, so a retried tell is harmless. A failed trial records
        ``failure_reason`` ``"reported"``.

        With ``idempotency_key``, in the same transaction under the study's write lock: if
        the key (of this owner and study) was stored within the retention, return its trial
        (``replayed``) and change nothing; otherwise finish the trial and store the key with
        the request's fingerprint and the trial's id. Only successes are stored: a call
        that raises stores no key.

        Args:
            study_id: The study.
            trial_id: The trial.
            status: ``"completed"`` (``values`` required) or ``"failed"`` (``values`` None).
            values: The reported metrics.
            idempotency_key: The request's ``Idempotency-Key``, or ``None``.
            sems: Standard errors of metrics of ``values`` (finite, non-negative), or
                ``None``.
            episodes: Episodes' values (at least 2) of metrics of ``values`` (which holds
                their mean), or ``None``.

        Raises:
            NotFoundError: No such study, or no such trial in it.
            ConflictError: The trial is already finished differently (code
                ``"trial_finished"``), or its lease ran out (``"trial_expired"``, whatever
                the finish: an expired trial takes no result). Not for a replay.
            InvalidInputError: ``status`` and ``values`` do not fit together; the key was
                stored with another ``fingerprint`` (``field`` ``"Idempotency-Key"``, code
                ``"idempotency_key_reused"``), or it is not 1 to 255 visible ASCII
                characters.
        """

    @abc.abstractmethod
    def prune_idempotency_keys(self) -> int:
        """Delete the keys older than the retention; returns how many."""

    # --------------------------------------------------------------------------- api keys

    @abc.abstractmethod
    def add_api_key(
        self, owner: str, digest: str, *, label: str | None = None, exist_ok: bool = False
    ) -> ApiKeyRecord:
        """Attach the key whose SHA-256 hex is ``digest`` to ``owner``.

        Serialised per digest, so replicas that import the same configured key at once add
        it once.

        Args:
            owner: The owner id (its studies' ``owner``).
            digest: SHA-256 hex of the key (64 lowercase hex digits).
            label: Whose key it is, in words.
            exist_ok: Return the stored key if this digest is known (whatever its owner and
                whether it is revoked) instead of refusing it.

        Raises:
            ConflictError: The digest is stored already (``"api_key_exists"``) and not
                ``exist_ok``.
            InvalidInputError: ``digest``, ``owner`` or ``label`` is malformed.
        """

    @abc.abstractmethod
    def find_api_key(self, digest: str) -> ApiKeyRecord | None:
        """The key with this digest (revoked or not), or ``None``."""

    @abc.abstractmethod
    def list_api_keys(self, owner: str | None = None) -> tuple[ApiKeyRecord, ...]:
        """Every key (of ``owner``, if given), revoked ones too, oldest first."""

    @abc.abstractmethod
    def revoke_api_key(self, key_id: str) -> ApiKeyRecord:
        """Revoke a key: it authenticates no more. Revoking it again keeps the first time.

        Raises:
            NotFoundError: No key with this id.
        """

    # ----------------------------------------------------------------------------- leases

    @abc.abstractmethod
    def heartbeat_trial(self, study_id: str, trial_id: str) -> TrialRecord:
        """Renew a pending trial's lease: ``heartbeat_at`` becomes now (the version stays).

        Raises:
            NotFoundError: No such study, or no such trial in it.
            ConflictError: The trial is not pending: code ``"trial_expired"`` if its lease
                ran out (it is failed now, and stays so), else ``"trial_finished"``.
        """

    @abc.abstractmethod
    def expire_trials(self, study_id: str | None = None) -> tuple[TrialRecord, ...]:
        """Fail the pending trials whose lease ran out, of one study or of all.

        Reads first and writes only the studies that have such trials. Without a lease,
        does nothing.

        Returns:
            The trials this call expired, as stored now (by study, then number).

        Raises:
            NotFoundError: ``study_id`` is given and there is no such study.
        """

    # -------------------------------------------------------------------------- lifecycle

    @abc.abstractmethod
    def close(self) -> None:
        """Release the storage's connections; the instance is unusable afterwards."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
