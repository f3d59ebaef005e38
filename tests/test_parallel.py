"""Several pending requests per study (``parallel``): the batch schedule, determinism whatever
the order of tells, restore with a partly told batch, q-batch and joint-context acquisition,
and the spec's limits."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from ctxcore import StudyDriver, StudySpec
from ctxcore.driver import Observation, batch_schedule
from ctxcore.errors import SpecError, StudyStateError
from ctxcore.executors import aggregate
from ctxcore.objectives import get


def spec_2d(**over) -> StudySpec:
    d = {
        "name": "par",
        "objective": {"name": "synthetic.latency", "simulations": 2, "batch_size": 1,
                      "params": {"latency": 0.0, "noise_sd": 0.01}},
        "contexts": [{"name": "t1", "low": 0, "high": 2}, {"name": "t2", "low": 0, "high": 2}],
        "variables": [{"name": "z1", "low": -1, "high": 2}, {"name": "z2", "low": -1, "high": 2}],
        "outer": {"iterations": 5, "initial": 2},
        "inner": {"iterations": 4, "initial": 3},
        "parallel": {"contexts": 2, "inner_batch": 2},
        "seed": 4,
    }
    for key, val in over.items():
        d[key] = {**d.get(key, {}), **val} if isinstance(val, dict) else val
    return StudySpec.model_validate(d)


def value_of(req) -> float:
    f = get("synthetic.latency", latency=0.0, noise_sd=0.01)
    return aggregate([f(req.z, req.theta, s) for s in req.seeds])


def drive(driver: StudyDriver, order=lambda batch: batch, n: int | None = None
          ) -> list[Observation]:
    """Tell every batch in ``order``; stop after ``n`` tells (mid-batch allowed)."""
    told: list[Observation] = []
    while batch := driver.ask_batch():
        for req in order([r for r in batch if r in driver.untold]):
            if n is not None and len(told) >= n:
                return told
            value = value_of(req)
            driver.tell(req, value)
            told.append(Observation(req, value))
    return told


def reverse(batch):
    return batch[::-1]


def test_schedule_covers_every_position_once_within_the_limits():
    for P, q in [(1, 1), (2, 2), (3, 1), (1, 3), (5, 4)]:
        sp = spec_2d(parallel={"contexts": P, "inner_batch": q})
        sched = batch_schedule(sp)
        flat = [p for b in sched for p in b]
        expected = [(j, k) for j in range(5) for k in range(sp.inner_total(j))]
        assert sorted(flat) == expected and len(flat) == sp.total_evaluations
        for b in sched:
            per = {}
            for j, k in b:
                per.setdefault(j, []).append(k)
            assert len(per) <= P and all(len(ks) <= q for ks in per.values())
            assert len(b) == min(P * q, len(b))
        for j in range(5):  # each context's steps in order, batch after batch
            assert [k for b in sched for jj, k in b if jj == j] == list(range(sp.inner_total(j)))
    seq = batch_schedule(spec_2d(parallel={"contexts": 1, "inner_batch": 1}))
    assert all(len(b) == 1 for b in seq)
    # P = 2, q = 2 on 5 contexts of 4 steps (7 for the first): 6 batches, the first two full
    sched = batch_schedule(spec_2d())
    assert sched[0] == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert sched[1] == [(0, 2), (0, 3), (1, 2), (1, 3)]
    assert sched[2] == [(0, 4), (0, 5), (2, 0), (2, 1)]  # context 1 done: context 2 starts


def test_default_parallel_is_the_sequential_driver():
    small = {"outer": {"iterations": 2, "initial": 1}, "inner": {"iterations": 3, "initial": 3}}
    a = StudyDriver(spec_2d(parallel={"contexts": 1, "inner_batch": 1}, **small))
    assert not a.batched and a.ask_batch() == [a.ask()]
    d = spec_2d(**small).model_dump()
    d.pop("parallel")
    b = StudyDriver(StudySpec.model_validate(d))
    ta, tb = drive(a), drive(b)
    assert [o.request for o in ta] == [o.request for o in tb]
    assert a.policy.to_json() == b.policy.to_json()


def test_requests_do_not_depend_on_the_order_of_tells():
    sp = spec_2d()
    a, b = StudyDriver(sp), StudyDriver(sp)
    ta = drive(a)
    rng = np.random.default_rng(0)
    tb = drive(b, order=lambda batch: [batch[i] for i in rng.permutation(len(batch))])
    assert len(ta) == len(tb) == sp.total_evaluations == 3 + 5 * 4
    key = lambda o: (o.request.outer, o.request.inner)  # noqa: E731
    assert [o.request for o in sorted(ta, key=key)] == [o.request for o in sorted(tb, key=key)]
    assert [o.request for o in ta] != [o.request for o in tb]  # the tells were reordered
    assert a.policy.to_json() == b.policy.to_json()
    assert a.policy_version == b.policy_version == len(a.solutions) == 5
    assert sorted(s.outer for s in a.solutions) == list(range(5))


def test_a_batch_is_idempotent_and_refits_once():
    sp = spec_2d()
    d = StudyDriver(sp)
    first = d.ask_batch()
    assert d.ask_batch() == first and len(first) == 4
    assert d.ask() == first[0]
    params = d.surrogate.params
    r = d.tell(first[2], value_of(first[2]))
    assert not r.batch_complete and d.surrogate.n == 0 and d.surrogate.params is params
    assert d.ask() == first[0] and d.untold == [first[0], first[1], first[3]]
    with pytest.raises(StudyStateError, match="already told"):
        d.tell(first[2], 1.0)
    for req in (first[3], first[0]):
        d.tell(req, value_of(req))
    last = d.tell(first[1], value_of(first[1]))
    assert last.batch_complete and d.surrogate.n == 4 and d.surrogate.params is not None
    # the data enter in the batch's order, whatever the order of the tells
    np.testing.assert_allclose(np.array(d.surrogate.X)[:, :2],
                               np.array([sp.variable_box.to_unit(r.z) for r in first]))
    with pytest.raises(StudyStateError, match="awaits"):
        d.tell(first[0], 1.0)
    with pytest.raises(StudyStateError, match="not finite"):
        d.tell(d.ask(), float("inf"))


def test_stream_chooses_one_request_per_draw_and_tells_between_draws_change_nothing():
    sp = spec_2d()
    a, b = StudyDriver(sp), StudyDriver(sp)
    ta = drive(a)  # ask_batch, then the tells in the batch's order
    stream = b.stream()
    first = next(stream)
    assert b.untold == [first]  # one request chosen: its batches can run while the rest is
    r = b.tell(first, value_of(first))  # told before the rest of its batch is even chosen
    assert not r.batch_complete and b.surrogate.n == 0 and b.untold == []
    told = [Observation(first, value_of(first))]
    while not b.done:
        for req in (stream if len(told) == 1 else b.stream()):
            assert b.untold[-1] == req  # the request drawn is the last chosen
            value = value_of(req)
            b.tell(req, value)
            told.append(Observation(req, value))
    assert [o.request for o in told] == [o.request for o in ta]
    assert b.policy.to_json() == a.policy.to_json()


def test_a_stream_left_mid_batch_resumes_and_ask_batch_completes_it():
    sp = spec_2d()
    ref = StudyDriver(sp).ask_batch()
    d = StudyDriver(sp)
    stream = d.stream()
    r0, r1 = next(stream), next(stream)
    d.tell(r1, value_of(r1))
    assert [r0, r1] == ref[:2]
    assert list(d.stream()) == [r0, ref[2], ref[3]]  # the told one skipped, the rest chosen
    assert d.ask_batch() == ref and d.untold == [r0, ref[2], ref[3]]
    assert list(stream) == ref[2:]  # the first stream goes on where it was, choosing nothing


def test_q_points_of_one_context_differ_and_the_believer_shrinks_variance_only():
    sp = spec_2d(outer={"iterations": 2, "initial": 1}, parallel={"contexts": 1, "inner_batch": 3},
                 inner={"iterations": 6, "initial": 3})
    d = StudyDriver(sp)
    drive(d, n=3)  # the three Sobol points: one batch
    batch = d.ask_batch()
    assert [r.kind for r in batch] == ["ucb"] * 3 and len({r.theta for r in batch}) == 1
    zs = np.array([r.z for r in batch])
    assert min(np.linalg.norm(zs[i] - zs[j]) for i in range(3) for j in range(i)) > 1e-3
    # the first point is the plain UCB argmax; the believer keeps the mean, shrinks the variance
    theta = np.array(batch[0].theta)
    from ctxcore.driver import derive
    plain = d.surrogate.ucb_argmax(theta, sp.inner.beta, seed=derive(sp.seed, "ucb", 0, 3))
    np.testing.assert_allclose(plain, batch[0].z, atol=1e-12)
    believer = d.surrogate.believing([(zs[0], theta)])
    m0, v0 = d.surrogate.predict(zs[:1], theta)
    m1, v1 = believer.predict(zs[:1], theta)
    assert v1[0] < 0.5 * v0[0]
    assert abs(m1[0] - m0[0]) < 0.05 * np.sqrt(v0[0]) + 1e-6


def test_parallel_contexts_are_chosen_jointly():
    """Once a solution exists, the contexts chosen in one batch differ: the second is chosen
    with the first believed solved (log-det drops there)."""
    sp = spec_2d(outer={"iterations": 6, "initial": 1}, parallel={"contexts": 3, "inner_batch": 1},
                 inner={"iterations": 2, "initial": 2})
    d = StudyDriver(sp)
    starts: list[list] = []
    while batch := d.ask_batch():
        new = [r for r in batch if r.inner == 0]
        if len(new) > 1 and d.solutions:
            starts.append([np.array(r.theta) for r in new])
        for r in batch:
            d.tell(r, value_of(r))
    assert starts, "no batch started two contexts after a solution"
    for thetas in starts:
        for i in range(len(thetas)):
            for j in range(i):
                assert np.linalg.norm(thetas[i] - thetas[j]) > 0.05
    assert len({s.theta for s in d.solutions}) == 6


@functools.cache
def reversed_study() -> tuple[list[Observation], str]:
    """The uninterrupted study told batch by batch in reverse order: its tells and policy."""
    d = StudyDriver(spec_2d())
    return drive(d, order=reverse), d.policy.to_json()


@pytest.mark.parametrize("m", [3, 4, 9])
def test_restore_with_a_partly_told_batch_gives_the_same_study(m):
    """Cut after m tells (4: a batch boundary; mid-batch otherwise), told in reverse order:
    replay and checkpoint restores ask the rest exactly as the uninterrupted study."""
    sp = spec_2d()
    full, policy = reversed_study()
    first = StudyDriver(sp)
    drive(first, order=reverse, n=m)
    untold = first.untold if first._batch is not None else first.ask_batch()
    for d in (StudyDriver.restore(sp, full[:m]),
              StudyDriver.restore(sp, full[:m], first.checkpoint())):
        assert d.untold == untold or (not d.untold and d.ask_batch() == untold)
        assert [o.request for o in d.history] == [o.request for o in full[:m]]
        rest = drive(d, order=reverse)
        assert [o.request for o in rest] == [o.request for o in full[m:]]
        assert d.policy.to_json() == policy


def test_restore_from_a_checkpoint_takes_the_told_requests_of_a_partly_told_batch_as_stored(
        monkeypatch):
    """An orchestrator on another machine resumes a study cut inside a batch. The other
    machine's acquisition chose (0, 3) a little differently (another CPU's BLAS rounds a fit
    differently; emulated here by shifting that one argmax): the restore takes the told
    request as stored, chooses the batch's untold ones with it pending, and the study goes
    on exactly as the uninterrupted one on the other machine. Replay without a checkpoint
    refits everything on this machine and still refuses it, saying why."""
    from ctxcore.models.surrogate import Surrogate
    from ctxcore.seeding import derive

    sp = spec_2d()
    assert batch_schedule(sp)[1] == [(0, 2), (0, 3), (1, 2), (1, 3)]
    here = Surrogate.ucb_argmax
    shifted = derive(sp.seed, "ucb", 0, 3)

    def other_machine(self, theta, beta, seed, *args, **kwargs):
        z = here(self, theta, beta, seed, *args, **kwargs)
        return z + np.where(z > 0.5, -0.05, 0.05) if seed == shifted else z  # inside the box

    monkeypatch.setattr(Surrogate, "ucb_argmax", other_machine)
    there = StudyDriver(sp)
    told = drive(there, n=6)  # batch 1 told up to (0, 3), the shifted point
    checkpoint = there.checkpoint()
    rest_there = drive(there)
    monkeypatch.setattr(Surrogate, "ucb_argmax", here)
    assert told[-1].request.kind == "ucb" and (told[-1].request.outer,
                                               told[-1].request.inner) == (0, 3)
    # this machine chooses (0, 3) elsewhere: the told point is not what it would ask
    here_driver = StudyDriver(sp)
    assert [o.request for o in drive(here_driver, n=4)] == [o.request for o in told[:4]]
    assert not np.allclose(here_driver.ask_batch()[1].z, told[5].request.z, atol=1e-3)

    d = StudyDriver.restore(sp, told, checkpoint)
    assert d.ask_batch()[:2] == [o.request for o in told[4:]]
    rest = drive(d)
    assert [o.request for o in rest] == [o.request for o in rest_there]
    assert [o.value for o in rest] == [o.value for o in rest_there]
    assert d.policy.to_json() == there.policy.to_json()

    with pytest.raises(StudyStateError, match="another CPU"):
        StudyDriver.restore(sp, told)
    # what the spec alone sets is still checked: a told request with other seeds is refused
    bad = Observation(dataclasses.replace(told[4].request, seeds=(1, 2)), told[4].value)
    with pytest.raises(StudyStateError, match="seeds or a context"):
        StudyDriver.restore(sp, told[:4] + [bad, told[5]], checkpoint)


def test_restore_rejects_an_observation_outside_the_batch():
    sp = spec_2d()
    full = drive(StudyDriver(sp))
    with pytest.raises(StudyStateError, match="not in the batch"):
        StudyDriver.restore(sp, [full[0], full[5]])
    with pytest.raises(StudyStateError, match="not what this spec asks"):
        StudyDriver.restore(spec_2d(seed=9), full[:2])


def test_failed_evaluations_in_a_batch_are_skipped():
    sp = spec_2d()
    d = StudyDriver(sp)
    batch = d.ask_batch()
    d.tell(batch[0], None)
    for r in batch[1:]:
        d.tell(r, value_of(r))
    assert d.surrogate.n == 3
    rest = drive(d)
    assert len(rest) == sp.total_evaluations - 4 and len(d.solutions) == 5


@pytest.mark.parametrize("sampling", ["trace", "ipv", "random", "grid"])
def test_every_parallel_sampling_rule_runs(sampling):
    over = {"outputs": "independent"} if sampling == "ipv" else {}
    sp = spec_2d(outer={"iterations": 4, "initial": 1, "sampling": sampling},
                 inner={"iterations": 2, "initial": 2}, solution_model=over,
                 parallel={"contexts": 2, "inner_batch": 1})
    d = StudyDriver(sp)
    drive(d)
    assert len(d.solutions) == 4
    for s in d.solutions:
        assert all(0 <= t <= 2 for t in s.theta)


def constrained_spec(parallel: dict | None = None, **inner) -> StudySpec:
    """A small constrained study (``g <= 0.3``) with qLogNEI, the given ``parallel`` (default
    sequential) and ``inner`` settings."""
    return StudySpec.model_validate({
        "name": "c", "objective": {"name": "tests.reliability_objectives:constrained",
                                   "simulations": 2, "batch_size": 2, "outcomes": {"g": {}},
                                   "constraints": ["g <= 0.3"]},
        "contexts": [{"name": "t", "low": 0, "high": 2}],
        "variables": [{"name": "z", "low": -1, "high": 2}],
        "outer": {"iterations": 3, "initial": 2},
        "inner": {"iterations": 4, "initial": 4, "acquisition": "qlognei",
                  "returns": "best_evaluated_mean", **inner},
        "parallel": parallel or {}, "seed": 2})


def test_constrained_qlognei_batches_run_and_restore():
    from reliability_objectives import constrained

    sp = constrained_spec({"contexts": 2, "inner_batch": 2})
    from ctxcore.executors import summarize_runs

    d = StudyDriver(sp)
    told = []
    while batch := d.ask_batch():
        zs = [r.z for r in batch if r.kind == "qlognei" and r.outer == batch[-1].outer]
        if len(zs) == 2:
            assert not np.allclose(zs[0], zs[1], atol=1e-4)  # X_pending: two points
        for r in reversed(batch):
            runs = [constrained(np.array(r.z), np.array(r.theta), s) for s in r.seeds]
            summary = summarize_runs(runs)
            d.tell(r, aggregate(runs), None, summary)
            told.append(Observation(r, aggregate(runs), None, summary))
    assert len(d.solutions) == 3
    for sol in d.solutions:
        assert sol.z[0] <= 0.3 + 1e-9
    assert StudyDriver.restore(sp, told).policy.to_json() == d.policy.to_json()
    assert StudyDriver.restore(sp, told, d.checkpoint()).policy.to_json() == d.policy.to_json()


@pytest.mark.parametrize("over, field", [
    ({"parallel": {"contexts": 6}}, "parallel.contexts (6) must be <= outer.iterations (5)"),
    ({"parallel": {"inner_batch": 5}}, "parallel.inner_batch (5) must be <= inner.iterations"),
    ({"parallel": {"contexts": 0}}, "parallel.contexts"),
    ({"parallel": {"inner_batch": 0}}, "parallel.inner_batch"),
    ({"parallel": {"contexts": 65}, "outer": {"iterations": 100}}, "parallel.contexts"),
    ({"parallel": {"inner_batch": 33}, "inner": {"iterations": 100}}, "parallel.inner_batch"),
    ({"parallel": {"workers": 3}}, "parallel.workers"),
    ({"outer": {"sampling": "regret"}}, "parallel.contexts > 1 does not go with"),
    ({"parallel": {"contexts": 1, "inner_batch": 1, "mode": "asynchronous"}},
     "parallel.mode 'asynchronous' needs parallel.contexts or parallel.inner_batch above 1"),
    ({"parallel": {"mode": "eventually"}}, "parallel.mode"),
])
def test_bad_parallel_settings_name_the_field(over, field):
    d = spec_2d().model_dump()
    for key, val in over.items():
        d[key] = {**d.get(key, {}), **val}
    with pytest.raises(SpecError, match=field.replace("(", r"\(").replace(")", r"\)")):
        StudySpec.parse(d)


# -- run_study dispatches a whole batch ---------------------------------------------------------
def test_run_study_dispatches_batches_and_equals_the_driver_by_hand():
    import ctxcore
    from ctxcore.executors import ProcessPoolExecutor

    sp = spec_2d(objective={"simulations": 4, "batch_size": 2,
                            "params": {"latency": 0.02, "noise_sd": 0.01}},
                 outer={"iterations": 3, "initial": 2}, inner={"iterations": 2, "initial": 2})
    seen: list[int] = []
    with ProcessPoolExecutor(2) as pool:
        res = ctxcore.run_study(sp, executor=pool,
                                progress=lambda d, ev: seen.append(len(d.untold)))
    assert len(res.evaluations) == sp.total_evaluations == 2 + 3 * 2
    assert all(e.status == "done" and len(e.runs) == 4 for e in res.evaluations)
    # the driver by hand, told the same values in batch order: the same points and policy
    f = get("synthetic.latency", latency=0.0, noise_sd=0.01)
    d = StudyDriver(sp)
    asked = []
    while batch := d.ask_batch():
        for r in batch:
            d.tell(r, aggregate([f(r.z, r.theta, s) for s in r.seeds]))
            asked.append(r)
    key = lambda r: (r.outer, r.inner)  # noqa: E731
    assert sorted(asked, key=key) == sorted((e.request for e in res.evaluations), key=key)
    for e in res.evaluations:
        assert e.value == pytest.approx(aggregate([f(e.request.z, e.request.theta, s)
                                                   for s in e.request.seeds]), abs=1e-12)
    assert res.policy.to_json() == d.policy.to_json()
    assert 0 in seen and max(seen) >= 1  # told one by one, the batch pending in between


def test_run_study_batch_with_a_failing_request_fails_only_that_one():
    import ctxcore

    sp = StudySpec.model_validate({
        "name": "f", "objective": {"name": "tests.test_driver:_raising_objective",
                                   "simulations": 2, "batch_size": 1},
        "contexts": [{"name": "t", "low": 0, "high": 2}],
        "variables": [{"name": "z", "low": -1, "high": 2}],
        "outer": {"iterations": 2, "initial": 1}, "inner": {"iterations": 2, "initial": 4},
        "parallel": {"contexts": 2, "inner_batch": 2}, "seed": 1})
    res = ctxcore.run_study(sp, attempts=2)
    failed = [e for e in res.evaluations if e.status == "failed"]
    done = [e for e in res.evaluations if e.status == "done"]
    assert len(failed) + len(done) == sp.total_evaluations
    assert failed and done
    assert all(e.request.z[0] > 1.0 and "simulator diverged" in e.error for e in failed)
    assert all(e.request.z[0] <= 1.0 and e.value == pytest.approx(
        float(e.request.z[0]) ** 2) for e in done)
