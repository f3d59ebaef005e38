"""How busy a study kept its workers, read from the store of ``ctx run SPEC --out DIR``.

    python bench/batch_occupancy.py DIR [DIR ...] [--out docs/results/NAME/occupancy.json]

From the stored batch times (``batches.started_at``: when the batch was dispatched,
``finished_at``: when its result was stored) over the study's wall time
(``studies.started_at`` to ``finished_at``): the seconds with no batch in flight (the
orchestrator's serial part that no run hides: fits, acquisitions, SQL), with exactly k
batches in flight for each k (queued or running: the local pool and Celery take up to two
a worker process), and the workers' seconds (the sum of ``batches.seconds``, each measured
by its worker). Meant for comparing a sequential and a parallel study of
the same spec on the same workers (docs/scaling.md, "The CAV paper-scale study with
parallel settings").
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.study_speedup import open_study_dir  # noqa: E402


def occupancy(directory: Path) -> dict[str, Any]:
    store, study = open_study_dir(directory)
    if study.started_at is None or study.finished_at is None:
        raise SystemExit(f"{directory}: the study has not finished (status {study.status})")
    t0, t1 = study.started_at, study.finished_at
    events: list[tuple[float, int]] = []
    worker_s = 0.0
    n_batches = 0
    for ev in store.all_evaluations(study.id):
        for b in store.batches(ev.id):
            if b.started_at is None or b.finished_at is None:
                continue
            n_batches += 1
            worker_s += b.seconds or 0.0
            events.append(((b.started_at - t0).total_seconds(), +1))
            events.append(((b.finished_at - t0).total_seconds(), -1))
    wall = (t1 - t0).total_seconds()
    events.sort()
    by_k: dict[int, float] = {}
    running, last = 0, 0.0
    for t, step in events + [(wall, 0)]:
        t = min(max(t, 0.0), wall)
        by_k[running] = by_k.get(running, 0.0) + (t - last)
        running, last = running + step, t
    return {"directory": str(directory), "status": study.status, "wall_s": round(wall, 1),
            "batches": n_batches, "worker_seconds": round(worker_s, 1),
            "seconds_with_k_batches_in_flight": {str(k): round(v, 1)
                                               for k, v in sorted(by_k.items())},
            "no_batch_in_flight_s": round(by_k.get(0, 0.0), 1),
            "no_batch_in_flight_share": round(by_k.get(0, 0.0) / wall, 3) if wall else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dirs", type=Path, nargs="+")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    rows = [occupancy(d) for d in args.dirs]
    for r in rows:
        print(f"{r['directory']}: wall {r['wall_s']} s, no batch in flight "
              f"{r['no_batch_in_flight_s']} s ({100 * r['no_batch_in_flight_share']:.0f} %), "
              f"workers' seconds "
              f"{r['worker_seconds']} in {r['batches']} batches; by batches in flight: "
              f"{r['seconds_with_k_batches_in_flight']}")
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
