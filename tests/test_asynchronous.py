"""``parallel.mode: asynchronous`` (issue 15): up to P·q requests always in flight, each value
applied the moment it is told (the hyperparameters refitted once per P·q values, a
context's last value included in the count), a new request asked into the freed slot. The
points depend on the order of tells, so determinism is stated for a given order, and restore
puts the requests in flight back, the same points."""

from __future__ import annotations

import time

import numpy as np
import pytest
from service_fixtures import db_url, pg_url  # noqa: F401
from test_parallel import constrained_spec, spec_2d, value_of
from test_two_studies import _parallel_spec, _wait_done

import ctxcore
from ctxcore import StudyDriver, StudySpec
from ctxcore.driver import Observation
from ctxcore.errors import StudyStateError
from ctxcore.executors import ProcessPoolExecutor

ASYNC = {"contexts": 2, "inner_batch": 2, "mode": "asynchronous"}


def lowest_z(batch):
    """A tell order that is a function of what is in flight (not of time): the request
    with the smallest first variable ends first."""
    return min(batch, key=lambda r: (r.z[0], r.outer, r.inner))


def newest(batch):
    return batch[-1]


def drive(d: StudyDriver, pick=lowest_z, n: int | None = None, check=None
          ) -> list[Observation]:
    told: list[Observation] = []
    while not d.done and (n is None or len(told) < n):
        flight = d.ask_batch()
        if check is not None:
            check(d, flight)
        req = pick(flight)
        value = value_of(req)
        d.tell(req, value)
        told.append(Observation(req, value))
    return told


def test_p_times_q_requests_stay_in_flight_and_every_position_is_asked_once():
    sp = spec_2d(parallel=ASYNC)
    sizes: list[int] = []

    def check(d, flight):
        sizes.append(len(flight))
        per: dict[int, int] = {}
        for r in flight:
            per[r.outer] = per.get(r.outer, 0) + 1
        assert all(n <= 2 for n in per.values())  # at most q per context
        assert len(set((r.outer, r.inner) for r in flight)) == len(flight)

    d = StudyDriver(sp)
    told = drive(d, check=check)
    positions = sorted((o.request.outer, o.request.inner) for o in told)
    assert positions == [(j, k) for j in range(5) for k in range(sp.inner_total(j))]
    assert len(told) == sp.total_evaluations == 23
    # full until the last contexts' last positions are asked: 23 - 4 + 1 = 20 tells at 4
    assert sizes == [4] * 20 + [3, 2, 1]
    assert sorted(s.outer for s in d.solutions) == list(range(5)) and d.policy is not None
    assert d.done and d.ask_batch() == [] and d.ask() is None


def test_each_value_is_applied_at_once_and_the_freed_slot_asked_with_it():
    sp = spec_2d(parallel=ASYNC)
    d = StudyDriver(sp)
    first = d.ask_batch()
    assert len(first) == 4 and d.surrogate.n == 0
    assert [(r.outer, r.inner) for r in first] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    d.tell(first[2], value_of(first[2]))
    assert d.surrogate.n == 1 and d.surrogate.params is not None  # applied and fitted at once
    again = d.ask_batch()  # the three still in flight and one new request
    assert again[:3] == [first[0], first[1], first[3]] and len(again) == 4
    assert (again[3].outer, again[3].inner) == (1, 2)  # context 0 has q = 2 in flight
    with pytest.raises(StudyStateError, match="in flight"):
        d.tell(first[2], 1.0)
    # conditioned on at once, hyperparameters refitted once per P·q = 4 values
    fitted = d.surrogate.params
    for i in range(4):
        req = next(r for r in d.ask_batch() if r.outer == 0)
        d.tell(req, value_of(req))
        assert d.surrogate.n == 2 + i
        assert (d.surrogate.params is fitted) == (i < 3)
    told, fitted = 5, d.surrogate.params
    while not d.solutions:  # context 1's values first: it finishes, context 0 still runs
        req = next(r for r in d.ask_batch() if r.outer == 1)
        d.tell(req, value_of(req))
        told += 1
        # no refit at its last value either (3 values since the refit): conditioned on, and
        # z* from the hyperparameters the GP has
        assert d.surrogate.params is fitted and d.surrogate.n == told
    assert d.solutions[0].outer == 1 and d.policy_version == 1 and told == 8
    assert d.position == (0, 4)  # the oldest running context, four of its values told
    req = d.ask_batch()[0]
    d.tell(req, value_of(req))
    assert d.surrogate.params is not fitted  # the fourth value since the refit


@pytest.fixture(scope="module")
def uninterrupted():
    """One asynchronous study driven whole, tells in the order of the requests (``drive``)."""
    sp = spec_2d(parallel=ASYNC)
    d = StudyDriver(sp)
    return drive(d), d.policy.to_json()


def test_the_same_order_of_tells_gives_the_same_study_another_order_another(uninterrupted):
    sp = spec_2d(parallel=ASYNC)
    ta, policy_a = uninterrupted
    b, c = StudyDriver(sp), StudyDriver(sp)
    tb, tc = drive(b), drive(c, pick=newest)
    assert [o.request for o in ta] == [o.request for o in tb]
    assert policy_a == b.policy.to_json()
    za = {(o.request.outer, o.request.inner): o.request.z for o in ta}
    zc = {(o.request.outer, o.request.inner): o.request.z for o in tc}
    first = [(r.outer, r.inner) for r in StudyDriver(sp).ask_batch()]
    assert [za[p] for p in first] == [zc[p] for p in first]  # asked before any tell
    assert za != zc and za.keys() == zc.keys()
    assert len(tc) == sp.total_evaluations


@pytest.mark.parametrize("m", [3, 9, 16])
def test_restore_with_requests_in_flight_goes_on_as_the_uninterrupted_study(m, uninterrupted):
    """Cut after m tells: the told values (in their order) plus the requests in flight (in
    their order) restore, by replay or from the checkpoint, a driver that asks the rest
    exactly as the uninterrupted study did with the same order of tells."""
    sp = spec_2d(parallel=ASYNC)
    full, policy = uninterrupted
    first = StudyDriver(sp)
    head = drive(first, n=m)
    flight, checkpoint = first.untold, first.checkpoint()
    assert len(flight) == 3  # cut after a tell, before its freed slot is asked
    for d in (StudyDriver.restore(sp, head, in_flight=flight),
              StudyDriver.restore(sp, head, checkpoint, in_flight=flight)):
        assert d.untold == flight and d.position == first.position
        assert [o.request for o in d.history] == [o.request for o in head]
        rest = drive(d)
        assert [o.request for o in rest] == [o.request for o in full[m:]]
        assert d.policy.to_json() == policy


def test_restore_refuses_what_cannot_be_the_study():
    sp = spec_2d(parallel=ASYNC)
    d = StudyDriver(sp)
    head = drive(d, n=6)
    flight = d.untold
    with pytest.raises(StudyStateError, match="two stored evaluations"):
        StudyDriver.restore(sp, head, in_flight=flight + flight[:1])
    later = [r for r in flight if r.outer == 1]
    with pytest.raises(StudyStateError, match=r"contexts \[0\] have no stored evaluation"):
        StudyDriver.restore(sp, [], in_flight=later)
    with pytest.raises(StudyStateError, match="asynchronous"):
        StudyDriver.restore(spec_2d(), [], in_flight=flight)
    moved = [Observation(o.request.__class__(o.request.outer, o.request.inner, (1.5, 1.5),
                                             o.request.z, o.request.seeds, o.request.kind),
                         o.value) if i == 1 else o for i, o in enumerate(head)]
    with pytest.raises(StudyStateError, match="another context"):
        StudyDriver.restore(sp, moved)


def test_failed_evaluations_and_constraints_run_asynchronously():
    """qLogNEI with a constraint and X_pending from every request in flight; a failed
    evaluation counts as told and enters no GP; the told order restores the policy."""
    from reliability_objectives import constrained

    from ctxcore.executors import aggregate, summarize_runs

    sp = constrained_spec(ASYNC)
    d = StudyDriver(sp)
    told: list[Observation] = []
    while not d.done:
        flight = d.ask_batch()
        nei = [r.z for r in flight if r.kind == "qlognei"]
        for a, b in zip(nei, nei[1:], strict=False):  # X_pending: distinct points
            assert not np.allclose(a, b, atol=1e-4)
        r = lowest_z(flight)
        if len(told) == 5:
            d.tell(r, None)
            told.append(Observation(r, None))
            continue
        runs = [constrained(np.array(r.z), np.array(r.theta), s) for s in r.seeds]
        summary = summarize_runs(runs)
        d.tell(r, aggregate(runs), None, summary)
        told.append(Observation(r, aggregate(runs), None, summary))
    assert len(told) == sp.total_evaluations and d.surrogate.n == len(told) - 1
    assert {o.request.kind for o in told} == {"sobol", "qlognei"}
    assert len(d.solutions) == 3 and all(s.z[0] <= 0.3 + 1e-9 for s in d.solutions)
    assert StudyDriver.restore(sp, told).policy.to_json() == d.policy.to_json()
    assert StudyDriver.restore(sp, told, d.checkpoint()).policy.to_json() == d.policy.to_json()


@pytest.mark.timeout(300)
def test_run_study_keeps_the_workers_busy_and_its_tells_replay_to_its_policy():
    """run_study on a 2-process pool: every position once, at most P·q in flight, and the
    evaluations in their order of tells restore (replaying every fit) the study's policy."""
    sp = spec_2d(parallel=ASYNC,
                 objective={"params": {"latency": 0.05, "noise_sd": 0.01}})
    with ProcessPoolExecutor(2) as ex:
        t0 = time.perf_counter()
        res = ctxcore.run_study(sp, executor=ex)
        wall = time.perf_counter() - t0
    assert len(res.evaluations) == sp.total_evaluations
    assert sorted((e.outer, e.inner) for e in res.evaluations) == \
        [(j, k) for j in range(5) for k in range(sp.inner_total(j))]
    obs = [Observation(e.request, e.value, e.variance) for e in res.evaluations]
    replayed = StudyDriver.restore(sp, obs)
    assert replayed.done and replayed.policy.to_json() == res.policy.to_json()
    print(f"asynchronous run_study: {wall:.1f} s")


def _service_spec(seed: int) -> dict:
    d = _parallel_spec(seed, "async")
    d["objective"]["params"] = {"latency": 0.3}
    d["inner"] = {"iterations": 4, "initial": 2}
    d["parallel"] = ASYNC
    return d


@pytest.mark.timeout(600)
def test_the_orchestrator_resumes_an_asynchronous_study_with_its_requests_in_flight(
        db_url, tmp_path):  # noqa: F811
    """Pause the study mid-flight (on a 2-process pool) and resume it, then shut the
    orchestrator down mid-study; a new one resumes it from SQL. Each time the evaluations
    open at the cut are taken up again (the same rows and points, their stored batches
    kept), every position is told once, and the stored order of tells replays (every fit
    refitted) to the policy the service published."""
    from services.api.db import Database
    from services.api.main import start_runtime
    from services.api.orchestrator import restore_driver
    from services.api.settings import Settings
    from services.api.store import Store

    sp = StudySpec.model_validate(_service_spec(6))
    rt = start_runtime(Settings(database_url=db_url, workers=2, resume_on_start=False),
                       scan_orphans=False)
    try:
        sid = rt.service.create(sp).id
        _wait_done(rt, [sid], until=lambda: rt.service.get(sid).progress.evaluations >= 2)
        assert rt.service.pause(sid).status == "paused"
        deadline = time.monotonic() + 60
        while rt.orchestrator.runner(sid) is not None:  # it stops at once, mid-flight
            assert time.monotonic() < deadline
            time.sleep(0.05)
        paused = rt.orchestrator.store.running_requests(sid)
        at_pause = rt.service.get(sid).progress.evaluations
        assert paused and rt.service.get(sid).status == "paused"
        assert at_pause + 3 < sp.total_evaluations  # the cut below is mid-study
        assert rt.service.resume(sid).status in ("queued", "running")
        # a new runner has taken it up (and set it running) once more values are told
        _wait_done(rt, [sid],
                   until=lambda: rt.service.get(sid).progress.evaluations >= at_pause + 3)
        assert rt.service.get(sid).status == "running"
    finally:
        rt.close()
    db = Database(db_url)
    try:
        store = Store(db)
        cut = {r.id: (r.outer, r.inner, r.z) for r in store.all_evaluations(sid)
               if r.status == "running"}
        told_at_cut = len(store.told_evaluations(sid))
    finally:
        db.dispose()
    assert cut and told_at_cut >= at_pause + 3
    rt = start_runtime(Settings(database_url=db_url, workers=2, resume_on_start=True),
                       scan_orphans=False)
    try:
        _wait_done(rt, [sid])
        assert rt.service.get(sid).status == "completed"
        store = rt.orchestrator.store
        rows = store.all_evaluations(sid)
        obs, _ = store.told_observations(sid)
        served = store.policy(sid)
        restored = restore_driver(store, sid, sp)
    finally:
        rt.close()
    assert len(rows) == sp.total_evaluations and all(r.status == "done" for r in rows)
    assert sorted((r.outer, r.inner) for r in rows) == \
        [(j, k) for j in range(4) for k in range(sp.inner_total(j))]
    by_id = {r.id: (r.outer, r.inner, r.z) for r in rows}
    assert all(by_id.get(i) == v for i, v in cut.items())  # taken up, not replaced
    requests = {(r.outer, r.inner): r.z for r in rows}
    assert all(requests[(q.outer, q.inner)] == list(q.z) for q in paused)
    replayed = StudyDriver.restore(sp, obs)  # no checkpoint: every fit again, in tell order
    strip = lambda art: {k: v for k, v in art.items() if k != "study_id"}  # noqa: E731
    assert replayed.done and strip(replayed.policy.artifact) == strip(served.artifact)
    assert restored.done and strip(restored.policy.artifact) == strip(served.artifact)
    print(f"cut with {len(cut)} in flight after {told_at_cut} told")


def test_gp_s_refits_while_p_contexts_remain_and_at_the_last_solution():
    """The solution model's hyperparameters are refitted at the first solution, while at
    least P contexts remain unfinished, and at the last; the P − 1 finishes before the last
    only condition GP_s on their solution (params kept, data added) and publish the policy
    from that exact posterior."""
    sp = spec_2d(parallel=ASYNC)  # 5 contexts, P = 2
    d = StudyDriver(sp)
    refits: list[bool] = []
    while not d.done:
        before_params, before_n = d.solution_model.params, d.solution_model.n
        req = lowest_z(d.ask_batch())
        d.tell(req, value_of(req))
        if d.solution_model.n == before_n:
            continue
        refits.append(d.solution_model.params is not before_params)
        sol = d.solutions[-1]
        assert d.policy_version == len(d.solutions)
        # the served policy is GP_s on every solution so far, with the params it holds
        mean, _ = d.solution_model.posterior(np.array([sol.theta]))
        np.testing.assert_allclose(d.policy.predict(list(sol.theta)).mean, mean[0],
                                   rtol=1e-9, atol=1e-9)
    # remaining after each solution: 4, 3, 2, 1, 0 against P = 2: only the fourth skips
    assert refits == [True, True, True, False, True]
