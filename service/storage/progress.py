"""Read models for watching studies (the dashboard): summaries, columns and pages.

A study with 10,000 trials must draw in well under a second, so these queries never build a
``TrialRecord`` per trial: the history is a handful of columns (no policies), a page of the
trial table is ``LIMIT``/``OFFSET`` in SQL, and a study's best value is one aggregate over the
JSON metric (``json_extract`` on SQLite, ``->>`` on PostgreSQL, through SQLAlchemy's JSON
index). Every query runs in one read transaction of the storage, with its error mapping.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, cast, get_args

from sqlalchemy import ColumnElement, and_, case, func, literal, select
from sqlalchemy.orm import Session

from gmmbo.client.schema import FittedKernelName, TrialOrder, TrialOrigin
from gmmbo.service.errors import InvalidInputError
from gmmbo.service.storage.models import StudyRow, TrialRow
from gmmbo.service.storage.records import TrialRecord, TrialStatus
from gmmbo.service.storage.sql import (
    SQLStorage,
    _find_study,
    _status_counts,
    _trial_record,
    _visible_to,
)

__all__ = [
    "TRIAL_ORDERS",
    "StudyProgressRecord",
    "TrialColumns",
    "TrialOrder",
    "study_progress",
    "trial_columns",
    "trial_page",
]

TRIAL_ORDERS: tuple[TrialOrder, ...] = get_args(TrialOrder)


@dataclass(frozen=True, slots=True)
class StudyProgressRecord:
    """Where a study stands, for a list of studies.

    Attributes:
        id, name, created_at: The study's.
        kernel: The study's kernel setting (``auto`` included).
        model_kernel: The kernel of the model in use (the chosen one for ``auto``), or
            ``None`` before the first fit.
        metric, goal: The objective.
        n_trials, n_completed, n_pending, n_failed: Trial counts.
        best_value: The objective's best completed value among the trials that meet the
            constraints, or ``None`` (also for a study with several objectives).
        last_activity_at: The latest trial creation or finish, else the study's creation.
        version: Changes on every change to the study's trials (a watcher's cue to reload).
    """

    id: str
    name: str
    created_at: datetime
    kernel: str
    model_kernel: str | None
    metric: str
    goal: str
    n_trials: int
    n_completed: int
    n_pending: int
    n_failed: int
    best_value: float | None
    last_activity_at: datetime
    version: int


@dataclass(frozen=True, slots=True)
class TrialColumns:
    """Every trial of a study as columns (no policies), in trial-number order.

    Attributes:
        number, status: Per trial.
        source: ``"sobol"`` or ``"gp"`` (what suggested an asked trial), ``"attach"``, or
            ``"ask"`` (asked before the service recorded what suggested it).
        value: The objective's value of a completed trial, else ``None``.
        kernel: The kernel of the GP that suggested a trial, else ``None``.
        feasible: Whether a completed trial meets the study's constraints (without
            constraints: always true).
    """

    number: tuple[int, ...]
    status: tuple[TrialStatus, ...]
    source: tuple[TrialOrigin, ...]
    value: tuple[float | None, ...]
    kernel: tuple[FittedKernelName | None, ...]
    feasible: tuple[bool, ...] = ()


def _objective(row: StudyRow) -> tuple[str, str]:
    """The (first) objective's metric and goal, from the stored spec."""
    objective = (row.spec.get("objectives") or [row.spec["objective"]])[0]
    return str(objective["metric"]), str(objective.get("goal", "minimize"))


def _feasible(row: StudyRow) -> list[ColumnElement[bool]]:
    """SQL conditions that a completed trial meets the study's outcome constraints."""
    out: list[ColumnElement[bool]] = []
    for constraint in row.spec.get("constraints") or []:
        value = TrialRow.values[str(constraint["metric"])].as_float()
        bound = float(constraint["bound"])
        out.append(value <= bound if constraint["op"] == "<=" else value >= bound)
    return out


def _metric_value(metric: str) -> ColumnElement[Any]:
    """The objective's value of a completed trial as a float column (else NULL)."""
    return case((TrialRow.status == "completed", TrialRow.values[metric].as_float()), else_=None)


def _model_kernel(row: StudyRow) -> str | None:
    state = row.model_state
    if not isinstance(state, dict):
        return None
    selection = state.get("selection")
    if isinstance(selection, dict) and isinstance(selection.get("chosen"), str):
        return str(selection["chosen"])
    kernel = state.get("kernel", row.spec.get("kernel"))
    return str(kernel) if isinstance(kernel, str) and kernel != "auto" else None


def _progress(session: Session, row: StudyRow) -> StudyProgressRecord:
    metric, goal = _objective(row)
    counts: Counter[str] = _status_counts(session, row.id)
    value = _metric_value(metric)
    feasible = _feasible(row)
    if feasible:  # the best value counts feasible trials only
        value = case((and_(*feasible), value), else_=None)
    best_of = func.max(value) if goal == "maximize" else func.min(value)
    # One pass over the study's trials: the best value counts completed trials only
    # (``_metric_value`` is NULL for the others); the latest ask or finish counts them all.
    best, last_created, last_finished = session.execute(
        select(best_of, func.max(TrialRow.created_at), func.max(TrialRow.finished_at)).where(
            TrialRow.study_id == row.id
        )
    ).one()
    if len(row.spec.get("objectives") or ()) > 1:
        best = None  # several objectives: a front, no single best value
    moments = [m for m in (row.created_at, last_created, last_finished) if m]
    return StudyProgressRecord(
        id=row.id,
        name=row.name,
        created_at=row.created_at,
        kernel=str(row.spec.get("kernel", "auto")),
        model_kernel=_model_kernel(row),
        metric=metric,
        goal=goal,
        n_trials=row.next_trial_number,
        n_completed=counts["completed"],
        n_pending=counts["pending"],
        n_failed=counts["failed"],
        best_value=float(best) if best is not None else None,
        last_activity_at=max(_aware(m) for m in moments),
        version=row.version,
    )


def _aware(moment: datetime | str) -> datetime:
    # An aggregate (func.max) skips the column's UTC type: SQLite returns its stored text.
    if isinstance(moment, str):
        moment = datetime.fromisoformat(moment)
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def study_progress(
    storage: SQLStorage,
    owner: str | None,
    *,
    study_id: str | None = None,
    name: str | None = None,
) -> tuple[StudyProgressRecord, ...]:
    """Progress of one study (``study_id``: 404 if ``owner`` cannot see it) or of every
    study ``owner`` can see (of ``name``, when given), oldest first."""
    with storage._reading() as session:
        if study_id is not None:
            return (_progress(session, _find_study(session, study_id, owner)),)
        where = (*_visible_to(owner), *(() if name is None else (StudyRow.name == name,)))
        rows = session.scalars(
            select(StudyRow).where(*where).order_by(StudyRow.created_at, StudyRow.id)
        ).all()
        return tuple(_progress(session, row) for row in rows)


def trial_columns(storage: SQLStorage, study_id: str, owner: str | None) -> TrialColumns:
    """The study's trials as columns, by number (404 if ``owner`` cannot see the study)."""
    with storage._reading() as session:
        study = _find_study(session, study_id, owner)
        metric, _ = _objective(study)
        conditions = _feasible(study)
        rows = session.execute(
            select(
                TrialRow.number,
                TrialRow.status,
                TrialRow.source,
                TrialRow.suggested_by,
                _metric_value(metric),
                TrialRow.suggested_kernel,
                case((and_(*conditions), True), else_=False) if conditions else literal(True),
            )
            .where(TrialRow.study_id == study_id)
            .order_by(TrialRow.number)
        ).all()
    return TrialColumns(
        number=tuple(int(row[0]) for row in rows),
        status=tuple(row[1] for row in rows),
        source=tuple("attach" if row[2] == "attach" else (row[3] or "ask") for row in rows),
        value=tuple(float(row[4]) if row[4] is not None else None for row in rows),
        kernel=tuple(cast(FittedKernelName | None, row[5]) for row in rows),
        feasible=tuple(bool(row[6]) for row in rows),
    )


def trial_page(
    storage: SQLStorage,
    study_id: str,
    owner: str | None,
    *,
    offset: int = 0,
    limit: int = 50,
    order: TrialOrder = "number",
    status: TrialStatus | None = None,
) -> tuple[tuple[TrialRecord, ...], int]:
    """One page of the study's trials and how many trials match in all.

    Sorted by ``order``; by value, trials without one (pending, failed) come last, and ties
    go by number. ``status`` keeps only trials of that status.
    """
    if order not in TRIAL_ORDERS:
        raise InvalidInputError(f"order: one of {', '.join(TRIAL_ORDERS)}", field="order")
    with storage._reading() as session:
        study = _find_study(session, study_id, owner)
        metric, _ = _objective(study)
        where = [TrialRow.study_id == study_id]
        if status is not None:
            where.append(TrialRow.status == status)
        total = session.scalar(select(func.count()).select_from(TrialRow).where(*where)) or 0
        value = _metric_value(metric)
        by: list[Any]
        if order == "number":
            by = [TrialRow.number]
        elif order == "-number":
            by = [TrialRow.number.desc()]
        elif order == "value":
            by = [value.is_(None), value, TrialRow.number]
        else:
            by = [value.is_(None), value.desc(), TrialRow.number]
        rows = session.scalars(
            select(TrialRow).where(*where).order_by(*by).offset(offset).limit(limit)
        ).all()
        return tuple(_trial_record(row, storage._lease) for row in rows), int(total)
