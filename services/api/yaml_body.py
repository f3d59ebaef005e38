"""YAML request bodies: ``POST /studies`` with ``Content-Type: application/yaml`` (or
``application/x-yaml``, ``text/yaml``) is parsed here and then validated exactly like a JSON
body, so it gets the same 422 field errors.

:class:`YamlBodyRoute` parses the YAML (``yaml.safe_load``, off the event loop) and hands FastAPI
a request whose ``json()`` is the parsed document. A syntax error, or a document that expands
past :data:`MAX_NODES` nodes through aliases (a "billion laughs" body fits in a few hundred
bytes), is a 422 on the field ``spec`` whose message names the problem. The body-size limit
(:class:`services.api.limits.BodySizeLimit`) runs before any of this.
"""

from __future__ import annotations

from collections.abc import Callable, Coroutine
from typing import Any

import yaml
from fastapi import Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.routing import APIRoute
from starlette.concurrency import run_in_threadpool

YAML_MEDIA_TYPES = ("application/yaml", "application/x-yaml", "text/yaml")
#: Most nodes (mappings, sequences, scalars) a YAML body may hold once aliases are expanded.
MAX_NODES = 100_000


def openapi_yaml_body(schema_ref: str) -> dict[str, Any]:
    """``openapi_extra`` of a route: its body's schema under the YAML media types too."""
    schema = {"$ref": f"#/components/schemas/{schema_ref}"}
    return {"requestBody": {"content": {t: {"schema": schema} for t in YAML_MEDIA_TYPES}}}


class YamlBodyError(ValueError):
    """The body is not a YAML document this server accepts."""


def is_yaml(content_type: str | None) -> bool:
    """``True`` for one of :data:`YAML_MEDIA_TYPES` (parameters such as ``charset`` ignored)."""
    media = (content_type or "").partition(";")[0].strip().lower()
    return media in YAML_MEDIA_TYPES


def load_yaml_body(body: bytes) -> Any:
    """Parse one YAML document; raise :class:`YamlBodyError` naming what is wrong."""
    try:
        data = yaml.safe_load(body)
    except yaml.MarkedYAMLError as exc:  # one line: what, where, and in what
        where = (f" at line {exc.problem_mark.line + 1}, column {exc.problem_mark.column + 1}"
                 if exc.problem_mark else "")
        context = f" ({exc.context})" if exc.context else ""
        raise YamlBodyError(f"not valid YAML: {exc.problem}{where}{context}") from None
    except yaml.YAMLError as exc:
        raise YamlBodyError(f"not valid YAML: {exc}") from None
    except RecursionError:
        raise YamlBodyError("the YAML document is nested too deeply") from None
    _check_size(data)
    return data


def _check_size(data: Any) -> None:
    """Count nodes as a JSON encoder would visit them (aliases once per use), up to the cap."""
    stack, seen = [data], 0
    while stack:
        node = stack.pop()
        seen += 1
        if seen > MAX_NODES:
            raise YamlBodyError(f"the YAML document expands to more than {MAX_NODES} nodes "
                                "(aliases included)")
        if isinstance(node, dict):
            stack.extend(node.keys())
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)


class _ParsedRequest(Request):
    """A request whose body was already read and parsed (FastAPI calls ``json()`` on it)."""

    def __init__(self, request: Request, body: bytes, data: Any) -> None:
        headers = [(k, v) for k, v in request.scope["headers"] if k != b"content-type"]
        scope = {**request.scope, "headers": [*headers, (b"content-type", b"application/json")]}
        super().__init__(scope, request.receive)
        self._raw, self._parsed = body, data

    async def body(self) -> bytes:
        return self._raw

    async def json(self) -> Any:
        return self._parsed


class YamlBodyRoute(APIRoute):
    """A route whose body may also be YAML (see the module docstring)."""

    def get_route_handler(self) -> Callable[[Request], Coroutine[Any, Any, Response]]:
        handler = super().get_route_handler()

        async def route(request: Request) -> Response:
            if is_yaml(request.headers.get("content-type")):
                body = await request.body()
                try:
                    data = await run_in_threadpool(load_yaml_body, body)
                except YamlBodyError as exc:
                    raise RequestValidationError([{
                        "type": "yaml_invalid", "loc": ("body",), "msg": str(exc),
                        "input": None}]) from None
                request = _ParsedRequest(request, body, data)
            return await handler(request)

        return route
