"""Closed-loop simulation of the intersection (paper §IV) and the run metric eq. (15).

A run: the CAV (vehicle 0 here, vehicle 1 in the paper) and one or two HDVs start before the
conflict point on crossing lanes. Each step the CAV solves its MPC eq. (14) and applies the first
input; every HDV applies its one-step IRL action (``hdv.py``); all move by eq. (6). The run ends
when the CAV passes ``exit_position`` (exit time interpolated linearly within the step) or after
``max_steps`` steps.

**Initial conditions.** ``initial="random"``: ``p ~ U[p0_low, p0_high]``, ``v ~ U[v0_low,
v0_high]`` i.i.d. per car from ``numpy.random.default_rng(seed)`` (drawn as ``p1, p2`` then
``v1, v2``, then ``v3`` for a second HDV). ``initial="grid"``: ``grid_levels`` equally spaced
levels per coordinate of ``(p1, v1, p2, v2)`` — 3 levels give the reference code's 3⁴ = 81 runs —
and the seed picks the point ``seed mod levels⁴`` (a second HDV then takes the first HDV's speed).

**Two HDVs (paper §IV-C).** The second HDV starts ``hdv_gap`` (0.8 m) behind the first on the
same lane. Each HDV runs the IRL model against the CAV with the same true weights ``10^θ``; they
interact only through a gap rule: the follower's acceleration is capped so that, with the leader
predicted at constant speed, its gap after the step is at least ``hdv_min_gap + hdv_headway·v``
(0.25 m + 0.5 s·v); its IRL minimizer is then taken over the capped interval (if the cap falls
below the lowest admissible input it brakes as hard as allowed). The MPC considers only the
first HDV that has not crossed the conflict point (``p ≤ 0``); once all have crossed, the last
one. When the considered HDV changes, the MPC's warm start and the IRL window are reset.

**Metric eq. (15).** ``J̃ = λ_time t_f + λ_acce ∫ a_1² dt + λ_coll sigmoid(μ g_coll)`` with
``g_coll = max_k (r² − p_1,k² − p_2,k²)`` over every recorded state (and every HDV). The
sharpness ``μ = collision_sharpness = 3000 m⁻²`` is chosen so the sigmoid acts as an indicator
of ``g_coll ≤ 0`` at the scale of the safety radius: ``g_coll`` changes by ``2 r δ`` when the
minimum distance changes by ``δ``, so a run that keeps 5 % (1 cm) outside ``r`` (``g ≤
−0.0041``) pays at most ``1e4·e^{−12.3} ≈ 0.05``, a comfortable one (10 cm margin) pays ``≈ 0``,
and a run that comes 1 cm inside ``r`` (``g ≥ 0.0039``) pays ``≥ 0.99999 λ_coll``. A much
smaller μ would charge safe runs hundreds (``μ = 100``: ``≈ 1e4·0.4`` at 1 cm margin) and blur
the safe/unsafe distinction BO has to learn; a much larger one would make the metric a step.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.special import expit

from ctxcore.objectives.cav.hdv import admissible_interval, hdv_action
from ctxcore.objectives.cav.irl import HdvObservation, IrlEstimator
from ctxcore.objectives.cav.mpc import CavMPC
from ctxcore.objectives.cav.params import CavParams


@dataclass
class Trajectory:
    """Time series of one run. Vehicle 0 is the CAV, 1.. the HDVs (lane order)."""

    t: np.ndarray            # (K+1,) times of the recorded states
    p: np.ndarray            # (n_veh, K+1) positions (signed distance to the conflict point)
    v: np.ndarray            # (n_veh, K+1) speeds
    a: np.ndarray            # (n_veh, K) applied inputs
    considered: np.ndarray   # (K,) index of the HDV the MPC considered at each step
    modes: list[str]         # (K,) "hard" | "slack" | "default"
    mpc_ms: np.ndarray       # (K,) MPC wall time per step
    irl_ms: np.ndarray       # (K,) IRL estimator wall time per step (empty when not online)
    theta_used: np.ndarray   # (K, 2) θ the MPC used (true, or the online estimate)
    z_used: np.ndarray       # (K, 2) z = log10 ω1 the MPC used
    t_f: float               # CAV exit time (interpolated) or the run's end
    exited: bool             # the CAV passed exit_position within max_steps
    r: float
    dt: float
    crossing_times: list[float | None] = field(default_factory=list)  # p = 0 per vehicle

    @property
    def n_hdvs(self) -> int:
        return self.p.shape[0] - 1

    @property
    def fallbacks(self) -> int:
        """Steps whose hard MPC failed (slack or default applied)."""
        return sum(m != "hard" for m in self.modes)

    @property
    def defaults(self) -> int:
        """Steps where even the slack MPC failed and the CAV braked at u_min."""
        return sum(m == "default" for m in self.modes)

    def distances(self) -> np.ndarray:
        """``(n_hdvs, K+1)`` distances ``sqrt(p_1² + p_j²)`` between the CAV and each HDV."""
        return np.sqrt(self.p[0][None, :] ** 2 + self.p[1:] ** 2)

    def g_coll(self) -> float:
        """``max_k (r² − p_1,k² − p_j,k²)`` over every step and HDV (eq. 15)."""
        return float(np.max(self.r ** 2 - (self.p[0][None, :] ** 2 + self.p[1:] ** 2)))

    def input_durations(self) -> np.ndarray:
        """Duration each CAV input was applied before ``t_f`` (the last step partial)."""
        k = self.a.shape[1]
        dur = np.full(k, self.dt)
        if k:
            dur[-1] = max(0.0, self.t_f - self.dt * (k - 1))
        return dur


def initial_state(params: CavParams, seed: int) -> np.ndarray:
    """``[p1, v1, p2, v2(, p3, v3)]`` of a run (module docstring)."""
    if params.initial == "grid":
        lv = params.grid_levels
        ps = np.linspace(params.p0_low, params.p0_high, lv)
        vs = np.linspace(params.v0_low, params.v0_high, lv)
        idx = int(seed) % lv ** 4
        p1, v1, p2, v2 = next(itertools.islice(itertools.product(ps, vs, ps, vs), idx, None))
        v3 = v2
    else:
        rng = np.random.default_rng(int(seed))
        p1, p2 = rng.uniform(params.p0_low, params.p0_high, 2)
        v1, v2 = rng.uniform(params.v0_low, params.v0_high, 2)
        v3 = rng.uniform(params.v0_low, params.v0_high)
    x = [p1, v1, p2, v2]
    if params.hdvs == 2:
        x += [p2 - params.hdv_gap, v3]
    return np.asarray(x, float)


def _follower_cap(p: float, v: float, p_lead: float, v_lead: float, params: CavParams) -> float:
    """Largest input keeping ``gap' ≥ s0 + h v'`` with the leader at constant speed."""
    dt = params.dt
    lead_next = p_lead + dt * v_lead
    return (lead_next - p - dt * v - params.hdv_min_gap - params.hdv_headway * v) / (
        0.5 * dt * dt + params.hdv_headway * dt)


def simulate(params: CavParams, z: np.ndarray, theta: np.ndarray, seed: int, *,
             state0: np.ndarray | None = None,
             policy: Callable[[np.ndarray], np.ndarray] | None = None,
             estimator: IrlEstimator | None = None) -> Trajectory:
    """One closed-loop run with CAV weights ``ω1 = 10^z`` and true HDV weights ``ω2 = 10^θ``.

    ``state0`` overrides the seeded initial state (``[p1, v1, p2, v2(, p3, v3)]``). ``policy``
    maps the θ the CAV uses to its z each step (the deployed adaptive MPC, Table II); with
    ``params.estimate_online`` (or an explicit ``estimator``) that θ is the moving-horizon IRL
    estimate, else the truth. Never raises on solver trouble (see ``mpc.py``).
    """
    z = np.asarray(z, float).reshape(2)
    theta = np.asarray(theta, float).reshape(2)
    w2_true = 10.0 ** theta
    x = initial_state(params, seed) if state0 is None else np.asarray(state0, float).copy()
    n_veh = x.size // 2
    if n_veh < 2:
        raise ValueError("state0 must hold [p1, v1, p2, v2(, p3, v3)]")
    dt = params.dt
    mpc = CavMPC(horizon=params.horizon, dt=dt, v_min=params.v_min, v_max=params.v_max,
                 u_min=params.u_min, u_max=params.u_max, r=params.r, eps=params.eps,
                 v_ref=params.v_ref, w12=params.w12)
    online = params.estimate_online or estimator is not None
    if online and estimator is None:
        estimator = IrlEstimator(window=params.irl_window, prior=params.irl_prior,
                                 w12=params.w12, v_ref=params.v_ref, eps=params.eps, dt=dt,
                                 u_min=params.u_min, u_max=params.u_max)
    if estimator is not None:
        estimator.reset()
    n = params.max_steps
    P = np.empty((n_veh, n + 1))
    V = np.empty((n_veh, n + 1))
    A = np.empty((n_veh, n))
    P[:, 0], V[:, 0] = x[0::2], x[1::2]
    considered = np.empty(n, int)
    modes: list[str] = []
    mpc_ms = np.empty(n)
    irl_ms: list[float] = []
    theta_used = np.empty((n, 2))
    z_used = np.empty((n, 2))
    t_f = n * dt
    exited = False
    current = -1
    k = 0
    for k in range(n):  # noqa: B007 - k is used after the loop
        p, v = P[:, k], V[:, k]
        ahead = [j for j in range(1, n_veh) if p[j] <= 0.0]
        j = ahead[0] if ahead else n_veh - 1
        if j != current:
            mpc.reset()
            if estimator is not None and current != -1:
                estimator.reset()
            current = j
        th = estimator.theta.copy() if estimator is not None else theta
        zk = np.asarray(policy(th), float).reshape(2) if policy is not None else z
        sol = mpc.solve([p[0], v[0], p[j], v[j]], 10.0 ** zk, 10.0 ** th)
        lo = max(params.u_min, (params.v_min - v[0]) / dt)
        hi = min(params.u_max, (params.v_max - v[0]) / dt)
        A[0, k] = min(max(sol.u, lo), hi) if lo <= hi else lo
        for i in range(1, n_veh):
            ilo, ihi = admissible_interval(v[i], params.u_min, params.u_max, dt)
            if i > 1:  # a following HDV keeps its gap to the one ahead (module docstring)
                ihi = max(ilo, min(ihi, _follower_cap(p[i], v[i], p[i - 1], v[i - 1], params)))
            A[i, k] = hdv_action(p[i], v[i], p[0], v[0], w2_true[0], w2_true[1], params.w12,
                                 v_ref=params.v_ref, eps=params.eps, dt=dt, interval=(ilo, ihi))
        if estimator is not None:
            t0 = time.perf_counter()
            estimator.make_step(HdvObservation(p[0], v[0], p[j], v[j], A[j, k]))
            irl_ms.append((time.perf_counter() - t0) * 1e3)
        considered[k] = j
        modes.append(sol.mode)
        mpc_ms[k] = sol.solve_ms
        theta_used[k], z_used[k] = th, zk
        P[:, k + 1] = p + dt * v + 0.5 * dt * dt * A[:, k]
        V[:, k + 1] = v + dt * A[:, k]
        if P[0, k + 1] >= params.exit_position:
            frac = (params.exit_position - P[0, k]) / (P[0, k + 1] - P[0, k])
            t_f = (k + frac) * dt
            exited = True
            break
    steps = k + 1
    t = dt * np.arange(steps + 1)
    Pk, Vk = P[:, :steps + 1], V[:, :steps + 1]
    crossing: list[float | None] = []
    for i in range(n_veh):
        idx = np.nonzero((Pk[i, :-1] < 0.0) & (Pk[i, 1:] >= 0.0))[0]
        if idx.size:
            c = int(idx[0])
            crossing.append(float((c + (-Pk[i, c]) / (Pk[i, c + 1] - Pk[i, c])) * dt))
        else:
            crossing.append(None)
    return Trajectory(t=t, p=Pk.copy(), v=Vk.copy(), a=A[:, :steps].copy(),
                      considered=considered[:steps].copy(), modes=modes,
                      mpc_ms=mpc_ms[:steps].copy(), irl_ms=np.asarray(irl_ms),
                      theta_used=theta_used[:steps].copy(), z_used=z_used[:steps].copy(),
                      t_f=float(t_f), exited=exited, r=params.r, dt=dt,
                      crossing_times=crossing)


def run_metrics(traj: Trajectory, params: CavParams) -> dict[str, float]:
    """The per-run metrics; ``value`` is ``J̃`` of eq. (15) (module docstring for μ)."""
    dur = traj.input_durations()
    a1 = traj.a[0]
    accel_integral = float(np.sum(a1 * a1 * dur))
    mean_abs = float(np.sum(np.abs(a1) * dur) / traj.t_f) if traj.t_f > 0 else 0.0
    g = traj.g_coll()
    coll = float(expit(params.collision_sharpness * g))
    value = (params.lambda_time * traj.t_f + params.lambda_acce * accel_integral
             + params.lambda_coll * coll)
    return {
        "value": float(value),
        "travel_time": float(traj.t_f),
        "accel_integral": accel_integral,
        "mean_abs_accel": mean_abs,
        "min_distance": float(traj.distances().min()),
        "g_coll": g,
        "collision_penalty": float(params.lambda_coll * coll),
        "safe": 1.0 if g <= 0.0 else 0.0,
        "exited": 1.0 if traj.exited else 0.0,
        "fallbacks": float(traj.fallbacks),
        "mpc_ms_median": float(np.median(traj.mpc_ms)) if traj.mpc_ms.size else 0.0,
    }
