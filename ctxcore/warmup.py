"""Pay a process's one-time costs of the model stack before its first study does.

The first study of a fresh process imports what the model code loads lazily (SciPy's
``stats`` for the Sobol points; torch's symbolic-shapes module, which pulls in SymPy and
mpmath, at the first kernel built; about 650 modules in all) and runs every torch, GPyTorch
and BoTorch path for the first time. The two imports alone take 0.34–0.44 s and 0.57–0.73 s
in a fresh interpreter that has the orchestrator's modules (5 runs). On the 36-evaluation
study of ``bench/bench_scaling.py`` driven in process, the first study of a process took a
median 1.0–2.1 s longer than the second (two runs of 6 processes); after :func:`warm_up`,
0.5 and −0.8 s (``bench/bench_warmup.py``). A long-running orchestrator calls it once at
start-up (1.2–2.6 s), so that its first study does not pay.

The warm-up drives a tiny study (:class:`ctxcore.driver.StudyDriver`, one context and one
variable, four evaluations told the objective's noiseless value), so it runs the code the
studies run: the Sobol points, GP_o's fit and UCB argmax, z*, GP_s's fit and a log-det outer
step. Every random choice of the driver is seeded and forks torch's generator, so nothing it
does changes what a later study asks (``tests/test_warmup.py``).
"""

from __future__ import annotations

import time

#: The tiny study: 1 initial context with 2 Sobol points and 1 UCB step, then a log-det
#: context with 1 step (4 evaluations).
WARMUP_SPEC = {
    "name": "ctx-warm-up",
    "objective": {"name": "synthetic.quadratic1d", "simulations": 1},
    "contexts": [{"name": "t", "low": 0.0, "high": 1.0}],
    "variables": [{"name": "z", "low": 0.0, "high": 1.0}],
    "outer": {"iterations": 2, "initial": 1},
    "inner": {"iterations": 1, "initial": 2},
    "seed": 0,
}


def warm_up() -> float:
    """Drive the tiny study to its end in this process; returns the seconds it took."""
    from ctxcore.driver import StudyDriver
    from ctxcore.objectives import get
    from ctxcore.spec import StudySpec

    t0 = time.perf_counter()
    spec = StudySpec.model_validate(WARMUP_SPEC)
    f = get(spec.objective.name).objective()
    driver = StudyDriver(spec)
    while (req := driver.ask()) is not None:
        driver.tell(req, float(f.noiseless([req.z], [req.theta])[0]))
    return time.perf_counter() - t0
