"""What watchers of a study read (the dashboard, or any client): its progress, its trials
as columns and pages, and a policy's GMR reference.

Read-only, so no study lock and no model: the queries are ``gmmbo.service.storage.progress``'s,
and the reference is the closed-form GMR of ``gmmbo.service.bo.gmr``, the one the
``trajectory`` kernel compares policies by.
"""

from __future__ import annotations

import math

import torch

from gmmbo.client.schema import (
    GMMPolicy,
    PolicyReference,
    StudyProgress,
    TrialHistory,
    TrialOrder,
    TrialPage,
    TrialStatus,
)
from gmmbo.service.bo.gmr import GMRExecution, conditional_moments
from gmmbo.service.bo.space import DTYPE, GMMTensors
from gmmbo.service.errors import ConflictError
from gmmbo.service.operations import StudyOperations
from gmmbo.service.storage import SQLStorage
from gmmbo.service.storage import progress as queries

__all__ = ["history", "policy_reference", "study_progress", "trial_page"]


def _database(operations: StudyOperations) -> SQLStorage:
    """The study storage as SQL: these reads aggregate and page in the database."""
    storage = operations.storage
    if not isinstance(storage, SQLStorage):  # pragma: no cover - the service has no other
        raise TypeError(f"progress queries need an SQLStorage, not {type(storage).__name__}")
    return storage


def study_progress(
    operations: StudyOperations,
    owner: str | None,
    *,
    study_id: str | None = None,
    name: str | None = None,
) -> list[StudyProgress]:
    """One study's progress (``study_id``), or that of every study ``owner`` can see."""
    records = queries.study_progress(_database(operations), owner, study_id=study_id, name=name)
    return [StudyProgress.model_validate(record, from_attributes=True) for record in records]


def history(operations: StudyOperations, study_id: str, owner: str | None) -> TrialHistory:
    """The study's trials as columns, with the best value so far after each."""
    study = operations.get_study(study_id, owner)
    spec = study.spec_model()
    columns = queries.trial_columns(_database(operations), study_id, owner)
    sign = 1.0 if spec.primary.goal == "maximize" else -1.0
    best: list[float | None] = []
    so_far = -math.inf
    # Only feasible trials count; several objectives have no single best value.
    counts = not spec.multi_objective
    for value, feasible in zip(columns.value, columns.feasible, strict=True):
        if value is not None and feasible and counts:
            so_far = max(so_far, sign * value)
        best.append(sign * so_far if so_far > -math.inf else None)
    return TrialHistory(
        metric=spec.primary.metric,
        goal=spec.primary.goal,
        n_initial=spec.n_initial,
        number=list(columns.number),
        status=list(columns.status),
        source=list(columns.source),
        value=list(columns.value),
        best=best,
        kernel=list(columns.kernel),
    )


def trial_page(
    operations: StudyOperations,
    study_id: str,
    owner: str | None,
    *,
    offset: int,
    limit: int,
    order: TrialOrder,
    status: TrialStatus | None,
) -> TrialPage:
    """A page of the study's trials, sorted by ``order``, of ``status`` only if given."""
    trials, total = queries.trial_page(
        _database(operations),
        study_id,
        owner,
        offset=offset,
        limit=limit,
        order=order,
        status=status,
    )
    return TrialPage(
        trials=[t.to_public() for t in trials], total=total, offset=offset, limit=limit
    )


def _gmm_tensors(policy: GMMPolicy) -> GMMTensors:
    """One policy as a batch of one: ``1 x K``, ``1 x K x D`` (and ``1 x K x D x D``)."""
    covariances = torch.tensor(policy.covariances, dtype=DTYPE)  # K x D x D
    stds = torch.diagonal(covariances, dim1=-2, dim2=-1).sqrt()  # K x D
    off_diagonal = covariances - torch.diag_embed(stds**2)
    corr_cholesky = None
    if bool(off_diagonal.abs().gt(0).any()):
        correlation = covariances / (stds.unsqueeze(-1) * stds.unsqueeze(-2))
        corr_cholesky = torch.linalg.cholesky(correlation).unsqueeze(0)
    return GMMTensors(
        log_weights=torch.tensor(policy.weights, dtype=DTYPE).log().unsqueeze(0),
        means=torch.tensor(policy.means, dtype=DTYPE).unsqueeze(0),
        stds=stds.unsqueeze(0),
        corr_cholesky=corr_cholesky,
    )


def policy_reference(
    operations: StudyOperations, study_id: str, trial_id: str, owner: str | None
) -> PolicyReference:
    """The GMR reference of a trial's policy on the study's declared query points.

    Raises:
        ConflictError: ``no_gmr``, the study's space declares no GMR execution.
    """
    study = operations.get_study(study_id, owner)
    space = study.spec_model().space
    if space.gmr is None:
        raise ConflictError(
            f"study {study_id} declares no GMR execution (space.gmr): a policy has no "
            "reference trajectory",
            code="no_gmr",
        )
    policy = operations.trial(study_id, trial_id, owner).to_public().policy
    execution = GMRExecution.from_spec(space.gmr, space.n_dims)
    mean, std = conditional_moments(_gmm_tensors(policy), execution)
    assert std is not None  # with_std=True
    return PolicyReference(
        inputs=list(execution.inputs),
        outputs=list(execution.outputs),
        points=execution.points.tolist(),
        mean=mean[0].tolist(),
        std=std[0].tolist(),
    )
