"""The policy of a stored study, with and without ``solution_model.pseudo_contexts``.

``solution_model.pseudo_contexts`` changes the served policy and nothing else: the study asks
bit for bit the same points (``tests/test_pseudo_contexts.py``). So the policy a study with the
option serves is the policy of the same study's stored state restored under the spec with the
option, and a stored CAV study (hours of simulation) gives both policies, paired by
construction, without being run again. Each policy is written as ``policy_p{N}.json``; evaluate
them with ``ctx evaluate --policy ...``.

Run (the seed-1 ``cav.yaml`` study of docs/results/cav905-p4q2, stopped at 746 evaluations)::

    mkdir -p runs/cavpseudo && gunzip -c docs/results/cav905-p4q2/s1-store.db.gz \\
        > runs/cavpseudo/ctx.db
    python bench/cav_pseudo_restore.py --db runs/cavpseudo/ctx.db \\
        --spec docs/results/cav905-p4q2/spec-s1.yaml --out runs/cavpseudo --pseudo 0 128
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    import yaml

    from bench.common import the_study_id
    from ctxcore import StudySpec
    from ctxcore.driver import StudyDriver
    from services.api.db import Database
    from services.api.store import Store

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", required=True, help="the study's SQLite store (ctx run --out DIR)")
    ap.add_argument("--spec", required=True, help="the study's spec (YAML)")
    ap.add_argument("--out", required=True, help="directory of the policy_p{N}.json files")
    ap.add_argument("--pseudo", type=int, nargs="+", default=[0, 128],
                    help="values of solution_model.pseudo_contexts (0: the study's own policy)")
    ap.add_argument("--pseudo-delta", type=float, nargs="+", default=[],
                    help="values of solution_model.pseudo_delta, each with every --pseudo > 0, "
                         "files policy_p{N}_d{DELTA}.json (default: the spec's own, files "
                         "policy_p{N}.json)")
    args = ap.parse_args()
    db = Database(f"sqlite:///{Path(args.db).resolve()}")
    try:
        study_id = the_study_id(db, args.db)
        obs, checkpoint = Store(db).told_observations(study_id)
    finally:
        db.dispose()
    if checkpoint is None:
        sys.exit(f"{args.db} has no checkpoint: restore needs one (another CPU's replay differs)")
    spec = StudySpec.model_validate(yaml.safe_load(Path(args.spec).read_text()))
    print(f"study {study_id}: {len(obs)} told evaluations, {len(checkpoint['solutions'])} "
          "contexts finished", flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    own = spec.solution_model.pseudo_delta
    runs = [(m, pd) for m in args.pseudo for pd in (args.pseudo_delta if m else []) or [None]]
    for m, pd in runs:
        sm = spec.solution_model.model_copy(update={
            "pseudo_contexts": m, "pseudo_delta": (own if pd is None else pd) if m else None})
        name = f"policy_p{m}.json" if pd is None else f"policy_p{m}_d{pd:g}.json"
        t0 = time.perf_counter()
        driver = StudyDriver.restore(spec.model_copy(update={"solution_model": sm}), obs,
                                     checkpoint)
        assert driver.policy is not None
        text = driver.policy.to_json()
        (out / name).write_text(text)
        print(f"pseudo_contexts {m}, pseudo_delta {sm.pseudo_delta}: policy version "
              f"{driver.policy.version} restored in {time.perf_counter() - t0:.1f} s, sha256 "
              f"{hashlib.sha256(text.encode()).hexdigest()[:12]} -> {out}/{name}",
              flush=True)


if __name__ == "__main__":
    main()
