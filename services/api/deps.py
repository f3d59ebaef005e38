"""FastAPI dependencies as ``Annotated`` aliases, so a test can swap one."""

from __future__ import annotations

import hmac
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Header, HTTPException, Request, status
from pydantic import SecretStr

from services.api.db import Database
from services.api.metrics import ServiceMetrics
from services.api.service import StudyService
from services.api.settings import Settings


@dataclass
class AppContext:
    """Everything the lifespan builds, kept on ``app.state.ctx``."""

    settings: Settings
    db: Database
    service: StudyService
    metrics: ServiceMetrics


async def get_context(request: Request) -> AppContext:
    return request.app.state.ctx


async def get_service(request: Request) -> StudyService:
    return request.app.state.ctx.service


ContextDep = Annotated[AppContext, Depends(get_context)]
ServiceDep = Annotated[StudyService, Depends(get_service)]


def _check_token(expected: SecretStr | None, authorization: str | None) -> None:
    """Accept ``Authorization: Bearer <expected>`` (constant-time comparison); else 401 with
    the detail ``unauthorized`` and nothing more. ``expected`` unset: no check."""
    if expected is None:
        return
    scheme, _, token = (authorization or "").strip().partition(" ")
    ok = hmac.compare_digest(token.strip().encode(), expected.get_secret_value().encode())
    if scheme.lower() != "bearer" or not ok:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "unauthorized",
                            headers={"WWW-Authenticate": "Bearer"})


async def require_api_token(ctx: ContextDep,
                      authorization: Annotated[str | None, Header()] = None) -> None:
    """Write endpoints need ``Authorization: Bearer $CTX_API_TOKEN`` when it is set."""
    _check_token(ctx.settings.api_token, authorization)


async def require_policy_token(ctx: ContextDep,
                         authorization: Annotated[str | None, Header()] = None) -> None:
    """``/policy`` needs ``Authorization: Bearer $CTX_POLICY_TOKEN`` when it is set."""
    _check_token(ctx.settings.policy_token, authorization)


WriteAuth = Depends(require_api_token)
PolicyAuth = Depends(require_policy_token)
