"""What one restore reads: ``Store.told_observations`` (+ a page of evaluations) on a study of
905 told evaluations, each told with a realistic checkpoint (issue 14, item 8).

The checkpoint is a real one (``ctxcore.run_study`` on a small DKL spec) padded to
``--checkpoint-bytes`` (~170 KB: a DKL solution model at paper scale). The study is written
through the store's own API (open, store the batches, finish), so the same script measures the
layout before the change (a checkpoint in every evaluation row; run it with ``PYTHONPATH`` on
an export of the older commit) and after it (one checkpoint per study). Bytes read are the JSON
documents the driver decodes (counted in the engine's ``json_deserializer``), seconds are the
median of ``--repeat`` calls.

    PYTHONPATH=. python bench/bench_restore.py --url sqlite:////tmp/restore.db
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any

import services.api.db as dbmod
from ctxcore.executors import summarize_runs

_read = {"bytes": 0}


def _counting_engine(url: str, **kwargs: Any) -> Any:
    def loads(text: str | bytes) -> Any:
        _read["bytes"] += len(text)
        return json.loads(text)

    return _create_engine(url, json_deserializer=loads, **kwargs)


_create_engine = dbmod.create_engine
dbmod.create_engine = _counting_engine  # type: ignore[assignment]


def real_checkpoint(pad_to: int) -> tuple[dict[str, Any], Any]:
    """A DKL study's checkpoint (padded to ``pad_to`` bytes if smaller) and a function that
    restores that study's driver from it (``StudyDriver.restore``: the part of a restore that
    does not depend on the store's layout)."""
    import ctxcore
    from ctxcore.driver import Observation, StudyDriver

    spec = ctxcore.StudySpec.model_validate({
        "name": "cp", "seed": 1,
        "objective": {"name": "synthetic.quadratic1d", "simulations": 2, "batch_size": 2},
        "contexts": [{"name": "t", "low": 0.0, "high": 2.0}],
        "variables": [{"name": "z", "low": -1.0, "high": 2.0}],
        "outer": {"iterations": 3, "initial": 2}, "inner": {"iterations": 2, "initial": 2},
        "solution_model": {"kernel": "dkl", "dkl_steps": 20}})
    res = ctxcore.run_study(spec)
    obs = [Observation(e.request, e.value) for e in res.evaluations]
    cp = dict(res.checkpoint)
    real = len(json.dumps(cp))
    if real < pad_to:
        cp["padding"] = [0.123456789] * ((pad_to - real) // 13)
    return cp, lambda: StudyDriver.restore(spec, obs, res.checkpoint)


def fill(store: Any, n: int, checkpoint: dict[str, Any]) -> str:
    from services.api.store import EvaluationOutcome

    sid = store.create_study("restore-bench", {"name": "restore-bench"}).id
    seeds = list(range(10))
    for i in range(n):
        opened = store.open_evaluation(sid, i, i // 5, i % 5, "sobol" if i % 5 < 2 else "ei",
                                       [0.1 * (i % 7)], [0.01 * (i // 5)], seeds,
                                       [seeds[:5], seeds[5:]])
        eid = opened[0]
        runs = [{"value": float(i + s), "speed": 1.0 + s} for s in seeds]
        store.store_batch_result(sid, eid, 0, runs[:5], "w", 0.1, 0)
        store.store_batch_result(sid, eid, 1, runs[5:], "w", 0.1, 5)
        cp = {**checkpoint, "n_told": i + 1}
        store.finish_evaluation(sid, eid, EvaluationOutcome(
            value=float(i), status="done", error=None, metrics=summarize_runs(runs),
            workers=["w"], checkpoint=cp, next_position=((i + 1) // 5, (i + 1) % 5),
            best_value=0.0))
    return sid


def measure(fn: Any, repeat: int) -> dict[str, float]:
    seconds, nbytes = [], []
    for _ in range(repeat):
        _read["bytes"] = 0
        t0 = time.perf_counter()
        fn()
        seconds.append(time.perf_counter() - t0)
        nbytes.append(_read["bytes"])
    return {"seconds_median": statistics.median(seconds), "seconds_min": min(seconds),
            "json_bytes_read": statistics.median(nbytes)}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", required=True)
    ap.add_argument("--evaluations", type=int, default=905)
    ap.add_argument("--checkpoint-bytes", type=int, default=170_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    from services.api.db import Database, upgrade
    from services.api.store import Store

    upgrade(args.url)
    db = Database(args.url)
    store = Store(db)
    cp, restore = real_checkpoint(args.checkpoint_bytes)
    t0 = time.perf_counter()
    sid = fill(store, args.evaluations, cp)
    fill_s = time.perf_counter() - t0
    obs, got = store.told_observations(sid)
    assert len(obs) == args.evaluations and got is not None and got["n_told"] == len(obs)
    out = {
        "url": args.url.split("@")[-1], "evaluations": args.evaluations,
        "checkpoint_bytes": len(json.dumps(cp)), "fill_seconds": round(fill_s, 1),
        "told_observations": measure(lambda: store.told_observations(sid), args.repeat),
        "evaluations_page_100": measure(lambda: store.evaluations(sid, 100, 0), args.repeat),
        "driver_restore_of_the_dkl_study": measure(restore, args.repeat),
    }
    print(json.dumps(out, indent=2))
    db.dispose()


if __name__ == "__main__":
    main()
