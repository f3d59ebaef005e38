"""Benchmark of the adaptive #2 argmax ``MeanArgmax.solve`` (issue 12): this tree vs a baseline.

``python -m bench.bench_argmax [--baseline REV] [--thetas N]`` (default ``4eb10e6``, the code
before the speed-up, and 400 θ): the baseline's ``ctxcore/models/surrogate_mean.py`` is read
with ``git show`` and imported beside this tree's, both built on the real surrogate
(``docs/results/surrogate.json``, 600 points) and fed the same θ, uniform in the context box
[-2, 2]², in one process with one BLAS thread (as a run is, ``table2.controllers``), one solve
at a time, alternating which side goes first so machine load hits both alike. Three kinds of
solve per θ: ``global`` (a run's first), ``warm_far`` (warm from the optimum at the previous θ:
a jump of θ̂ into another basin) and ``warm_near`` (warm from the optimum at this θ, θ moved by
U(-0.05, 0.05) per coordinate: the usual re-solve once the IRL estimate is informative).

Figures per kind and side: median and p99 ms per solve, the ratio of the medians; equality: the
largest difference of the returned z (log10 units) and how many cases differ by > 1e-6, with
``μ_o(z_old) − μ_o(z_new)`` at the worst of those (a tie of μ_o when ≤ 1e-9).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

try:
    from bench.common import stats, write_result
except ModuleNotFoundError:  # run as a script: bench/ itself is on sys.path
    from common import stats, write_result  # type: ignore[no-redef]

ROOT = Path(__file__).resolve().parent.parent
BASELINE = "4eb10e6"


def _baseline_module(rev: str) -> Any:
    """The baseline revision's ``surrogate_mean`` module, imported under another name."""
    src = subprocess.run(["git", "show", f"{rev}:ctxcore/models/surrogate_mean.py"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "surrogate_mean_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("surrogate_mean_baseline", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", default=BASELINE)
    ap.add_argument("--thetas", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    from threadpoolctl import threadpool_limits

    from ctxcore.models.surrogate import Surrogate
    from ctxcore.models.surrogate_mean import MeanArgmax

    s = Surrogate.from_dict(json.loads((ROOT / "docs/results/surrogate.json").read_text()))
    sides = {"old": _baseline_module(args.baseline).MeanArgmax(s), "new": MeanArgmax(s)}
    rng = np.random.default_rng(args.seed)
    thetas = rng.uniform(-2.0, 2.0, (args.thetas, 2))
    near = np.clip(thetas + rng.uniform(-0.05, 0.05, thetas.shape), -2.0, 2.0)
    kinds = ("global", "warm_far", "warm_near")
    times: dict[str, dict[str, list[float]]] = {k: {"old": [], "new": []} for k in kinds}
    diffs: dict[str, list[float]] = {k: [] for k in kinds}
    worse: dict[str, list[float]] = {k: [] for k in kinds}
    mean = sides["new"].mean

    def one(kind: str, i: int, theta: np.ndarray, warm: np.ndarray | None) -> np.ndarray:
        order = ("old", "new") if i % 2 == 0 else ("new", "old")
        got = {}
        for side in order:
            t0 = time.perf_counter()
            got[side] = sides[side].solve(theta, warm=warm)
            times[kind][side].append(time.perf_counter() - t0)
        diffs[kind].append(float(np.max(np.abs(got["new"] - got["old"]))))
        if diffs[kind][-1] > 1e-6:
            mu = mean.value(s.variables.to_unit(np.array([got["old"], got["new"]])),
                            mean.weights(theta))
            worse[kind].append(float(mu[0] - mu[1]))
        return got["old"]

    with threadpool_limits(limits=1, user_api="blas"):
        for side in sides.values():  # warm-up, untimed
            side.solve(thetas[0])
        prev = None
        for i, theta in enumerate(thetas):
            z = one("global", i, theta, None)
            if prev is not None:
                one("warm_far", i, theta, prev)
            one("warm_near", i, near[i], z)
            prev = z

    figures: dict[str, Any] = {"surrogate_points": len(s.y), "baseline": args.baseline,
                               "thetas": args.thetas}
    for k in kinds:
        old, new = stats(times[k]["old"]), stats(times[k]["new"])
        figures[k] = {
            "old": old, "new": new,
            "median_ratio": old["median_ms"] / new["median_ms"],
            "p99_ratio": old["p99_ms"] / new["p99_ms"],
            "max_abs_z_diff": max(diffs[k]),
            "cases": len(diffs[k]),
            "cases_differing_1e-6": sum(d > 1e-6 for d in diffs[k]),
            "worst_mu_old_minus_new": max(worse[k], default=None),
        }
    cmd = f"python -m bench.bench_argmax --baseline {args.baseline} --thetas {args.thetas}"
    if args.seed:
        cmd += f" --seed {args.seed}"
    write_result("argmax", figures, cmd)


if __name__ == "__main__":
    sys.exit(main())
