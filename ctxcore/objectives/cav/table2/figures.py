"""The figures of ``ctx evaluate``: the policy heat maps (paper Fig. 2) and the trajectories of
four HDV styles (Figs. 3–4)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ctxcore.objectives.cav.table2.controllers import (
    Controller,
    Table2Setup,
    default_controllers,
    run_one,
)
from ctxcore.objectives.cav.table2.scenarios import Scenario
from ctxcore.policy import Policy
from ctxcore.seeding import derive


def refit_policy(policy: Policy, kernel: str, seed: int = 0) -> Policy:
    """A solution model with ``kernel`` refitted on the policy's own ``(θ_j, z*_j)`` pairs."""
    from ctxcore.models.solution import SolutionModel

    thetas, zs = policy.solutions
    sm = SolutionModel(policy.contexts, policy.variables, kernel=kernel)
    for t, z in zip(thetas, zs, strict=True):
        sm.add(t, z)
    sm.fit(derive(seed, "evaluate-refit", {"matern32": 0, "rbf": 1, "dkl": 2}.get(kernel, 3)))
    return Policy(sm.export(version=policy.version, study_id=policy.study_id))


def policy_heatmaps(policies: Sequence[tuple[str, Policy]], path: Path,
                    resolution: int = 60) -> Path:
    """Paper Fig. 2: one row per solution model, one heat map per output, sampled θ_j as red
    crosses (2-D context spaces)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    first = policies[0][1]
    ctx, var = first.contexts, first.variables
    axes = [np.linspace(ctx.low[i], ctx.high[i], resolution) for i in range(2)]
    mesh = np.meshgrid(*axes, indexing="xy")
    pts = np.tile((ctx.low + ctx.high) / 2.0, (mesh[0].size, 1))
    pts[:, 0], pts[:, 1] = mesh[0].ravel(), mesh[1].ravel()
    fig = Figure(figsize=(4.6 * var.dim, 3.8 * len(policies)), layout="constrained")
    FigureCanvasAgg(fig)
    for r, (title, pol) in enumerate(policies):
        mean = pol.predict(pts).mean
        thetas, _ = pol.solutions
        for i in range(var.dim):
            ax = fig.add_subplot(len(policies), var.dim, r * var.dim + i + 1)
            im = ax.pcolormesh(axes[0], axes[1], mean[:, i].reshape(resolution, resolution),
                               shading="auto", cmap="viridis", vmin=var.low[i],
                               vmax=var.high[i])
            fig.colorbar(im, ax=ax, label=var.names[i])
            if len(thetas):
                ax.scatter(thetas[:, 0], thetas[:, 1], color="red", marker="x", s=30, zorder=3)
            ax.set_xlabel(ctx.names[0])
            ax.set_ylabel(ctx.names[1])
            ax.set_title(f"{var.names[i]}: {title}", fontsize="small")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    return path


#: Four HDV styles, θ = log10 [ω21 (input effort), ω22 (tracking v_ref)], by box corner.
STYLE_TARGETS = {"gentle (smooth inputs, speed no priority)": (1.5, -1.5),
                 "aggressive (hard inputs to hold v_ref)": (-1.5, 1.5),
                 "smooth and speed-keen": (1.5, 1.5),
                 "distance-driven (the log-distance term dominates)": (-1.5, -1.5)}


def pick_styles(scenarios: Sequence[Scenario]) -> list[tuple[str, Scenario]]:
    """Four scenarios whose θ is nearest to the four corners of the θ box (distinct ones)."""
    chosen: list[tuple[str, Scenario]] = []
    used: set[int] = set()
    for name, target in STYLE_TARGETS.items():
        cands = [s for s in scenarios if s.index not in used]
        if not cands:
            break
        s = min(cands, key=lambda s: float(np.sum((np.asarray(s.theta) - target) ** 2)))
        used.add(s.index)
        chosen.append((name, s))
    return chosen


def trajectory_figures(setup: Table2Setup, scenarios: Sequence[Scenario], out: Path,
                       controller: Controller | None = None) -> list[Path]:
    """Position/speed profiles (``cav/plot.py``) of four runs with different HDV styles."""
    from ctxcore.objectives.cav.plot import plot_trajectory

    controller = controller or default_controllers(False)[0]
    paths = []
    for k, (style, sc) in enumerate(pick_styles(scenarios)):
        traj, rec = run_one(setup, controller, sc)
        theta = ", ".join(f"{t:.2f}" for t in sc.theta)
        title = (f"{controller.name}, run {sc.index}: θ = [{theta}]"
                 f" ({style.split(' (')[0]}); t_f = {traj.t_f:.2f} s, "
                 f"{'safe' if rec['safe'] else 'UNSAFE'}")
        paths.append(plot_trajectory(traj, out / f"trajectory_{k + 1}.png", title=title))
    return paths
