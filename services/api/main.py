"""The app factory: ``create_app(settings)`` composes routers; the lifespan builds the
:class:`ServiceRuntime` (database, executor, orchestrator and caches; never at import time), and
resumes interrupted studies."""

from __future__ import annotations

import gc
import logging
import threading
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from ctxcore.errors import field_errors, join_field_errors
from services.api.db import Database, upgrade
from services.api.deps import AppContext
from services.api.errors import FieldInvalid, Invalid, ServiceError
from services.api.executors import build_executor
from services.api.limits import BodySizeLimit
from services.api.metrics import ServiceMetrics
from services.api.orchestrator import Orchestrator
from services.api.policy_cache import PolicyCache
from services.api.routers import dashboard, health, plots, policy, studies
from services.api.service import StudyService
from services.api.settings import Settings
from services.api.store import Store

log = logging.getLogger("ctx.api")


@dataclass
class ServiceRuntime:
    """The running parts of a service instance (also used by ``ctx run`` without HTTP)."""

    db: Database
    store: Store
    orchestrator: Orchestrator
    service: StudyService
    metrics: ServiceMetrics
    #: Set once the start-up warm-up ended (at once when there is none: ``warm_up`` off, or
    #: a serving-only replica).
    warmed: threading.Event = field(default_factory=threading.Event)

    def close(self) -> None:
        """Stop the runners (studies stay resumable), then the executor and the database."""
        self.orchestrator.shutdown()
        self.orchestrator.executor.close()
        self.db.dispose()


def start_runtime(settings: Settings, *, migrate: bool = True, resume: bool | None = None,
                  scan_orphans: bool = True) -> ServiceRuntime:
    """Upgrade the schema, build store, executor, orchestrator and service, and start them.

    Sets torch's default dtype to float64 for this process: the orchestrator's models run in
    double (as the test suite does), and torch's ``SobolEngine`` rounds its first scrambled
    point in the *default* dtype, so a process left at float32 would ask for contexts that
    differ in the 8th digit from every other process (DESIGN.md §6).
    """
    import torch

    torch.set_default_dtype(torch.float64)
    if migrate:
        upgrade(settings.database_url)
    db = Database(settings.database_url, idle_in_transaction_timeout=settings.lease_ttl)
    store = Store(db)
    executor = build_executor(settings)
    orchestrator = Orchestrator(store, executor, lease_ttl=settings.lease_ttl,
                                batch_attempts=settings.batch_attempts,
                                batch_timeout=(None if settings.batch_timeout is None else
                                               settings.batch_timeout
                                               + 2 * settings.batch_timeout_grace),
                                scan_orphans=scan_orphans,
                                passive=not settings.orchestrate)
    cache = PolicyCache(store, ttl=settings.policy_cache_ttl)
    metrics = ServiceMetrics(store)
    orchestrator.on_policy(cache.publish)
    orchestrator.on_batch(metrics.batch_seconds.observe)
    service = StudyService(store, orchestrator, cache, metrics)
    orchestrator.start()
    if settings.resume_on_start if resume is None else resume:
        resumed = orchestrator.resume_all()
        if resumed:
            log.info("resumed %d studies: %s", len(resumed), ", ".join(resumed))
    runtime = ServiceRuntime(db, store, orchestrator, service, metrics)
    if settings.warm_up and settings.orchestrate:
        threading.Thread(target=_warm_up, args=(runtime.warmed,), name="ctx-warm-up",
                         daemon=True).start()
    else:
        runtime.warmed.set()
    return runtime


def _warm_up(done: threading.Event) -> None:
    """:func:`ctxcore.warmup.warm_up`, logged; a failure costs the first study its imports,
    never the service."""
    from ctxcore.warmup import warm_up

    try:
        log.info("model stack warmed up in %.1f s", warm_up())
    except Exception:
        log.warning("model stack warm-up failed (the first study pays its imports instead)",
                    exc_info=True)
    finally:
        done.set()


async def _validation_error(_request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 whose body names each offending field: ``{"detail": "...", "errors": [...]}``."""
    errors = field_errors(exc, request=True)
    detail = join_field_errors(errors)
    return JSONResponse({"detail": detail, "errors": errors}, status_code=422)


async def _service_error(_request: Request, exc: ServiceError) -> JSONResponse:
    if isinstance(exc, Invalid):  # shaped like a validation error: the field is named
        if isinstance(exc, FieldInvalid):
            field, message = exc.field, exc.message
        else:
            field, _, message = exc.detail.partition(": ")
        errors = [{"field": field, "message": message or exc.detail, "type": "value_error"}]
        return JSONResponse({"detail": exc.detail, "errors": errors},
                            status_code=exc.status_code)
    return JSONResponse({"detail": exc.detail}, status_code=exc.status_code)


def create_app(settings: Settings | None = None, *, freeze_gc: bool = False) -> FastAPI:
    """The FastAPI app; everything stateful is built in its lifespan from ``settings``.

    ``freeze_gc``: move every object alive after start-up to the collector's permanent
    generation (``gc.freeze``), for a server process (:func:`serve_app`); not for apps a test
    process builds by the dozen (their start-up cycles would never be collected)."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        cfg = settings or Settings()
        runtime = start_runtime(cfg)
        app.state.ctx = AppContext(settings=cfg, db=runtime.db, service=runtime.service,
                                   metrics=runtime.metrics)
        if freeze_gc:
            # what is imported and built so far lives as long as the process: out of the
            # collector's sight, a full collection no longer walks torch's and BoTorch's
            # objects (a 2,000-context POST /policy: 220 ms -> 70 ms)
            gc.freeze()
        try:
            yield
        finally:
            runtime.close()

    app = FastAPI(title="ctx experiment service", version="0.1.0", lifespan=lifespan,
                  description="Contextual BO studies, their evaluations and the learned policy.")
    app.add_exception_handler(RequestValidationError, _validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(ServiceError, _service_error)  # type: ignore[arg-type]
    app.add_middleware(BodySizeLimit,  # type: ignore[arg-type]
                       max_bytes=(settings or Settings()).max_body_bytes)
    for module in (studies, policy, plots, health, dashboard):
        app.include_router(module.router)
    return app


def serve_app() -> FastAPI:
    """The app ``ctx serve`` runs (uvicorn's factory): :func:`create_app` with ``freeze_gc``."""
    return create_app(freeze_gc=True)
