"""The policy: the posterior of the solution model, evaluated with numpy alone.

``Policy.predict(θ)`` returns the adapted parameters ``μ_s(θ)`` with their covariance ``Σ_s(θ)``
(paper eq. 3) from a JSON artifact holding the training inputs, the precomputed weights
``W = (K⊗B + I⊗D)⁻¹ (Y − m)`` arranged per output (``D`` the diagonal of per-output noise
variances; eq. 3 is the case ``D = σ²I``; with ``model: "lmc"`` the kernel is
``Σ_c K_c⊗B_c`` and the weights are per component), the inverse of the Cholesky factor of that
matrix, the kernel hyperparameters and the normalizations. A controller can load it and predict
locally, with no torch and no network in its loop.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ctxcore.errors import SpecError
from ctxcore.space import Box, Dim

FORMAT = "ctx-policy/1"
_SQRT3 = math.sqrt(3.0)
_SQRT5 = math.sqrt(5.0)


@dataclass(frozen=True)
class Prediction:
    """Adapted parameters for one context (``(d_z,)`` arrays) or many (``(n, d_z)``)."""

    mean: np.ndarray
    std: np.ndarray
    cov: np.ndarray
    in_domain: np.ndarray | bool


def scaled_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between the rows of ``a (..., n, d)`` and ``b (..., m, d)``."""
    diff = a[..., :, None, :] - b[..., None, :, :]
    return np.sqrt(np.maximum(np.einsum("...ijk,...ijk->...ij", diff, diff), 0.0))


def kernel_values(kind: str, d: np.ndarray) -> np.ndarray:
    """Stationary kernel ``k(d)`` (``matern32``, ``matern52`` or ``rbf``) of scaled distances
    ``d``; the one numpy copy of the kernels, shared by the policy, the exporter of
    :class:`~ctxcore.models.solution.SolutionModel` and the surrogate's closed-form mean."""
    if kind == "matern32":
        s = _SQRT3 * d
        return (1.0 + s) * np.exp(-s)
    if kind == "matern52":
        s = _SQRT5 * d
        return (1.0 + s + s * s / 3.0) * np.exp(-s)
    # rbf, also the base kernel of the deep kernel
    return np.exp(-0.5 * d * d)


def mlp_features(layers: list[tuple[np.ndarray, np.ndarray]], u: np.ndarray) -> np.ndarray:
    """The deep kernel's feature map: ``(weight, bias)`` linear layers, ReLU between them
    (the identity when ``layers`` is empty)."""
    for i, (W, b) in enumerate(layers):
        u = u @ W.T + b
        if i < len(layers) - 1:
            u = np.maximum(u, 0.0)
    return u


class Policy:
    """A numpy-only solution-model posterior (DESIGN.md §4, "Policy artifact").

    Example:
        >>> policy = Policy.from_json(text)                      # doctest: +SKIP
        >>> pred = policy.predict([0.5, -1.0])                   # doctest: +SKIP
        >>> pred.mean, pred.std, pred.in_domain                  # doctest: +SKIP
    """

    def __init__(self, artifact: dict[str, Any]) -> None:
        if artifact.get("format") != FORMAT:
            raise SpecError(f"not a ctx policy artifact (format {artifact.get('format')!r}, "
                            f"expected {FORMAT!r})")
        self.artifact = artifact
        self.contexts = Box([Dim(**c) for c in artifact["contexts"]])
        self.variables = Box([Dim(**v) for v in artifact["variables"]])
        self.version = int(artifact.get("version", 0))
        self.study_id = artifact.get("study_id")
        k = artifact["kernel"]
        self._kind = "rbf" if k["type"] == "dkl" else k["type"]
        self._layers = [(np.asarray(layer["weight"], float), np.asarray(layer["bias"], float))
                        for layer in k.get("layers", [])]
        self._B = np.asarray(artifact["B"], float)
        self._independent = artifact.get("model") == "independent"
        self._lmc = artifact.get("model") == "lmc"
        x = np.asarray(artifact["train_x"], float)
        if self._lmc:  # one kernel per component: (C, d) lengthscales, (C, Q, Q) B_c
            self._inv_ls = 1.0 / np.asarray(k["lengthscale"], float)
            self._Xf = x[None, :, :] * self._inv_ls[:, None, :]
            self._Bc = np.asarray(artifact["B_components"], float)
        elif self._independent:  # one GP per output: (Q, d) lengthscales, (Q, N, N) factors
            self._inv_ls = 1.0 / np.asarray(k["lengthscale"], float)
            self._Xf = x[None, :, :] * self._inv_ls[:, None, :]
            self._s = np.diagonal(self._B).copy()
        else:
            self._inv_ls = 1.0 / np.asarray(k["lengthscale"], float).reshape(-1)
            self._Xf = self._features(x) * self._inv_ls
        self._W = np.asarray(artifact["weights"], float)
        self._Linv = np.asarray(artifact["chol_inv"], float)
        self._m = np.asarray(artifact["mean_constant"], float)
        w = self.variables.width
        self._loc = self.variables.low + np.asarray(artifact["y_mean"], float) * w
        self._scale = np.asarray(artifact["y_std"], float) * w
        self._cov_scale = np.outer(self._scale, self._scale)
        self._q = self._B.shape[0]

    # -- evaluation ------------------------------------------------------------------------
    def _features(self, u: np.ndarray) -> np.ndarray:
        return mlp_features(self._layers, u)

    def _k_star(self, u: np.ndarray) -> np.ndarray:
        f = self._features(u) * self._inv_ls
        return kernel_values(self._kind, scaled_distances(f, self._Xf))

    def _k_star_independent(self, u: np.ndarray) -> np.ndarray:
        """Each output's ``k*`` ``(Q, n, N)``, times its signal variance."""
        f = u[None, :, :] * self._inv_ls[:, None, :]  # (Q, n, d)
        return kernel_values(self._kind, scaled_distances(f, self._Xf)) * self._s[:, None, None]

    def _k_star_lmc(self, u: np.ndarray) -> np.ndarray:
        """Each component's ``k*`` ``(C, n, N)``."""
        f = u[None, :, :] * self._inv_ls[:, None, :]  # (C, n, d)
        return kernel_values(self._kind, scaled_distances(f, self._Xf))

    def _mean_lmc(self, ks: np.ndarray) -> np.ndarray:
        return self._loc + (self._m + np.einsum("cnj,cjq->nq", ks, self._W)) * self._scale

    def _predict_lmc(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n, Q)`` and covariance ``(n, Q, Q)`` of the LMC."""
        ks = self._k_star_lmc(u)
        # (Σ_c k*_c ⊗ B_c)ᵀ, data-major, for each context: (n, N·Q, Q)
        kb = np.einsum("cnj,cst->njst", ks, self._Bc).reshape(len(u), -1, self._q)
        v = self._Linv @ kb
        return self._mean_lmc(ks), (self._B - np.swapaxes(v, 1, 2) @ v) * self._cov_scale

    def _mean_icm(self, ks: np.ndarray) -> np.ndarray:
        """Means ``(n, Q)`` from the shared kernel's ``k*`` ``(n, N)`` (ICM or one output)."""
        return self._loc + (self._m + ks @ self._W) * self._scale

    def _mean_independent(self, ks: np.ndarray) -> np.ndarray:
        return self._loc + (self._m + np.einsum("qnj,jq->nq", ks, self._W)) * self._scale

    def _predict_independent(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n, Q)`` and covariance ``(n, Q, Q)`` (diagonal) of independent outputs."""
        ks = self._k_star_independent(u)
        mean = self._mean_independent(ks)
        v = np.einsum("qij,qnj->nqi", self._Linv, ks)
        var = np.maximum(self._s - np.einsum("nqi,nqi->nq", v, v), 0.0)
        return mean, np.einsum("nq,qr->nqr", var, np.eye(self._q)) * self._cov_scale

    def _unit(self, theta: np.ndarray | list[float]) -> tuple[np.ndarray, np.ndarray, bool]:
        """The checked contexts ``(n, d_θ)``, scaled to the unit box, and whether one was given."""
        T = np.asarray(theta, dtype=float)
        single = T.ndim == 1
        T = np.atleast_2d(T)
        if T.ndim != 2 or T.shape[1] != self.contexts.dim:
            raise SpecError(f"context must have {self.contexts.dim} values "
                            f"({', '.join(self.contexts.names)}), got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise SpecError("context values must be finite numbers")
        return T, (T - self.contexts.low) / self.contexts.width, single

    def mean(self, theta: np.ndarray | list[float], clip: bool = True) -> np.ndarray:
        """``μ_s(θ)`` alone, what a controller applies: ``predict(θ, clip).mean`` bit for bit,
        without the covariance (about half the cost of :meth:`predict` at one context).

        Args:
            theta: one context ``(d_θ,)`` or several ``(n, d_θ)``, in actual units.
            clip: clip into the variable box.

        Returns:
            ``(d_z,)`` or ``(n, d_z)``.
        """
        T, u, single = self._unit(theta)
        if self._lmc:
            mean = self._mean_lmc(self._k_star_lmc(u))
        elif self._independent:
            mean = self._mean_independent(self._k_star_independent(u))
        else:
            mean = self._mean_icm(self._k_star(u))
        if clip:
            mean = np.clip(mean, self.variables.low, self.variables.high)
        return mean[0] if single else mean

    def predict(self, theta: np.ndarray | list[float], clip: bool = True) -> Prediction:
        """Mean, standard deviation and covariance of ``z*`` at ``θ``.

        Args:
            theta: one context ``(d_θ,)`` or several ``(n, d_θ)``, in actual units.
            clip: clip the mean into the variable box (what a controller should apply).

        Returns:
            A :class:`Prediction` with ``mean``/``std`` ``(d_z,)`` or ``(n, d_z)``, ``cov``
            ``(d_z, d_z)`` or ``(n, d_z, d_z)``, ``in_domain`` a bool or ``(n,)``.
        """
        T, u, single = self._unit(theta)
        if self._lmc:
            mean, cov = self._predict_lmc(u)
        elif self._independent:
            mean, cov = self._predict_independent(u)
        else:
            ks = self._k_star(u)  # (n, N)
            mean = self._mean_icm(ks)
            # (k*⊗B)ᵀ, data-major, for each context: (n, N·Q, Q)
            kb = (ks[:, :, None, None] * self._B).reshape(len(T), -1, self._q)
            v = self._Linv @ kb
            cov = (self._B - np.swapaxes(v, 1, 2) @ v) * self._cov_scale
        std = np.sqrt(np.clip(np.diagonal(cov, axis1=1, axis2=2), 0.0, None))
        if clip:
            mean = np.clip(mean, self.variables.low, self.variables.high)
        inside = self.contexts.contains(T)
        if single:
            return Prediction(mean[0], std[0], cov[0], bool(inside[0]))
        return Prediction(mean, std, cov, inside)

    # -- artifact --------------------------------------------------------------------------
    @property
    def solutions(self) -> tuple[np.ndarray, np.ndarray]:
        """The sampled contexts and their solutions ``(θ_j, z*_j)`` in actual units."""
        s = self.artifact.get("solutions") or {"contexts": [], "variables": []}
        return (np.asarray(s["contexts"], float).reshape(-1, self.contexts.dim),
                np.asarray(s["variables"], float).reshape(-1, self.variables.dim))

    def to_json(self) -> str:
        return json.dumps(self.artifact)

    @classmethod
    def from_json(cls, text: str | bytes) -> Policy:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SpecError(f"policy artifact is not valid JSON: {exc}") from None
        return cls(data)
