"""``/healthz`` and ``/metrics``."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from gmmbo.service.api.deps import OperationsDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz(operations: OperationsDep) -> dict[str, str]:
    """200 when the service and its database answer."""
    # A cheap query that touches the database: no study has this owner (owners are hex).
    operations.storage.list_studies("-health-")
    return {"status": "ok"}


@router.get("/metrics", response_class=Response)
def metrics(request: Request, operations: OperationsDep) -> Response:
    """Prometheus metrics: request, ask and fit latency; studies and trials."""
    state = request.app.state.metrics
    studies = operations.storage.list_studies()
    state.studies.set(len(studies))
    state.cached_studies.set(operations.cached_studies)
    pending = sum(s.n_pending for s in studies)
    completed = sum(s.n_completed for s in studies)
    state.trials.labels("pending").set(pending)
    state.trials.labels("completed").set(completed)
    state.trials.labels("failed").set(sum(s.n_trials for s in studies) - pending - completed)
    return Response(generate_latest(state.registry), media_type=CONTENT_TYPE_LATEST)
