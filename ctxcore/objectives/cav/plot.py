"""Position and speed profiles of a run (paper Figs. 3–4), rendered with matplotlib's Agg backend.

Top: every vehicle's position over time, the conflict point (p = 0), each vehicle's crossing time
and the time of minimum CAV–HDV distance marked. Bottom: speed profiles with the CAV's bounds.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ctxcore.objectives.cav.sim import Trajectory  # noqa: E402


def vehicle_labels(traj: Trajectory) -> list[str]:
    """``["CAV 1", "HDV 2", ...]`` in the paper's numbering."""
    return ["CAV 1"] + [f"HDV {i + 1}" for i in range(1, traj.p.shape[0])]


def plot_trajectory(traj: Trajectory, path: str | Path, *, title: str | None = None,
                    v_bounds: tuple[float, float] | None = (0.0, 0.5)) -> Path:
    """Write the position (top) and speed (bottom) profiles of ``traj`` to ``path`` (PNG)."""
    path = Path(path)
    fig, (ax_p, ax_v) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    colors = ["tab:blue", "tab:red", "tab:orange", "tab:green"]
    for i, label in enumerate(vehicle_labels(traj)):
        c = colors[i % len(colors)]
        ax_p.plot(traj.t, traj.p[i], color=c, label=label)
        ax_v.plot(traj.t, traj.v[i], color=c, label=label)
        tc = traj.crossing_times[i] if i < len(traj.crossing_times) else None
        if tc is not None:
            ax_p.axvline(tc, color=c, ls=":", lw=1)
            ax_p.plot([tc], [0.0], "o", color=c, ms=5)
            ax_p.annotate(f"{tc:.2f} s", (tc, 0.0), textcoords="offset points",
                          xytext=(4, -12 - 10 * i), color=c, fontsize=8)
    ax_p.axhline(0.0, color="k", lw=0.8)
    d = traj.distances()
    j, k = np.unravel_index(int(np.argmin(d)), d.shape)
    tk = traj.t[k]
    ax_p.axvline(tk, color="gray", ls="--", lw=1)
    ax_p.plot([tk, tk], [traj.p[0, k], traj.p[j + 1, k]], "k--", lw=1)
    ax_p.annotate(f"min distance {d[j, k]:.3f} m (r = {traj.r:g})", (tk, traj.p[0, k]),
                  textcoords="offset points", xytext=(6, 8), fontsize=8)
    ax_p.set_ylabel("position to conflict point (m)")
    ax_p.legend(loc="upper left", fontsize=8)
    ax_p.grid(alpha=0.3)
    if v_bounds is not None:
        for b in v_bounds:
            ax_v.axhline(b, color="gray", ls=":", lw=0.8)
    ax_v.set_xlabel("time (s)")
    ax_v.set_ylabel("speed (m/s)")
    ax_v.grid(alpha=0.3)
    fb = traj.fallbacks
    ax_p.set_title(title or f"t_f = {traj.t_f:.2f} s, fallbacks = {fb}")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
