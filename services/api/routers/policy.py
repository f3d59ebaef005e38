"""The policy: its artifact, and ``/policy`` answers for controllers (cached numpy policy).

The ``/policy`` handlers are ``async``: a request whose policy is in memory
(:meth:`PolicyCache.cached`, which never waits on the database once a study is cached) and whose
batch is small is answered on the event loop (the fast path, ~1 ms); a first request of a
study (a database read) or a batch of more than :data:`INLINE_CONTEXTS` contexts runs in the
threadpool, so neither a stalled database nor a large batch holds the loop.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from services.api import schemas
from services.api.deps import PolicyAuth, ServiceDep

router = APIRouter(tags=["policy"], responses=schemas.ERROR_RESPONSES)

#: A POST batch with more contexts than this is computed in the threadpool, off the event loop
#: (100 contexts take ~0.2 ms; the body limit allows tens of thousands).
INLINE_CONTEXTS = 64

Version = Annotated[int | None, Query(ge=0, le=2**31 - 1, description="pin a policy version")]


@router.get("/studies/{study_id}/policy", response_model=dict[str, Any],
            responses={409: schemas.POLICY_RESPONSES[409]})
def get_policy_artifact(study_id: str, service: ServiceDep, version: Version = None
                        ) -> dict[str, Any]:
    """The policy artifact (JSON for ``ctxcore.Policy.from_json``), latest or ``?version=N``."""
    return service.policy_artifact(study_id, version)


@router.get("/policy/{study_id}", response_model=schemas.PolicyAnswer, dependencies=[PolicyAuth],
             responses=schemas.POLICY_RESPONSES)
async def get_policy(study_id: str, service: ServiceDep,
                     context: Annotated[str, Query(min_length=1, max_length=10_000,
                                                   description="comma-separated values")],
                     version: Version = None) -> schemas.PolicyAnswer:
    """Adapted parameters for one context, ``?context=a,b`` in the spec's context order."""
    if service.cache.cached(study_id, version):
        return service.predict_one(study_id, context, version)
    return await run_in_threadpool(service.predict_one, study_id, context, version)


@router.post("/policy/{study_id}", response_model=schemas.PolicyBatchAnswer,
             dependencies=[PolicyAuth],
             responses=schemas.POLICY_RESPONSES)
async def post_policy(study_id: str, body: schemas.PolicyBatchRequest, service: ServiceDep,
                      version: Version = None) -> schemas.PolicyBatchAnswer:
    """Adapted parameters for each context of the body."""
    if len(body.contexts) <= INLINE_CONTEXTS and service.cache.cached(study_id, version):
        return service.predict(study_id, body.contexts, version)
    return await run_in_threadpool(service.predict, study_id, body.contexts, version)
