"""Clients of the ctx service (httpx only; no web-server, SQL or queue code).

* :class:`StudyClient` — everything a user does from a laptop: submit a spec, list, watch,
  pause/resume/cancel, read evaluations and solutions, get the policy, download a study's files.
* :class:`PolicyClient` — the controller side: adapted parameters over HTTP
  (``weights(theta)``), or a local numpy copy (``local().predict(theta)``, no network in the
  control loop; ``refresh()`` outside it).

Both sit on one HTTP layer, :class:`Http`: the bearer token, the timeout, retries with
exponential backoff, and typed errors carrying the server's message. A call is retried on a
connection error, a timeout or a 5xx only when it is idempotent (every GET, and ``POST
/policy``, a read); a write (submit, pause, resume, cancel) is retried only when the connection
could not even be opened, so nothing was sent.

Errors (all :class:`ClientError`, a :class:`ctxcore.CtxError`):

* :class:`Unreachable` — no answer (refused, reset, timed out), after the retries; also an
  ``httpx.TransportError``.
* :class:`ServiceError` — the server answered 4xx/5xx; ``status_code``, ``message`` (the
  server's ``detail``) and, for a 422, ``errors`` (each ``field``, ``message``, ``type``). Also
  an ``httpx.HTTPStatusError``. Subclasses by status: :class:`BadRequest` (400),
  :class:`Unauthorized` (401), :class:`NotFound` (404), :class:`Conflict` (409),
  :class:`PayloadTooLarge` (413), :class:`InvalidRequest` (422), :class:`ServerError` (5xx).

Example:
    >>> with StudyClient("http://127.0.0.1:8000") as c:                # doctest: +SKIP
    ...     study = c.submit("examples/synthetic.yaml")
    ...     c.wait(study.id).status
    'completed'
    >>> PolicyClient("http://127.0.0.1:8000", study.id).weights([0.5])  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any, Self

import httpx
import numpy as np

from ctxcore import rest
from ctxcore.errors import CtxError
from ctxcore.policy import Policy, Prediction
from ctxcore.rest import FieldError, StudySummary

#: A study's state as the service reports it (``GET /studies/{id}``).
Study = rest.StudyPublic

__all__ = [
    "BadRequest", "ClientError", "Conflict", "Http", "InvalidRequest", "LocalPolicy",
    "NotFound", "PayloadTooLarge", "PolicyClient", "ServerError", "ServiceError", "Study",
    "StudyClient", "Unauthorized", "Unreachable",
]


# -- errors ---------------------------------------------------------------------------------
class ClientError(CtxError):
    """Base of every error of the service clients."""


class Unreachable(ClientError, httpx.TransportError):
    """The service did not answer (connection refused or lost, timeout), after the retries."""

    def __init__(self, message: str, request: httpx.Request | None = None) -> None:
        httpx.TransportError.__init__(self, message, request=request)


class ServiceError(ClientError, httpx.HTTPStatusError):
    """The service answered with an error status; ``message`` is its ``detail``."""

    def __init__(self, response: httpx.Response) -> None:
        self.status_code = response.status_code
        self.message, self.errors = _error_body(response)
        httpx.HTTPStatusError.__init__(self, self.message, request=response.request,
                                       response=response)


class BadRequest(ServiceError):
    """400: the body could not be parsed."""


class Unauthorized(ServiceError):
    """401: a token is missing or wrong (``CTX_API_TOKEN`` for writes, ``CTX_POLICY_TOKEN``
    for ``/policy``)."""


class NotFound(ServiceError):
    """404: no such study (or policy version)."""


class Conflict(ServiceError):
    """409: the study's state does not allow it (a lifecycle transition, no policy yet)."""


class PayloadTooLarge(ServiceError):
    """413: the body is over the server's ``CTX_MAX_BODY_BYTES``."""


class InvalidRequest(ServiceError):
    """422: fields are invalid; ``errors`` names each (``field``, ``message``, ``type``)."""


class ServerError(ServiceError):
    """5xx: the server failed (retried first when the call is idempotent)."""


_BY_STATUS: dict[int, type[ServiceError]] = {
    400: BadRequest, 401: Unauthorized, 404: NotFound, 409: Conflict, 413: PayloadTooLarge,
    422: InvalidRequest,
}


def _error_body(response: httpx.Response) -> tuple[str, list[FieldError]]:
    """The server's ``detail`` and field ``errors``; the status and text of anything else."""
    try:
        body = response.json()
    except ValueError:
        body = None
    if isinstance(body, dict) and isinstance(body.get("detail"), str):
        errors = [FieldError.model_validate(e) for e in body.get("errors") or []
                  if isinstance(e, dict) and {"field", "message", "type"} <= set(e)]
        return body["detail"], errors
    text = response.text.strip().splitlines()[0][:200] if response.text.strip() else ""
    return f"HTTP {response.status_code} {response.reason_phrase}" + (
        f": {text}" if text else ""), []


def _error(response: httpx.Response) -> ServiceError:
    cls = _BY_STATUS.get(response.status_code)
    if cls is None:
        cls = ServerError if response.status_code >= 500 else ServiceError
    return cls(response)


def _transport_message(url: str, exc: httpx.TransportError) -> str:
    if isinstance(exc, httpx.TimeoutException):
        what = "timed out"
    elif isinstance(exc, httpx.ConnectError):
        what = "connection failed"
    else:
        what = "connection lost"
    detail = str(exc) or type(exc).__name__
    return f"cannot reach the ctx service at {url}: {what} ({detail})"


def _request_of(exc: httpx.TransportError) -> httpx.Request | None:
    try:
        return exc.request
    except RuntimeError:  # raised before a request was bound to it
        return None


# -- the HTTP layer -------------------------------------------------------------------------
class Http:
    """One place for the base URL, auth, timeouts, retries and error mapping.

    Args:
        url: the service, e.g. ``http://127.0.0.1:8000``.
        token: sent as ``Authorization: Bearer …`` when given.
        timeout: seconds per request (connect, read, write, pool).
        retries: extra attempts of a failed idempotent call (see the module docstring).
        backoff: seconds before the first retry, doubled for each next one.
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0,
                 retries: int = 3, backoff: float = 0.25) -> None:
        if retries < 0 or backoff < 0:
            raise ValueError("retries and backoff must be >= 0")
        try:
            parsed = httpx.URL(url)
        except httpx.InvalidURL as exc:
            raise ClientError(f"{url!r} is not a URL: {exc}") from None
        if parsed.scheme not in ("http", "https") or not parsed.host:
            raise ClientError(f"{url!r} is not an http:// or https:// URL of the ctx service")
        self.url = url.rstrip("/")
        self.retries = retries
        self.backoff = backoff
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self._client = httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def request(self, method: str, path: str, *, idempotent: bool | None = None,
                params: Mapping[str, Any] | None = None, **kwargs: Any) -> httpx.Response:
        """Send, retry as allowed, and return a 2xx response; raise a :class:`ClientError`
        (a 3xx too: redirects are not followed).

        ``idempotent`` defaults to ``True`` for GET and HEAD. ``None`` values in ``params`` are
        left out.
        """
        if idempotent is None:
            idempotent = method.upper() in ("GET", "HEAD")
        query = {k: v for k, v in (params or {}).items() if v is not None}
        attempt = 0
        while True:
            last = attempt >= self.retries
            try:
                response = self._client.request(method, path, params=query, **kwargs)
            except httpx.TransportError as exc:
                # a write is retried only when nothing was sent (the connection never opened)
                unsent = isinstance(exc, httpx.ConnectError | httpx.ConnectTimeout)
                if last or not (idempotent or unsent):
                    raise Unreachable(_transport_message(self.url, exc),
                                      request=_request_of(exc)) from exc
            else:
                if response.is_success:
                    return response
                if last or not idempotent or response.status_code < 500:
                    raise _error(response)
            time.sleep(self.backoff * 2 ** attempt)
            attempt += 1

    def json(self, method: str, path: str, **kwargs: Any) -> Any:
        """:meth:`request`, decoded as JSON."""
        return self.request(method, path, **kwargs).json()

    def close(self) -> None:
        self._client.close()


class _Closing:
    """Context-manager support for a class holding an :class:`Http` as ``self.http``."""

    http: Http

    def close(self) -> None:
        self.http.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# -- studies --------------------------------------------------------------------------------
class StudyClient(_Closing):
    """A user's client of the service: studies, their results and their files.

    Args:
        url: the service, e.g. ``http://127.0.0.1:8000``.
        token: ``CTX_API_TOKEN`` of the server, needed for submit, pause, resume and cancel.
        timeout: seconds per request.
        retries, backoff: see :class:`Http`.
    """

    PAGE = 1000  # the server's largest page

    def __init__(self, url: str, token: str | None = None, timeout: float = 30.0,
                 retries: int = 3, backoff: float = 0.25) -> None:
        self.http = Http(url, token, timeout, retries, backoff)

    @property
    def url(self) -> str:
        return self.http.url

    def submit(self, spec: str | Path | Mapping[str, Any] | Any) -> Study:
        """Create and start a study; return its state.

        ``spec``: a path to a YAML (or JSON) spec file, sent as is with ``Content-Type:
        application/yaml`` so the server validates it; a mapping, or a
        :class:`ctxcore.StudySpec`, sent as JSON. :class:`InvalidRequest` lists the bad fields.
        """
        if isinstance(spec, str | Path):
            path = Path(spec)
            try:
                body = path.read_bytes()
            except OSError as exc:
                raise ClientError(f"cannot read spec {path}: {exc.strerror}") from None
            kwargs: dict[str, Any] = {"content": body,
                                      "headers": {"Content-Type": "application/yaml"}}
        elif isinstance(spec, Mapping):
            kwargs = {"json": dict(spec)}
        elif hasattr(spec, "model_dump"):
            kwargs = {"json": spec.model_dump(mode="json")}
        else:
            raise TypeError(f"spec must be a path, a mapping or a StudySpec, not {type(spec)}")
        created = rest.StudyCreated.model_validate(self.http.json("POST", "/studies", **kwargs))
        return self.get(created.id)

    def list(self) -> list[Study]:
        """Every study, newest first (every page)."""
        return [s for page in self._pages("/studies", rest.StudiesPublic) for s in page.data]

    def get(self, study_id: str) -> Study:
        """Status, progress, policy version, best value and error of one study."""
        return Study.model_validate(self.http.json("GET", f"/studies/{study_id}"))

    def wait(self, study_id: str, progress: bool = True, interval: float = 0.5,
             timeout: float | None = None) -> Study:
        """Poll until the study is no longer queued or running (completed, failed, cancelled
        or paused) and return that state; ``progress`` shows a bar on stderr (plain lines when
        stderr is not a terminal). ``TimeoutError`` after ``timeout`` seconds."""
        from ctxcore.progress import follow
        from ctxcore.rest import ACTIVE_STATUSES

        deadline = None if timeout is None else time.monotonic() + timeout

        def poll() -> Study:
            st = self.get(study_id)
            if (deadline is not None and st.status in ACTIVE_STATUSES
                    and time.monotonic() > deadline):
                raise TimeoutError(f"study {study_id} still {st.status} after {timeout} s")
            return st

        if progress:
            return follow(poll, interval=interval)
        while (st := poll()).status in ACTIVE_STATUSES:
            time.sleep(interval)
        return st

    def pause(self, study_id: str) -> Study:
        """Pause after the evaluation in flight; :class:`Conflict` unless queued or running."""
        return Study.model_validate(self.http.json("POST", f"/studies/{study_id}/pause"))

    def resume(self, study_id: str) -> Study:
        """Resume a paused study; :class:`Conflict` unless paused."""
        return Study.model_validate(self.http.json("POST", f"/studies/{study_id}/resume"))

    def cancel(self, study_id: str) -> Study:
        """Cancel at once; :class:`Conflict` when already completed, failed or cancelled."""
        return Study.model_validate(self.http.json("POST", f"/studies/{study_id}/cancel"))

    def evaluations(self, study_id: str) -> list[rest.EvaluationPublic]:
        """Every evaluation in request order (all pages)."""
        path = f"/studies/{study_id}/evaluations"
        return [e for page in self._pages(path, rest.EvaluationsPublic) for e in page.data]

    def solutions(self, study_id: str) -> list[rest.SolutionPublic]:
        """The ``(θ_j, z*_j)`` pairs of the outer loop."""
        body = self.http.json("GET", f"/studies/{study_id}/solutions")
        return rest.SolutionsPublic.model_validate(body).data

    def policy(self, study_id: str, version: int | None = None) -> Policy:
        """The numpy policy (latest or ``version``); :class:`Conflict` before the first."""
        return Policy(self.http.json("GET", f"/studies/{study_id}/policy",
                                     params={"version": version}))

    def summary(self, study_id: str) -> StudySummary:
        """Outcome of the study: status, progress, best evaluation, solutions, duration."""
        return StudySummary.model_validate(self.http.json("GET", f"/studies/{study_id}/summary"))

    #: ``download``'s files: name, endpoint under ``/studies/{id}``, needed.
    FILES = (("policy.json", "/policy", False), ("surrogate.json", "/surrogate", False),
             ("policy.png", "/plots/policy.png", False), ("summary.json", "/summary", True))

    def download(self, study_id: str, directory: str | Path) -> dict[str, Path]:
        """Write the study's files into ``directory``, each byte for byte as the server serves
        it: ``policy.json`` (the artifact), ``surrogate.json`` (the final surrogate, for
        ``ctx evaluate --surrogate``), ``policy.png`` and ``summary.json``. Before the first
        policy (409), or from a server that does not serve a file (404 on an existing study),
        that file is left out. Returns ``{name: path}`` of the files written."""
        out = Path(directory)
        self.get(study_id)  # NotFound before anything is written
        out.mkdir(parents=True, exist_ok=True)
        written: dict[str, Path] = {}
        for name, suffix, needed in self.FILES:
            try:
                body = self.http.request("GET", f"/studies/{study_id}{suffix}").content
            except (Conflict, NotFound):
                if needed:
                    raise
                continue
            (out / name).write_bytes(body)
            written[name] = out / name
        return written

    def _pages(self, path: str, model: type[Any]) -> Iterator[Any]:
        offset = 0
        while True:
            page = model.model_validate(self.http.json(
                "GET", path, params={"limit": self.PAGE, "offset": offset}))
            yield page
            offset += len(page.data)
            if not page.data or offset >= page.count:
                return


# -- policy (controller side) ---------------------------------------------------------------
class PolicyClient(_Closing):
    """Talks to ``/policy/{id}`` and ``/studies/{id}`` of one study.

    Args:
        base_url: the service, e.g. ``http://127.0.0.1:8000``.
        study_id: the study whose policy to use.
        token: sent as ``Authorization: Bearer …`` (``CTX_POLICY_TOKEN``), if given.
        timeout: seconds per request.
        retries: extra attempts of a failed call (default none: a controller would rather fall
            back at once than wait; every call here is a read).
    """

    def __init__(self, base_url: str, study_id: str, token: str | None = None,
                 timeout: float = 1.0, retries: int = 0) -> None:
        self.study_id = study_id
        self.http = Http(base_url, token, timeout, retries)

    def weights(self, theta: Sequence[float], version: int | None = None) -> dict[str, Any]:
        """``GET /policy/{id}?context=…``: ``{"variables", "std", "in_domain", ...}``."""
        context = ",".join(repr(float(v)) for v in theta)
        return self.http.json("GET", f"/policy/{self.study_id}",
                              params={"context": context, "version": version})

    def weights_many(self, thetas: Sequence[Sequence[float]]) -> list[dict[str, Any]]:
        """``POST /policy/{id}``: one answer per context."""
        body = {"contexts": [[float(v) for v in t] for t in thetas]}
        return self.http.json("POST", f"/policy/{self.study_id}", json=body,
                              idempotent=True)["results"]

    def version(self) -> int:
        """The study's latest policy version (``0``: none yet)."""
        return int(self.http.json("GET", f"/studies/{self.study_id}")["policy_version"])

    def artifact(self, version: int | None = None) -> dict[str, Any]:
        """The policy artifact JSON (latest or ``version``)."""
        return self.http.json("GET", f"/studies/{self.study_id}/policy",
                              params={"version": version})

    def local(self) -> LocalPolicy:
        """A local copy of the latest policy (see :class:`LocalPolicy`)."""
        return LocalPolicy(self)


class LocalPolicy:
    """The numpy policy held in memory: ``predict`` never touches the network."""

    def __init__(self, client: PolicyClient) -> None:
        self._client = client
        self.policy = Policy(client.artifact())

    @property
    def version(self) -> int:
        return self.policy.version

    def predict(self, theta: Sequence[float] | Sequence[Sequence[float]]) -> Prediction:
        """``μ_s(θ)``, ``σ``, ``Σ`` and ``in_domain`` (see :meth:`ctxcore.Policy.predict`)."""
        return self.policy.predict(theta)  # type: ignore[arg-type]

    def mean(self, theta: Sequence[float] | Sequence[Sequence[float]]) -> np.ndarray:
        """``μ_s(θ)`` alone, clipped into the box: the control loop's call (see
        :meth:`ctxcore.Policy.mean`, about half the cost of :meth:`predict`)."""
        return self.policy.mean(theta)  # type: ignore[arg-type]

    def refresh(self) -> bool:
        """Download the policy again if the service has a newer version; ``True`` if it did."""
        if self._client.version() <= self.policy.version:
            return False
        self.policy = Policy(self._client.artifact())
        return True
