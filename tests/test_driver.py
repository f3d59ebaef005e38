"""The ask/tell driver (Alg. 1–2): convergence, determinism, resume, failure paths."""

from __future__ import annotations

import numpy as np
import pytest

import ctxcore
from ctxcore import StudyDriver, StudySpec
from ctxcore.driver import Observation
from ctxcore.errors import StudyStateError
from ctxcore.executors import (
    Batch,
    InProcessExecutor,
    ProcessPoolExecutor,
    aggregate,
    results_of,
    split_batches,
)
from ctxcore.objectives import get
from ctxcore.runner import BatchRunner, Job, MemorySink


def spec_1d(**over) -> StudySpec:
    d = {
        "name": "q1d",
        "objective": {"name": "synthetic.quadratic1d", "simulations": 2, "batch_size": 1,
                      "params": {"noise_sd": 0.01}},
        "contexts": [{"name": "t", "low": 0, "high": 2}],
        "variables": [{"name": "z", "low": -1, "high": 2}],
        "outer": {"iterations": 3, "initial": 2},
        "inner": {"iterations": 3, "initial": 3},
        "seed": 3,
    }
    for key, val in over.items():
        if isinstance(val, dict):
            d[key] = {**d.get(key, {}), **val}
        else:
            d[key] = val
    return StudySpec.model_validate(d)


def drive(driver: StudyDriver, n: int | None = None) -> list[Observation]:
    f = get(driver.spec.objective.name, **driver.spec.objective.params)
    told = []
    while (req := driver.ask()) is not None and (n is None or len(told) < n):
        value = aggregate([f(req.z, req.theta, s) for s in req.seeds])
        driver.tell(req, value)
        told.append(Observation(req, value))
    return told


def test_alg1_finds_a_quadratic_optimum_in_15_iterations():
    """One context, minimize (z − 0.5 − 0.3 sin 3t)²: z* within 0.03 after ≤ 15 evaluations."""
    spec = spec_1d(outer={"iterations": 1, "initial": 1},
                   inner={"iterations": 12, "initial": 3})
    driver = StudyDriver(spec)
    told = drive(driver)
    assert len(told) == 15
    theta = np.array(driver.solutions[0].theta)
    optimum = get("synthetic.quadratic1d").objective().optimum(theta)
    assert abs(driver.solutions[0].z[0] - optimum[0]) < 0.03
    kinds = [o.request.kind for o in told]
    assert kinds == ["sobol"] * 3 + ["ucb"] * 12


def test_request_sequence_and_policy_versions():
    spec = spec_1d()
    driver = StudyDriver(spec)
    told = drive(driver)
    assert len(told) == spec.total_evaluations == 3 + 3 * 3
    positions = [(o.request.outer, o.request.inner) for o in told]
    assert positions[:6] == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (0, 5)]
    assert positions[6:] == [(1, 0), (1, 1), (1, 2), (2, 0), (2, 1), (2, 2)]
    assert driver.done and driver.ask() is None and driver.policy_version == 3
    # Every request of an outer iteration shares its context; common seeds everywhere.
    for j in range(3):
        assert len({o.request.theta for o in told if o.request.outer == j}) == 1
    assert len({o.request.seeds for o in told}) == 1
    assert driver.policy is not None and driver.policy.version == 3


def test_independent_seeds_differ_per_evaluation():
    driver = StudyDriver(spec_1d(objective={"seeds": "independent"}))
    told = drive(driver, 4)
    assert len({o.request.seeds for o in told}) == 4


def test_same_seed_same_study_different_seed_differs():
    a = drive(StudyDriver(spec_1d()))
    b = drive(StudyDriver(spec_1d()))
    c = drive(StudyDriver(spec_1d(seed=4)))
    assert [o.request for o in a] == [o.request for o in b]
    assert [o.value for o in a] == [o.value for o in b]
    assert [o.request.z for o in a] != [o.request.z for o in c]


@pytest.mark.parametrize("m", [4, 6, 8])
def test_rebuilt_study_asks_the_same_next_point(m):
    """Rebuilt from its first m told values — by replay or from the checkpoint — a study asks
    exactly what the uninterrupted one asked next (m = 6 is an outer-iteration boundary)."""
    spec = spec_1d()
    full = drive(StudyDriver(spec))
    first = StudyDriver(spec)
    drive(first, m)
    checkpoint = first.checkpoint()
    replayed = StudyDriver.restore(spec, full[:m])
    restored = StudyDriver.restore(spec, full[:m], checkpoint)
    for d in (replayed, restored):
        assert d.ask() == full[m].request
        assert d.policy_version == first.policy_version
        rest = drive(d)
        assert [o.request for o in rest] == [o.request for o in full[m:]]
        assert d.policy.to_json() == StudyDriver.restore(spec, full).policy.to_json()


def test_restore_rejects_a_foreign_history():
    spec = spec_1d()
    told = drive(StudyDriver(spec), 4)
    with pytest.raises(StudyStateError, match="not what this spec asks"):
        StudyDriver.restore(spec_1d(seed=9), told)
    with pytest.raises(StudyStateError, match="checkpoint is for"):
        StudyDriver.restore(spec, told[:3], {"format": 1, "n_told": 4})


def test_tell_must_match_the_pending_request():
    driver = StudyDriver(spec_1d())
    req = driver.ask()
    assert driver.ask() is req  # idempotent
    driver.tell(req, 1.0)
    with pytest.raises(StudyStateError, match="awaits"):
        driver.tell(req, 1.0)
    with pytest.raises(StudyStateError, match="not finite"):
        driver.tell(driver.ask(), float("nan"))


def test_failed_evaluations_are_skipped_not_fed_to_the_surrogate():
    driver = StudyDriver(spec_1d())
    first = driver.ask()
    driver.tell(first, None)
    assert driver.surrogate.n == 0 and driver.history[0].value is None
    second = driver.ask()
    assert second.kind == "sobol" and second.z != first.z  # the next Sobol point
    drive(driver)
    assert driver.done and driver.surrogate.n == driver.spec.total_evaluations - 1


def test_every_evaluation_failing_is_a_clear_error():
    spec = spec_1d(outer={"iterations": 1, "initial": 1}, inner={"iterations": 1, "initial": 1})
    driver = StudyDriver(spec)
    driver.tell(driver.ask(), None)
    with pytest.raises(StudyStateError, match="every evaluation so far failed"):
        driver.tell(driver.ask(), None)


def test_best_observed_returns_an_observed_point():
    driver = StudyDriver(spec_1d(inner={"returns": "best_observed"}))
    told = drive(driver)
    for sol in driver.solutions:
        mine = [o for o in told if o.request.outer == sol.outer]
        best = min(mine, key=lambda o: o.value)
        assert sol.z == best.request.z


def test_beta_decay_shrinks_exploration():
    wide = drive(StudyDriver(spec_1d(inner={"beta": 100.0})))
    narrow = drive(StudyDriver(spec_1d(inner={"beta": 100.0, "beta_decay": 0.01})))
    assert [o.request.z for o in wide][:4] == [o.request.z for o in narrow][:4]  # Sobol + k=0
    assert [o.request.z for o in wide] != [o.request.z for o in narrow]


@pytest.mark.parametrize("sampling", ["logdet", "trace", "random", "grid"])
def test_every_sampling_rule_runs_and_stays_in_the_box(sampling):
    spec = spec_1d(outer={"iterations": 4, "initial": 1, "sampling": sampling},
                   inner={"iterations": 1, "initial": 2})
    driver = StudyDriver(spec)
    drive(driver)
    thetas = [s.theta[0] for s in driver.solutions]
    assert len(thetas) == 4 and all(0 <= t <= 2 for t in thetas)
    assert len(set(thetas)) == 4


def test_run_study_with_a_process_pool_equals_in_process():
    spec = spec_1d(objective={"simulations": 4, "batch_size": 2},
                   outer={"iterations": 2, "initial": 1}, inner={"iterations": 2, "initial": 2})
    a = ctxcore.run_study(spec, executor=InProcessExecutor())
    with ProcessPoolExecutor(2) as pool:
        b = ctxcore.run_study(spec, executor=pool)
    assert [e.value for e in a.evaluations] == [e.value for e in b.evaluations]
    assert a.policy.to_json() == b.policy.to_json()
    assert all(len(e.runs) == 4 for e in b.evaluations)


def _raising_objective(z, theta, seed):
    if z[0] > 1.0:
        raise RuntimeError("simulator diverged")
    return float(z[0] ** 2)


def test_objective_errors_are_recorded_and_skipped():
    spec = spec_1d(objective={"name": "tests.test_driver:_raising_objective", "params": {},
                              "simulations": 1},
                   outer={"iterations": 2, "initial": 1}, inner={"iterations": 2, "initial": 2})
    result = ctxcore.run_study(spec)
    failed = [e for e in result.evaluations if e.status == "failed"]
    done = [e for e in result.evaluations if e.status == "done"]
    assert len(failed) + len(done) == spec.total_evaluations
    assert failed and done
    assert all(e.request.z[0] > 1.0 for e in failed)
    assert all(e.request.z[0] <= 1.0 for e in done)
    for e in failed:
        assert "simulator diverged" in e.error and e.value is None


def test_split_batches_and_aggregate_in_seed_order():
    assert split_batches([1, 2, 3, 4, 5], 2) == [[1, 2], [3, 4], [5]]
    runs = [{"value": v} for v in (0.1, 0.2, 0.3)]
    assert aggregate(runs) == pytest.approx(0.2)


def _killing_objective(z, theta, seed):
    """Kills its own worker process the first time it runs in that process."""
    import os
    import tempfile
    from pathlib import Path

    flag = Path(tempfile.gettempdir()) / f"ctx-test-killed-{os.getppid()}"
    if not flag.exists():
        flag.write_text("1")
        os._exit(1)
    return float(z[0] ** 2)


def test_process_pool_survives_a_dead_worker():
    import os
    import tempfile
    from pathlib import Path

    flag = Path(tempfile.gettempdir()) / f"ctx-test-killed-{os.getpid()}"
    flag.unlink(missing_ok=True)
    try:
        with ProcessPoolExecutor(1) as pool:
            sink: MemorySink[int] = MemorySink()
            jobs = [Job(i, Batch.repeat(_killing_objective, [0.5], [1.0], [s]))
                    for i, s in enumerate([1, 2, 3])]
            BatchRunner(pool).run(jobs, sink)
            assert [r["value"] for r in results_of(sink.outcomes)] == [0.25, 0.25, 0.25]
            assert flag.exists()  # a worker really died
            # the batch that ran first killed its worker; it and the batches queued with it in
            # the broken pool counted one failed attempt each, and ran again on a fresh pool
            assert (0, 1) in [(k, a) for k, a, _ in sink.failures]
            assert all(a == 1 and "worker process of the local pool died" in why
                       for _, a, why in sink.failures)
    finally:
        flag.unlink(missing_ok=True)


def test_requests_do_not_depend_on_torch_default_dtype():
    """A process at torch's float32 default asks exactly what one at float64 asks."""
    import json
    import subprocess
    import sys

    spec = spec_1d()
    code = (
        "import json, sys, torch, ctxcore\n"
        "torch.set_default_dtype(torch.float32)\n"
        "spec = ctxcore.StudySpec.model_validate_json(sys.stdin.read())\n"
        "d = ctxcore.StudyDriver(spec)\n"
        "out = []\n"
        "for _ in range(4):\n"
        "    r = d.ask(); out.append([r.z, r.theta]); d.tell(r, float(r.z[0]) ** 2)\n"
        "print(json.dumps(out))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], input=spec.model_dump_json(),
                          capture_output=True, text=True, check=True, timeout=120)
    driver = StudyDriver(spec)
    mine = []
    for _ in range(4):
        r = driver.ask()
        mine.append([list(r.z), list(r.theta)])
        driver.tell(r, float(r.z[0]) ** 2)
    assert json.loads(proc.stdout) == mine
