"""The policy: the posterior of the solution model, evaluated with numpy alone.

``Policy.predict(θ)`` returns the adapted parameters ``μ_s(θ)`` with their covariance ``Σ_s(θ)``
(paper eq. 3) from a JSON artifact holding the training inputs, the precomputed weights
``W = (K⊗B + I⊗D)⁻¹ (Y − m)`` arranged per output (``D`` the diagonal of per-output noise
variances; eq. 3 is the case ``D = σ²I``), the inverse of the Cholesky factor of that matrix,
the kernel hyperparameters and the normalizations. A controller can load it and
predict locally, with no torch and no network in its loop.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ctxcore.errors import SpecError
from ctxcore.space import Box, Dim

if TYPE_CHECKING:
    from ctxcore.models.solution import SolutionModel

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


def _scaled_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Euclidean distances between the rows of ``a (..., n, d)`` and ``b (..., m, d)``."""
    diff = a[..., :, None, :] - b[..., None, :, :]
    return np.sqrt(np.maximum(np.einsum("...ijk,...ijk->...ij", diff, diff), 0.0))


def _kernel_values(kind: str, d: np.ndarray) -> np.ndarray:
    """Stationary kernel of scaled distances ``d``."""
    if kind == "matern32":
        s = _SQRT3 * d
        return (1.0 + s) * np.exp(-s)
    if kind == "matern52":
        s = _SQRT5 * d
        return (1.0 + s + s * s / 3.0) * np.exp(-s)
    # rbf, also the base kernel of the deep kernel
    return np.exp(-0.5 * d * d)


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
        x = np.asarray(artifact["train_x"], float)
        if self._independent:  # one GP per output: (Q, d) lengthscales, (Q, N, N) factors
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
        for i, (W, b) in enumerate(self._layers):
            u = u @ W.T + b
            if i < len(self._layers) - 1:
                u = np.maximum(u, 0.0)
        return u

    def _k_star(self, u: np.ndarray) -> np.ndarray:
        f = self._features(u) * self._inv_ls
        return _kernel_values(self._kind, _scaled_distances(f, self._Xf))

    def _predict_independent(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean ``(n, Q)`` and covariance ``(n, Q, Q)`` (diagonal) of independent outputs."""
        f = u[None, :, :] * self._inv_ls[:, None, :]  # (Q, n, d)
        ks = _kernel_values(self._kind, _scaled_distances(f, self._Xf)) * self._s[:, None, None]
        mean = self._loc + (self._m + np.einsum("qnj,jq->nq", ks, self._W)) * self._scale
        v = np.einsum("qij,qnj->nqi", self._Linv, ks)
        var = np.maximum(self._s - np.einsum("nqi,nqi->nq", v, v), 0.0)
        return mean, np.einsum("nq,qr->nqr", var, np.eye(self._q)) * self._cov_scale

    def predict(self, theta: np.ndarray | list[float], clip: bool = True) -> Prediction:
        """Mean, standard deviation and covariance of ``z*`` at ``θ``.

        Args:
            theta: one context ``(d_θ,)`` or several ``(n, d_θ)``, in actual units.
            clip: clip the mean into the variable box (what a controller should apply).

        Returns:
            A :class:`Prediction` with ``mean``/``std`` ``(d_z,)`` or ``(n, d_z)``, ``cov``
            ``(d_z, d_z)`` or ``(n, d_z, d_z)``, ``in_domain`` a bool or ``(n,)``.
        """
        T = np.asarray(theta, dtype=float)
        single = T.ndim == 1
        T = np.atleast_2d(T)
        if T.ndim != 2 or T.shape[1] != self.contexts.dim:
            raise SpecError(f"context must have {self.contexts.dim} values "
                            f"({', '.join(self.contexts.names)}), got shape {T.shape}")
        if not np.all(np.isfinite(T)):
            raise SpecError("context values must be finite numbers")
        u = (T - self.contexts.low) / self.contexts.width
        if self._independent:
            mean, cov = self._predict_independent(u)
        else:
            ks = self._k_star(u)  # (n, N)
            mean = self._loc + (self._m + ks @ self._W) * self._scale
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

    def with_meta(self, *, study_id: str | None = None, version: int | None = None) -> Policy:
        """A copy with another study id or version."""
        art = dict(self.artifact)
        if study_id is not None:
            art["study_id"] = study_id
        if version is not None:
            art["version"] = int(version)
        return Policy(art)


def export_solution_model(sm: SolutionModel, *, version: int = 0,
                          study_id: str | None = None) -> dict[str, Any]:
    """Build the artifact of a fitted :class:`~ctxcore.models.solution.SolutionModel`.

    The weights are computed here in numpy from the fitted hyperparameters (not copied from
    torch's caches), so the torch/numpy agreement test checks two computations of eq. (3).
    """
    import torch
    from botorch.models import SingleTaskGP

    from ctxcore.models.kernels import DeepKernel

    model = sm.model
    if isinstance(model, SingleTaskGP) and (model.num_outputs > 1 or sm.noise != "learned"):
        return _export_independent(sm, version=version, study_id=study_id)
    with torch.no_grad():
        if isinstance(model, SingleTaskGP):
            data_k = model.covar_module.base_kernel
            B = model.covar_module.outputscale.reshape(1, 1).numpy()
            means = np.array([float(model.mean_module.constant)])
            Y = model.train_targets.numpy().reshape(-1, 1)
            noise = model.likelihood.noise.reshape(-1).numpy()
        else:
            data_k = model.covar_module.data_covar_module
            B = model.covar_module.task_covar_module.covar_matrix.to_dense().numpy()
            means = np.array([float(m.constant) for m in model.mean_module.base_means])
            Y = model.train_targets.numpy()
            noise = model.likelihood.task_noises.reshape(-1).numpy()
        X = model.train_inputs[0].numpy()
        if isinstance(data_k, DeepKernel):
            layers = [{"weight": m.weight.numpy().tolist(), "bias": m.bias.numpy().tolist()}
                      for m in data_k.feature_extractor if isinstance(m, torch.nn.Linear)]
            kernel = {"type": "dkl", "layers": layers,
                      "lengthscale": data_k.base.lengthscale.reshape(-1).numpy().tolist()}
        else:
            kernel = {"type": sm.kernel,
                      "lengthscale": data_k.lengthscale.reshape(-1).numpy().tolist()}
        tf = model.outcome_transform
        y_mean = tf.means.reshape(-1).numpy()
        y_std = tf.stdvs.reshape(-1).numpy()
    art: dict[str, Any] = {
        "format": FORMAT, "study_id": study_id, "version": version,
        "contexts": sm.contexts.to_list(), "variables": sm.variables.to_list(),
        "model": "single" if B.shape[0] == 1 else "icm", "kernel": kernel,
        "B": B.tolist(), "noise": noise.tolist(), "mean_constant": means.tolist(),
        "y_mean": y_mean.tolist(), "y_std": y_std.tolist(), "train_x": X.tolist(),
    }
    # Build K with the same numpy code the policy uses, then the weights and Cholesky factor.
    probe = Policy({**art, "weights": np.zeros((len(X), B.shape[0])).tolist(),
                    "chol_inv": np.eye(len(X) * B.shape[0]).tolist()})
    K = probe._k_star(X)
    A = np.kron(K, B) + np.kron(np.eye(len(K)), np.diag(noise))
    L = np.linalg.cholesky(A)
    Linv = np.linalg.solve(L, np.eye(len(A)))
    alpha = Linv.T @ (Linv @ (Y - means).reshape(-1))
    art["weights"] = (alpha.reshape(len(X), -1) @ B).tolist()
    art["chol_inv"] = Linv.tolist()
    art["solutions"] = {
        "contexts": sm.contexts.from_unit(np.array(sm.thetas)).tolist(),
        "variables": sm.variables.from_unit(np.array(sm.zs)).tolist(),
    }
    return art


def _export_independent(sm: SolutionModel, *, version: int,
                        study_id: str | None) -> dict[str, Any]:
    """The artifact of independent outputs: per output ``q`` its lengthscales, outputscale
    ``s_q`` (the diagonal of ``B``), noise, weights ``(s_q K_q + σ_q² I)⁻¹ (y_q − m_q)`` and
    the inverse Cholesky factor of that matrix, computed in numpy from the hyperparameters."""
    import torch

    model = sm.model
    with torch.no_grad():
        ls = model.covar_module.base_kernel.lengthscale.reshape(sm.q, -1).numpy()
        s = model.covar_module.outputscale.reshape(-1).numpy()
        X = model.train_inputs[0]
        X = (X[0] if X.dim() == 3 else X).numpy()  # Q copies of the contexts, or one
        # learned (one per output) or given (one per solution and output)
        noise = np.broadcast_to(model.likelihood.noise.reshape(sm.q, -1).numpy(),
                                (sm.q, len(X)))
        means = model.mean_module.constant.reshape(-1).numpy()
        Y = model.train_targets.reshape(sm.q, -1).numpy()
        tf = model.outcome_transform
        y_mean = tf.means.reshape(-1).numpy()
        y_std = tf.stdvs.reshape(-1).numpy()
    f = X[None, :, :] / ls[:, None, :]
    K = _kernel_values(sm.kernel, _scaled_distances(f, f)) * s[:, None, None]
    A = K + noise[:, :, None] * np.eye(len(X))
    Linv = np.linalg.inv(np.linalg.cholesky(A))
    alpha = np.einsum("qji,qjk,qk->qi", Linv, Linv, Y - means[:, None])
    return {
        "format": FORMAT, "study_id": study_id, "version": version,
        "contexts": sm.contexts.to_list(), "variables": sm.variables.to_list(),
        "model": "independent", "kernel": {"type": sm.kernel, "lengthscale": ls.tolist()},
        "B": np.diag(s).tolist(), "noise": noise.tolist(), "mean_constant": means.tolist(),
        "y_mean": y_mean.tolist(), "y_std": y_std.tolist(), "train_x": X.tolist(),
        "weights": alpha.T.tolist(), "chol_inv": Linv.tolist(),
        "solutions": {
            "contexts": sm.contexts.from_unit(np.array(sm.thetas)).tolist(),
            "variables": sm.variables.from_unit(np.array(sm.zs)).tolist(),
        },
    }
