"""Policy accuracy on ``synthetic.nonsmooth`` at the reference implementation's budget.

Budget: outer 10 (3 initial) × inner 8 (5 initial Sobol points for the first context), one run
per evaluation (noise sd 0.1); policy error = mean distance between μ_s(θ) and the true optimum in
box widths over 200 random test contexts. The paper's reference implementation, measured on this
machine: 0.16 (Matérn 3/2) and 0.21 (DKL), 32–43 s per study. Goal here: ≤ 0.08 in ≤ 30 s.

Run: ``ctx bench nonsmooth [SEEDS]`` (default 4 seeds: 0..3).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import write_result  # noqa: E402
from ctxcore import StudySpec, policy_error, run_study  # noqa: E402
from ctxcore.objectives import get  # noqa: E402

VARIANTS = {
    "matern32_paper": {"solution_model": {"kernel": "matern32"}},
    "matern32_bilog": {"solution_model": {"kernel": "matern32"}, "surrogate": {"warp": "bilog"}},
    "dkl_bilog": {"solution_model": {"kernel": "dkl"}, "surrogate": {"warp": "bilog"}},
}


def main() -> None:
    seeds = range(int(sys.argv[1]) if len(sys.argv) > 1 else 4)
    obj = get("synthetic.nonsmooth").objective()
    figures: dict[str, object] = {}
    for label, extra in VARIANTS.items():
        errors, maxima, regrets, times = [], [], [], []
        for seed in seeds:
            spec = StudySpec.model_validate({
                "name": f"nonsmooth-{label}", "seed": seed,
                "objective": {"name": "synthetic.nonsmooth", "simulations": 1, "batch_size": 1},
                "contexts": obj.contexts.to_list(), "variables": obj.variables.to_list(),
                "outer": {"iterations": 10, "initial": 3},
                "inner": {"iterations": 8, "initial": 5}, **extra,
            })
            t0 = time.perf_counter()
            result = run_study(spec)
            times.append(time.perf_counter() - t0)
            err = policy_error(result.policy, obj, n_test=200, seed=0)
            errors.append(err.mean_error)
            maxima.append(err.max_error)
            regrets.append(err.mean_regret)
            print(f"{label} seed {seed}: mean error {err.mean_error:.3f}, max "
                  f"{err.max_error:.3f}, regret {err.mean_regret:.2f}, {times[-1]:.1f} s",
                  flush=True)
        figures[label] = {
            "spec_overrides": extra, "seeds": list(seeds),
            "mean_error_per_seed": errors, "mean_error_avg": float(np.mean(errors)),
            "max_error_per_seed": maxima, "mean_regret_avg": float(np.mean(regrets)),
            "seconds_per_study_median": float(np.median(times)),
        }
    write_result("nonsmooth", figures, "ctx bench nonsmooth")


if __name__ == "__main__":
    main()
