"""A small controller-side client of the ctx service (httpx only; no web-server imports).

Two ways to get adapted parameters:

* over HTTP, one request per query: ``PolicyClient(url, study_id).weights(theta)``;
* locally, no network in the control loop: ``local = PolicyClient(...).local()`` downloads the
  policy artifact once; ``local.predict(theta)`` runs the numpy policy; ``local.refresh()``
  (call it outside the loop, e.g. every few seconds) re-downloads when a newer version exists.

Example:
    >>> client = PolicyClient("http://127.0.0.1:8000", study_id)       # doctest: +SKIP
    >>> client.weights([0.5, -1.0])["variables"]                        # doctest: +SKIP
    {'log10_w11': -0.93, 'log10_w12': 0.41}
    >>> local = client.local(); local.predict([0.5, -1.0]).mean         # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import httpx

from ctxcore.policy import Policy, Prediction


class PolicyClient:
    """Talks to ``/policy/{id}`` and ``/studies/{id}`` of one study.

    Args:
        base_url: the service, e.g. ``http://127.0.0.1:8000``.
        study_id: the study whose policy to use.
        token: sent as ``Authorization: Bearer …`` (``CTX_POLICY_TOKEN``), if given.
        timeout: seconds per request.
    """

    def __init__(self, base_url: str, study_id: str, token: str | None = None,
                 timeout: float = 1.0) -> None:
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        self.study_id = study_id
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers,
                                  timeout=timeout)

    def _get(self, path: str, **params: Any) -> Any:
        r = self._http.get(path, params={k: v for k, v in params.items() if v is not None})
        r.raise_for_status()
        return r.json()

    def weights(self, theta: Sequence[float], version: int | None = None) -> dict[str, Any]:
        """``GET /policy/{id}?context=…``: ``{"variables", "std", "in_domain", ...}``."""
        context = ",".join(repr(float(v)) for v in theta)
        return self._get(f"/policy/{self.study_id}", context=context, version=version)

    def weights_many(self, thetas: Sequence[Sequence[float]]) -> list[dict[str, Any]]:
        """``POST /policy/{id}``: one answer per context."""
        r = self._http.post(f"/policy/{self.study_id}",
                            json={"contexts": [[float(v) for v in t] for t in thetas]})
        r.raise_for_status()
        return r.json()["results"]

    def version(self) -> int:
        """The study's latest policy version (``0``: none yet)."""
        return int(self._get(f"/studies/{self.study_id}")["policy_version"])

    def artifact(self, version: int | None = None) -> dict[str, Any]:
        """The policy artifact JSON (latest or ``version``)."""
        return self._get(f"/studies/{self.study_id}/policy", version=version)

    def local(self) -> LocalPolicy:
        """A local copy of the latest policy (see :class:`LocalPolicy`)."""
        return LocalPolicy(self)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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

    def refresh(self) -> bool:
        """Download the policy again if the service has a newer version; ``True`` if it did."""
        if self._client.version() <= self.policy.version:
            return False
        self.policy = Policy(self._client.artifact())
        return True
