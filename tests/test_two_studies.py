"""Two studies driven at once in one process (issue 14, item 10): the model code mutates
process-wide torch state (default dtype, thread count, global generator), so every model block
holds ``ctxcore.seeding.TORCH_STATE_LOCK`` and a driver step holds it whole. Two runner threads
stepping two studies must then ask exactly what each asks alone (``run_study``), and a thread at
torch's float32 default doing model work meanwhile must not disturb them."""

from __future__ import annotations

import threading
import time

import pytest
import torch

import ctxcore
from ctxcore.spec import StudySpec
from services.api.main import start_runtime
from services.api.settings import Settings


def _spec(seed: int, name: str) -> dict:
    return {
        "name": name,
        "objective": {"name": "synthetic.smooth", "simulations": 2, "batch_size": 1},
        "contexts": [{"name": "t1", "low": 0.0, "high": 10.0},
                     {"name": "t2", "low": -1.0, "high": 1.0}],
        "variables": [{"name": "z1", "low": -1.0, "high": 1.0},
                      {"name": "z2", "low": -1.0, "high": 1.0},
                      {"name": "z3", "low": -1.0, "high": 1.0}],
        "outer": {"iterations": 3, "initial": 2},
        "inner": {"iterations": 3, "initial": 2},
        "seed": seed,
    }


@pytest.mark.timeout(300)
def test_two_studies_at_once_ask_what_each_asks_alone(tmp_path) -> None:
    specs = [_spec(1, "a"), _spec(2, "b")]
    refs = [ctxcore.run_study(StudySpec.model_validate(s)) for s in specs]
    stop = threading.Event()

    def float32_model_work() -> None:  # another caller of the model code, at float32
        from ctxcore.models.surrogate import Surrogate

        torch.set_default_dtype(torch.float32)
        try:
            while not stop.is_set():
                s = Surrogate.from_dict(refs[0].surrogate.to_dict())
                s.predict([[0.0, 0.0, 0.0]], [[5.0, 0.0]])
        finally:
            torch.set_default_dtype(torch.float64)

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'ctx.db'}", workers=0,
                        resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    noise = threading.Thread(target=float32_model_work, daemon=True)
    noise.start()
    try:
        t0 = time.monotonic()
        ids = [rt.service.create(StudySpec.model_validate(s)).id for s in specs]
        deadline = time.monotonic() + 240
        while any(rt.service.get(i).status in ("queued", "running") for i in ids):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        both = time.monotonic() - t0
        evs = [rt.service.all_evaluations(i) for i in ids]
        assert [rt.service.get(i).status for i in ids] == ["completed", "completed"]
    finally:
        stop.set()
        noise.join(30)
        rt.close()
    for got, ref in zip(evs, refs, strict=True):
        assert [e.value for e in got] == [e.value for e in ref.evaluations]
        assert [list(e.variables.values()) for e in got] == \
            [list(e.request.z) for e in ref.evaluations]
    alone = sum(r.seconds for r in refs)
    print(f"two studies at once: {both:.1f} s; one after the other (run_study): {alone:.1f} s")


def _parallel_spec(seed: int, name: str) -> dict:
    return {
        "name": name,
        "objective": {"name": "synthetic.latency", "simulations": 4, "batch_size": 2,
                      "params": {"latency": 0.02}},
        "contexts": [{"name": "t1", "low": 0.0, "high": 2.0},
                     {"name": "t2", "low": 0.0, "high": 2.0}],
        "variables": [{"name": "z1", "low": -1.0, "high": 2.0},
                      {"name": "z2", "low": -1.0, "high": 2.0}],
        "outer": {"iterations": 4, "initial": 2},
        "inner": {"iterations": 2, "initial": 2},
        "parallel": {"contexts": 2, "inner_batch": 2},
        "seed": seed,
    }


def _by_position(evaluations, key):
    return sorted(evaluations, key=key)


def _wait_done(rt, ids, timeout=240.0, until=None):
    deadline = time.monotonic() + timeout
    while any(rt.service.get(i).status in ("queued", "running") for i in ids):
        assert time.monotonic() < deadline
        if until is not None and until():
            return
        time.sleep(0.05)


@pytest.mark.timeout(400)
def test_two_parallel_studies_dispatch_batches_and_ask_what_each_asks_alone(tmp_path) -> None:
    """Two studies with parallel settings on one orchestrator (a 2-process pool): both
    complete, each with exactly the evaluations and policy of run_study alone; the stored
    order of tells is a valid restore order (a new driver rebuilt from SQL asks nothing)."""
    from ctxcore.executors import InProcessExecutor
    from services.api.orchestrator import restore_driver

    specs = [_parallel_spec(1, "a"), _parallel_spec(2, "b")]
    refs = [ctxcore.run_study(StudySpec.model_validate(s), executor=InProcessExecutor())
            for s in specs]
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'ctx.db'}", workers=2,
                        resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    try:
        ids = [rt.service.create(StudySpec.model_validate(s)).id for s in specs]
        _wait_done(rt, ids)
        assert [rt.service.get(i).status for i in ids] == ["completed", "completed"]
        evs = [rt.service.all_evaluations(i) for i in ids]
        store = rt.orchestrator.store
        drivers = [restore_driver(store, i, StudySpec.model_validate(s))
                   for i, s in zip(ids, specs, strict=True)]
        solutions = [store.solutions(i) for i in ids]
        policies = [store.policy(i) for i in ids]
    finally:
        rt.close()
    for got, ref, drv, sols, pol in zip(evs, refs, drivers, solutions, policies, strict=True):
        g = _by_position(got, key=lambda e: (e.outer, e.inner))
        r = _by_position(ref.evaluations, key=lambda e: (e.outer, e.inner))
        assert [e.value for e in g] == [e.value for e in r]
        assert [list(e.variables.values()) for e in g] == [list(e.request.z) for e in r]
        assert drv.done and drv.ask_batch() == []
        strip = lambda art: {k: v for k, v in art.items() if k != "study_id"}  # noqa: E731
        assert strip(drv.policy.artifact) == strip(ref.policy.artifact)
        assert sorted(s.outer for s in sols) == list(range(4))
        assert pol.version == ref.policy.version


@pytest.mark.timeout(400)
def test_parallel_study_resumes_after_a_shutdown_mid_batch(tmp_path) -> None:
    """Shut the orchestrator down while a batch is partly told; a new one resumes the study
    from SQL (checkpoint + told evaluations) and ends with run_study's evaluations."""
    from ctxcore.executors import InProcessExecutor

    spec = _parallel_spec(3, "r")
    ref = ctxcore.run_study(StudySpec.model_validate(spec), executor=InProcessExecutor())
    url = f"sqlite:///{tmp_path / 'ctx.db'}"
    rt = start_runtime(Settings(database_url=url, workers=2, resume_on_start=False),
                       scan_orphans=False)
    try:
        sid = rt.service.create(StudySpec.model_validate(spec)).id
        # stop once some evaluations are told but not a whole number of 4-request batches
        _wait_done(rt, [sid], until=lambda: rt.service.get(sid).progress.evaluations % 4 != 0
                   and rt.service.get(sid).progress.evaluations > 4)
        cut = rt.service.get(sid).progress.evaluations
    finally:
        rt.close()
    rt = start_runtime(Settings(database_url=url, workers=2, resume_on_start=True),
                       scan_orphans=False)
    try:
        _wait_done(rt, [sid])
        assert rt.service.get(sid).status == "completed"
        got = rt.service.all_evaluations(sid)
    finally:
        rt.close()
    print(f"cut after {cut} told evaluations")
    g = _by_position(got, key=lambda e: (e.outer, e.inner))
    r = _by_position(ref.evaluations, key=lambda e: (e.outer, e.inner))
    assert len(g) == len(r) == StudySpec.model_validate(spec).total_evaluations
    assert [e.value for e in g] == [e.value for e in r]
    assert [list(e.variables.values()) for e in g] == [list(e.request.z) for e in r]


@pytest.mark.timeout(300)
def test_the_orchestrator_dispatches_each_request_of_a_batch_as_it_is_chosen(tmp_path) -> None:
    """With an in-process executor a batch's runs end inside ``submit``, so when each request
    of a batch is dispatched as the driver chooses it, each evaluation is stored before the
    next one is even opened (dispatching once the whole batch is chosen would open all four
    of a batch first). The study is run_study's, position by position."""
    from ctxcore.executors import InProcessExecutor

    sp = StudySpec.model_validate(_parallel_spec(3, "streamed"))
    ref = ctxcore.run_study(sp, executor=InProcessExecutor())
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'ctx.db'}", workers=0,
                        resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    try:
        sid = rt.service.create(sp).id
        _wait_done(rt, [sid])
        assert rt.service.get(sid).status == "completed"
        rows = sorted(rt.orchestrator.store.all_evaluations(sid), key=lambda r: r.id)
    finally:
        rt.close()
    assert len(rows) == sp.total_evaluations == 2 + 4 * 2
    assert all(a.finished_at <= b.started_at for a, b in zip(rows, rows[1:], strict=False))
    assert [(r.outer, r.inner) for r in rows] == \
        [(e.request.outer, e.request.inner) for e in ref.evaluations]
    assert [r.z for r in rows] == [list(e.request.z) for e in ref.evaluations]
    assert [r.value for r in rows] == [e.value for e in ref.evaluations]


def test_fair_share_splits_two_batches_per_worker_process_among_the_studies() -> None:
    from services.api.orchestrator import fair_share

    assert [fair_share(8, n) for n in (0, 1, 2, 3, 16, 17)] == [16, 16, 8, 6, 1, 1]
    assert fair_share(0, 1) == 1  # no live worker yet: one batch each, so none waits unseen


def _latency_spec(name: str, simulations: int) -> dict:
    """A sequential study of 2 evaluations of ``simulations`` one-run batches of 0.1 s."""
    d = {k: v for k, v in _parallel_spec(4, name).items() if k != "parallel"}
    d["objective"] = {"name": "synthetic.latency", "simulations": simulations, "batch_size": 1,
                      "params": {"latency": 0.1}}
    return {**d, "outer": {"iterations": 1, "initial": 1},
            "inner": {"iterations": 1, "initial": 1}}


@pytest.mark.timeout(300)
def test_a_small_study_is_not_queued_behind_a_large_one(tmp_path) -> None:
    """Study ``big`` submits 100 batches of 0.1 s an evaluation to a 2-process pool; study
    ``small`` (2 batches an evaluation) is submitted once ``big`` has started. Each keeps at
    most its share in flight (2 studies, 2 processes: 2 batches each), so ``small`` completes
    before ``big`` has told its first evaluation. First come, first served, its batches would
    wait behind the 100 (about 5 s): measured before the share, ``small`` ended after
    ``big``'s first evaluation. ``small`` is run_study's."""
    specs = {"big": _latency_spec("big", 100), "small": _latency_spec("small", 2)}
    ref = ctxcore.run_study(StudySpec.model_validate(specs["small"]))
    settings = Settings(database_url=f"sqlite:///{tmp_path / 'ctx.db'}", workers=2,
                        resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    try:
        big = rt.service.create(StudySpec.model_validate(specs["big"])).id
        _wait_done(rt, [big], until=lambda: rt.service.get(big).progress.simulations >= 4)
        small = rt.service.create(StudySpec.model_validate(specs["small"])).id
        _wait_done(rt, [big, small])
        rows = {k: sorted(rt.orchestrator.store.all_evaluations(i), key=lambda r: r.seq)
                for k, i in (("big", big), ("small", small))}
        ended = rt.service.get(small).finished_at
        statuses = [rt.service.get(i).status for i in (big, small)]
    finally:
        rt.close()
    assert statuses == ["completed", "completed"]
    naive = lambda t: t.replace(tzinfo=None)  # noqa: E731 - SQLite drops the zone
    lead = (naive(rows["big"][0].finished_at) - naive(ended)).total_seconds()
    print(f"small ended {lead:.1f} s before big's first evaluation")
    assert lead > 0
    assert [r.value for r in rows["small"]] == [e.value for e in ref.evaluations]
    assert [r.status for r in rows["big"]] == ["done", "done"]
