"""Table II from the stored runs: the table (``table.json``), the timings (``timing.json``),
``table.md`` beside the paper's figures, and ``runs.csv``."""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ctxcore.objectives.cav.table2.controllers import Controller
from ctxcore.objectives.cav.table2.records import write_csv
from ctxcore.objectives.cav.table2.timing import TIMERS, histogram_quantiles

#: Table II of the paper (10,000 runs), by controller name.
PAPER_TABLE: dict[str, dict[str, float]] = {
    "adaptive1": {"safe": 9997, "travel_time": 11.6, "mean_accel": 0.130},
    "adaptive2": {"safe": 9970, "travel_time": 12.9, "mean_accel": 0.127},
    "fixed_safety": {"safe": 10000, "travel_time": 15.8, "mean_accel": 0.119},
    "fixed_time": {"safe": 9796, "travel_time": 11.7, "mean_accel": 0.134},
    "fixed_accel": {"safe": 9989, "travel_time": 17.5, "mean_accel": 0.098},
}
PAPER_RUNS = 10_000
#: The paper's timings (ms): GP policy query, IRL + MPC per step, PSO argmax (≥).
PAPER_TIMING_MS = {"policy": 2.4, "irl_plus_mpc": 17.8, "argmax_pso_min": 400.0}


def summarize_table(records: Mapping[tuple[str, int], dict[str, Any]],
                    controllers: Sequence[Controller], n: int) -> dict[str, Any]:
    """Table II: per controller, over scenarios ``0..n-1`` stored so far (index order)."""
    rows = []
    for c in controllers:
        recs = [records[(c.name, i)] for i in range(n) if (c.name, i) in records]
        k = len(recs)

        def mean(key: str, recs: list[dict[str, Any]] = recs, k: int = k) -> float | None:
            return float(math.fsum(r[key] for r in recs) / k) if k else None

        paper = PAPER_TABLE.get(c.name)
        rows.append({
            "controller": c.name, "label": c.label, "runs": k, "complete": k == n,
            "safe": int(sum(int(r["safe"]) for r in recs)),
            "travel_time": mean("travel_time"), "mean_accel": mean("mean_abs_accel"),
            "value": mean("value"), "min_distance": mean("min_distance"),
            "not_exited": int(sum(1 for r in recs if not r["exited"])),
            "fallback_steps": int(sum(int(r["fallbacks"]) for r in recs)),
            "paper": None if paper is None else {**paper, "runs": PAPER_RUNS},
        })
    return {"runs": n, "controllers": rows}


def timing_summary(records: Iterable[dict[str, Any]], controllers: Sequence[Controller]
                   ) -> dict[str, Any]:
    """Per-step timers (median, p99 ms, steps) over every run, and seconds per run."""
    recs = list(records)
    hists: dict[str, dict[int, int]] = {t: {} for t in TIMERS}
    for r in recs:
        for name, h in r.get("hist", {}).items():
            acc = hists.setdefault(name, {})
            for b, c in h.items():
                acc[b] = acc.get(b, 0) + c
    steps = {}
    for name, h in hists.items():
        med, p99 = histogram_quantiles(h, (0.5, 0.99))
        steps[name] = {"median_ms": med, "p99_ms": p99, "count": int(sum(h.values()))}
    per_run = {}
    for c in controllers:
        sec = [r["seconds"] for r in recs if r["controller"] == c.name]
        a2 = [r for r in recs if r["controller"] == c.name and c.kind == "argmax"]
        per_run[c.name] = {
            "runs": len(sec),
            "median_s": float(np.median(sec)) if sec else None,
            "mean_s": float(np.mean(sec)) if sec else None,
        }
        if a2:
            solves = sum(r["argmax_solves"] for r in a2)
            st = sum(r["steps"] for r in a2)
            per_run[c.name]["argmax_solves_per_step"] = solves / st if st else None
            per_run[c.name]["argmax_full_solves"] = int(sum(r["argmax_full"] for r in a2))
    return {"per_step": steps, "per_run": per_run,
            "note": "histogram quantiles: geometric bin centres, bins 10^(1/40) (~6 %) wide",
            "paper_ms": PAPER_TIMING_MS}


def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def render_table(table: Mapping[str, Any], *, meta: Mapping[str, Any] | None = None,
                 timing: Mapping[str, Any] | None = None) -> str:
    """``table.md``: Table II with the paper's figure beside each of ours."""
    n = table["runs"]
    lines = [f"# Table II protocol: {n} randomized runs per controller", ""]
    if meta:
        lines += [f"- scenarios: seed {meta.get('seed')}, hash `{meta.get('scenario_hash')}` "
                  "(SHA-256 of the scenario list's JSON, first 12 hex), identical for every "
                  "controller", f"- policy: {meta.get('policy_source')}"]
        if meta.get("surrogate_source"):
            lines.append(f"- surrogate (adaptive #2): {meta['surrogate_source']}; argmax rule: "
                         f"{meta.get('argmax_rule')}")
        else:
            lines.append("- adaptive #2 skipped: no surrogate given")
        lines.append("")
    lines += ["| controller | runs | runs with safety (paper) | mean travel time s (paper) | "
              "mean acceleration m/s² (paper) | mean J̃ | runs not exited | fallback steps |",
              "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in table["controllers"]:
        p = r["paper"]
        safe = f"{r['safe']} / {r['runs']}" + (f" ({p['safe']:.0f} / {p['runs']})" if p else "")
        tt = _fmt(r["travel_time"], ".2f") + (f" ({p['travel_time']:.1f})" if p else "")
        acc = _fmt(r["mean_accel"], ".3f") + (f" ({p['mean_accel']:.3f})" if p else "")
        mark = "" if r["complete"] else " (incomplete)"
        lines.append(f"| {r['label']}{mark} | {r['runs']} | {safe} | {tt} | {acc} | "
                     f"{_fmt(r['value'], '.2f')} | {r['not_exited']} | {r['fallback_steps']} |")
    lines += ["", "Runs with safety: `g_coll ≤ 0` (the CAV–HDV distance never below r). Travel "
              "time: the CAV's exit time t_f (40 s for a run that never exits). Mean "
              "acceleration: ∫|a_1| dt / t_f. The MPC of every online row uses the moving-horizon "
              "IRL estimate θ̂ of the HDV's weights; the true-θ row gives the MPC and the policy "
              "the truth.", ""]
    if timing:
        lines += ["## Timing (ms per control step, over every step of every run)", "",
                  "| timer | median | p99 | steps |", "| --- | ---: | ---: | ---: |"]
        names = {"policy": "policy query μ_s(θ̂)", "irl": "IRL estimator step",
                 "mpc": "MPC step (the CAV MPC of cav/mpc.py)",
                 "argmax": "adaptive #2 argmax, per step (reuse included)",
                 "argmax_solve": "adaptive #2 argmax, per actual solve"}
        for key, label in names.items():
            s = timing["per_step"].get(key)
            if s and s["count"]:
                lines.append(f"| {label} | {_fmt(s['median_ms'], '.3g')} | "
                             f"{_fmt(s['p99_ms'], '.3g')} | {s['count']} |")
        lines += ["", "Paper: GP policy query 2.4 ms; IRL + MPC 17.8 ms per step; PSO argmax "
                  "≥ 400 ms (100-point surrogate).", "",
                  "| controller | runs | median s per run | mean s per run |",
                  "| --- | ---: | ---: | ---: |"]
        for name, s in timing["per_run"].items():
            extra = ""
            if s.get("argmax_solves_per_step") is not None:
                extra = f" (argmax solves per step {s['argmax_solves_per_step']:.3f})"
            lines.append(f"| {name}{extra} | {s['runs']} | {_fmt(s['median_s'], '.3f')} | "
                         f"{_fmt(s['mean_s'], '.3f')} |")
        lines.append("")
    return "\n".join(lines)


def write_report(out: Path, records: Mapping[tuple[str, int], dict[str, Any]],
                 controllers: Sequence[Controller], n: int,
                 meta: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """``table.json``, ``table.md``, ``timing.json`` and ``runs.csv`` from the stored records.

    ``table.json`` holds only deterministic numbers (no timings), so a resumed evaluation
    writes the same file as an uninterrupted one.
    """
    table = summarize_table(records, controllers, n)
    if meta:
        table["scenario_hash"] = meta.get("scenario_hash")
        table["seed"] = meta.get("seed")
    names = [c.name for c in controllers]
    in_scope = [records[(c, i)] for c in names for i in range(n) if (c, i) in records]
    timing = timing_summary(in_scope, controllers)
    (out / "table.json").write_text(json.dumps(table, indent=2) + "\n")
    (out / "timing.json").write_text(json.dumps(timing, indent=2) + "\n")
    (out / "table.md").write_text(render_table(table, meta=meta, timing=timing))
    write_csv(out / "runs.csv", in_scope)
    return table
