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
    state.set_totals(operations.storage.totals())
    state.cached_studies.set(operations.cached_studies)
    return Response(generate_latest(state.registry), media_type=CONTENT_TYPE_LATEST)
