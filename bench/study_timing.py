"""Where a sequential study's wall time went, read from the store of ``ctx run SPEC --out DIR``.

    python bench/study_timing.py DIR [--out docs/results/NAME/timing.json]

Per evaluation, from the stored times (``evaluations.started_at/finished_at``,
``batches.finished_at``): *simulations* = from the evaluation's opening to its last batch
stored; *tell* = from there to the evaluation's end (the driver's refit of GP_o, or with
``surrogate.refit_lag: 1`` the wait for the refit running since the ask, plus the SQL write);
*ask* = from the previous evaluation's end to this one's opening (the acquisition). Prints a
Markdown table by hundreds of evaluations and the totals; ``--out`` writes them with every
evaluation's row. Meant for studies with one request at a time (with parallel settings the
evaluations overlap and the three parts do not add up to the wall time).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.study_speedup import done_evaluations, open_study_dir  # noqa: E402


def breakdown(directory: Path) -> dict[str, Any]:
    store, study = open_study_dir(directory)
    rows, previous = [], study.started_at
    worker_s, batches = 0.0, 0
    for e in done_evaluations(store, study):
        done = store.batches(e.id)
        last = max(b.finished_at for b in done if b.finished_at is not None)
        worker_s += sum(b.seconds or 0.0 for b in done)
        batches += len(done)
        rows.append({"seq": e.seq,
                     "simulations_s": round((last - e.started_at).total_seconds(), 4),
                     "tell_s": round((e.finished_at - last).total_seconds(), 4),
                     "ask_s": round((e.started_at - previous).total_seconds(), 4)})
        previous = e.finished_at
    total = {k: round(sum(r[k] for r in rows), 1) for k in ("simulations_s", "tell_s", "ask_s")}
    end = study.finished_at or previous
    return {"wall_s": round((end - study.started_at).total_seconds(), 1), **total,
            "evaluations": len(rows), "worker_seconds": round(worker_s, 1), "batches": batches,
            "per_evaluation": rows}


def table(result: dict[str, Any]) -> str:
    rows = result["per_evaluation"]
    lines = ["| evaluations | simulations | tells | asks | wall |",
             "| --- | ---: | ---: | ---: | ---: |"]

    def line(name: str, part: list[dict[str, Any]]) -> None:
        s, t, a = (sum(r[k] for r in part) for k in ("simulations_s", "tell_s", "ask_s"))
        lines.append(f"| {name} | {s:.1f} s | {t:.1f} s | {a:.1f} s | {s + t + a:.0f} s |")

    for lo in range(0, len(rows), 100):
        hi = len(rows) if lo + 200 > len(rows) else lo + 100  # the last block takes the rest
        line(f"{lo}–{hi - 1}", rows[lo:hi])
        if hi == len(rows):
            break
    line("**whole study**", rows)
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("directory", type=Path)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    result = breakdown(args.directory)
    print(table(result))
    print(f"wall {result['wall_s']} s, worker seconds {result['worker_seconds']} over "
          f"{result['batches']} batches")
    if args.out:
        args.out.write_text(json.dumps(result, indent=1) + "\n")
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
