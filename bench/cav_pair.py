"""Two ``ctx evaluate`` runs of one scenario list, compared scenario by scenario.

Each argument is an evaluation's output directory (``runs.csv`` in it) or a ``runs.csv`` /
``runs.csv.gz`` of its own; both must hold the same scenarios (same seeds, same order) of one
controller. Prints each side's unsafe runs, mean travel time and runs not exited, then B - A:
the mean difference, on how many scenarios B is faster and slower, and the paired Wilcoxon
p-value. ``--by-theta2`` adds the table by bin of the second context (the HDV's
``log10_w22``): mean travel time, unsafe runs and the share of runs closer than ``--margin``.
``--keep FILE`` writes a side's columns that these figures need (gzip CSV) for committing.

    python bench/cav_pair.py runs/own-val runs/served-val --by-theta2
"""

from __future__ import annotations

import argparse
import csv
import gzip
import os
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from bench.common import paired_wilcoxon  # noqa: E402

#: the columns of runs.csv these comparisons read (what ``--keep`` writes)
COLUMNS = ("index", "seed", "theta1", "theta2", "travel_time", "min_distance", "safe",
           "exited")
#: those of them that are counts or flags, written back as integers
INT_COLUMNS = ("index", "seed", "safe", "exited")


def load(path: str) -> dict[str, np.ndarray]:
    p = Path(path)
    if p.is_dir():
        p = p / "runs.csv"
    opener = gzip.open if p.suffix == ".gz" else open
    with opener(p, "rt", newline="") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        raise SystemExit(f"{p}: no runs")
    if len({r.get("controller", "") for r in rows}) > 1:
        raise SystemExit(f"{p}: runs of several controllers; evaluate one (--controllers)")
    return {k: np.array([float(r[k]) for r in rows]) for k in COLUMNS}


def side(name: str, r: dict[str, np.ndarray]) -> str:
    return (f"{name}: {int((1 - r['safe']).sum())} unsafe of {len(r['safe'])}, "
            f"{r['travel_time'].mean():.2f} s, {int((1 - r['exited']).sum())} not exited")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", help="evaluation A (directory or runs.csv[.gz])")
    ap.add_argument("b", help="evaluation B, same scenario list")
    ap.add_argument("--by-theta2", action="store_true", help="table by bin of θ2 (--edges)")
    ap.add_argument("--edges", type=float, nargs="+", default=[-2, -1, 0, 1, 2],
                    help="bin edges of θ2 (default: the quarters of the CAV context box)")
    ap.add_argument("--margin", type=float, default=0.8, help="closest-approach margin, m")
    ap.add_argument("--keep", nargs=2, metavar=("FILE_A", "FILE_B"),
                    help="write each side's needed columns to these .csv.gz files")
    args = ap.parse_args()
    a, b = load(args.a), load(args.b)
    if len(a["seed"]) != len(b["seed"]) or not (a["seed"] == b["seed"]).all():
        raise SystemExit("the two evaluations are not of the same scenario list")
    print(side("A", a))
    print(side("B", b))
    d = b["travel_time"] - a["travel_time"]
    p = paired_wilcoxon(b["travel_time"], a["travel_time"])
    print(f"B - A: mean {d.mean():+.3f} s, median {np.median(d):+.3f} s; B faster in "
          f"{int((d < 0).sum())}, slower in {int((d > 0).sum())} of {len(d)} scenarios; "
          "paired Wilcoxon p = " + ("— (every scenario ties)" if p is None else f"{p:.2g}"))
    if args.by_theta2:
        print(f"\n| θ2 | scenarios | A s | A unsafe | A % < {args.margin:g} m | B s | B unsafe "
              f"| B % < {args.margin:g} m | B - A s | share of the mean's difference s |")
        print("| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
        edges = args.edges
        for k, (lo, hi) in enumerate(zip(edges[:-1], edges[1:], strict=True)):
            last = k == len(edges) - 2
            m = (a["theta2"] >= lo) & ((a["theta2"] <= hi) if last else (a["theta2"] < hi))
            cells = []
            for r in (a, b):
                cells += [f"{r['travel_time'][m].mean():.2f}", f"{int((1 - r['safe'][m]).sum())}",
                          f"{100 * (r['min_distance'][m] < args.margin).mean():.1f}"]
            dm = d[m].mean()
            print(f"| [{lo:g}, {hi:g}{']' if last else ')'} | {int(m.sum())} | " + " | ".join(cells)
                  + f" | {dm:+.2f} | {dm * m.sum() / len(d):+.2f} |")
    if args.keep:
        for r, out in zip((a, b), args.keep, strict=True):
            with gzip.open(out, "wt", newline="") as f:
                w = csv.writer(f)
                w.writerow(COLUMNS)
                for i in range(len(r["seed"])):
                    w.writerow([int(r[k][i]) if k in INT_COLUMNS else float(r[k][i])
                                for k in COLUMNS])


if __name__ == "__main__":
    main()
