"""The model work of a study without its simulations: where the orchestrator's time goes.

The driver of ``SPEC`` asks and is told values drawn from a stored surrogate's posterior mean
(``--values``, by default the final ``GP_o`` of the paper-scale study, so the landscape is the
CAV example's) plus Gaussian noise of sd ``--noise``. Every ask and tell is timed, and the whole
run profiled with cProfile: the figures are the seconds of the asks, of the tells, of the
marginal-likelihood fits inside them, and how many fits and likelihood evaluations there were.
Nothing is simulated, so on an idle core the figures measure the serial part alone.

Run (plain-text progress every 50 evaluations)::

    python bench/bench_model_work.py --limit 494                   # examples/paper.yaml
    python bench/bench_model_work.py --limit 494 --set surrogate.refit_every=3
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import ROOT, apply_sets, write_result  # noqa: E402
from ctxcore.driver import StudyDriver  # noqa: E402
from ctxcore.models.surrogate import Surrogate  # noqa: E402
from ctxcore.spec import StudySpec  # noqa: E402


def cumulative(stats: pstats.Stats, suffix: str) -> tuple[int, float]:
    """Calls and cumulative seconds of the profiled function whose ``file:line(name)`` ends
    with ``suffix``."""
    for (file, line, name), (_, ncalls, _, cum, _) in stats.stats.items():  # type: ignore[attr-defined]
        if f"{file}:{line}({name})".endswith(suffix):
            return ncalls, cum
    return 0, 0.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "examples" / "paper.yaml"))
    ap.add_argument("--values", default=str(ROOT / "docs" / "results" / "issue12-study" /
                                            "surrogate.json"),
                    help="surrogate.json whose posterior mean gives the told values")
    ap.add_argument("--noise", type=float, default=0.5, help="sd of the noise on each value")
    ap.add_argument("--limit", type=int, default=None, help="stop after this many evaluations")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=YAML")
    ap.add_argument("--name", default="model_work", help="bench/results/NAME.json")
    args = ap.parse_args()

    spec = StudySpec.model_validate(apply_sets(StudySpec.from_yaml(args.spec).model_dump(),
                                                args.set))
    ref = Surrogate.from_dict(json.loads(Path(args.values).read_text()))
    rng = np.random.default_rng(0)
    driver = StudyDriver(spec)
    prof = cProfile.Profile()
    asks, tells = [], []
    while not driver.done and (args.limit is None or len(asks) < args.limit):
        t0 = time.perf_counter()
        prof.enable()
        req = driver.ask()
        prof.disable()
        t1 = time.perf_counter()
        assert req is not None
        mean, _ = ref.predict(np.array([req.z]), np.array(req.theta))
        # the stored surrogate holds sign·J; the driver is told J in the user's sense
        value = float(spec.sign * mean[0] + args.noise * rng.standard_normal())
        t2 = time.perf_counter()
        prof.enable()
        driver.tell(req, value)
        prof.disable()
        asks.append(t1 - t0)
        tells.append(time.perf_counter() - t2)
        if len(asks) % 50 == 0:
            print(f"{len(asks)} evaluations: asks {sum(asks):.1f} s, tells {sum(tells):.1f} s",
                  flush=True)
    stats = pstats.Stats(prof)
    fits, fit_s = cumulative(stats, "botorch/fit.py:76(fit_gpytorch_mll)")
    closures, closure_s = cumulative(stats, "botorch/optim/closures/core.py:42(__call__)")
    figures = {
        "spec": os.path.relpath(args.spec, ROOT), "overrides": args.set,
        "evaluations": len(asks), "asks_s": sum(asks), "tells_s": sum(tells),
        "model_work_s": sum(asks) + sum(tells),
        "fits": fits, "fit_s": fit_s, "likelihood_evaluations": closures,
        "likelihood_evaluation_ms": 1e3 * closure_s / closures if closures else None,
        "median_ask_s": float(np.median(asks)), "median_tell_s": float(np.median(tells)),
    }
    command = "python bench/bench_model_work.py " + " ".join(sys.argv[1:])
    write_result(args.name, figures, command)


if __name__ == "__main__":
    main()
