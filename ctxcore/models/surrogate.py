"""The surrogate ``GP_o(z, θ)`` of the performance metric, shared across contexts (paper §III-B).

A BoTorch ``SingleTaskGP`` on inputs ``[z, θ]`` normalized to the unit cube, with the product
kernel ``s² κ_z(z, z') κ_θ(θ, θ')`` (paper eq. 4), learned Gaussian noise and standardized
outcomes. Internally it models ``y = sign · J`` so that every acquisition *maximizes*.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from botorch.acquisition import PosteriorMean, UpperConfidenceBound
from botorch.models import SingleTaskGP
from botorch.models.transforms.outcome import Standardize
from botorch.optim import optimize_acqf

from ctxcore.errors import NotFittedError
from ctxcore.models.common import (
    DTYPE,
    HyperparameterBacked,
    Params,
    exact,
    float64,
    set_params,
)
from ctxcore.models.kernels import product_kernel
from ctxcore.seeding import torch_seed
from ctxcore.space import Box


def warp_values(warp: str, y: np.ndarray) -> np.ndarray:
    """The GP's targets: ``y`` itself, or ``bilog(y) = sign(y)·log(1 + |y|)``.

    ``bilog`` is monotone, so every argmax is unchanged, and it tames metrics spanning orders of
    magnitude (a collision penalty of 1e4 beside travel times of 10 s) that a stationary GP
    models badly.
    """
    if warp == "bilog":
        return np.sign(y) * np.log1p(np.abs(y))
    return y


@dataclass(frozen=True)
class AcqOptions:
    """Multi-start L-BFGS-B settings for acquisition maximization."""

    num_restarts: int = 8
    raw_samples: int = 256


class Surrogate(HyperparameterBacked):
    """Data and model of ``GP_o``, with a cap on its data and a replacement rule (Remark 1).

    Replacement rules when ``max_points`` is reached:

    * ``fifo``: drop the oldest point.
    * ``density``: drop from the most densely sampled context (the outer iteration holding the
      most points, the current one spared while another exists) its worst observed point, so that
      crowded contexts give up their least informative points first and the best of each survives.
    """

    def __init__(
        self, variables: Box, contexts: Box, *, kernel: str = "matern32", max_points: int = 600,
        replacement: str = "fifo", warp: str = "none",
    ) -> None:
        self.variables = variables
        self.contexts = contexts
        self.kernel = kernel
        self.max_points = max_points
        self.replacement = replacement
        self.warp = warp
        self.X: list[np.ndarray] = []  # unit-cube rows [z, θ]
        self.y: list[float] = []  # sign · J
        self.outer: list[int] = []  # outer iteration of each point
        self.params: Params | None = None
        self._model: SingleTaskGP | None = None

    # -- data ------------------------------------------------------------------------------
    @property
    def n(self) -> int:
        return len(self.y)

    @property
    def dz(self) -> int:
        return self.variables.dim

    def add(self, z: np.ndarray, theta: np.ndarray, y: float, outer: int) -> int | None:
        """Add one observation (actual units); returns the index evicted to respect the cap."""
        row = np.concatenate([self.variables.to_unit(z), self.contexts.to_unit(theta)])
        self.X.append(row)
        self.y.append(float(y))
        self.outer.append(int(outer))
        self._model = None
        if self.n > self.max_points:
            idx = self._eviction_index(current=int(outer))
            del self.X[idx], self.y[idx], self.outer[idx]
            return idx
        return None

    def _eviction_index(self, current: int) -> int:
        if self.replacement == "fifo":
            return 0
        counts: dict[int, int] = {}
        for o in self.outer:
            counts[o] = counts.get(o, 0) + 1
        candidates = {o: c for o, c in counts.items() if o != current} or counts
        top = max(candidates.values())
        crowded = min(o for o, c in candidates.items() if c == top)  # oldest among the densest
        idxs = [i for i, o in enumerate(self.outer) if o == crowded]
        return min(idxs, key=lambda i: (self.y[i], i))  # worst value, then oldest

    # -- model -----------------------------------------------------------------------------
    def _build(self, init_seed: int | None = None) -> SingleTaskGP:
        if self.n == 0:
            raise NotFittedError("the surrogate has no data yet")
        X = torch.tensor(np.array(self.X), dtype=DTYPE)
        Y = torch.tensor(warp_values(self.warp, np.asarray(self.y)), dtype=DTYPE).unsqueeze(-1)
        with float64():
            model = SingleTaskGP(
                X, Y, covar_module=product_kernel(self.kernel, self.dz, self.contexts.dim),
                outcome_transform=Standardize(m=1),
            )
        if self.params is not None:
            set_params(model, self.params)
        model.eval()
        return model

    # -- queries ---------------------------------------------------------------------------
    def _argmax_at(self, acq: Any, theta: np.ndarray, seed: int, opts: AcqOptions) -> np.ndarray:
        d = self.dz + self.contexts.dim
        bounds = torch.stack([torch.zeros(d, dtype=DTYPE), torch.ones(d, dtype=DTYPE)])
        t_unit = self.contexts.to_unit(theta)
        fixed = {self.dz + i: float(t_unit[i]) for i in range(self.contexts.dim)}
        with torch_seed(seed), exact():
            cand, _ = optimize_acqf(acq, bounds=bounds, q=1, num_restarts=opts.num_restarts,
                                    raw_samples=opts.raw_samples, fixed_features=fixed)
        z_unit = cand.detach().numpy()[0, : self.dz]
        return self.variables.clip(self.variables.from_unit(z_unit))

    def ucb_argmax(self, theta: np.ndarray, beta: float, seed: int,
                   opts: AcqOptions = AcqOptions()) -> np.ndarray:
        """``argmax_z μ_o(z, θ) + β^½ σ_o(z, θ)`` with θ fixed (paper eq. 6, Alg. 1 line 4)."""
        return self._argmax_at(UpperConfidenceBound(self.model, beta=beta), theta, seed, opts)

    def mean_argmax(self, theta: np.ndarray, seed: int,
                    opts: AcqOptions = AcqOptions()) -> np.ndarray:
        """``argmax_z μ_o(z, θ)`` (Alg. 1 return; the adaptive #2 baseline of Char et al.)."""
        return self._argmax_at(PosteriorMean(self.model), theta, seed, opts)

    def mean_argmax_pso(self, theta: np.ndarray, seed: int, particles: int = 40,
                        iterations: int = 60) -> np.ndarray:
        """``argmax_z μ_o(z, θ)`` by particle swarm, as the paper timed adaptive #2.

        Written by hand (a standard global-best PSO, inertia 0.72, c1 = c2 = 1.49): it is a
        baseline to time, and none of our dependencies ships one.
        """
        rng = np.random.default_rng(seed)
        t_unit = self.contexts.to_unit(theta)
        pos = rng.random((particles, self.dz))
        vel = np.zeros_like(pos)

        def score(p: np.ndarray) -> np.ndarray:
            X = np.hstack([p, np.broadcast_to(t_unit, (len(p), self.contexts.dim))])
            with torch.no_grad(), exact():
                return self.model.posterior(torch.tensor(X, dtype=DTYPE)).mean.numpy()[:, 0]

        best_p, best_s = pos.copy(), score(pos)
        g = best_p[np.argmax(best_s)].copy()
        for _ in range(iterations):
            r1, r2 = rng.random(pos.shape), rng.random(pos.shape)
            vel = 0.72 * vel + 1.49 * r1 * (best_p - pos) + 1.49 * r2 * (g - pos)
            pos = np.clip(pos + vel, 0.0, 1.0)
            s = score(pos)
            better = s > best_s
            best_p[better], best_s[better] = pos[better], s[better]
            g = best_p[np.argmax(best_s)].copy()
        return self.variables.from_unit(g)

    def best_observed(self, outer: int) -> np.ndarray:
        """The observed z with the best value among the points of outer iteration ``outer``."""
        idxs = [i for i, o in enumerate(self.outer) if o == outer]
        if not idxs:
            raise NotFittedError(f"no observation left for outer iteration {outer}")
        best = max(idxs, key=lambda i: self.y[i])
        return self.variables.from_unit(self.X[best][: self.dz])

    def predict(self, z: np.ndarray, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Posterior mean and variance of the (warped) ``sign·J``.

        ``z`` is ``(n, d_z)``, ``θ`` is ``(n, d_θ)`` or ``(d_θ,)``; both are ``(n,)`` arrays.
        """
        z = np.atleast_2d(z)
        theta = np.broadcast_to(np.atleast_2d(theta), (len(z), self.contexts.dim))
        X = np.hstack([self.variables.to_unit(z), self.contexts.to_unit(theta)])
        with torch.no_grad(), exact():
            post = self.model.posterior(torch.tensor(X, dtype=DTYPE))
        return post.mean.numpy()[:, 0], post.variance.numpy()[:, 0]

    # -- persistence -----------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Data and hyperparameters: enough to rebuild the model (adaptive #2 at query time)."""
        return {
            "kernel": self.kernel, "max_points": self.max_points,
            "replacement": self.replacement, "warp": self.warp,
            "variables": self.variables.to_list(),
            "contexts": self.contexts.to_list(), "X": [r.tolist() for r in self.X],
            "y": list(self.y), "outer": list(self.outer), "params": self.params,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Surrogate:
        from ctxcore.space import Dim

        s = cls(Box([Dim(**v) for v in d["variables"]]), Box([Dim(**c) for c in d["contexts"]]),
                kernel=d["kernel"], max_points=d["max_points"], replacement=d["replacement"],
                warp=d.get("warp", "none"))
        s.X = [np.asarray(r, float) for r in d["X"]]
        s.y = [float(v) for v in d["y"]]
        s.outer = [int(o) for o in d["outer"]]
        s.params = d["params"]
        return s

