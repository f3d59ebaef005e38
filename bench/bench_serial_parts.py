"""Where the serial part of the scaling bench's study goes, without a profiler.

The study of ``bench/bench_scaling.py`` (36 evaluations of ``synthetic.latency``) at zero
latency, in process: everything left is the driver's model work, the part no worker count can
shorten. Each model operation is wrapped with a wall-clock timer (cProfile inflates GPyTorch's
Python-heavy calls 2-3x, so its figures overstate the acquisitions), and the study is run
``--repeats`` times per acquisition setting, the settings alternating run by run. A setting
``R,N`` runs every UCB argmax with ``R`` L-BFGS-B restarts from the best ``R`` of ``N`` raw
samples (the driver's are 8 of 256) to show how much of an acquisition's cost is its
multi-start; it is a measurement only, not a spec option.

Run (one line of progress per study)::

    python bench/bench_serial_parts.py --setting p8q2async --acq 8,256 2,64 --repeats 3
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from collections import defaultdict
from typing import Any

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.bench_scaling import SETTINGS, spec  # noqa: E402
from bench.common import write_result  # noqa: E402

#: (class path, method, label) of every timed operation
TIMED = [("surrogate.Surrogate", "ucb_argmax", "UCB argmax (GP_o)"),
         ("surrogate.Surrogate", "fit", "GP_o fit"),
         ("solution.SolutionModel", "fit", "GP_s fit"),
         ("solution.SolutionModel", "next_context", "next context (GP_s)"),
         ("driver.StudyDriver", "_solve_inner", "z* of a finished context"),
         ("driver.StudyDriver", "_publish", "policy published")]


def _install_timers(times: dict[str, list[float]]) -> None:
    from ctxcore import driver
    from ctxcore.models import solution, surrogate

    modules = {"surrogate": surrogate, "solution": solution, "driver": driver}
    for path, name, label in TIMED:
        mod, cls_name = path.split(".")
        cls = getattr(modules[mod], cls_name)
        f = getattr(cls, name)

        @functools.wraps(f)
        def timed(*a: Any, _f: Any = f, _label: str = label, **k: Any) -> Any:
            t0 = time.perf_counter()
            try:
                return _f(*a, **k)
            finally:
                times[_label].append(time.perf_counter() - t0)
        setattr(cls, name, timed)


def _set_acquisition(original: Any, restarts: int, raw: int) -> None:
    """Every acquisition through ``original`` (the driver's ``_argmax_at``) with these
    multi-start settings instead of the ones it is given."""
    from ctxcore.models import surrogate

    def argmax_at(self: Any, acq: Any, theta: Any, seed: int, opts: Any) -> Any:
        return original(self, acq, theta, seed,
                        surrogate.AcqOptions(num_restarts=restarts, raw_samples=raw))
    surrogate.Surrogate._argmax_at = argmax_at  # type: ignore[method-assign]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--setting", default="p8q2async", choices=list(SETTINGS))
    ap.add_argument("--acq", nargs="+", default=["8,256", "2,64"], metavar="R,N")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()

    from ctxcore.models.surrogate import Surrogate
    from ctxcore.spec import StudySpec
    from ctxcore.study import run_study

    original_argmax_at = Surrogate._argmax_at

    times: dict[str, list[float]] = defaultdict(list)
    _install_timers(times)
    # warm-up: imports, first fits and acquisitions, outside the figures
    run_study(StudySpec.model_validate(spec(args.setting, 0.0) | {
        "outer": {"iterations": 2, "initial": 2}, "parallel": {"contexts": 1, "inner_batch": 1}}))
    runs: dict[str, list[dict[str, Any]]] = {a: [] for a in args.acq}
    for rep in range(args.repeats):
        for acq in args.acq:
            restarts, raw = (int(x) for x in acq.split(","))
            _set_acquisition(original_argmax_at, restarts, raw)
            times.clear()
            t0 = time.perf_counter()
            res = run_study(StudySpec.model_validate(spec(args.setting, 0.0)))
            wall = time.perf_counter() - t0
            parts = {k: {"calls": len(v), "seconds": round(sum(v), 3)} for k, v in times.items()}
            runs[acq].append({"wall_s": round(wall, 3), "parts": parts,
                              "sum_of_values": sum(e.value for e in res.evaluations)})
            print(f"[{rep + 1}/{args.repeats}] acquisition {acq}: {wall:.2f} s, UCB argmax "
                  f"{parts['UCB argmax (GP_o)']['seconds']:.2f} s, GP_s fits "
                  f"{parts['GP_s fit']['seconds']:.2f} s", flush=True)
    summary = {}
    for acq, rs in runs.items():
        labels = sorted({k for r in rs for k in r["parts"]})
        summary[acq] = {
            "wall_s_median": round(statistics.median(r["wall_s"] for r in rs), 2),
            "parts_median_s": {k: round(statistics.median(r["parts"].get(k, {"seconds": 0})
                                                           ["seconds"] for r in rs), 2)
                               for k in labels},
            "calls": {k: v["calls"] for k, v in rs[0]["parts"].items()},
        }
    write_result("serial_parts", {"setting": args.setting, "summary": summary, "runs": runs},
                 command="python bench/bench_serial_parts.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
