"""What watchers read: studies' progress, a study's trials as columns and pages, and a
policy's GMR reference (the dashboard's data; any client may use them)."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response

from gmmbo.client.schema import (
    ErrorBody,
    PolicyReference,
    StudyProgress,
    StudyProgressList,
    TrialHistory,
    TrialOrder,
    TrialPage,
    TrialStatus,
)
from gmmbo.service import progress
from gmmbo.service.api.deps import OperationsDep, OwnerDep

router = APIRouter(tags=["progress"])

NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such study or trial"},
    422: {"model": ErrorBody, "description": "Invalid input; `field` names it"},
}
#: Largest page of ``trial-page``.
MAX_PAGE = 1000


@router.get("/v1/progress", response_model=StudyProgressList)
def list_progress(
    operations: OperationsDep,
    owner: OwnerDep,
    name: Annotated[
        str | None, Query(min_length=1, max_length=200, description="Only studies of this name")
    ] = None,
) -> StudyProgressList:
    """Where every study you can see stands (counts, best value, kernel in use, last
    activity), oldest first."""
    return StudyProgressList(studies=progress.study_progress(operations, owner, name=name))


@router.get("/v1/studies/{study_id}/progress", response_model=StudyProgress, responses=NOT_FOUND)
def study_progress(study_id: str, operations: OperationsDep, owner: OwnerDep) -> StudyProgress:
    """Where one study stands; its `version` changes whenever its trials do."""
    return progress.study_progress(operations, owner, study_id=study_id)[0]


@router.get("/v1/studies/{study_id}/history", response_model=TrialHistory, responses=NOT_FOUND)
def history(study_id: str, operations: OperationsDep, owner: OwnerDep) -> Response:
    """Every trial as columns (number, status, source, value, best so far), no policies."""
    # Serialised once, by pydantic's own encoder: FastAPI would validate the 10,000-trial
    # columns again against the response model before encoding them.
    body = progress.history(operations, study_id, owner).model_dump_json()
    return Response(body, media_type="application/json")


@router.get("/v1/studies/{study_id}/trial-page", response_model=TrialPage, responses=NOT_FOUND)
def trial_page(
    study_id: str,
    operations: OperationsDep,
    owner: OwnerDep,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1, description="Trials to skip")] = 0,
    limit: Annotated[int, Query(ge=1, le=MAX_PAGE, description="Trials per page")] = 50,
    order: Annotated[
        TrialOrder, Query(description="`number`, `value`, or either reversed (`-value`)")
    ] = "number",
    status: Annotated[TrialStatus | None, Query(description="Only trials of this status")] = None,
) -> TrialPage:
    """One page of the study's trials; by value, trials without one come last."""
    return progress.trial_page(
        operations, study_id, owner, offset=offset, limit=limit, order=order, status=status
    )


@router.get(
    "/v1/studies/{study_id}/trials/{trial_id}/reference",
    response_model=PolicyReference,
    responses={
        **NOT_FOUND,
        409: {"model": ErrorBody, "description": "`no_gmr`: the space declares no GMR"},
    },
)
def policy_reference(
    study_id: str, trial_id: str, operations: OperationsDep, owner: OwnerDep
) -> PolicyReference:
    """The trial's policy's GMR reference on the study's declared query points."""
    return progress.policy_reference(operations, study_id, trial_id, owner)
