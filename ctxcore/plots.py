"""Plots of a policy (matplotlib Agg, no pyplot state, safe from any thread).

``policy_png(policy)`` draws, for each adapted parameter ``z_i``, the policy mean ``μ_s(θ)_i``:
a line with a ±2σ band over a 1-D context space, or a heat map over the first two context
dimensions (the others fixed at their midpoint, or at ``fixed``); the sampled contexts
``θ_j`` are marked. Used by the REST service, ``ctx run`` and the evaluation reports.
``policy_grid(policy)`` gives the same grid as data, for the interactive dashboard.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ctxcore.policy import Policy


def _context_grid(policy: Policy, resolution: int, fixed: Mapping[str, float] | None
                  ) -> tuple[np.ndarray, list[np.ndarray]]:
    """Points ``(n, d_θ)`` of a grid over the first one or two context dims and their axes."""
    box = policy.contexts
    base = (box.low + box.high) / 2.0
    for name, value in (fixed or {}).items():
        base[box.names.index(name)] = float(value)
    axes = [np.linspace(box.low[i], box.high[i], resolution) for i in range(min(2, box.dim))]
    mesh = np.meshgrid(*axes, indexing="xy")
    pts = np.tile(base, (mesh[0].size, 1))
    for i, m in enumerate(mesh):
        pts[:, i] = m.ravel()
    return pts, axes


def policy_grid(policy: Policy, *, resolution: int = 41,
                fixed: Mapping[str, float] | None = None) -> dict[str, Any]:
    """The policy mean and standard deviation on a grid, as plain lists (JSON-ready).

    Over the first context dimension (1-D) or the first two (the others fixed at their
    midpoint, or at ``fixed``): ``axes`` holds the grid of each plotted dimension, ``mean``
    and ``std`` one array per adapted parameter, shaped ``(n,)`` in 1-D and ``(n_y, n_x)``
    (rows along the second dimension) in 2-D, and ``samples`` the sampled ``(θ_j, z*_j)``.
    """
    ctx, var = policy.contexts, policy.variables
    pts, axes = _context_grid(policy, resolution, fixed)
    pred = policy.predict(pts)
    shape = (len(axes[0]),) if len(axes) == 1 else (len(axes[1]), len(axes[0]))
    thetas, zs = policy.solutions
    plotted = ctx.names[:len(axes)]
    return {
        "policy_version": policy.version,
        "axes": {name: a.tolist() for name, a in zip(plotted, axes, strict=True)},
        "fixed": {n: float(pts[0, i]) for i, n in enumerate(ctx.names) if n not in plotted},
        "contexts": [{"name": n, "low": float(lo), "high": float(hi)}
                     for n, lo, hi in zip(ctx.names, ctx.low, ctx.high, strict=True)],
        "variables": [{"name": n, "low": float(lo), "high": float(hi)}
                      for n, lo, hi in zip(var.names, var.low, var.high, strict=True)],
        "mean": {n: pred.mean[:, i].reshape(shape).tolist() for i, n in enumerate(var.names)},
        "std": {n: pred.std[:, i].reshape(shape).tolist() for i, n in enumerate(var.names)},
        "samples": {"contexts": thetas.tolist(), "variables": zs.tolist()},
    }


def policy_figure(policy: Policy, *, resolution: int = 60,
                  fixed: Mapping[str, float] | None = None) -> Figure:
    """A figure with one panel per adapted parameter (see the module docstring).

    Args:
        policy: the policy to draw.
        resolution: grid points per plotted context axis.
        fixed: values of context dimensions beyond the first two, by name (default midpoint).
    """
    ctx, var = policy.contexts, policy.variables
    pts, axes = _context_grid(policy, resolution, fixed)
    pred = policy.predict(pts)
    thetas, zs = policy.solutions
    fig = Figure(figsize=(4.6 * var.dim, 3.8), layout="constrained")
    FigureCanvasAgg(fig)
    for i in range(var.dim):
        ax = fig.add_subplot(1, var.dim, i + 1)
        if ctx.dim == 1:
            x = axes[0]
            mu, sd = pred.mean[:, i], pred.std[:, i]
            ax.plot(x, mu, color="C0", label="policy mean")
            ax.fill_between(x, mu - 2 * sd, mu + 2 * sd, color="C0", alpha=0.25, label="±2σ")
            if len(thetas):
                ax.scatter(thetas[:, 0], zs[:, i], color="C3", marker="x", zorder=3,
                           label="sampled θ_j, z*_j")
            ax.set_xlabel(ctx.names[0])
            ax.set_ylabel(var.names[i])
            ax.set_ylim(var.low[i], var.high[i])
            ax.legend(loc="best", fontsize="small")
        else:
            shape = (len(axes[1]), len(axes[0]))
            im = ax.pcolormesh(axes[0], axes[1], pred.mean[:, i].reshape(shape),
                               shading="auto", cmap="viridis", vmin=var.low[i],
                               vmax=var.high[i])
            fig.colorbar(im, ax=ax, label=var.names[i])
            if len(thetas):
                ax.scatter(thetas[:, 0], thetas[:, 1], color="white", edgecolor="black",
                           marker="o", s=28, zorder=3, label="sampled θ_j")
                ax.legend(loc="upper right", fontsize="small")
            ax.set_xlabel(ctx.names[0])
            ax.set_ylabel(ctx.names[1])
            if ctx.dim > 2:
                ax.set_title(f"{var.names[i]} (other contexts at midpoint)", fontsize="small")
        if ctx.dim <= 2:
            ax.set_title(f"{var.names[i]}: policy v{policy.version}", fontsize="small")
    return fig


def policy_png(policy: Policy, path: str | Path | None = None, *, resolution: int = 60,
               fixed: Mapping[str, float] | None = None, dpi: int = 100) -> bytes:
    """The policy plot as PNG bytes; also written to ``path`` when given."""
    fig = policy_figure(policy, resolution=resolution, fixed=fixed)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    data = buf.getvalue()
    if path is not None:
        Path(path).write_bytes(data)
    return data
