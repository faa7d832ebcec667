"""The FastAPI application: ``create_app(settings)`` wires settings, storage and routes.

The parts it wires live in ``gmmbo.service.api``: the routes, the error handlers
(``errors``), the middleware (``middleware``) and the OpenAPI document and ``/docs``
(``openapi``).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import torch
from fastapi import Depends, FastAPI

from gmmbo.service.api.errors import install_error_handlers
from gmmbo.service.api.keys import ApiKeys
from gmmbo.service.api.middleware import BodySizeLimit, record_latency, require_json_body
from gmmbo.service.api.openapi import install_openapi, serve_swagger_ui
from gmmbo.service.api.routes import health, progress, studies, trials
from gmmbo.service.bo.suggest import AcquisitionSettings, acquisition_for_effort
from gmmbo.service.maintenance import Maintenance
from gmmbo.service.metrics import ServiceMetrics
from gmmbo.service.operations import StudyOperations
from gmmbo.service.settings import Settings
from gmmbo.service.storage import SQLStorage
from gmmbo.service.structured_logging import configure_logging
from gmmbo.service.ui import install_ui

logger = logging.getLogger("gmmbo.app")


def _set_torch_threads(threads: int) -> None:
    # GP tensors here are small: more intra-op threads than cores only adds synchronisation
    # (measured 3 ms vs 43 ms per marginal-likelihood step with 1 vs 2 threads on 2 cores).
    torch.set_num_threads(threads)
    # Raises when already set, or once parallel work has run in this process.
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)


def create_app(
    settings: Settings | None = None,
    *,
    acquisition: AcquisitionSettings | None = None,
    background_fits: bool = True,
) -> FastAPI:
    """The service as an ASGI app.

    Args:
        settings: configuration (default: from ``GMMBO_*`` environment variables).
        acquisition: the acquisition optimiser's effort (default: that of
            ``settings.acquisition_effort``).
        background_fits: refit GPs after tells on a background thread.
    """
    settings = settings or Settings()
    configure_logging(settings.log_level)
    _set_torch_threads(settings.torch_threads)
    acquisition = acquisition or acquisition_for_effort(settings.acquisition_effort)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        storage = SQLStorage.from_settings(settings)
        storage.upgrade_schema()
        app.state.api_keys = ApiKeys(storage, settings)
        app.state.api_keys.start()  # imports GMMBO_API_KEYS; are keys required?
        app.state.operations = StudyOperations(
            storage, settings, acquisition=acquisition, background_fits=background_fits
        )
        app.state.operations.on_fit = app.state.metrics.fit_seconds.observe
        app.state.operations.on_suggestion = app.state.metrics.count_suggestion
        app.state.operations.on_ask_timing = app.state.metrics.observe_ask
        app.state.maintenance = Maintenance(storage, settings)  # lease sweep, key pruning
        app.state.maintenance.start()
        logger.info("service started", extra={"database": settings.database_url_for_logs})
        try:
            yield
        finally:
            app.state.maintenance.close()
            app.state.operations.close()
            storage.close()
            logger.info("service stopped")

    app = FastAPI(
        docs_url=None,  # served below from the package's own files, not a CDN
        redoc_url=None,
        title="gmmbo",
        version="0.1.0",
        summary="Bayesian optimisation of Gaussian-mixture-model robot policies",
        description=(
            "Create a study with a GMM policy space, then ask for policies, evaluate them "
            "(rollouts), and tell the results. The GP compares policies with the probability "
            "product kernel."
        ),
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.metrics = ServiceMetrics()
    install_error_handlers(app)
    for router in (studies.router, trials.router, progress.router):
        app.include_router(router, dependencies=[Depends(require_json_body)])
    app.include_router(health.router)
    serve_swagger_ui(app)
    install_ui(app)

    install_openapi(app, api_keys=settings.api_keys is not None)
    record_latency(app, app.state.metrics)
    app.add_middleware(BodySizeLimit, limit=settings.max_body_bytes)
    return app
