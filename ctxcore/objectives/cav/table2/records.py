"""A run's record: its flat form for the executors, ``runs.jsonl`` (append, read, torn last
line) and ``runs.csv``."""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

RUNS_FILE = "runs.jsonl"
_CSV_HEAD = ("controller", "index", "seed", "p1", "v1", "p2", "v2")
_CSV_TAIL = ("value", "travel_time", "accel_integral", "mean_abs_accel", "min_distance",
             "g_coll", "safe", "exited", "fallbacks", "steps", "argmax_solves", "argmax_full",
             "seconds")


def csv_fields(theta_dim: int = 2) -> tuple[str, ...]:
    """Per-run fields written to the CSV (the histograms stay in the JSONL): ``theta1`` to
    ``theta{theta_dim}`` after the initial state of the CAV and the HDV."""
    return (*_CSV_HEAD, *(f"theta{k + 1}" for k in range(theta_dim)), *_CSV_TAIL)


#: The CSV fields of the paper's 2-D θ.
CSV_FIELDS = csv_fields(2)


def flatten_record(rec: dict[str, Any]) -> dict[str, float]:
    """A record as the flat ``{str: float}`` an executor carries (``value`` first)."""
    out: dict[str, float] = {"value": float(rec["value"])}
    for k, v in rec.items():
        if k == "hist":
            for name, h in v.items():
                for b, c in h.items():
                    out[f"h.{name}.{b}"] = float(c)
        elif k != "controller":
            out[k] = float(v)
    return out


_INT_FIELDS = ("index", "seed", "steps", "argmax_solves", "argmax_full")


def unflatten_record(flat: Mapping[str, float], controller: str) -> dict[str, Any]:
    """The record of :func:`flatten_record` back, for a run of ``controller``."""
    rec: dict[str, Any] = {"controller": controller}
    hist: dict[str, dict[int, int]] = {}
    for k, v in flat.items():
        if k.startswith("h."):
            _, name, b = k.split(".", 2)
            hist.setdefault(name, {})[int(b)] = int(v)
        else:
            rec[k] = int(v) if k in _INT_FIELDS else float(v)
    rec["hist"] = hist
    return rec


def read_runs(path: Path) -> dict[tuple[str, int], dict[str, Any]]:
    """Stored records by ``(controller, index)``; a torn (unparsable) line is ignored."""
    out: dict[tuple[str, int], dict[str, Any]] = {}
    if not path.exists():
        return out
    with path.open() as fh:
        for line in fh:
            line = line.strip()
            if not line:
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            rec["hist"] = {n: {int(b): int(c) for b, c in h.items()}
                           for n, h in rec.get("hist", {}).items()}
            out[(rec["controller"], int(rec["index"]))] = rec
    return out


def drop_torn_line(path: Path) -> None:
    """Drop a torn (unterminated) last line of ``path``, so that the next append starts a
    fresh line."""
    if path.exists():
        lines = path.read_text().splitlines(keepends=True)
        if lines and not lines[-1].endswith("\n"):
            path.write_text("".join(lines[:-1]))


def append_run(fh: Any, rec: dict[str, Any]) -> None:
    """Append one record to an open ``runs.jsonl`` as one line, flushed and synced."""
    fh.write(json.dumps(rec, separators=(",", ":")) + "\n")
    fh.flush()
    os.fsync(fh.fileno())


def write_csv(path: Path, records: Iterable[dict[str, Any]]) -> None:
    """The per-run CSV (no histograms), rows in the order given (controller then index); the
    θ columns follow the records' ``theta1..thetaK`` (two when there is none)."""
    rows = list(records)
    dim = sum(1 for k in rows[0] if k.startswith("theta") and k[5:].isdigit()) if rows else 2
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(csv_fields(dim)), extrasaction="ignore")
        w.writeheader()
        for rec in rows:
            w.writerow(rec)
