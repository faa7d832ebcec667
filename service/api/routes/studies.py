"""``/v1/studies``: create, list, read and delete studies."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query, Response, status

from gmmbo.client.schema import ErrorBody, StudyCreate, StudyList, StudyPublic
from gmmbo.service.api.deps import OperationsDep, OwnerDep

router = APIRouter(prefix="/v1/studies", tags=["studies"])

NOT_FOUND: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such study"}
}
INVALID: dict[int | str, dict[str, Any]] = {
    422: {"model": ErrorBody, "description": "Invalid input; `field` names it"}
}

CREATE_EXAMPLE = {
    "name": "reach-f2",
    "space": {
        "n_components": 4,
        "n_dims": 3,
        "mean_bounds": [[[t, t], [-0.5, 0.5], [0.3, 1.0]] for t in (0.0, 0.33, 0.67, 1.0)],
        "std_bounds": [[0.1, 0.1], [0.03, 0.2], [0.03, 0.2]],
        "covariance": "diagonal",
        "weights": "equal",
        "gmr": {"inputs": [0], "grid": {"low": 0.0, "high": 1.0, "n": 41}},
    },
    "objective": {"metric": "f2", "goal": "minimize"},
    "kernel": "auto",
    "n_initial": 8,
    "seed": 0,
}


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=StudyPublic,
    responses={
        **INVALID,
        200: {"model": StudyPublic, "description": "`load_if_exists`: the study of that name"},
        409: {
            "model": ErrorBody,
            "description": "`study_exists`: `load_if_exists`, and the study of that name has "
            "another space, objective or kernel",
        },
    },
    openapi_extra={"requestBody": {"content": {"application/json": {"example": CREATE_EXAMPLE}}}},
)
def create_study(
    body: StudyCreate,
    response: Response,
    operations: OperationsDep,
    owner: OwnerDep,
    load_if_exists: Annotated[
        bool,
        Query(
            description="Return the oldest study of this name instead of creating one (200), "
            "if it has the same space, objective and kernel (else 409 `study_exists`). "
            "Workers that start together get the same study."
        ),
    ] = False,
) -> StudyPublic:
    """Create a study: a policy space, an objective and a kernel."""
    if not load_if_exists:
        return operations.create_study(body, owner).to_public()
    study, created = operations.create_or_load_study(body, owner)
    if not created:
        response.status_code = status.HTTP_200_OK
    return study.to_public()


@router.get("", response_model=StudyList)
def list_studies(
    operations: OperationsDep,
    owner: OwnerDep,
    name: Annotated[
        str | None, Query(min_length=1, max_length=200, description="Only studies of this name")
    ] = None,
) -> StudyList:
    """Every study you can see, oldest first."""
    return StudyList(studies=[s.to_public() for s in operations.list_studies(owner, name=name)])


@router.get("/{study_id}", response_model=StudyPublic, responses=NOT_FOUND)
def get_study(study_id: str, operations: OperationsDep, owner: OwnerDep) -> StudyPublic:
    """One study, with its trial counts."""
    return operations.get_study(study_id, owner).to_public()


@router.delete("/{study_id}", status_code=status.HTTP_204_NO_CONTENT, responses=NOT_FOUND)
def delete_study(study_id: str, operations: OperationsDep, owner: OwnerDep) -> Response:
    """Delete a study and all its trials."""
    operations.delete_study(study_id, owner)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
