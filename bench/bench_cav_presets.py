"""The CAV example from scratch: the paper's scalar-J preset against the constrained one.

Each (preset, study seed) is a whole study run with ``ctx run`` (embedded, resumable), at a
budget given on the command line, then its policy (adaptive #1, θ estimated online by IRL) is
evaluated with ``ctx evaluate`` on one list of randomized scenarios drawn from ``--scenario-seed``
(disjoint from the training seeds, which derive from the study seed), beside the fixed designs.
The unsafe rate gets a 95 % Wilson interval. Output: ``bench/results/cav_presets.json`` and the
study/evaluation directories under ``--out``.

Presets: ``paper`` = ``examples/paper.yaml`` (penalty in J, UCB β = 100, posterior-mean z*, ICM,
common seeds); ``constrained`` = ``examples/cav.yaml`` (travel time subject to the safe rate,
qLogNEI, best evaluated mean with P(feasible) >= 0.95, known noise, independent outputs and seeds).

Run::

    python bench/bench_cav_presets.py --outer 10 --inner 10 --simulations 10 --seeds 0 1 \\
        --scenarios 1000 --out runs/cav-presets
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.common import apply_sets, wilson, write_result  # noqa: E402

PRESETS = {"paper": ROOT / "examples" / "paper.yaml",
           "constrained": ROOT / "examples" / "cav.yaml"}
CTX = [sys.executable, "-m", "services.cli"]


def spec_file(preset: str, seed: int, args: argparse.Namespace, out: Path) -> Path:
    d = yaml.safe_load(PRESETS[preset].read_text())
    d["name"] = f"cav-{preset}-s{seed}"
    d["seed"] = seed
    d["objective"]["simulations"] = args.simulations
    d["objective"]["batch_size"] = max(1, args.simulations // 2)
    d["outer"].update(iterations=args.outer, initial=min(5, args.outer))
    d["inner"].update(iterations=args.inner, initial=5)
    if preset == "constrained" and args.constraint:
        d["objective"]["constraints"] = args.constraint
    if preset == "constrained" and args.delta is not None:
        d["inner"]["delta"] = args.delta
    if preset == "constrained":
        apply_sets(d, args.set)
    path = out / f"{preset}-s{seed}.yaml"
    path.write_text(yaml.safe_dump(d, sort_keys=False))
    return path


def run(cmd: list[str]) -> float:
    print("$", " ".join(cmd[2:] if cmd[:2] == CTX[:2] else cmd), flush=True)
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--outer", type=int, default=10)
    ap.add_argument("--inner", type=int, default=10)
    ap.add_argument("--simulations", type=int, default=10)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--scenarios", type=int, default=1000)
    ap.add_argument("--scenario-seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--presets", nargs="+", default=list(PRESETS), choices=list(PRESETS))
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "cav-presets")
    ap.add_argument("--result", default="cav_presets", help="bench/results/NAME.json")
    ap.add_argument("--constraint", action="append", default=None,
                    help="replace the constrained preset's constraints (repeatable), "
                         "e.g. 'min_distance >= 0.5'")
    ap.add_argument("--no-fixed", action="store_true",
                    help="evaluate the learned policy only (the fixed designs do not depend on "
                         "the study: evaluate them once per scenario list)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=YAML",
                    help="set a field of the constrained preset, e.g. "
                         "'objective.outcomes.min_distance={aggregate: quantile, level: 0.001}'")
    ap.add_argument("--controllers", default=None,
                    help="ctx evaluate's --controllers for every study (default: the learned "
                         "policy with the estimator and fed the true θ, plus the fixed designs "
                         "for the first study unless --no-fixed)")
    ap.add_argument("--delta", type=float, default=None,
                    help="replace the constrained preset's inner.delta")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for preset in args.presets:
        for seed in args.seeds:
            study = args.out / f"{preset}-s{seed}"
            spec = spec_file(preset, seed, args, args.out)
            secs = run([*CTX, "run", str(spec), "--out", str(study),
                        "--workers", str(args.workers)])
            ev = args.out / f"{preset}-s{seed}-eval"
            controllers = args.controllers or (
                "adaptive1,adaptive1_true" if rows or args.no_fixed
                else "adaptive1,adaptive1_true,fixed_safety,fixed_time")
            run([*CTX, "evaluate", "--policy", str(study / "policy.json"), "--runs",
                 str(args.scenarios), "--seed", str(args.scenario_seed), "--workers",
                 str(args.workers), "--out", str(ev), "--controllers", controllers,
                 "--no-figures"])
            table = json.loads((ev / "table.json").read_text())
            summary = json.loads((study / "summary.json").read_text())
            for c in table["controllers"]:
                unsafe = c["runs"] - c["safe"]
                lo, hi = wilson(unsafe, c["runs"])
                learned = c["controller"].startswith("adaptive1")
                rows.append({
                    "preset": preset if learned else "-",
                    "study_seed": seed if learned else None,
                    "controller": c["controller"], "runs": c["runs"], "safe": c["safe"],
                    "unsafe_rate": unsafe / c["runs"], "unsafe_wilson95": [lo, hi],
                    "travel_time": c["travel_time"], "mean_accel": c["mean_accel"],
                    "not_exited": c.get("not_exited"),
                    # the study's own duration (a resumed study's command takes seconds)
                    "study_seconds": (summary.get("seconds") or secs) if learned else None,
                    "study_evaluations": summary["progress"]["evaluations"],
                    "scenario_hash": table["scenario_hash"],
                    "objective_spec": yaml.safe_load(spec.read_text())["objective"],
                })
                print(f"{rows[-1]['preset']:>11} seed {seed} {c['controller']:>12}: "
                      f"safe {c['safe']}/{c['runs']} (unsafe 95 % ≤ {hi:.4f}), "
                      f"travel {c['travel_time']:.2f} s", flush=True)
    write_result(args.result, {"budget": vars(args) | {"out": str(args.out)}, "rows": rows},
                 "python bench/bench_cav_presets.py " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    os.environ.setdefault("CTX_TORCH_THREADS", "1")
    main()
