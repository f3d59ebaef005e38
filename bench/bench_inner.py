"""One inner iteration (refit GP_o warm-started + optimize UCB with θ fixed) vs surrogate size.

Figures: median seconds at 100, 300, 600 and 900 points (goal ≤ 2 s at 900), and the growth
exponent between sizes. The data are points of ``synthetic.nonsmooth`` (4-D inputs).

Run: ``ctx bench inner`` (or ``python bench/bench_inner.py [REPEATS]``).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import stats, write_result  # noqa: E402
from ctxcore.models.surrogate import Surrogate  # noqa: E402
from ctxcore.objectives import get  # noqa: E402


def main() -> None:
    repeats = int(sys.argv[1]) if len(sys.argv) > 1 else 5
    obj = get("synthetic.nonsmooth").objective()
    rng = np.random.default_rng(0)
    figures: dict[str, object] = {}
    medians = {}
    for n in (100, 300, 600, 900):
        sur = Surrogate(obj.variables, obj.contexts, max_points=max(n + repeats + 1, 10))
        for i in range(n):
            z = obj.variables.from_unit(rng.random(2))
            t = obj.contexts.from_unit(rng.random(2))
            sur.add(z, t, -obj(z, t, i)["value"], outer=i // 30)
        sur.fit(seed=0)  # the previous fit the next ones warm-start from
        times = []
        for r in range(repeats):
            theta = obj.contexts.from_unit(rng.random(2))
            z = obj.variables.from_unit(rng.random(2))
            sur.add(z, theta, -obj(z, theta, 10_000 + r)["value"], outer=n // 30 + 1)
            t0 = time.perf_counter()
            sur.fit(seed=r)
            sur.ucb_argmax(theta, beta=100.0, seed=r)
            times.append(time.perf_counter() - t0)
        figures[f"points_{n}"] = stats(times, "s")
        medians[n] = figures[f"points_{n}"]["median_s"]
        print(f"{n} points: median {medians[n]:.3f} s", flush=True)
    sizes = sorted(medians)
    figures["growth_exponent"] = {
        f"{a}->{b}": float(np.log(medians[b] / medians[a]) / np.log(b / a))
        for a, b in zip(sizes, sizes[1:], strict=False)
    }
    write_result("inner", figures, "ctx bench inner")


if __name__ == "__main__":
    main()
