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
import sqlite3
from datetime import datetime
from pathlib import Path
from typing import Any


def _t(stamp: str) -> float:
    return datetime.fromisoformat(stamp).timestamp()


def breakdown(directory: Path) -> dict[str, Any]:
    con = sqlite3.connect(f"file:{(directory / 'ctx.db').resolve()}?mode=ro", uri=True)
    try:
        start, end = (_t(x) for x in con.execute(
            "SELECT started_at, finished_at FROM studies").fetchone())
        evals = con.execute("SELECT id, seq, started_at, finished_at FROM evaluations "
                            "WHERE finished_at IS NOT NULL ORDER BY seq").fetchall()
        last = {e: _t(t) for e, t in con.execute(
            "SELECT evaluation_id, max(finished_at) FROM batches GROUP BY evaluation_id")}
        worker_s, batches = con.execute("SELECT sum(seconds), count(*) FROM batches").fetchone()
    finally:
        con.close()
    rows, previous = [], start
    for eid, seq, opened, closed in evals:
        opened, closed = _t(opened), _t(closed)
        rows.append({"seq": seq, "simulations_s": round(last[eid] - opened, 4),
                     "tell_s": round(closed - last[eid], 4), "ask_s": round(opened - previous, 4)})
        previous = closed
    total = {k: round(sum(r[k] for r in rows), 1) for k in ("simulations_s", "tell_s", "ask_s")}
    return {"wall_s": round(end - start, 1), **total, "evaluations": len(rows),
            "worker_seconds": round(worker_s or 0.0, 1), "batches": batches,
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
