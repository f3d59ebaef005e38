"""/policy under a fixed request rate while a study runs in the same service.

``ctx serve`` (SQLite, local pool of one process) gets a finished synthetic 2-D study (its
policy is what /policy answers) and a second, long study that keeps running — fits and
acquisition in the server process — for the whole measurement. A load generator in a separate
process sends ``GET /policy/{id}?context=a,b`` over keep-alive connections on loopback on an
open-loop schedule (request i is due at ``t0 + i / rate``); a request's latency runs from its
due time to the end of its response, so a server that falls behind pays for the queue
(no coordinated omission). Reported: p50, p99, max, errors, achieved rate.

With ``--targets same,replica`` (the default) the same load is then sent to a serving-only
replica (``CTX_ORCHESTRATE=false``) on the same database, the layout DESIGN.md §7 prescribes for
controllers: its process never fits, so its tail does not carry the study's GIL-bound work.

Run: ``ctx bench policy_load`` (defaults: 500 req/s for 30 s, then a sweep of 10 s steps to find
the highest rate with p99 <= 10 ms, on each target), or
``python bench/bench_policy_load.py --rate 500 --seconds 30 --sweep 300,500,800,1200,1600``.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from bench.common import free_port, serve, stats, stop, write_result  # noqa: E402

POLICY_STUDY = {
    "name": "load-policy",
    "objective": {"name": "synthetic.nonsmooth", "simulations": 2, "batch_size": 2},
    "contexts": [{"name": "a", "low": -1, "high": 1}, {"name": "b", "low": -1, "high": 1}],
    "variables": [{"name": "x", "low": -1, "high": 1}, {"name": "y", "low": -1, "high": 1}],
    "outer": {"iterations": 4, "initial": 2}, "inner": {"iterations": 2, "initial": 3},
}
#: Runs for minutes: the orchestrator fits and optimizes in the server all along.
BACKGROUND_STUDY = {**POLICY_STUDY, "name": "load-background",
                    "outer": {"iterations": 200, "initial": 2},
                    "inner": {"iterations": 10, "initial": 3}}
CONNECTIONS = 8


async def _connection(port: int, path: bytes, due: list[float], out: list[float],
                      errors: list[str]) -> None:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    request = b"GET " + path + b" HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n"
    try:
        for t_due in due:
            delay = t_due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = 0
            for line in head.split(b"\r\n"):
                if line.lower().startswith(b"content-length:"):
                    length = int(line.split(b":")[1])
            await reader.readexactly(length)
            status = head.split(b" ", 2)[1]
            if status != b"200":
                errors.append(status.decode())
            out.append(time.perf_counter() - t_due)
    except (OSError, asyncio.IncompleteReadError) as exc:
        errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        writer.close()


def _generate(port: int, path: str, rate: float, seconds: float, queue: mp.Queue) -> None:
    """The load generator (its own process): ``rate`` req/s for ``seconds`` over CONNECTIONS."""

    async def main() -> tuple[list[float], list[str], float]:
        n = int(rate * seconds)
        t0 = time.perf_counter() + 0.5
        due = [t0 + i / rate for i in range(n)]
        lat: list[float] = []
        errors: list[str] = []
        conns = [_connection(port, path.encode(), due[c::CONNECTIONS], lat, errors)
                 for c in range(CONNECTIONS)]
        await asyncio.gather(*conns)
        return lat, errors, time.perf_counter() - t0

    lat, errors, wall = asyncio.run(main())
    queue.put((lat, errors, wall))


def run_load(port: int, path: str, rate: float, seconds: float) -> dict:
    ctx = mp.get_context("spawn")
    q: mp.Queue = ctx.Queue()
    load0 = os.getloadavg()[0]
    proc = ctx.Process(target=_generate, args=(port, path, rate, seconds, q))
    proc.start()
    lat, errors, wall = q.get(timeout=seconds * 4 + 60)
    proc.join()
    out = {"rate_target": rate, "seconds": seconds, "requests": len(lat) + len(errors),
           "errors": len(errors), "error_kinds": sorted(set(errors))[:5],
           "rate_achieved": round(len(lat) / wall, 1), "loadavg_1m_before": load0,
           "loadavg_1m_after": os.getloadavg()[0]}
    if lat:
        s = stats(lat, "ms")
        out.update({"p50_ms": s["median_ms"], "p90_ms": s["p90_ms"], "p99_ms": s["p99_ms"],
                    "max_ms": max(lat) * 1e3})
    return out


def _measure(port: int, path: str, args: argparse.Namespace) -> dict:
    main_run = run_load(port, path, args.rate, args.seconds)
    print("main", main_run, flush=True)
    sweep = []
    for rate in [float(r) for r in args.sweep.split(",") if r.strip()]:
        r = run_load(port, path, rate, args.sweep_seconds)
        print("sweep", r, flush=True)
        sweep.append(r)
    ok = [r["rate_target"] for r in sweep if r.get("p99_ms", 1e9) <= 10 and not r["errors"]]
    return {"main": main_run, "sweep": sweep,
            "highest_rate_p99_le_10ms": max(ok) if ok else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--rate", type=float, default=500)
    ap.add_argument("--seconds", type=float, default=30)
    ap.add_argument("--sweep", default="300,500,800,1200,1600",
                    help="comma-separated rates of 10 s steps ('' to skip)")
    ap.add_argument("--sweep-seconds", type=float, default=10)
    ap.add_argument("--targets", default="same,replica",
                    help="which server takes the load: 'same' (the one driving the study) "
                         "and/or 'replica' (a serving-only replica, CTX_ORCHESTRATE=false, on "
                         "the same database)")
    args = ap.parse_args()
    targets = [t.strip() for t in args.targets.split(",") if t.strip()]

    tmp = Path(tempfile.mkdtemp(prefix="ctx-load-"))
    port, replica_port = free_port(), free_port()
    env = {**os.environ, "CTX_DATABASE_URL": f"sqlite:///{tmp / 'load.db'}",
           "CTX_WORKERS": "1", "CTX_TORCH_THREADS": "1"}
    server = serve(port, env, tmp / "serve.log")
    replica = None
    try:
        base = f"http://127.0.0.1:{port}"
        if "replica" in targets:
            replica = serve(replica_port, {**env, "CTX_ORCHESTRATE": "false"},
                            tmp / "replica.log")
        sid = httpx.post(f"{base}/studies", json=POLICY_STUDY).json()["id"]
        while httpx.get(f"{base}/studies/{sid}").json()["status"] != "completed":
            time.sleep(0.5)
        bg = httpx.post(f"{base}/studies", json=BACKGROUND_STUDY).json()["id"]
        time.sleep(3)  # the background study is fitting by now
        path = f"/policy/{sid}?context=0.25,-0.5"
        figures: dict[str, object] = {"connections": CONNECTIONS, "cores": os.cpu_count()}
        for target in targets:
            p = port if target == "same" else replica_port
            assert httpx.get(f"http://127.0.0.1:{p}{path}").status_code == 200
            print("target", target, flush=True)
            figures[target] = _measure(p, path, args)
        bg_state = httpx.get(f"{base}/studies/{bg}").json()
        figures["background_study"] = {"status": bg_state["status"],
                                       "evaluations": bg_state["progress"]["evaluations"]}
        cmd = (f"python bench/bench_policy_load.py --rate {args.rate:g} --seconds "
               f"{args.seconds:g} --sweep {args.sweep} --sweep-seconds {args.sweep_seconds:g} "
               f"--targets {args.targets}")
        write_result("policy_load", figures, cmd)
    finally:
        stop(server)
        if replica is not None:
            stop(replica)


if __name__ == "__main__":
    main()
