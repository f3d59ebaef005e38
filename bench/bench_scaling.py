"""Scaling of one study over Celery worker processes: sequential against parallel settings.

    python bench/bench_scaling.py run [--workers 1 2 4 8 16] [--latency 0.3] [--setting seq ...]
    python bench/bench_scaling.py report      # bench/results/scaling.json from the runs so far
    python bench/bench_scaling.py run --runs bench/results/other.jsonl ...   # another record

One study on ``synthetic.latency`` (every run waits ``--latency`` seconds: latency-bound, so
16 workers fit on a 2-core machine) is submitted to an in-process service runtime (the
orchestrator, a SQLite store, the Celery executor) with ``ctx worker -c N`` on a Redis broker
(database 11, flushed before each run). Wall time is from ``create`` to ``completed``;
throughput is evaluations per minute; parallel efficiency is ``T(1) / (N · T(N))`` against one
worker with the same settings. Each finished run is appended to
``bench/results/scaling.jsonl`` and skipped when the command is run again (resumable).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import CTX, RESULTS, start, stop, write_result  # noqa: E402

BROKER = "redis://127.0.0.1:6379/11"
RUNS = RESULTS / "scaling.jsonl"
#: name -> parallel settings
SETTINGS = {"seq": {"contexts": 1, "inner_batch": 1},
            "p4q2": {"contexts": 4, "inner_batch": 2},
            "p8q2": {"contexts": 8, "inner_batch": 2},
            "p4q2async": {"contexts": 4, "inner_batch": 2, "mode": "asynchronous"},
            "p8q2async": {"contexts": 8, "inner_batch": 2, "mode": "asynchronous"},
            "seqlag": {"contexts": 1, "inner_batch": 1},
            "p8q2lag": {"contexts": 8, "inner_batch": 2}}
#: name -> other spec sections of a setting (``*lag``: GP_o refitted one step behind the
#: data, on a background thread while the step's evaluations run)
SPEC_EXTRA: dict[str, dict[str, Any]] = {"seqlag": {"surrogate": {"refit_lag": 1}},
                                         "p8q2lag": {"surrogate": {"refit_lag": 1}}}


def spec(setting: str, latency: float, seed: int = 0, spread: float = 0.0) -> dict[str, Any]:
    """The issue's study: 36 evaluations of 4 runs (one run per Celery batch); with
    ``spread`` the runs' waits are lognormal of mean ``latency`` (a simulator's varying run
    times)."""
    return {
        "name": f"scaling-{setting}",
        "objective": {"name": "synthetic.latency", "simulations": 4, "batch_size": 1,
                      "params": {"latency": latency, "spread": spread}},
        "contexts": [{"name": "t1", "low": 0, "high": 2}, {"name": "t2", "low": 0, "high": 2}],
        "variables": [{"name": "z1", "low": -1, "high": 2}, {"name": "z2", "low": -1, "high": 2}],
        "outer": {"iterations": 8, "initial": 4},
        "inner": {"iterations": 4, "initial": 4},
        "parallel": SETTINGS[setting],
        "seed": seed,
        **SPEC_EXTRA.get(setting, {}),
    }


def done_runs(path: Path = RUNS) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def run_one(setting: str, workers: int, latency: float, spread: float = 0.0) -> dict[str, Any]:
    import redis

    from ctxcore.spec import StudySpec
    from services.api.main import start_runtime
    from services.api.settings import Settings

    redis.Redis.from_url(BROKER).flushdb()
    tmp = Path(tempfile.mkdtemp(prefix="ctx-scaling-"))
    log = tmp / "worker.log"
    worker = start([CTX, "worker", "-c", str(workers), "-n", f"scale-{uuid.uuid4().hex[:6]}@%h"],
                   {"CTX_BROKER_URL": BROKER}, log)
    try:
        deadline = time.monotonic() + 180
        while log.read_bytes().count(b"ready.") < 1:
            if worker.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"worker did not start:\n{log.read_text()[-3000:]}")
            time.sleep(0.3)
        settings = Settings(database_url=f"sqlite:///{tmp / 'ctx.db'}", broker_url=BROKER,
                            workers=workers, resume_on_start=False)
        rt = start_runtime(settings, scan_orphans=False)
        try:
            # a started service: its model stack warmed up (ctxcore.warmup), as a long-running
            # orchestrator's is by the time a study comes
            if not rt.warmed.wait(120):
                raise SystemExit("the orchestrator's warm-up did not end in 120 s")
            sp = StudySpec.model_validate(spec(setting, latency, spread=spread))
            t0 = time.monotonic()
            sid = rt.service.create(sp).id
            last = -1
            while (row := rt.service.get(sid)).status in ("queued", "running"):
                if row.progress.evaluations != last:
                    last = row.progress.evaluations
                    print(f"  {setting} N={workers}: {last}/{sp.total_evaluations} evaluations, "
                          f"{time.monotonic() - t0:.1f} s", flush=True)
                time.sleep(0.05)
            wall = time.monotonic() - t0
            if row.status != "completed":
                raise SystemExit(f"study ended {row.status}: {row.error}")
            evs = rt.service.all_evaluations(sid)
            workers_seen = sorted({w for e in evs for w in e.workers})
        finally:
            rt.close()
    finally:
        stop(worker)
    n = len(evs)
    return {"setting": setting, "parallel": SETTINGS[setting], "workers": workers,
            "latency": latency, "spread": spread, "evaluations": n, "runs": n * 4,
            "wall_s": round(wall, 2),
            "evaluations_per_min": round(60 * n / wall, 2),
            "worker_hosts": len(workers_seen), "values": [e.value for e in evs]}


def report(path: Path = RUNS) -> dict[str, Any]:
    rows = done_runs(path)
    table: dict[str, Any] = {}
    for r in rows:
        key = f"{r['setting']}@{r['latency']:g}s" + (f"~{r['spread']:g}" if r.get("spread") else "")
        table.setdefault(key, {})[str(r["workers"])] = {
            k: r[k] for k in ("wall_s", "evaluations_per_min", "evaluations", "runs")}
    for by_n in table.values():
        t1 = by_n.get("1", {}).get("wall_s")
        for n, fig in by_n.items():
            if t1:
                fig["speedup_vs_1"] = round(t1 / fig["wall_s"], 2)
                fig["efficiency"] = round(t1 / (int(n) * fig["wall_s"]), 3)
    for key, by_n in table.items():
        lat = key.split("@")[1]  # latency and spread
        seq = table.get(f"seq@{lat}", {})
        for n, fig in by_n.items():
            if n in seq:
                fig["speedup_vs_sequential_same_workers"] = round(seq[n]["wall_s"] /
                                                                  fig["wall_s"], 2)
    return {"study": spec("seq", 0.3) | {"parallel": "see settings"}, "settings": SETTINGS,
            "table": table}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    run = sub.add_parser("run")
    run.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4, 8, 16])
    run.add_argument("--setting", nargs="+", default=["seq", "p4q2"], choices=list(SETTINGS))
    run.add_argument("--latency", type=float, default=0.3)
    run.add_argument("--spread", type=float, default=0.0,
                     help="log-sd of the runs' lognormal waits (mean --latency); 0: constant")
    rep = sub.add_parser("report")
    for p in (run, rep):
        p.add_argument("--runs", type=Path, default=RUNS,
                       help="the record of runs (JSON lines; runs in it are skipped)")
    args = ap.parse_args()
    path = args.runs
    # a plain `kill` must still stop the worker this run started (run_one's finally): left
    # running, it would take the next run's tasks from the same Redis database
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if args.cmd == "run":
        os.environ.setdefault("CTX_LOG_LEVEL", "warning")
        for setting in args.setting:
            for n in args.workers:
                if any(r["setting"] == setting and r["workers"] == n and
                       r["latency"] == args.latency and r.get("spread", 0.0) == args.spread
                       for r in done_runs(path)):
                    print(f"{setting} N={n} latency {args.latency:g}: done already, skipped")
                    continue
                print(f"{setting} N={n} latency {args.latency:g} s: starting", flush=True)
                res = run_one(setting, n, args.latency, args.spread)
                path.parent.mkdir(parents=True, exist_ok=True)
                with path.open("a") as fh:
                    fh.write(json.dumps(res) + "\n")
                print(f"{setting} N={n}: {res['wall_s']} s, {res['evaluations_per_min']} "
                      f"evaluations/min", flush=True)
    # the table beside its record: another record's table never lands in bench/results/
    name = "scaling" if path == RUNS else path.stem
    write_result(name, report(path), command="python bench/bench_scaling.py " +
                 " ".join(sys.argv[1:]), directory=path.parent)


if __name__ == "__main__":
    main()
