"""Ask/tell and the study's trials, model and predictions."""

from __future__ import annotations

import time
from typing import Annotated, Any

from fastapi import APIRouter, Body, Query, Request, Response, status

from gmmbo.client.schema import (
    AskRequest,
    AskResponse,
    AttachRequest,
    BestBy,
    ErrorBody,
    ModelSummary,
    PredictRequest,
    PredictResponse,
    TellRequest,
    TrialList,
    TrialPublic,
)
from gmmbo.service.api.deps import IdempotencyKeyDep, OperationsDep, OwnerDep
from gmmbo.service.storage import TrialWrite

router = APIRouter(prefix="/v1/studies/{study_id}", tags=["trials"])

ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"model": ErrorBody, "description": "No such study or trial"},
    409: {"model": ErrorBody, "description": "Conflicts with the stored state"},
    422: {"model": ErrorBody, "description": "Invalid input; `field` names it"},
}

#: The answers of a write that names a pending trial (tell, heartbeat).
TRIAL_ERRORS: dict[int | str, dict[str, Any]] = {
    **ERRORS,
    409: {
        "model": ErrorBody,
        "description": "`trial_expired`: the trial's lease ran out (it is failed); "
        "`trial_finished`: it is already finished otherwise",
    },
}


#: Marks the answer to a retry that an earlier request with its ``Idempotency-Key`` wrote.
REPLAYED_HEADER = "Idempotent-Replayed"


def written_trial(written: TrialWrite, response: Response) -> TrialPublic:
    """The trial a tell or attach left. A replay gets the first answer's status and body (a
    finished trial never changes, so rendering it again gives them), and says it is one."""
    if written.replayed:
        response.headers[REPLAYED_HEADER] = "true"
    return written.trial.to_public()


@router.post(
    "/ask",
    response_model=AskResponse,
    responses=ERRORS,
    openapi_extra={
        "requestBody": {
            "content": {"application/json": {"example": {"count": 1, "worker_id": "robot-1"}}}
        }
    },
)
def ask(
    study_id: str,
    request: Request,
    operations: OperationsDep,
    owner: OwnerDep,
    body: Annotated[AskRequest | None, Body()] = None,
) -> AskResponse:
    """Policies to evaluate next. Asking again with the same `worker_id` while that worker's
    trials are pending returns those same trials: a retried request never creates new ones.
    Every field has a default: no body (or `{}`) asks for one trial for no worker."""
    body = body or AskRequest()
    start = time.perf_counter()
    result = operations.ask(study_id, body.count, body.worker_id, owner)
    if result.source is not None:
        elapsed = time.perf_counter() - start
        request.app.state.metrics.ask_seconds.labels(result.source).observe(elapsed)
    return AskResponse(trials=[t.to_public() for t in result.trials])


@router.post(
    "/tell",
    response_model=TrialPublic,
    responses=TRIAL_ERRORS,
    openapi_extra={
        "requestBody": {
            "content": {
                "application/json": {
                    "example": {"trial_id": "3f2a9c...", "values": {"f2": 0.042, "f1": 0.31}}
                }
            }
        }
    },
)
def tell(
    study_id: str,
    body: TellRequest,
    response: Response,
    operations: OperationsDep,
    owner: OwnerDep,
    idempotency_key: IdempotencyKeyDep = None,
) -> TrialPublic:
    """Report a trial's result (`values`, which must hold every objective's and constrained
    metric, with optional `sems`; or `episodes` of a metric, stored with their mean and its
    standard error) or its failure (`status: "failed"`). An identical repeated tell returns
    the same trial; a different tell on a finished trial is 409 `trial_finished`, any tell
    on a trial whose lease expired 409 `trial_expired`. With an `Idempotency-Key`, a retry
    gets the first
    response back."""
    written = operations.tell(study_id, body, owner, idempotency_key=idempotency_key)
    return written_trial(written, response)


EXAMPLE_POLICY = {
    "weights": [0.5, 0.5],
    "means": [[0.0, 0.1, 0.5], [1.0, -0.2, 0.6]],
    "covariances": [
        [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.02]],
        [[0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.02]],
    ],
}


@router.post(
    "/trials",
    status_code=status.HTTP_201_CREATED,
    response_model=TrialPublic,
    responses=ERRORS,
    openapi_extra={
        "requestBody": {
            "content": {
                "application/json": {
                    "example": {"policy": EXAMPLE_POLICY, "values": {"f2": 0.12, "f1": 0.03}}
                }
            }
        }
    },
)
def attach_trial(
    study_id: str,
    body: AttachRequest,
    response: Response,
    operations: OperationsDep,
    owner: OwnerDep,
    idempotency_key: IdempotencyKeyDep = None,
) -> TrialPublic:
    """Attach a policy evaluated elsewhere (warm start from data you already have). With an
    `Idempotency-Key`, a retry after a lost response attaches nothing more and gets the
    first response back."""
    written = operations.attach(study_id, body, owner, idempotency_key=idempotency_key)
    return written_trial(written, response)


@router.get("/trials", response_model=TrialList, responses=ERRORS)
def list_trials(study_id: str, operations: OperationsDep, owner: OwnerDep) -> TrialList:
    """Every trial of the study, by number."""
    return TrialList(trials=[t.to_public() for t in operations.trials(study_id, owner)])


@router.get("/trials/{trial_id}", response_model=TrialPublic, responses=ERRORS)
def get_trial(
    study_id: str, trial_id: str, operations: OperationsDep, owner: OwnerDep
) -> TrialPublic:
    """One trial of the study."""
    return operations.trial(study_id, trial_id, owner).to_public()


@router.post("/trials/{trial_id}/heartbeat", response_model=TrialPublic, responses=TRIAL_ERRORS)
def heartbeat(
    study_id: str, trial_id: str, operations: OperationsDep, owner: OwnerDep
) -> TrialPublic:
    """Renew a pending trial's lease while its evaluation runs: `heartbeat_at` becomes now
    and `lease_expires_at` moves on. When the service has a lease (`lease_expires_at` is
    set), a trial without a heartbeat for that long is failed (`failure_reason:
    "lease_expired"`); send one every third of the lease or so. 409 `trial_expired` when
    too late, `trial_finished` once the trial is told."""
    return operations.heartbeat(study_id, trial_id, owner).to_public()


@router.get("/best", response_model=TrialPublic, responses=ERRORS)
def best_trial(
    study_id: str, operations: OperationsDep, owner: OwnerDep, by: BestBy | None = None
) -> TrialPublic:
    """The best completed trial that meets the study's constraints (409
    `no_completed_trials` while there is none, `no_feasible_trials` while none meets them).
    `by=model`: the one with the best posterior mean of the GP (noise-aware: a lucky noisy
    value does not win); `by=observed`: the best told value. Default: `model` for a study
    with any trial told with `sems` or `episodes`, else `observed`. A study with several
    objectives has no single best: 409 `multi_objective`, see `/pareto`."""
    return operations.best(study_id, owner, by=by).to_public()


@router.get("/pareto", response_model=TrialList, responses=ERRORS)
def pareto_front(study_id: str, operations: OperationsDep, owner: OwnerDep) -> TrialList:
    """The Pareto front: the completed trials that meet the constraints and that no other
    such trial dominates (as good on every objective, better on one), by number. For one
    objective, the best trial (and any tied with it). 409 like `/best`."""
    return TrialList(trials=[t.to_public() for t in operations.pareto(study_id, owner)])


@router.get("/model", response_model=ModelSummary, responses=ERRORS)
def model(
    study_id: str,
    operations: OperationsDep,
    owner: OwnerDep,
    metric: Annotated[
        str | None,
        Query(
            description="Another modelled metric than the first objective: a second "
            "objective or a constrained metric (each has its own GP)"
        ),
    ] = None,
) -> ModelSummary:
    """The fitted GP: its hyperparameters and which mixture component the objective (or
    `metric`) depends on (`component_relevance`). 409 while fewer than 2 trials are
    completed; 422 for a metric the study does not model."""
    return operations.model_summary(study_id, owner, metric=metric)


@router.post(
    "/predict",
    response_model=PredictResponse,
    responses=ERRORS,
    openapi_extra={
        "requestBody": {
            "content": {"application/json": {"example": {"policies": [EXAMPLE_POLICY]}}}
        }
    },
)
def predict(
    study_id: str, body: PredictRequest, operations: OperationsDep, owner: OwnerDep
) -> PredictResponse:
    """The posterior mean and standard deviation at these policies, in the units of the
    objective (or of the body's `metric`)."""
    return operations.predict(study_id, body.policies, owner, metric=body.metric)
