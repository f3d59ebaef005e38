"""A one-minute study on ``synthetic.nonsmooth``: the learned policy beside the true optimum.

Run with ``make demo`` (or ``python examples/demo_synthetic.py``).
"""

from __future__ import annotations

import numpy as np
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

import ctxcore
from ctxcore.objectives import get

SPEC = {
    "name": "demo-nonsmooth",
    "objective": {"name": "synthetic.nonsmooth", "simulations": 1, "batch_size": 1},
    "contexts": [{"name": "t1", "low": -5, "high": 5}, {"name": "t2", "low": -10, "high": 10}],
    "variables": [{"name": "z1", "low": -5, "high": 10}, {"name": "z2", "low": 0, "high": 15}],
    "outer": {"iterations": 10, "initial": 3},
    "inner": {"iterations": 8, "initial": 5},
    "surrogate": {"warp": "bilog"},
    "seed": 0,
}


def main() -> None:
    console = Console()
    spec = ctxcore.StudySpec.model_validate(SPEC)
    objective = get(spec.objective.name).objective()
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[status]}"), TimeElapsedColumn(),
                  console=console) as bar:
        task = bar.add_task("evaluations", total=spec.total_evaluations, status="")

        def progress(driver: ctxcore.StudyDriver, ev: ctxcore.Evaluation) -> None:
            j, k = ev.outer + 1, ev.inner + 1
            bar.update(task, advance=1, status=f"outer {j}/{spec.outer.iterations} "
                       f"inner {k}/{driver.inner_total(ev.outer)} J={ev.value:.3g}")

        result = ctxcore.run_study(spec, progress=progress)

    rng = np.random.default_rng(1)
    thetas = objective.contexts.from_unit(rng.random((8, 2)))
    pred = result.policy.predict(thetas)
    table = Table(title=f"Learned policy vs true optimum ({spec.objective.name})")
    for col in ("t1", "t2", "policy z1", "optimum z1", "policy z2", "optimum z2", "σ z1", "σ z2"):
        table.add_column(col, justify="right")
    for t, m, s in zip(thetas, pred.mean, pred.std, strict=True):
        opt = objective.optimum(t)
        table.add_row(f"{t[0]:.2f}", f"{t[1]:.2f}", f"{m[0]:.2f}", f"{opt[0]:.2f}",
                      f"{m[1]:.2f}", f"{opt[1]:.2f}", f"{s[0]:.2f}", f"{s[1]:.2f}")
    console.print(table)
    err = ctxcore.policy_error(result.policy, objective, n_test=200, seed=0)
    console.print(f"{len(result.evaluations)} evaluations in {result.seconds:.1f} s; policy error "
                  f"over 200 held-out contexts: mean {err.mean_error:.3f}, max "
                  f"{err.max_error:.3f} box widths; mean regret {err.mean_regret:.3f}")


if __name__ == "__main__":
    main()
