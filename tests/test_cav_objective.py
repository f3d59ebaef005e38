"""The registered ``cav_intersection`` objective: metric eq. (15), determinism, registry, CLI."""

import numpy as np
import pytest
import typer
from typer.testing import CliRunner

import ctxcore.objectives as objectives
from ctxcore.errors import SpecError
from ctxcore.objectives.cav import CavParams, initial_state, run_metrics, simulate
from ctxcore.objectives.cav.plot import plot_trajectory

KEYS = {"value", "travel_time", "accel_integral", "mean_abs_accel", "min_distance", "g_coll",
        "safe", "fallbacks", "mpc_ms_median"}
Z = np.array([-1.0, 0.5])
TH = np.array([0.0, 0.0])


def test_registry_returns_every_key():
    f = objectives.get("cav_intersection")
    out = f(Z, TH, 3)
    assert KEYS <= set(out)
    assert all(isinstance(v, float) for v in out.values())
    expected = out["travel_time"] + 5.0 * out["accel_integral"] + out["collision_penalty"]
    assert out["value"] == pytest.approx(expected, rel=1e-12)
    assert out["safe"] == 1.0 and out["g_coll"] < 0
    assert out["min_distance"] == pytest.approx(np.sqrt(0.04 - out["g_coll"]), rel=1e-9)


def test_params_validation():
    with pytest.raises(SpecError, match="dt"):
        objectives.get("cav_intersection", dt=-0.1)
    with pytest.raises(SpecError, match="p0_low"):
        objectives.get("cav_intersection", p0_low=-1.0, p0_high=-1.5)
    with pytest.raises(SpecError, match="nonsense"):
        objectives.get("cav_intersection", nonsense=1)
    assert CavParams().horizon == 20 and CavParams().lambda_coll == 1e4


def test_run_is_deterministic_given_seed():
    p = CavParams()
    a = run_metrics(simulate(p, Z, TH, 7), p)
    b = run_metrics(simulate(p, Z, TH, 7), p)
    c = run_metrics(simulate(p, Z, TH, 8), p)
    assert {k: v for k, v in a.items() if k != "mpc_ms_median"} == \
        {k: v for k, v in b.items() if k != "mpc_ms_median"}
    assert a["value"] != c["value"]


def test_initial_conditions_random_and_grid():
    p = CavParams()
    x = initial_state(p, 5)
    rng = np.random.default_rng(5)
    pp, vv = rng.uniform(-2.0, -1.5, 2), rng.uniform(0.2, 0.5, 2)
    np.testing.assert_allclose(x, [pp[0], vv[0], pp[1], vv[1]])
    g = CavParams(initial="grid", grid_levels=3)
    pts = {tuple(initial_state(g, s)) for s in range(81)}
    assert len(pts) == 81
    np.testing.assert_array_equal(initial_state(g, 81), initial_state(g, 0))
    assert set(np.round([q[0] for q in pts], 9)) == {-2.0, -1.75, -1.5}


def test_forced_collision_pays_lambda_coll_and_safe_run_pays_little():
    p = CavParams()
    traj = simulate(p, Z, TH, 0, state0=np.array([-0.02, 0.3, -0.02, 0.3]))
    m = run_metrics(traj, p)
    assert m["safe"] == 0.0
    assert m["collision_penalty"] == pytest.approx(1e4, rel=1e-6)
    assert m["value"] > 1e4
    safe = run_metrics(simulate(p, np.array([-1.0, 0.0]), TH, 1), p)
    assert safe["min_distance"] > 0.25 and safe["collision_penalty"] < 1.0


def test_speed_weight_crosses_sooner_than_accel_weight():
    p = CavParams()
    fast = [run_metrics(simulate(p, np.array([-1.0, 1.5]), TH, s), p) for s in range(3)]
    slow = [run_metrics(simulate(p, np.array([1.5, -1.0]), TH, s), p) for s in range(3)]
    t_fast = np.mean([m["travel_time"] for m in fast])
    t_slow = np.mean([m["travel_time"] for m in slow])
    assert t_fast < t_slow - 1.0
    assert np.mean([m["accel_integral"] for m in fast]) > \
        np.mean([m["accel_integral"] for m in slow])


def test_exit_time_is_interpolated():
    p = CavParams()
    traj = simulate(p, Z, TH, 2)
    k = traj.a.shape[1]
    assert traj.exited and traj.p[0, -2] < 1.0 <= traj.p[0, -1]
    frac = (1.0 - traj.p[0, -2]) / (traj.p[0, -1] - traj.p[0, -2])
    assert traj.t_f == pytest.approx((k - 1 + frac) * 0.2)
    dur = traj.input_durations()
    assert dur.sum() == pytest.approx(traj.t_f)


def test_two_hdvs_consider_first_uncrossed_and_keep_gap():
    p = CavParams(hdvs=2)
    traj = simulate(p, Z, TH, 3)
    assert traj.p.shape[0] == 3
    np.testing.assert_allclose(traj.p[2, 0], traj.p[1, 0] - 0.8)
    for k in range(traj.a.shape[1]):
        j = traj.considered[k]
        if traj.p[1, k] <= 0:
            assert j == 1
        elif traj.p[2, k] <= 0:
            assert j == 2
    assert np.min(traj.p[1] - traj.p[2]) > 0.25  # the follower never closes in
    m = run_metrics(traj, p)
    assert m["min_distance"] == pytest.approx(traj.distances().min())


def test_online_estimation_runs_and_uses_estimate():
    p = CavParams(estimate_online=True)
    theta = np.array([1.0, -1.0])
    traj = simulate(p, Z, theta, 4)
    np.testing.assert_array_equal(traj.theta_used[0], [0.0, 0.0])  # prior before data
    assert np.any(np.abs(traj.theta_used - theta).max(axis=1) < 1e-6)  # then the truth
    assert traj.irl_ms.size == traj.a.shape[1]


def test_policy_callback_sets_z_each_step():
    p = CavParams()
    traj = simulate(p, Z, TH, 1, policy=lambda th: np.array([-0.5, 0.25]))
    np.testing.assert_array_equal(np.unique(traj.z_used, axis=0), [[-0.5, 0.25]])


def test_plot_and_cli(tmp_path):
    p = CavParams(hdvs=2)
    out = plot_trajectory(simulate(p, Z, TH, 0), tmp_path / "run.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    from services.cli_sim import sim

    app = typer.Typer()
    app.command("sim")(sim)
    app.command("other")(lambda: None)
    res = CliRunner().invoke(app, ["sim", "--variables", "-1,0.5", "--context", "0,0",
                                   "--seed", "2", "--plot", str(tmp_path / "cli.png")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "cli.png").stat().st_size > 1000
    bad = CliRunner().invoke(app, ["sim", "--variables", "1", "--context", "0,0"])
    assert bad.exit_code != 0


def test_run_study_tiny_budget():
    import ctxcore

    spec = ctxcore.StudySpec.model_validate({
        "name": "cav-tiny",
        "objective": {"name": "cav_intersection", "simulations": 2, "batch_size": 2},
        "contexts": [{"name": "log10_w21", "low": -2, "high": 2},
                     {"name": "log10_w22", "low": -2, "high": 2}],
        "variables": [{"name": "log10_w11", "low": -2, "high": 2},
                      {"name": "log10_w12", "low": -2, "high": 2}],
        "outer": {"iterations": 2, "initial": 2},
        "inner": {"iterations": 2, "initial": 2},
    })
    result = ctxcore.run_study(spec)
    assert len(result.evaluations) >= 4
    done = [e for e in result.evaluations if e.status == "done"]
    assert done and all(np.isfinite(e.value) for e in done)
    pred = result.policy.predict(np.array([0.0, 0.0]))
    assert np.asarray(pred.mean).shape == (2,)
