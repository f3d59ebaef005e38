"""Service benchmark: /policy latency over HTTP, and one CAV evaluation on 1 vs 2 workers.

1. ``ctx serve`` (SQLite, no broker) with a finished synthetic 2-D study; a separate process
   sends ``GET /policy/{id}?context=…`` on loopback at a fixed rate (default 200 req/s for 10 s,
   keep-alive) and reports p50/p99 of the client-side latency. Goal: p50 ≤ 2 ms.
2. One ``cav_intersection`` evaluation of 20 runs (batches of 5) through the Celery executor on
   1 worker process, then on 2 (two ``ctx worker -c 1``); goal: 2-worker time ≤ 0.6 × 1-worker.

Needs Redis at 127.0.0.1:6379 (database 12 is used and flushed). Run: ``ctx bench service``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.common import CTX, free_port, serve, start, stats, stop, write_result  # noqa: E402

BROKER = "redis://127.0.0.1:6379/12"

STUDY = {
    "name": "bench-policy",
    "objective": {"name": "synthetic.nonsmooth", "simulations": 2, "batch_size": 2},
    "contexts": [{"name": "a", "low": -1, "high": 1}, {"name": "b", "low": -1, "high": 1}],
    "variables": [{"name": "x", "low": -1, "high": 1}, {"name": "y", "low": -1, "high": 1}],
    "outer": {"iterations": 4, "initial": 2}, "inner": {"iterations": 2, "initial": 3},
}


def _load(url: str, rate: float, seconds: float, queue: mp.Queue) -> None:
    """Client process: GET ``url`` every 1/rate s (open loop on a schedule); latencies in s."""
    out = []
    with httpx.Client(timeout=5) as client:
        for _ in range(20):
            client.get(url)
        period = 1.0 / rate
        start = time.perf_counter()
        n = int(rate * seconds)
        for i in range(n):
            target = start + i * period
            delay = target - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            t0 = time.perf_counter()
            r = client.get(url)
            out.append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text
        achieved = n / (time.perf_counter() - start)
    queue.put((out, achieved))


def bench_policy(rate: float, seconds: float, tmp: Path) -> dict:
    port = free_port()
    env = {"CTX_DATABASE_URL": f"sqlite:///{tmp / 'bench.db'}", "CTX_BROKER_URL": "",
           "CTX_WORKERS": "0"}
    proc = serve(port, env, tmp / "serve.log")
    base = f"http://127.0.0.1:{port}"
    try:
        sid = httpx.post(f"{base}/studies", json=STUDY, timeout=10).json()["id"]
        while httpx.get(f"{base}/studies/{sid}").json()["status"] not in ("completed",
                                                                           "failed"):
            time.sleep(0.3)
        queue: mp.Queue = mp.get_context("spawn").Queue()
        client = mp.get_context("spawn").Process(
            target=_load, args=(f"{base}/policy/{sid}?context=0.3,-0.4", rate, seconds, queue))
        client.start()
        samples, achieved = queue.get(timeout=seconds * 5 + 60)
        client.join()
    finally:
        stop(proc)
    s = stats(samples, "ms")
    return {"rate_req_s": rate, "achieved_req_s": round(achieved, 1), "seconds": seconds,
            "p50_ms": s["median_ms"], "p99_ms": s["p99_ms"], "p90_ms": s["p90_ms"],
            "mean_ms": s["mean_ms"], "n": s["n"], "goal_p50_ms": 2.0}


def _evaluate_once(executor, z, theta, seeds) -> float:
    from ctxcore.executors import Batch, results_of, split_batches
    from ctxcore.objectives.registry import ObjectiveHandle
    from ctxcore.runner import BatchRunner, Job, MemorySink

    t0 = time.perf_counter()
    handle = ObjectiveHandle("cav_intersection", {})
    jobs = [Job(i, Batch.repeat(handle, z, theta, b))
            for i, b in enumerate(split_batches(seeds, 5))]
    sink: MemorySink[int] = MemorySink()
    BatchRunner(executor).run(jobs, sink)
    assert len(results_of(sink.outcomes)) == len(seeds)
    return time.perf_counter() - t0


def bench_cav(tmp: Path, repeats: int) -> dict:
    import redis

    from ctxcore.seeding import derive
    from services.api.executors import CeleryExecutor

    redis.Redis.from_url(BROKER).flushdb()
    seeds = [derive(0, "sim", r) for r in range(20)]
    z, theta = [-1.0, 0.0], [0.0, 0.0]
    out = {}
    for n in (1, 2):
        workers = [start([CTX, "worker", "-c", "1", "-n", f"bench{n}-{i}@%h", "--loglevel",
                           "WARNING"], {"CTX_BROKER_URL": BROKER},
                          tmp / f"worker{n}-{i}.log") for i in range(n)]
        executor = CeleryExecutor(BROKER)
        try:
            executor.ping()
            for _ in range(n):  # warm up every worker (imports, objective build)
                _evaluate_once(executor, z, theta, seeds[:5 * n])
            times = [_evaluate_once(executor, z, theta, seeds) for _ in range(repeats)]
        finally:
            executor.close()
            for w in workers:
                stop(w)
        out[f"workers_{n}_s"] = min(times)
        out[f"workers_{n}_all_s"] = times
    out["ratio_2_over_1"] = out["workers_2_s"] / out["workers_1_s"]
    out["goal_ratio"] = 0.6
    out["runs"] = 20
    out["batch_size"] = 5
    return out


def _spin(n: int) -> None:
    s = 0
    for i in range(n):
        s += i


def cpu_control(n: int = 10_000_000) -> dict:
    """How much two CPU-bound processes slow each other here: wall time of 2 processes doing
    the same pure-Python loop at once over 1 process alone (1.0 on two free cores)."""
    ctx = mp.get_context("spawn")

    def wall(k: int) -> float:
        procs = [ctx.Process(target=_spin, args=(n,)) for _ in range(k)]
        t0 = time.perf_counter()
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        return time.perf_counter() - t0

    one, two = wall(1), wall(2)
    return {"one_process_s": one, "two_processes_s": two, "ratio": two / one}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--rate", type=float, default=200.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--skip-cav", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        figures = {"policy_http": bench_policy(args.rate, args.seconds, tmp)}
        print(figures)
        if not args.skip_cav:
            figures["cav_evaluation"] = bench_cav(tmp, args.repeats)
        figures["cpu_scaling_control"] = cpu_control()
    write_result("service", figures, command="ctx bench service " + " ".join(sys.argv[1:]))


if __name__ == "__main__":
    main()
