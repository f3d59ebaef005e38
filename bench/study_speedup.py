"""Worker speed-up of one study run twice (``ctx run SPEC --workers N``), read from the stores.

    python bench/study_speedup.py runs/paper-2w runs/paper-1w [--out docs/results/speedup.json]

The two directories hold ``ctx.db`` of the same spec run with more and with fewer workers; the
slower one may be a prefix (a run paused with Ctrl-C). Over the evaluations both stores hold,
it reports the wall time from the study's start to the end of the last common evaluation, the
ratio and speed-up, whether every common evaluation has the same value (the study is
deterministic whatever the worker count), and the serial part (the orchestrator's time between
two evaluations: refit, acquisition). ``estimate_full_seconds_slow`` extrapolates the slower
run to the whole study: the faster run's serial time plus its evaluation time scaled by the
prefix's ratio of evaluation times (an estimate, labelled as one).
"""

from __future__ import annotations

import argparse
import json
import statistics
from itertools import pairwise
from pathlib import Path
from typing import Any

from services.api.db import Database
from services.api.store import Store


def open_study_dir(directory: Path) -> tuple[Store, Any]:
    """The store of a `ctx run` directory and its one study."""
    store = Store(Database(f"sqlite:///{(directory / 'ctx.db').resolve()}"))
    studies, count = store.list_studies(10, 0)
    if count != 1:
        raise SystemExit(f"{directory}/ctx.db holds {count} studies; expected the one of ctx run")
    return store, studies[0]


def done_evaluations(store: Store, study: Any) -> list[Any]:
    """A study's finished evaluations in request order."""
    return [r for r in store.all_evaluations(study.id) if r.status == "done"]


def load_study_dir(directory: Path) -> tuple[Any, list[Any]]:
    """The one study of a `ctx run` directory and its finished evaluations in request order."""
    store, study = open_study_dir(directory)
    return study, done_evaluations(store, study)


def _gaps(rows: list[Any]) -> list[float]:
    return [(b.started_at - a.finished_at).total_seconds() for a, b in pairwise(rows)]


def compare(fast_dir: Path, slow_dir: Path) -> dict[str, Any]:
    (fs, fast), (ss, slow) = load_study_dir(fast_dir), load_study_dir(slow_dir)
    if fs.spec != ss.spec:
        raise SystemExit("the two stores hold different specs")
    k = min(len(fast), len(slow))
    if k < 2:
        raise SystemExit("fewer than two evaluations in common")
    t_fast = (fast[k - 1].finished_at - fs.started_at).total_seconds()
    t_slow = (slow[k - 1].finished_at - ss.started_at).total_seconds()
    same = sum(1 for a, b in zip(fast[:k], slow[:k], strict=True) if a.value == b.value)
    eval_ratio = sum(r.seconds for r in slow[:k]) / sum(r.seconds for r in fast[:k])
    serial_fast = sum(_gaps(fast))
    out: dict[str, Any] = {
        "fast": str(fast_dir), "slow": str(slow_dir),
        "evaluations_fast": len(fast), "evaluations_slow": len(slow), "common_evaluations": k,
        "common_outer_iterations": slow[k - 1].outer + 1,
        "seconds_fast": t_fast, "seconds_slow": t_slow,
        "ratio": t_fast / t_slow, "speedup": t_slow / t_fast,
        "identical_values": same,
        "evaluation_seconds_median_fast": statistics.median(r.seconds for r in fast[:k]),
        "evaluation_seconds_median_slow": statistics.median(r.seconds for r in slow[:k]),
        "between_evaluations_median_fast": statistics.median(_gaps(fast[:k])),
        "between_evaluations_median_slow": statistics.median(_gaps(slow[:k])),
        "study_seconds_fast": (fs.finished_at - fs.started_at).total_seconds()
        if fs.finished_at else None,
        "serial_seconds_fast": serial_fast,
    }
    if fs.finished_at and len(slow) < len(fast):
        out["estimate_full_seconds_slow"] = serial_fast + eval_ratio * sum(r.seconds for r in fast)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("fast", type=Path, help="ctx run --out DIR with more workers")
    ap.add_argument("slow", type=Path, help="the same spec with fewer workers (may be paused)")
    ap.add_argument("--out", type=Path, help="write the figures as JSON here too")
    args = ap.parse_args()
    result = compare(args.fast, args.slow)
    text = json.dumps(result, indent=2)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
