"""Counterfactual policy of a finished study: each context's z* replaced by its best *observed* z.

    python bench/best_observed_policy.py runs/paper-2w runs/paper-2w-best-observed.json

The study returned z*_j = argmax of the surrogate's posterior mean (``inner.returns:
posterior_mean``). This refits the study's solution model on the same contexts θ_j with z*_j :=
the evaluated z of the best mean value at θ_j (what ``inner.returns: best_observed`` returns)
and writes the policy artifact, for ``ctx evaluate --policy``. A real ``best_observed`` study
would differ after its first context (the outer loop's choice depends on the solution model's
hyperparameters), so this isolates the inner loop's return rule on fixed contexts.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.study_speedup import load_study_dir  # noqa: E402
from ctxcore.models.common import exact  # noqa: E402
from ctxcore.models.solution import SolutionModel  # noqa: E402
from ctxcore.spec import StudySpec  # noqa: E402


def best_observed_policy(directory: Path) -> tuple[dict, list[dict]]:
    study, rows = load_study_dir(directory)
    spec = StudySpec.model_validate(study.spec)
    sm = spec.solution_model
    model = SolutionModel(spec.context_box, spec.variable_box, kernel=sm.kernel,
                          dkl_steps=sm.dkl_steps, dkl_lr=sm.dkl_lr)
    table = []
    for j in range(spec.outer.iterations):
        best = spec.best(r for r in rows if r.outer == j)
        if best is None:
            continue
        model.add(np.asarray(best.theta, float), np.asarray(best.z, float))
        table.append({"outer": j, "theta": best.theta, "z": best.z, "value": best.value})
    with exact():
        model.fit(seed=spec.seed)
        artifact = model.export(version=study.policy_version or 0, study_id=study.id)
    return artifact, table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("study", type=Path, help="a finished ctx run --out DIR")
    ap.add_argument("out", type=Path, help="policy artifact to write (JSON)")
    args = ap.parse_args()
    artifact, table = best_observed_policy(args.study)
    args.out.write_text(json.dumps(artifact))
    for row in table:
        print(f"outer {row['outer']:2d}  θ {np.round(row['theta'], 2)}  z {np.round(row['z'], 2)}"
              f"  J {row['value']:.2f}")
    print(f"wrote {args.out} ({len(table)} contexts)")


if __name__ == "__main__":
    main()
