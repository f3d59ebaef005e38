"""The policies a stored study published at given versions, as ``policy.json`` files.

A study publishes a policy version as its outer iterations end (version j: after its j-th
solution; with parallel contexts the inner loops that end in the same batch are published as
one version, the highest: the others are never served), and its store keeps each one as it was
served. So one study from scratch at a larger budget also gives the policies of the smaller
budgets along the same path: version 28 of an outer-50 study is the policy it served after 28
contexts, on the same contexts, evaluations and fits as far as there, which no second study
from scratch on another CPU would be (another CPU's rounding sends a study down another path
from its first acquisition on). Each version is written as ``policy_v{N}.json`` (the artifact
as ``ctx run`` writes ``policy.json``), and the tool prints how many evaluations the study had
told when it published it (with parallel contexts, more than ``N`` contexts' worth: the
contexts in flight were told some).

Run (the outer-50 studies of docs/results/time-levers/budget-1505/)::

    python bench/cav_policy_versions.py --db runs/b50/ctx.db --versions 28 50 --out runs/b50
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from services.api.db import Database

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def main() -> None:
    import sqlalchemy as sa

    from bench.common import the_study_id
    from services.api.db import Database
    from services.api.store import Store

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--db", required=True, help="the study's SQLite store (ctx run --out DIR)")
    ap.add_argument("--versions", type=int, nargs="+", required=True,
                    help="policy versions to write (version j: after the j-th solution)")
    ap.add_argument("--out", required=True, help="directory of the policy_v{N}.json files")
    args = ap.parse_args()
    db = Database(f"sqlite:///{Path(args.db).resolve()}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    try:
        study_id = the_study_id(db, args.db)
        store = Store(db)
        for v in args.versions:
            row = store.policy(study_id, v)
            if row is None:
                kept = _kept_versions(db, study_id) or "none"
                sys.exit(f"{args.db} has no policy version {v} (kept: {kept}); a store "
                         "reduced for committing keeps only some")
            with db.engine.connect() as conn:
                told = conn.execute(sa.text(
                    "select count(*) from evaluations where study_id = :s and status in "
                    "('done', 'failed') and finished_at <= :t"),
                    {"s": study_id, "t": row.created_at}).scalar_one()
            text = json.dumps(row.artifact)
            path = out / f"policy_v{v}.json"
            path.write_text(text)
            print(f"{path}: version {v}, {told} evaluations told, "
                  f"{len(row.artifact['solutions']['contexts'])} solutions, "
                  f"sha256 {hashlib.sha256(text.encode()).hexdigest()[:12]}")
    finally:
        db.dispose()


def _kept_versions(db: Database, study_id: str) -> str:
    import sqlalchemy as sa

    with db.engine.connect() as conn:
        got = conn.execute(sa.text("select version from policies where study_id = :s "
                                   "order by version"), {"s": study_id}).scalars().all()
    return ", ".join(map(str, got))


if __name__ == "__main__":
    main()
