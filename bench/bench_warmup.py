"""What a fresh orchestrator process's first study pays, with and without the start-up warm-up.

Each round starts two fresh interpreters, one after the other: ``cold`` imports what the
orchestrator imports (``services.api.main``) and drives the 36-evaluation study of
``bench/bench_scaling.py`` in process twice (zero latency, tells oldest first, the objective's
noiseless value plus noise); ``warm`` calls :func:`ctxcore.warmup.warm_up` first. The figure
is the first study's wall time minus the second's, within each process, so that the host's speed,
which drifts from minute to minute here, mostly cancels. Both studies ask the same points
(checked: a digest of every z).

    python bench/bench_warmup.py --rounds 6      # -> bench/results/warmup.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import ROOT, write_result  # noqa: E402

CHILD = """
import hashlib, json, sys, time
from collections import deque
import numpy as np
import torch
torch.set_default_dtype(torch.float64)  # as start_runtime does
import services.api.main  # noqa: F401  (the orchestrator's imports)
from bench.bench_scaling import spec
from ctxcore.driver import StudyDriver
from ctxcore.objectives import get
from ctxcore.spec import StudySpec

out = {}
if sys.argv[1] == "warm":
    from ctxcore.warmup import warm_up
    out["warm_up_s"] = warm_up()
sp = StudySpec.model_validate(spec("p8q2async", 0.0))
f = get(sp.objective.name).objective()

def study():
    d, q, rng, zs = StudyDriver(sp), deque(), np.random.default_rng(0), []
    while not d.done:
        for r in d.ask_batch():
            if all((r.outer, r.inner) != (x.outer, x.inner) for x in q):
                q.append(r)
        r = q.popleft()
        d.tell(r, float(f.noiseless([r.z], [r.theta])[0] + 0.05 * rng.standard_normal()))
        zs.append(r.z)
    return hashlib.sha256(repr(zs).encode()).hexdigest()[:12]

for name in ("first", "second"):
    t = time.perf_counter()
    out[name + "_digest"] = study()
    out[name + "_s"] = time.perf_counter() - t
print(json.dumps(out))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args()
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    rows: dict[str, list[dict[str, float]]] = {"cold": [], "warm": []}
    for r in range(args.rounds):
        for mode in ("cold", "warm"):
            out = subprocess.run([sys.executable, "-c", CHILD, mode], capture_output=True,
                                 text=True, env=env, cwd=ROOT, check=True)
            rec = json.loads(out.stdout.strip().splitlines()[-1])
            assert rec["first_digest"] == rec["second_digest"]
            rows[mode].append(rec)
            print(f"round {r + 1}/{args.rounds} {mode}: first {rec['first_s']:.2f} s, "
                  f"second {rec['second_s']:.2f} s", flush=True)
    digests = {rec["first_digest"] for recs in rows.values() for rec in recs}
    figures = {mode: {"first_minus_second_s": [round(x["first_s"] - x["second_s"], 2)
                                               for x in recs],
                      "median_first_minus_second_s": round(statistics.median(
                          x["first_s"] - x["second_s"] for x in recs), 2),
                      "median_second_s": round(statistics.median(x["second_s"] for x in recs),
                                               2),
                      **({"median_warm_up_s": round(statistics.median(
                          x["warm_up_s"] for x in recs), 2)} if mode == "warm" else {})}
               for mode, recs in rows.items()}
    figures["same_points_in_every_study"] = len(digests) == 1
    write_result("warmup", figures, command=f"python bench/bench_warmup.py --rounds "
                                            f"{args.rounds}")


if __name__ == "__main__":
    main()
