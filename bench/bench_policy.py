"""Policy query time (numpy) against the adaptive #2 baseline (argmax of the surrogate mean).

Figures: ``Policy.predict`` and ``Policy.mean`` (no covariance: a controller's path) for one
context, 30 training points, 2-D θ and z (median µs; goal ≤ 50 µs, the paper's GP query took
2.4 ms); adaptive #2 per query with L-BFGS (multi-start) and with particle swarm on a surrogate
of 100 points (the paper: PSO ≥ 400 ms); their ratios.

Run: ``ctx bench policy`` (or ``python bench/bench_policy.py``).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import stats, time_calls, write_result  # noqa: E402
from ctxcore import Box, Policy  # noqa: E402
from ctxcore.models.solution import SolutionModel  # noqa: E402
from ctxcore.models.surrogate import Surrogate  # noqa: E402
from ctxcore.objectives import get  # noqa: E402


def main() -> None:
    rng = np.random.default_rng(0)
    contexts = Box.from_bounds([(-2, 2), (-2, 2)], names=["t1", "t2"])
    variables = Box.from_bounds([(-2, 2), (-2, 2)], names=["z1", "z2"])
    sm = SolutionModel(contexts, variables)
    for _ in range(30):
        t = contexts.from_unit(rng.random(2))
        sm.add(t, np.clip([np.sin(t[0]) + 0.3 * t[1], 0.5 * np.cos(t[1])], -2, 2))
    sm.fit(seed=0)
    policy = Policy.from_json(Policy(sm.export()).to_json())
    theta = np.array([0.3, -0.7])
    batch = contexts.from_unit(rng.random((100, 2)))
    one = stats(time_calls(lambda: policy.predict(theta), n=20000, warmup=500), "us")
    hundred = stats(time_calls(lambda: policy.predict(batch), n=2000, warmup=50), "us")
    # the controller's path (Table II's adaptive #1): the mean alone, no covariance
    mean_one = stats(time_calls(lambda: policy.mean(theta), n=20000, warmup=500), "us")

    # Adaptive #2: a surrogate of 100 points on synthetic.nonsmooth.
    obj = get("synthetic.nonsmooth").objective()
    sur = Surrogate(obj.variables, obj.contexts)
    for i in range(100):
        z = obj.variables.from_unit(rng.random(2))
        t = obj.contexts.from_unit(rng.random(2))
        sur.add(z, t, -obj(z, t, i)["value"], outer=i // 10)
    sur.fit(seed=0)
    queries = obj.contexts.from_unit(rng.random((20, 2)))
    lbfgs, pso = [], []
    for i, q in enumerate(queries):
        t0 = time.perf_counter()
        sur.mean_argmax(q, seed=i)
        lbfgs.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        sur.mean_argmax_pso(q, seed=i)
        pso.append(time.perf_counter() - t0)
    lb, ps = stats(lbfgs, "ms"), stats(pso, "ms")
    one_ms = one["median_us"] / 1e3
    figures = {
        "policy_predict_one_context": one,
        "policy_predict_100_contexts": hundred,
        "policy_mean_one_context": mean_one,
        "ratio_mean_to_predict": mean_one["median_us"] / one["median_us"],
        "adaptive2_lbfgs_per_query": lb,
        "adaptive2_pso_per_query": ps,
        "ratio_lbfgs_to_policy": lb["median_ms"] / one_ms,
        "ratio_pso_to_policy": ps["median_ms"] / one_ms,
        "setup": "policy: 30 training points, 2-D θ and z, ICM Matérn 3/2; adaptive #2: "
                 "surrogate of 100 points on synthetic.nonsmooth, L-BFGS 8 restarts / 256 raw "
                 "samples, PSO 40 particles × 60 iterations",
    }
    write_result("policy", figures, "ctx bench policy")


if __name__ == "__main__":
    main()
