"""``ctx evaluate``: the paper's Table II protocol end to end, on a tiny study made here.

The fixture is a real ``ctx run`` of ``cav_intersection`` with a very small budget (6
evaluations of 2 runs) in this process; it must write ``surrogate.json`` beside ``policy.json``.
The evaluation uses 24 scenarios per controller (the issue says 50: 6 controllers × 50 runs
took 43 s of this module's 59 s on this 2-core machine when idle, and twice that when it is
busy — over the ~90 s budget); every check below is about the protocol, not the statistics,
and holds for any number of runs.
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import signal
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from ctxcore.models.surrogate import Surrogate
from ctxcore.models.surrogate_mean import MeanArgmax
from ctxcore.objectives.cav import CavParams, run_metrics, simulate
from ctxcore.objectives.cav.table2 import (
    CSV_FIELDS,
    histogram,
    histogram_quantiles,
    make_scenarios,
    scenario_hash,
)
from ctxcore.policy import Policy
from services.cli import app
from tests.service_fixtures import (  # noqa: F401
    CTX,
    REDIS_HOST,
    REDIS_PORT,
    process_group,
    require_service,
    start_process,
)

RUNS = 24
SEED = 1
CONTROLLERS = ["adaptive1", "adaptive2", "fixed_safety", "fixed_time", "fixed_accel",
               "adaptive1_true"]
SPEC = """
name: cav-eval-fixture
objective: {name: cav_intersection, params: {}, simulations: 2, batch_size: 1, seeds: common}
sense: minimize
contexts: [{name: log10_w21, low: -2, high: 2}, {name: log10_w22, low: -2, high: 2}]
variables: [{name: log10_w11, low: -2, high: 2}, {name: log10_w12, low: -2, high: 2}]
outer: {iterations: 3, initial: 3, sampling: logdet}
inner: {iterations: 1, initial: 3, beta: 100.0}
surrogate: {kernel: matern32, warp: bilog}
seed: 0
"""

runner = CliRunner()


def _invoke(args: list[str], env: dict[str, str] | None = None) -> tuple[int, str]:
    res = runner.invoke(app, args, env=env)
    if res.exception and not isinstance(res.exception, SystemExit):
        raise res.exception
    return res.exit_code, res.output


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished tiny ``ctx run`` (in this process): policy.json, surrogate.json, ctx.db."""
    d = tmp_path_factory.mktemp("study")
    (d / "spec.yaml").write_text(SPEC)
    code, out = _invoke(["run", str(d / "spec.yaml"), "--out", str(d / "run"), "--workers", "0"])
    assert code == 0, out
    return d / "run"


@pytest.fixture(scope="module")
def evaluated(study_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """One full evaluation on a process pool: every controller, every file."""
    out = tmp_path_factory.mktemp("eval") / "ev"
    code, text = _invoke(["evaluate", "--policy", str(study_dir / "policy.json"),
                          "--surrogate", str(study_dir / "surrogate.json"), "--runs", str(RUNS),
                          "--workers", "2", "--out", str(out), "--seed", str(SEED)])
    assert code == 0, text
    return out, text


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_ctx_run_writes_the_final_surrogate(study_dir: Path) -> None:
    d = json.loads((study_dir / "surrogate.json").read_text())
    s = Surrogate.from_dict(d)
    assert s.n == 6 and s.params is not None  # every evaluation of the study, fitted params
    mean, _ = s.predict(np.array([[0.0, 0.0]]), np.array([0.5, -0.5]))
    assert np.isfinite(mean).all()


def test_end_to_end_writes_every_file(evaluated: tuple[Path, str]) -> None:
    out, text = evaluated
    for name in ("table.md", "table.json", "timing.json", "runs.csv", "runs.jsonl", "meta.json",
                 "policy_heatmaps.png", *(f"trajectory_{k}.png" for k in range(1, 5))):
        assert (out / name).stat().st_size > 0, name
    table = json.loads((out / "table.json").read_text())
    assert [r["controller"] for r in table["controllers"]] == CONTROLLERS
    for r in table["controllers"]:
        assert r["runs"] == RUNS and r["complete"]
        assert 0 <= r["safe"] <= RUNS and 0 < r["travel_time"] <= 40.0
        assert r["mean_accel"] > 0
    assert table["controllers"][0]["paper"]["travel_time"] == 11.6
    md = (out / "table.md").read_text()
    assert "(9997 / 10000)" in md and "adaptive #2 argmax, per actual solve" in md
    timing = json.loads((out / "timing.json").read_text())
    for key in ("policy", "irl", "mpc", "argmax", "argmax_solve"):
        s = timing["per_step"][key]
        assert s["count"] > 0 and 0 < s["median_ms"] <= s["p99_ms"], key
    for name in CONTROLLERS:
        assert timing["per_run"][name]["runs"] == RUNS and timing["per_run"][name]["median_s"] > 0
    rows = _rows(out / "runs.csv")
    assert len(rows) == RUNS * len(CONTROLLERS)
    assert list(rows[0]) == list(CSV_FIELDS)
    a2 = [r for r in rows if r["controller"] == "adaptive2"]
    assert all(int(r["argmax_full"]) == 1 and int(r["argmax_solves"]) >= 1 for r in a2)
    flat = " ".join(text.split())
    assert "Matérn 3/2 (the study's policy)" in flat and "deep kernel (refit on" in flat


def test_every_controller_sees_the_same_scenarios(evaluated: tuple[Path, str]) -> None:
    out, text = evaluated
    scenarios = make_scenarios(RUNS, SEED, CavParams())
    h = scenario_hash(scenarios)
    assert json.loads((out / "meta.json").read_text())["scenario_hash"] == h
    assert json.loads((out / "table.json").read_text())["scenario_hash"] == h
    assert h in text
    rows = _rows(out / "runs.csv")
    keys = ("seed", "p1", "v1", "p2", "v2", "theta1", "theta2")
    for sc in scenarios:
        seen = {tuple(r[k] for k in keys) for r in rows if int(r["index"]) == sc.index}
        assert len(seen) == 1  # identical for all six controllers
        (got,) = seen
        assert int(got[0]) == sc.seed
        assert np.array_equal(np.array(got[1:5], float), np.array(sc.state0))
        assert np.array_equal(np.array(got[5:], float), np.array(sc.theta))
        assert all(-2.0 <= t <= 2.0 for t in sc.theta)
    # scenario i does not depend on how many runs are asked for
    assert make_scenarios(3, SEED, CavParams()) == scenarios[:3]
    assert scenario_hash(make_scenarios(RUNS, SEED + 1, CavParams())) != h


def test_interrupted_evaluation_resumes_to_the_same_table(evaluated: tuple[Path, str],
                                                          study_dir: Path,
                                                          tmp_path: Path) -> None:
    out, _ = evaluated
    part = tmp_path / "ev"
    shutil.copytree(out, part)
    for name in ("table.json", "table.md", "runs.csv"):
        (part / name).unlink()
    lines = (part / "runs.jsonl").read_text().splitlines(keepends=True)
    # an interruption: the last 5 runs are lost and a sixth was cut mid-line
    (part / "runs.jsonl").write_text("".join(lines[:-6]) + lines[-6][:40])
    args = ["evaluate", "--policy", str(study_dir / "policy.json"), "--surrogate",
            str(study_dir / "surrogate.json"), "--runs", str(RUNS), "--workers", "0",
            "--out", str(part), "--seed", str(SEED), "--no-figures"]
    code, text = _invoke([*args, "--max-new-runs", "2"])
    assert code == 3, text  # stopped early: incomplete
    assert len((part / "runs.jsonl").read_text().splitlines()) == len(lines) - 4
    assert "(incomplete)" in (part / "table.md").read_text()
    code, text = _invoke(args)
    assert code == 0, text
    assert len((part / "runs.jsonl").read_text().splitlines()) == len(lines)
    assert (part / "table.json").read_text() == (out / "table.json").read_text()
    code, text = _invoke(args)  # nothing left to run: the same table again
    assert code == 0, text
    assert (part / "table.json").read_text() == (out / "table.json").read_text()


@pytest.mark.timeout(240)
def test_ctrl_c_on_a_pool_evaluation_keeps_runs_and_resumes(evaluated: tuple[Path, str],
                                                            study_dir: Path, tmp_path: Path,
                                                            process_group: list) -> None:  # noqa: F811
    """A real Ctrl-C (SIGINT to the whole process group, as a terminal sends it) during a
    2-process pool evaluation: exit 130 with the resume hint and no traceback from the pool
    workers; the same command then finishes with the table of an uninterrupted run."""
    out, _ = evaluated
    part = tmp_path / "ev"
    args = [CTX, "evaluate", "--policy", str(study_dir / "policy.json"), "--surrogate",
            str(study_dir / "surrogate.json"), "--runs", str(RUNS), "--workers", "2",
            "--out", str(part), "--seed", str(SEED), "--no-figures"]
    log = tmp_path / "interrupted.log"
    proc = start_process(args, {}, log)
    process_group.append(proc)
    deadline = time.monotonic() + 150
    while not ((part / "runs.jsonl").exists()
               and len((part / "runs.jsonl").read_text().splitlines()) >= 3):
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    os.killpg(proc.pid, signal.SIGINT)
    assert proc.wait(timeout=60) == 130, log.read_text()
    text = log.read_text()
    assert "interrupted" in text and "Traceback" not in text and "KeyboardInterrupt" not in text
    kept = len((part / "runs.jsonl").read_text().splitlines())
    assert 3 <= kept < RUNS * len(CONTROLLERS)
    proc = start_process(args, {}, tmp_path / "resumed.log")
    process_group.append(proc)
    assert proc.wait(timeout=150) == 0, (tmp_path / "resumed.log").read_text()
    assert f"stored before {kept}" in (tmp_path / "resumed.log").read_text()
    assert (part / "table.json").read_text() == (out / "table.json").read_text()


def test_fixed_and_true_theta_runs_equal_direct_simulations(evaluated: tuple[Path, str],
                                                            study_dir: Path) -> None:
    out, _ = evaluated
    rows = {(r["controller"], int(r["index"])): r for r in _rows(out / "runs.csv")}
    policy = Policy.from_json((study_dir / "policy.json").read_text())
    sc = make_scenarios(2, SEED, CavParams())[1]
    theta, x0 = np.array(sc.theta), np.array(sc.state0)
    keys = ("travel_time", "accel_integral", "mean_abs_accel", "min_distance", "g_coll",
            "safe", "value")
    # a fixed controller: the MPC with the online IRL estimate, z fixed
    m = run_metrics(simulate(CavParams(estimate_online=True), np.array([-1.0, 0.5]), theta,
                             sc.seed, state0=x0), CavParams())
    for k in keys:
        assert float(rows[("fixed_time", 1)][k]) == pytest.approx(m[k], rel=1e-9, abs=1e-12), k
    # adaptive #1 fed the true θ is the MPC with z = μ_s(θ) fixed and the true weights
    z = policy.predict(theta).mean
    m = run_metrics(simulate(CavParams(), z, theta, sc.seed, state0=x0), CavParams())
    for k in keys:
        assert float(rows[("adaptive1_true", 1)][k]) == pytest.approx(m[k], rel=1e-9,
                                                                      abs=1e-12), k


def test_adaptive2_argmax_matches_botorch(study_dir: Path) -> None:
    s = Surrogate.from_dict(json.loads((study_dir / "surrogate.json").read_text()))
    solver = MeanArgmax(s)
    rng = np.random.default_rng(0)
    Z = rng.uniform(-2, 2, (6, 2))
    for theta in rng.uniform(-2, 2, (4, 2)):
        mu_torch, _ = s.predict(Z, theta)
        mu_np = solver.mean.value(s.variables.to_unit(Z), solver.mean.weights(theta))
        np.testing.assert_allclose(mu_np, mu_torch, rtol=1e-8, atol=1e-10)
        ours = solver.solve(theta)
        ref = s.mean_argmax(theta, seed=0)
        vals, _ = s.predict(np.array([ours, ref]), theta)
        assert vals[0] >= vals[1] - 1e-6  # as good as BoTorch's multi-start L-BFGS-B
    # reuse rule: an unchanged θ̂ does not re-solve, a moved one does
    solver.reset()
    solver(np.array([0.3, -0.4]))
    solver(np.array([0.3, -0.4 + 5e-4]))
    solver(np.array([0.5, -0.4]))
    assert (solver.full_solves, solver.solves, len(solver.step_ms)) == (1, 2, 3)


def test_study_from_the_store_and_missing_surrogate(evaluated: tuple[Path, str],
                                                    study_dir: Path, tmp_path: Path) -> None:
    out, _ = evaluated
    study_id = json.loads((study_dir / "summary.json").read_text())["study_id"]
    env = {"CTX_DATABASE_URL": f"sqlite:///{study_dir / 'ctx.db'}"}
    code, text = _invoke(["evaluate", "--study", study_id, "--runs", "1", "--workers", "0",
                          "--controllers", "adaptive2,fixed_safety", "--no-figures",
                          "--out", str(tmp_path / "s"), "--seed", str(SEED)], env=env)
    assert code == 0, text
    got = {r["controller"]: r for r in _rows(tmp_path / "s" / "runs.csv")}
    ref = {r["controller"]: r for r in _rows(out / "runs.csv") if r["index"] == "0"}
    for c in ("adaptive2", "fixed_safety"):  # the store's surrogate is the file's surrogate
        for k in ("travel_time", "accel_integral", "g_coll", "theta1", "p1"):
            assert float(got[c][k]) == float(ref[c][k]), (c, k)
    code, text = _invoke(["evaluate", "--policy", str(study_dir / "policy.json"), "--runs", "2",
                          "--max-new-runs", "0", "--no-figures", "--out", str(tmp_path / "m")])
    assert code == 3 and "adaptive #2 is skipped" in " ".join(text.split())
    table = json.loads((tmp_path / "m" / "table.json").read_text())
    assert "adaptive2" not in [r["controller"] for r in table["controllers"]]
    code, text = _invoke(["evaluate", "--study", "nope", "--runs", "1"], env=env)
    assert code == 2 and "no study 'nope'" in " ".join(text.split())


def test_runs_on_celery_workers_equal_local_runs(evaluated: tuple[Path, str], study_dir: Path,
                                                tmp_path: Path) -> None:
    """With CTX_BROKER_URL set the runs go to a real ``ctx worker`` (task ctx.run_batch), each
    task carrying the shared setup's key, not the policy and surrogate (under 2 KB)."""
    require_service("Redis", REDIS_HOST, REDIS_PORT)
    import redis

    db = 12  # not the service tests' database (13): they flush theirs
    redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=db).flushdb()
    broker = f"redis://{REDIS_HOST}:{REDIS_PORT}/{db}"
    log = tmp_path / "worker.log"
    proc = start_process([CTX, "worker", "-c", "1", "-n", f"eval-{os.getpid()}@%h"],
                         {"CTX_BROKER_URL": broker}, log)
    try:
        deadline = time.monotonic() + 60
        while b"ready." not in log.read_bytes():
            assert proc.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            time.sleep(0.3)
        code, text = _invoke(["evaluate", "--policy", str(study_dir / "policy.json"),
                              "--surrogate", str(study_dir / "surrogate.json"), "--runs", "2",
                              "--controllers", "adaptive2,fixed_time", "--no-figures",
                              "--out", str(tmp_path / "c"), "--seed", str(SEED)],
                             env={"CTX_BROKER_URL": broker})
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(15)
    assert code == 0, text
    flat = " ".join(text.split())
    assert "ctx.run_batch" in flat and b"ctx.run_batch" in log.read_bytes()
    sent = re.search(r"(\d+) tasks sent, largest (\d+) bytes", flat)
    assert sent and int(sent[1]) == 2 and int(sent[2]) < 2048, flat  # 2 controllers × 1 batch
    out, _ = evaluated
    ref = {(r["controller"], r["index"]): r for r in _rows(out / "runs.csv")}
    for r in _rows(tmp_path / "c" / "runs.csv"):
        for k in ("travel_time", "accel_integral", "g_coll", "value"):
            assert float(r[k]) == float(ref[(r["controller"], r["index"])][k]), k


def test_timing_histogram_quantiles() -> None:
    vals = np.geomspace(0.01, 100.0, 1001)
    med, p99 = histogram_quantiles(histogram(vals), (0.5, 0.99))
    assert med == pytest.approx(np.median(vals), rel=0.06)
    assert p99 == pytest.approx(np.quantile(vals, 0.99), rel=0.06)
    assert histogram_quantiles({}, (0.5,)) == [None]


def test_a_run_limits_blas_to_one_thread_and_restores_it() -> None:
    """Inside a run's ``_one_blas_thread`` every loaded BLAS has one thread, outside the counts
    are back; the controller behind it is built once per process, not per run (~3 ms each)."""
    from threadpoolctl import threadpool_info

    from ctxcore.objectives.cav.table2 import controllers

    def blas() -> list[int]:
        return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]

    before = blas()
    assert before, "no BLAS library loaded: numpy should have one"
    for _ in range(2):
        with controllers._one_blas_thread():
            assert blas() == [1] * len(before)
        assert blas() == before
    assert controllers._blas_controller.cache_info().misses == 1


def test_csv_columns_follow_the_records_theta(tmp_path: Path) -> None:
    """``theta1..thetaK`` from the records (the paper's 2-D θ gives ``CSV_FIELDS``)."""
    from ctxcore.objectives.cav.table2 import csv_fields, write_csv

    assert csv_fields(2) == CSV_FIELDS
    rec = {k: 0 for k in csv_fields(3)}
    write_csv(tmp_path / "runs.csv", [rec])
    assert list(_rows(tmp_path / "runs.csv")[0]) == list(csv_fields(3))
    assert [k for k in csv_fields(3) if k.startswith("theta")] == ["theta1", "theta2", "theta3"]
    write_csv(tmp_path / "empty.csv", [])
    assert (tmp_path / "empty.csv").read_text().strip() == ",".join(CSV_FIELDS)
