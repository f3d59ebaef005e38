"""Request guards that sit in front of every route: the body-size limit and the objective
allowlist.

* :class:`BodySizeLimit` (pure ASGI middleware) answers 413 when ``Content-Length`` exceeds
  ``CTX_MAX_BODY_BYTES``, or when a body sent without a length (chunked) grows past it; the
  route never sees such a body.
* :func:`check_objective_allowed` refuses an import-path objective (``"module:callable"``, code
  that the workers would import and run) unless its module is under a prefix listed in
  ``CTX_OBJECTIVE_MODULES``; unset, none is allowed through the REST API. Registered names are
  always allowed. ``ctx run`` and ``ctxcore.run_study`` do not go through this check: there the
  user runs their own code on their own machine.
"""

from __future__ import annotations

import json
from collections.abc import Awaitable, Callable, MutableMapping, Sequence
from typing import Any

from services.api.errors import FieldInvalid

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


class BodySizeLimit:
    """ASGI middleware: 413 ``{"detail": "request body over N bytes"}`` for larger bodies."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    too_large = int(value) > self.max_bytes
                except ValueError:
                    too_large = False  # h11 rejects a malformed length before we get here
                if too_large:
                    await self._reject(send)
                    return
        # No Content-Length (a chunked body): read it here, up to the limit, then replay it.
        chunks: list[bytes] = []
        seen = 0
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":
                break  # the client went away: let the app see the disconnect
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.max_bytes:
                await self._reject(send)
                return
            chunks.append(chunk)
            more = message.get("more_body", False)
        body = b"".join(chunks)
        replayed = False

        async def replay() -> Message:
            nonlocal replayed
            if not replayed:
                replayed = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay, send)

    async def _reject(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body over {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()),
                                (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})


def module_allowed(module: str, prefixes: Sequence[str]) -> bool:
    """``True`` when ``module`` is one of ``prefixes`` or inside one (``a.b`` allows ``a.b.c``,
    not ``a.bc``)."""
    return any(module == p or module.startswith(p.rstrip(".") + ".") for p in prefixes)


def objective_refusal(name: str, prefixes: Sequence[str], where: str = "server") -> str | None:
    """Why an import-path objective ``name`` may not run on this ``where`` (server, worker), or
    ``None``: a registered name, or a module under ``prefixes``."""
    if ":" not in name or module_allowed(name.partition(":")[0], prefixes):
        return None
    if prefixes:
        allowed = f"only modules under {', '.join(prefixes)} are allowed (CTX_OBJECTIVE_MODULES)"
    else:
        allowed = (f"import-path objectives are disabled on this {where} (set "
                   "CTX_OBJECTIVE_MODULES to allow module prefixes)")
    return f"objective {name!r} is not allowed: {allowed}"


def check_objective_allowed(name: str, prefixes: Sequence[str]) -> None:
    """Raise :class:`FieldInvalid` on ``objective.name`` for an import path outside the
    allowlist (see the module docstring)."""
    reason = objective_refusal(name, prefixes)
    if reason is not None:
        raise FieldInvalid("objective.name", reason)
