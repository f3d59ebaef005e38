"""Per-operation costs behind the 1,000-worker plan (docs/scaling.md).

    python bench/bench_ops.py             # -> bench/results/scaling_ops.json
    python bench/bench_ops.py --sql-only  # the SQL part alone -> scaling_ops_sql.json

* SQL: the writes of one evaluation of 4 one-run batches (``open_evaluation``, 4 ×
  ``store_batch_result``, ``finish_evaluation`` with a checkpoint) on SQLite and PostgreSQL,
  50 evaluations each: milliseconds per operation, evaluations per second one writer sustains;
  then 50 more whose 4 batches are marked dispatched in one ``mark_dispatched_many`` call
  and whose 4 batch results are stored in one ``store_batch_results`` call.
* Celery round trip: 50 one-run zero-latency batches one after the other through ``ctx worker
  -c 4`` on Redis (database 12): median submit-to-result; then 400 submitted at once: tasks/s.
* The driver's serial part: one 36-evaluation ``synthetic.latency`` study with zero latency,
  in process, sequential and with ``parallel: {contexts: 4, inner_batch: 2}``: seconds per
  batch (ask + acquisition + refits), i.e. what the orchestrator does between two batches.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time
import uuid
from concurrent import futures
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import CTX, start, stop, write_result  # noqa: E402

BROKER = "redis://127.0.0.1:6379/12"


def sql_costs(url: str, n: int = 50) -> dict[str, Any]:
    from ctxcore.executors import split_batches
    from services.api.db import Database, upgrade
    from services.api.store import BatchResult, EvaluationOutcome, Store

    upgrade(url)
    store = Store(Database(url))
    study = store.create_study("ops", {"name": "ops"})
    cp = {"format": 1, "n_told": 0, "surrogate": {"p": [0.1] * 50}, "solutions": []}
    t_open, t_batch, t_finish, t_mark = [], [], [], []
    for i in range(n):
        seeds = [1, 2, 3, 4]
        t0 = time.perf_counter()
        eid, _ = store.open_evaluation(study.id, i, i // 4, i % 4, "ucb", [0.1, 0.2], [0.3, 0.4],
                                       seeds, split_batches(seeds, 1))
        ta = time.perf_counter()
        for b in range(4):
            store.mark_dispatched(eid, b)
        t_mark.append((time.perf_counter() - ta) / 4)
        t1 = time.perf_counter()
        for b in range(4):
            store.store_batch_result(study.id, eid, b, [{"value": 0.5}], "w", 0.3, b)
        t2 = time.perf_counter()
        store.finish_evaluation(study.id, eid, EvaluationOutcome(
            value=0.5, status="done", error=None, metrics={"value": {"mean": 0.5}},
            workers=["w"], checkpoint={**cp, "n_told": i + 1}, next_position=(0, i),
            best_value=0.5))
        t3 = time.perf_counter()
        t_open.append(t1 - t0)
        t_batch.append((t2 - t1) / 4)
        t_finish.append(t3 - t2)
    per_eval = statistics.median(o + 4 * b + f for o, b, f in
                                 zip(t_open, t_batch, t_finish, strict=True))
    # the same 4 batch results stored in one call, as a runner's poll that found them finished
    # together does (Store.store_batch_results: one transaction)
    t_many, t_mark_many = [], []
    for i in range(n, 2 * n):
        seeds = [1, 2, 3, 4]
        eid, _ = store.open_evaluation(study.id, i, i // 4, i % 4, "ucb", [0.1, 0.2], [0.3, 0.4],
                                       seeds, split_batches(seeds, 1))
        t0 = time.perf_counter()
        store.mark_dispatched_many([(eid, b, True) for b in range(4)])
        t_mark_many.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        store.store_batch_results(study.id, [BatchResult(eid, b, [{"value": 0.5}], "w", 0.3, b)
                                             for b in range(4)])
        t_many.append(time.perf_counter() - t0)
    return {"open_evaluation_ms": round(1e3 * statistics.median(t_open), 2),
            "store_batch_result_ms": round(1e3 * statistics.median(t_batch), 2),
            "finish_evaluation_ms": round(1e3 * statistics.median(t_finish), 2),
            "per_evaluation_ms": round(1e3 * per_eval, 2),
            "evaluations_per_s_one_writer": round(1 / per_eval, 1),
            "store_batch_results_4_in_one_call_ms": round(1e3 * statistics.median(t_many), 2),
            "mark_dispatched_ms": round(1e3 * statistics.median(t_mark), 2),
            "mark_dispatched_many_4_in_one_call_ms": round(1e3 * statistics.median(t_mark_many),
                                                           2)}


def celery_costs() -> dict[str, Any]:
    import redis

    from ctxcore.executors import Batch
    from ctxcore.objectives.registry import ObjectiveHandle
    from services.api.executors import CeleryExecutor

    redis.Redis.from_url(BROKER).flushdb()
    tmp = Path(tempfile.mkdtemp(prefix="ctx-ops-"))
    log = tmp / "worker.log"
    worker = start([CTX, "worker", "-c", "4", "-n", f"ops-{uuid.uuid4().hex[:6]}@%h"],
                   {"CTX_BROKER_URL": BROKER}, log)
    ex = None
    try:
        deadline = time.monotonic() + 120
        while b"ready." not in log.read_bytes():
            if worker.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(log.read_text()[-2000:])
            time.sleep(0.3)
        ex = CeleryExecutor(BROKER, parallelism=4)
        f = ObjectiveHandle("synthetic.latency", {"latency": 0.0, "noise_sd": 0.1})
        batch = lambda s: Batch.repeat(f, (0.1, 0.2), (0.3, 0.4), (s,))  # noqa: E731
        for s in range(10):  # warm up every process
            ex.submit(batch(s)).result(60)
        rtt = []
        for s in range(50):
            t0 = time.perf_counter()
            ex.submit(batch(100 + s)).result(60)
            rtt.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        futs = [ex.submit(batch(1000 + s)) for s in range(400)]
        futures.wait(futs, 120)
        wall = time.perf_counter() - t0
        assert all(x.done() and x.exception() is None for x in futs)
    finally:
        if ex is not None:
            ex.close()
        stop(worker)
    return {"round_trip_ms_median": round(1e3 * statistics.median(rtt), 1),
            "round_trip_ms_p90": round(1e3 * sorted(rtt)[int(0.9 * len(rtt))], 1),
            "tasks_per_s_400_at_once_4_processes": round(400 / wall, 1)}


def driver_costs() -> dict[str, Any]:
    """The driver by hand (values computed in process, zero latency): seconds in
    ``ask_batch`` (context choice and acquisitions) and in the tells (refits, z*, GP_s)."""
    from bench.bench_scaling import spec
    from ctxcore import StudyDriver, StudySpec
    from ctxcore.executors import aggregate
    from ctxcore.objectives import get

    f = get("synthetic.latency", latency=0.0)
    out = {}
    for setting in ("seq", "p4q2", "p8q2"):
        sp = StudySpec.model_validate(spec(setting, 0.0))
        d = StudyDriver(sp)
        t_ask = t_tell = 0.0
        n = 0
        t0 = time.perf_counter()
        while True:
            a = time.perf_counter()
            batch = d.ask_batch()
            t_ask += time.perf_counter() - a
            if not batch:
                break
            n += 1
            values = [aggregate([f(r.z, r.theta, s) for s in r.seeds]) for r in batch]
            a = time.perf_counter()
            for r, v in zip(batch, values, strict=True):
                d.tell(r, v)
            t_tell += time.perf_counter() - a
        wall = time.perf_counter() - t0
        out[setting] = {"seconds": round(wall, 1), "batches": n,
                        "seconds_per_batch": round(wall / n, 2),
                        "ask_seconds_per_batch": round(t_ask / n, 2),
                        "tell_seconds_per_batch": round(t_tell / n, 2),
                        "serial_seconds_per_evaluation": round(wall / sp.total_evaluations, 3)}
        print(setting, out[setting], flush=True)
    return out


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
    from service_fixtures import scratch_pg_database

    sql_only = "--sql-only" in sys.argv[1:]  # -> bench/results/scaling_ops_sql.json
    figures: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as d:
        figures["sql_sqlite"] = sql_costs(f"sqlite:///{d}/ops.db")
        print("sqlite", figures["sql_sqlite"], flush=True)
    with scratch_pg_database() as url:
        figures["sql_postgresql"] = sql_costs(url)
        print("postgresql", figures["sql_postgresql"], flush=True)
    if sql_only:
        write_result("scaling_ops_sql", figures, command="python bench/bench_ops.py --sql-only")
        return
    figures["celery"] = celery_costs()
    print("celery", figures["celery"], flush=True)
    figures["driver_serial"] = driver_costs()
    write_result("scaling_ops", figures, command="python bench/bench_ops.py")


if __name__ == "__main__":
    main()
