"""Immutable snapshots of stored studies and trials, as the storage returns them.

Records are frozen dataclasses whose JSON fields are frozen too (mappings are read-only
``MappingProxyType`` views, lists are tuples), so a record can be shared between threads
and cached without anyone changing it behind the storage's back. ``to_public()`` converts a
record to the wire schema.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime
from types import MappingProxyType
from typing import Any, Literal, NamedTuple

from gmmbo.client.schema import (
    FailureReason,
    FittedKernelName,
    StudyCreate,
    StudyPublic,
    Suggester,
    TrialPublic,
    TrialStatus,
)
from gmmbo.service.errors import InvalidInputError

__all__ = [
    "ApiKeyRecord",
    "AskedTrials",
    "FrozenJSON",
    "IdempotencyKey",
    "StorageTotals",
    "StudyRecord",
    "StudySnapshot",
    "StudyStates",
    "Suggester",
    "TrialRecord",
    "TrialSource",
    "TrialState",
    "TrialWrite",
    "freeze_json",
    "json_copy",
    "thaw_json",
]

TrialSource = Literal["ask", "attach"]

#: A read-only JSON object: nested mappings are ``MappingProxyType``, arrays are tuples.
FrozenJSON = Mapping[str, Any]


def json_copy(value: Any, *, field: str) -> Any:
    """A deep copy of ``value`` through JSON, refusing what JSON cannot hold.

    Used on everything the storage writes, so that a caller's later changes to its own
    objects never reach the database and NaN or infinity never enter it.

    Raises:
        InvalidInputError: ``value`` holds NaN, an infinity or a non-JSON type.
    """
    try:
        return json.loads(json.dumps(value, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise InvalidInputError(f"{field}: not storable as JSON ({exc})", field=field) from exc


#: The types ``json.loads`` gives scalars (exactly: a subclass goes the general way).
_JSON_SCALAR_TYPES = frozenset({float, int, str, bool, type(None)})


def freeze_json(value: Any) -> Any:
    """A read-only view of a JSON value: dicts become mapping proxies, lists become tuples."""
    kind = type(value)
    if kind is list or kind is tuple or isinstance(value, list | tuple):
        # Lists of numbers (a policy's rows) in one step, their element types checked in
        # one C-level pass: snapshots freeze every trial's policy on every ask (measured,
        # K = 4, D = 3: 0.2 ms per policy with a per-element ``isinstance``, 0.1 ms so).
        if _JSON_SCALAR_TYPES.issuperset(map(type, value)):
            return tuple(value)
        return tuple(freeze_json(item) for item in value)
    if kind is dict or isinstance(value, Mapping):
        return MappingProxyType({key: freeze_json(item) for key, item in value.items()})
    return value


def thaw_json(value: Any) -> Any:
    """A fresh, mutable copy of a frozen JSON value (the inverse of ``freeze_json``)."""
    if isinstance(value, Mapping):
        return {key: thaw_json(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [thaw_json(item) for item in value]
    return value


@dataclass(frozen=True, slots=True)
class StudyRecord:
    """A study as stored, at one moment.

    Attributes:
        id: uuid4 hex string.
        name: The study's name.
        owner: Who may see the study (an API key's owner), or ``None``.
        spec: ``StudyCreate`` without ``name`` (space, objective, kernel, n_initial, seed).
        created_at: When the study was created (aware, UTC).
        version: Bumped on every change to the study's trials; starts at 0.
        n_trials: Number of trials; also the number the next trial gets.
        n_completed: Number of completed trials.
        n_pending: Number of pending trials.
        model_state: GP hyperparameters saved for a warm start, or ``None``.
        model_state_version: The ``version`` whose data ``model_state`` was fitted to.
    """

    id: str
    name: str
    owner: str | None
    spec: FrozenJSON
    created_at: datetime
    version: int
    n_trials: int
    n_completed: int
    n_pending: int
    model_state: FrozenJSON | None
    model_state_version: int | None

    def spec_model(self) -> StudyCreate:
        """The study's creation request, parsed anew (a fresh, mutable object each call)."""
        return StudyCreate.model_validate({"name": self.name, **thaw_json(self.spec)})

    def to_public(self) -> StudyPublic:
        """The study in the wire schema."""
        spec = thaw_json(self.spec)
        # Old specs have one `objective`, newer ones either that or a list of `objectives`:
        # the public study always shows both (`objective` is the first of them).
        objectives = spec.get("objectives") or [spec["objective"]]
        return StudyPublic.model_validate(
            {
                "id": self.id,
                "name": self.name,
                **spec,
                "objective": objectives[0],
                "objectives": objectives,
                "created_at": self.created_at,
                "n_trials": self.n_trials,
                "n_completed": self.n_completed,
            }
        )


@dataclass(frozen=True, slots=True)
class TrialRecord:
    """A trial as stored, at one moment.

    Attributes:
        id: uuid4 hex string.
        study_id: The study the trial belongs to.
        number: Position in the study, ``0..n-1`` without gaps.
        status: ``"pending"``, ``"completed"`` or ``"failed"``.
        worker_id: The worker that asked for the trial, or ``None``.
        policy: The GMM policy (``GMMPolicy`` as JSON).
        values: Reported metrics of a completed trial, else ``None``.
        source: ``"ask"`` (suggested by the service) or ``"attach"`` (evaluated elsewhere).
        created_at: When the trial was created (aware, UTC).
        finished_at: When it was completed or failed, else ``None``.
        heartbeat_at: Last sign of life of its worker (set by the ask, renewed by
            heartbeats), else ``None`` (attached trials).
        failure_reason: Of a failed trial, ``"reported"`` (told) or ``"lease_expired"``.
        lease_expires_at: Of a pending trial when the service has a lease: when it expires
            unless renewed (``heartbeat_at`` + the lease); else ``None``.
        suggested_by: Of an asked trial, ``"sobol"`` or ``"gp"``; ``None`` for attached ones
            (and ones asked before the service recorded it).
        suggested_kernel: Of a trial the GP suggested, the fitted kernel of the model the
            ask used (for ``auto``, the one chosen then); else ``None``.
        sems: Of a completed trial told with standard errors (or episodes): metric ->
            standard error of its value; else ``None``.
        episodes: Of a completed trial told with episodes: metric -> their values.
    """

    id: str
    study_id: str
    number: int
    status: TrialStatus
    worker_id: str | None
    policy: FrozenJSON
    values: FrozenJSON | None
    source: TrialSource
    created_at: datetime
    finished_at: datetime | None
    heartbeat_at: datetime | None
    failure_reason: FailureReason | None = None
    lease_expires_at: datetime | None = None
    suggested_by: Suggester | None = None
    suggested_kernel: FittedKernelName | None = None
    sems: FrozenJSON | None = None
    episodes: FrozenJSON | None = None

    @property
    def is_finished(self) -> bool:
        """Whether the trial is completed or failed (and so immutable)."""
        return self.status != "pending"

    def to_public(self) -> TrialPublic:
        """The trial in the wire schema."""
        return TrialPublic.model_validate(
            {
                "id": self.id,
                "number": self.number,
                "status": self.status,
                "worker_id": self.worker_id,
                "policy": thaw_json(self.policy),
                "values": thaw_json(self.values),
                "created_at": self.created_at,
                "finished_at": self.finished_at,
                "heartbeat_at": self.heartbeat_at,
                "lease_expires_at": self.lease_expires_at,
                "failure_reason": self.failure_reason,
                "suggested_kernel": self.suggested_kernel,
                "sems": thaw_json(self.sems),
                "episodes": thaw_json(self.episodes),
            }
        )


@dataclass(frozen=True, slots=True)
class IdempotencyKey:
    """An ``Idempotency-Key`` sent with a write, with what identifies its request.

    Storing (key, fingerprint, trial id) is enough to answer a retry: a finished trial never
    changes, so the route re-renders it as the first response rendered it.

    Attributes:
        key: The header's value.
        owner: The caller's owner id, or ``None`` (no API keys).
        route: Which write it is (``"tell"``, ``"attach"``), named in a refusal.
        fingerprint: SHA-256 hex of the canonical request: a retry has the same one.
    """

    key: str
    owner: str | None
    route: str
    fingerprint: str


class TrialWrite(NamedTuple):
    """The trial a tell or attach left, and whether an earlier request with the same
    ``Idempotency-Key`` wrote it (``replayed``: this call changed nothing)."""

    trial: TrialRecord
    replayed: bool


@dataclass(frozen=True, slots=True)
class ApiKeyRecord:
    """An API key as stored (without the key: only its digest is kept, and not shown).

    Attributes:
        id: uuid4 hex string, what ``gmmbo keys revoke`` takes.
        owner: The owner id the key authenticates as (``StudyRecord.owner``).
        label: Whose key it is, in words, or ``None``.
        created_at: When it was added (aware, UTC).
        revoked_at: When it was revoked, or ``None`` while it is valid.
    """

    id: str
    owner: str
    label: str | None
    created_at: datetime
    revoked_at: datetime | None


class StudySnapshot(NamedTuple):
    """A study and all its trials (ordered by number), read in one transaction."""

    study: StudyRecord
    trials: tuple[TrialRecord, ...]


class TrialState(NamedTuple):
    """A trial's id and status: what the prepared-suggestion check reads."""

    id: str
    status: TrialStatus


class StudyStates(NamedTuple):
    """A study and its trials' ids and statuses (ordered by number), read in one
    transaction: a snapshot without the policies and values."""

    study: StudyRecord
    trials: tuple[TrialState, ...]


class StorageTotals(NamedTuple):
    """How many studies the database holds, and how many trials by status (all owners)."""

    studies: int
    trials: Mapping[TrialStatus, int]


class AskedTrials(NamedTuple):
    """The trials an ask returns; ``created`` is false when a retried ask found them pending."""

    trials: tuple[TrialRecord, ...]
    created: bool
