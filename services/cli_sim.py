"""``ctx sim``: one closed-loop run of the CAV–HDV intersection example (paper §IV).

Registered by ``services/cli.py`` as ``app.command("sim")(sim)``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import typer
from rich.console import Console
from rich.table import Table


def _pair(text: str, what: str) -> np.ndarray:
    try:
        vals = [float(s) for s in text.split(",")]
    except ValueError:
        raise typer.BadParameter(f"{what} must be two numbers 'a,b', got {text!r}") from None
    if len(vals) != 2:
        raise typer.BadParameter(f"{what} must be two numbers 'a,b', got {text!r}")
    return np.asarray(vals)


def sim(
    variables: str = typer.Option(..., "--variables", help="z = log10 ω1 of the CAV, 'a,b'"),
    context: str = typer.Option(..., "--context", help="θ = log10 ω2 of the HDV(s), 'c,d'"),
    seed: int = typer.Option(0, "--seed", help="seed of the initial conditions"),
    hdvs: int = typer.Option(1, "--hdvs", min=1, max=2, help="HDVs on the conflicting lane"),
    runs: int = typer.Option(1, "--runs", min=1, help="runs with seeds seed, seed+1, ..."),
    estimate_online: bool = typer.Option(False, "--estimate-online",
                                         help="the MPC uses the moving-horizon IRL estimate"),
    plot: Path | None = typer.Option(None, "--plot", help="write the first run's profiles (PNG)"),
) -> None:
    """Simulate the CAV meeting HDV(s) with the MPC of eq. (14); print eq. (15)'s metrics."""
    # here, not at the top: every ctx command imports this module (scipy, matplotlib: 0.5 s)
    from ctxcore.objectives.cav import CavParams, run_metrics, simulate
    from ctxcore.objectives.cav.plot import plot_trajectory

    z = _pair(variables, "--variables")
    theta = _pair(context, "--context")
    params = CavParams(hdvs=hdvs, estimate_online=estimate_online)  # type: ignore[arg-type]
    table = Table(title=f"cav_intersection  z={z.tolist()}  θ={theta.tolist()}  hdvs={hdvs}")
    cols = ["seed", "value", "travel_time", "accel_integral", "mean_abs_accel", "min_distance",
            "g_coll", "safe", "fallbacks", "mpc_ms_median"]
    for c in cols:
        table.add_column(c, justify="right")
    first = None
    for s in range(seed, seed + runs):
        traj = simulate(params, z, theta, s)
        first = first or traj
        m = run_metrics(traj, params)
        table.add_row(str(s), *(f"{m[c]:.4g}" for c in cols[1:]))
    console = Console()
    console.print(table)
    if plot is not None and first is not None:
        out = plot_trajectory(first, plot)
        console.print(f"wrote {out}")
