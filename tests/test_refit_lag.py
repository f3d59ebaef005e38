"""``surrogate.refit_lag: 1``: GP_o's refits (and the outcomes' GPs') fitted on the data of one
step earlier, on a background thread while the step's evaluations run.

References: the default driver (on Sobol steps both see the same data, so the lagged fit at
step t must be the default's fit at step t − 1, bit for bit), the closed-form posterior over
all the data told (eq. 1), an event that holds the fit until the test lets it go (the request
must be out before the fit ends), replay and checkpoint restores cut anywhere, and the service
on both stores."""

from __future__ import annotations

import re
import threading

import numpy as np
import pytest
from service_fixtures import db_url, pg_url  # noqa: F401
from test_policy_options import CTX, VARS, closed_form_posterior, spec, through_service

from ctxcore import StudySpec
from ctxcore.driver import Observation, StudyDriver
from ctxcore.errors import SpecError
from ctxcore.executors import aggregate, summarize_runs, value_variance
from ctxcore.models.surrogate import Surrogate
from ctxcore.objectives import get
from ctxcore.study import run_study

F = get("synthetic.quadratic1d").objective()


def told_value(req) -> tuple[float, float]:
    runs = [F(np.array(req.z), np.array(req.theta), s) for s in req.seeds]
    return aggregate(runs), value_variance(summarize_runs(runs), len(runs))


def test_the_lagged_fit_is_the_default_fit_one_step_later_and_conditions_on_every_value():
    """On the first context's Sobol steps both drivers are told the same values, so after tell
    t the lagged driver must hold exactly the default's hyperparameters of tell t − 1 (the
    first fit is made at once: tell 0 agrees). After every tell its posterior is the closed
    form over all the data told so far, the last value included."""
    over = dict(surrogate={"noise": "known"}, inner={"iterations": 3, "initial": 6},
                outer={"iterations": 2, "initial": 2})
    base, lag = StudyDriver(spec(**over)), StudyDriver(
        spec(**{**over, "surrogate": {"noise": "known", "refit_lag": 1}}))
    Xs = np.random.default_rng(4).random((5, 2))
    base_params, lag_params = [], []
    for _ in range(6):  # the Sobol steps
        a, b = base.ask(), lag.ask()
        assert a == b and a.kind == "sobol"
        value, var = told_value(a)
        base.tell(a, value, var)
        lag.tell(b, value, var)
        base_params.append(base.surrogate.params)
        lag_params.append(lag.surrogate.params)
        s = lag.surrogate
        if s.n >= 3:  # the closed form standardizes with the sample sd
            mu, v = closed_form_posterior(s, np.array(s.yvar), Xs)
            mean, variance = s.predict(VARS.from_unit(Xs[:, :1]), CTX.from_unit(Xs[:, 1:]))
            np.testing.assert_allclose(mean, mu, rtol=1e-8, atol=1e-10)
            np.testing.assert_allclose(variance, v, rtol=1e-6, atol=1e-12)
    assert lag_params[0] == base_params[0]  # the first fit, made at once
    for t in range(1, 6):
        assert lag_params[t] == base_params[t - 1], f"tell {t}"
        assert base_params[t] != base_params[t - 1]  # each refit moved: the check can fail


def test_the_fit_runs_while_the_request_is_out(monkeypatch):
    """After the first fit, ``ask`` returns while the refit owed by the last tell is still
    held inside its training (it waits for an event only the test sets, after the ask): so
    it runs on a thread of its own. The next tell waits for it and adopts its result; an
    error inside it is raised by the tell that adopts it."""
    release, entered = threading.Event(), threading.Event()
    armed = {"on": False, "fail": False}
    train = Surrogate._train

    def held(self, model, seed):
        if armed["on"]:
            entered.set()
            if not release.wait(timeout=60):
                raise AssertionError("the fit was not released: it ran inside ask()")
            if armed["fail"]:
                raise RuntimeError("the lagged fit failed")
        train(self, model, seed)

    monkeypatch.setattr(Surrogate, "_train", held)
    driver = StudyDriver(spec(surrogate={"refit_lag": 1}))
    req = driver.ask()
    driver.tell(req, told_value(req)[0])  # the first fit: at once, not held
    first = driver.surrogate.params
    assert first is not None and driver._fit_owed is None
    req = driver.ask()
    driver.tell(req, told_value(req)[0])  # owes a refit, keeps the first fit's params
    assert driver.surrogate.params is first and driver._fit_owed == (0, 1)
    armed["on"] = True
    req = driver.ask()  # launches the refit owed by the tell above and returns
    assert entered.wait(timeout=60)
    running = driver._fit_running
    assert running is not None and running._thread is not None and running._thread.is_alive()
    assert driver.checkpoint()["fit_owed"] == [0, 1]  # named for a restore
    release.set()
    driver.tell(req, told_value(req)[0])
    assert not running._thread.is_alive()
    assert driver.surrogate.params is not first  # adopted at this tell
    assert driver._fit_running is None

    release.clear()
    armed["fail"] = True
    req = driver.ask()
    assert entered.wait(timeout=60)
    release.set()
    with pytest.raises(RuntimeError, match="the lagged fit failed"):
        driver.tell(req, told_value(req)[0])


@pytest.mark.parametrize("over", [
    {},
    {"parallel": {"contexts": 2, "inner_batch": 2}},
    {"surrogate": {"refit_lag": 1, "refit_every": 2}},
], ids=["sequential", "batches", "refit_every"])
def test_a_lagged_study_restores_exactly(over):
    """Cut anywhere (inside a batch too), restored by replay or from the checkpoint, the study
    asks what the uninterrupted one asked and ends with its policy; ``run_study`` (its fits on
    the background thread, requests dispatched as chosen) computes the same study as the
    driver told in this thread."""
    body = {"surrogate": {"refit_lag": 1}, "outer": {"iterations": 4, "initial": 2},
            "inner": {"iterations": 4, "initial": 3}, **over}
    sp = spec(**body)
    full = StudyDriver(sp)
    told: list[Observation] = []
    cuts: dict[int, dict] = {}
    while batch := full.ask_batch():
        for req in batch:
            value, var = told_value(req)
            full.tell(req, value, var)
            told.append(Observation(req, value, var))
            if len(told) in (4, 9, 13):
                cuts[len(told)] = full.checkpoint()
    assert sorted(cuts) == [4, 9, 13]
    assert any(c["fit_owed"] is not None for c in cuts.values())
    for n, cut in cuts.items():
        for d in (StudyDriver.restore(sp, told[:n]), StudyDriver.restore(sp, told[:n], cut)):
            rest = []
            while d.ask_batch():
                for req in d.untold:
                    rest.append(req)
                    o = next(o for o in told if o.request == req)
                    d.tell(req, o.value, o.variance)
            assert rest == [o.request for o in told[n:]], f"cut {n}"
            assert d.policy.to_json() == full.policy.to_json()
    assert run_study(sp).policy.to_json() == full.policy.to_json()


def test_lagged_refits_of_the_outcome_gps_too():
    """With constraints every outcome's GP is refitted on the lagged data as GP_o is: on the
    Sobol steps each one's hyperparameters after tell t are the default driver's of t − 1."""
    from reliability_objectives import constrained

    def body(**surrogate) -> dict:
        return {"name": "c", "objective": {"name": "tests.reliability_objectives:constrained",
                                           "simulations": 2, "batch_size": 2,
                                           "outcomes": {"g": {}}, "constraints": ["g <= 0.3"]},
                "contexts": [{"name": "t", "low": 0, "high": 2}],
                "variables": [{"name": "z", "low": -1, "high": 2}],
                "outer": {"iterations": 2, "initial": 2},
                "inner": {"iterations": 2, "initial": 5, "acquisition": "qlognei",
                          "returns": "best_evaluated_mean"},
                "surrogate": surrogate, "seed": 2}

    base = StudyDriver(StudySpec.model_validate(body()))
    lag = StudyDriver(StudySpec.model_validate(body(refit_lag=1)))
    history = []
    for _ in range(5):
        a, b = base.ask(), lag.ask()
        assert a == b and a.kind == "sobol"
        runs = [constrained(np.array(a.z), np.array(a.theta), s) for s in a.seeds]
        summary = summarize_runs(runs)
        base.tell(a, aggregate(runs), None, summary)
        lag.tell(b, aggregate(runs), None, summary)
        history.append((base.constraints["g"].surrogate.params,
                        lag.constraints["g"].surrogate.params))
    assert history[0][1] == history[0][0]
    for t in range(1, 5):
        assert history[t][1] == history[t - 1][0], f"tell {t}"
        assert history[t][0] != history[t - 1][0]


@pytest.mark.parametrize("over,field", [
    ({"surrogate": {"refit_lag": 2}}, "surrogate.refit_lag"),
    ({"surrogate": {"refit_lag": 1},
      "parallel": {"contexts": 2, "inner_batch": 2, "mode": "asynchronous"}},
     "surrogate.refit_lag 1 does not go with parallel.mode 'asynchronous'"),
])
def test_bad_refit_lag_names_the_field(over, field):
    d = {"name": "t", "objective": {"name": "synthetic.quadratic1d", "simulations": 3},
         "contexts": [{"name": "t", "low": 0, "high": 2}],
         "variables": [{"name": "z", "low": -1, "high": 2}]}
    d.update(over)
    with pytest.raises(SpecError, match=re.escape(field)):
        StudySpec.parse(d)


@pytest.mark.timeout(300)
def test_a_lagged_study_through_the_service(db_url):  # noqa: F811
    """The orchestrator on each store (its checkpoints name the owed refit) serves the policy
    the study computes in process, and restores from the stored checkpoint to the same."""
    body = {"name": "lag", "objective": {"name": "synthetic.quadratic1d", "simulations": 3,
                                         "batch_size": 3},
            "contexts": [{"name": "t", "low": 0, "high": 2}],
            "variables": [{"name": "z", "low": -1, "high": 2}],
            "outer": {"iterations": 3, "initial": 2}, "inner": {"iterations": 3, "initial": 3},
            "surrogate": {"refit_lag": 1}}
    served, obs, checkpoint, _ = through_service(db_url, body)
    sp = StudySpec.parse(body)
    expected = run_study(sp).policy.artifact
    assert checkpoint["fit_owed"] is not None  # the last tell owed a refit, never launched
    for art in (served, StudyDriver.restore(sp, obs, checkpoint).policy.artifact):
        assert art["weights"] == expected["weights"]
        assert art["solutions"] == expected["solutions"]
