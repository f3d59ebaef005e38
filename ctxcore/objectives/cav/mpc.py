"""The CAV's potential-game MPC of paper eq. (9)–(14), built once per process with CasADi.

Over the horizon ``k = t, …, t+H−1`` the MPC chooses both cars' inputs to minimize the potential
function eq. (9)::

    Σ_k Σ_{i=1,2} [ω_i1 a_{i,k}² + ω_i2 (v_{i,k+1} − v_ref)²] − ω12 log(p_{1,k+1}² + p_{2,k+1}² + ε)

subject to the dynamics eq. (6), the bounds eq. (7) (``u_min ≤ a_{i,k} ≤ u_max`` for both cars,
``v_min ≤ v_{1,k+1} ≤ v_max`` for the CAV) and the safety constraint eq. (8)
``r² − (p_{1,k+1}² + p_{2,k+1}²) ≤ 0``; the CAV applies its first input.

**Formulation.** The states are eliminated by substituting the dynamics (a condensed NLP): the
only decision variables are the ``2H`` inputs, whose bounds are simple variable bounds; the
constraints are the ``H`` CAV speeds (linear) and the ``H`` safety constraints. The NLP is built
with CasADi ``SX`` and solved by IPOPT (exact Hessian, MUMPS), with the initial states and the
weights as NLP parameters, so one solver serves every step of every run of a process (a
module-level cache keyed by the horizon and the constants). Each step is warm-started from the
previous solution shifted one step along the time axis (the last input repeated), primal and dual
(``lam_x0``/``lam_g0``), with ``warm_start_init_point`` and a small ``mu_init``; the barrier
parameter is adaptive (Mehrotra-style), which halves the iterations against the monotone
default. Measured alternatives, rejected: a sparse formulation keeping the states (~4x more
iterations), a limited-memory Hessian (10x slower, with fallbacks), and ``sqpmethod`` with
``qrqp`` (seconds per solve on this non-convex problem).

**Fast path.** Warm steps first try the compiled SQP solver of ``fast.py`` (``daqp`` QPs); if
that fails (an indefinite Hessian, mostly next to the conflict point) the same compiled SQP on
the augmented NLP that penalizes the constraints active in the warm start (same solution, convex
QPs), then the uncompiled SQP with ``ipqp`` QPs — each one call of a checked-step function that
also computes the KKT error and the feasibility of its answer, accepted only at a KKT point of
eq. (14) within ``KKT_TOL`` with violations ``≤ FEAS_TOL``; otherwise the IPOPT path above runs
unchanged. Cold starts (the first step of a run, or after a reset) try the compiled SQP and then
the ``ipqp`` one from a few initial guesses (``CavMPC._cold_starts``; status ``"cold"``), checked
the same way, before IPOPT; warm steps whose two compiled tries fail try the compiled SQP from
those guesses before the ``ipqp`` SQP (status ``"restart"``; the order: ``CavMPC._fast_tries``).
``CavMPC(fast=False)`` or ``CTX_CAV_FAST=0`` gives the plain IPOPT controller.

**Fallbacks.** A solve whose status is not a success, or whose solution violates a constraint by
more than ``1e-6``, is retried on the slack problem — the safety constraints softened to
``r² − d_k² ≤ s``, ``s ≥ 0``, with the penalty ``1e4 s² + 1e4 s`` added — and counted as a
fallback. If that fails too, the CAV brakes at ``u_min`` (limited so its speed stays ``≥ v_min``)
and the step is counted as a default. A solve never raises.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import casadi as ca
import numpy as np

from ctxcore.objectives.cav.fast import (
    AUG_PENALTY,
    KKT_TOL,
    fast_enabled,
    fast_solver,
    kkt_function,
    nonconvex_step,
    quiet_stderr,
    step_size,
)

SLACK_PENALTY = 1e4
FEAS_TOL = 1e-6
_OK = ("Solve_Succeeded", "Solved_To_Acceptable_Level", "SOLVER_RET_SUCCESS")

_SOLVERS: dict[tuple[Any, ...], dict[str, Any]] = {}

_IPOPT_COMMON: dict[str, Any] = {
    "ipopt.print_level": 0,
    "print_time": False,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-6,
    "ipopt.acceptable_tol": 1e-5,
    "ipopt.max_iter": 150,
    "ipopt.constr_viol_tol": 1e-8,
    "ipopt.mu_strategy": "adaptive",
}


def _nlp(horizon: int, dt: float, v_ref: float, eps: float, r: float,
         slack: bool) -> dict[str, Any]:
    """The condensed NLP of eq. (14) (or its slack version) as a CasADi ``SX`` dict."""
    h = horizon
    a1 = ca.SX.sym("a1", h)
    a2 = ca.SX.sym("a2", h)
    par = ca.SX.sym("par", 9)
    p1, v1, p2, v2, w11, w12, w21, w22, wsh = (par[i] for i in range(9))
    cost = 0
    g_speed = []
    g_safe = []
    s = ca.SX.sym("s") if slack else None
    for k in range(h):
        p1 = p1 + dt * v1 + 0.5 * dt * dt * a1[k]
        v1 = v1 + dt * a1[k]
        p2 = p2 + dt * v2 + 0.5 * dt * dt * a2[k]
        v2 = v2 + dt * a2[k]
        d2 = p1 * p1 + p2 * p2
        cost += (w11 * a1[k] ** 2 + w12 * (v1 - v_ref) ** 2
                 + w21 * a2[k] ** 2 + w22 * (v2 - v_ref) ** 2 - wsh * ca.log(d2 + eps))
        g_speed.append(v1)
        g_safe.append(r * r - d2 - (s if slack else 0))
    x = ca.vertcat(a1, a2)
    if slack:
        x = ca.vertcat(x, s)
        cost += SLACK_PENALTY * s * s + SLACK_PENALTY * s
    return {"x": x, "p": par, "f": cost, "g": ca.vertcat(*g_speed, *g_safe)}


def _build(horizon: int, dt: float, v_ref: float, eps: float, r: float,
           slack: bool, warm: bool) -> Any:
    """The condensed NLP of eq. (14) (or its slack version) as a CasADi IPOPT solver."""
    nlp = _nlp(horizon, dt, v_ref, eps, r, slack)
    opts = dict(_IPOPT_COMMON)
    if warm:
        opts.update({
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-4,
            "ipopt.warm_start_bound_push": 1e-6,
            "ipopt.warm_start_mult_bound_push": 1e-6,
            "ipopt.warm_start_slack_bound_push": 1e-6,
        })
    return ca.nlpsol("cav_mpc" + ("_slack" if slack else "") + ("_warm" if warm else ""),
                     "ipopt", nlp, opts)


def get_solvers(horizon: int, dt: float, v_ref: float, eps: float, r: float) -> dict[str, Any]:
    """The cached solvers (``cold``, ``warm``, ``slack``; ``fast`` and its ``kkt`` check unless
    ``CTX_CAV_FAST=0``, see ``fast.py``) for these constants, built once per process."""
    key = (horizon, float(dt), float(v_ref), float(eps), float(r))
    entry = _SOLVERS.get(key)
    if entry is None:
        entry = {
            "cold": _build(horizon, dt, v_ref, eps, r, slack=False, warm=False),
            "warm": _build(horizon, dt, v_ref, eps, r, slack=False, warm=True),
            "slack": _build(horizon, dt, v_ref, eps, r, slack=True, warm=False),
        }
        if fast_enabled():
            nlp = _nlp(horizon, dt, v_ref, eps, r, slack=False)
            entry["fast"], entry["fast_kind"] = fast_solver(nlp, horizon, dt)
            entry["aug"], entry["aug_kind"] = fast_solver(nlp, horizon, dt, AUG_PENALTY)
            entry["nonconvex"] = nonconvex_step(nlp, horizon, dt)
            entry["kkt"] = kkt_function(nlp)
        _SOLVERS[key] = entry
    return entry


@dataclass
class MPCSolution:
    """One MPC step: the applied CAV input and the predicted trajectories ``(H+1,)``."""

    a1: np.ndarray
    a2: np.ndarray
    p1: np.ndarray
    v1: np.ndarray
    p2: np.ndarray
    v2: np.ndarray
    status: str
    mode: str  # "hard" | "slack" | "default"
    solve_ms: float
    iterations: int = 0

    @property
    def u(self) -> float:
        """The CAV's first input, the one applied (receding horizon)."""
        return float(self.a1[0])


@dataclass
class CavMPC:
    """The CAV controller of eq. (14) with its warm-start state (one instance per run)."""

    horizon: int = 20
    dt: float = 0.2
    v_min: float = 0.0
    v_max: float = 0.5
    u_min: float = -1.0
    u_max: float = 0.8
    r: float = 0.2
    eps: float = 1e-6
    v_ref: float = 0.5
    w12: float = 1.0
    fast: bool | None = None  # SQP warm steps (``fast.py``); None: on unless CTX_CAV_FAST=0
    reuse_cold: bool = True  # a cold step with the last cold step's inputs: its result again
    fast_steps: int = field(default=0, repr=False)  # steps solved by the SQP path
    nonconvex_steps: int = field(default=0, repr=False)  # of which by the ipqp SQP
    cold_fast_steps: int = field(default=0, repr=False)  # of which cold steps (_cold_starts)
    restart_steps: int = field(default=0, repr=False)  # of which warm ones from _cold_starts
    _x: np.ndarray | None = field(default=None, repr=False)
    _lam_x: np.ndarray | None = field(default=None, repr=False)
    _lam_g: np.ndarray | None = field(default=None, repr=False)
    _prev: np.ndarray | None = field(default=None, repr=False)  # the last fast step's output
    _last_cold: tuple[Any, ...] | None = field(default=None, repr=False)  # see solve()

    def __post_init__(self) -> None:
        if self.fast is None:
            self.fast = fast_enabled()
        self._solvers = get_solvers(self.horizon, self.dt, self.v_ref, self.eps, self.r)
        h = self.horizon
        self._lbx = np.full(2 * h, self.u_min)
        self._ubx = np.full(2 * h, self.u_max)
        self._lbg = np.concatenate([np.full(h, self.v_min), np.full(h, -np.inf)])
        self._ubg = np.concatenate([np.full(h, self.v_max), np.zeros(h)])
        self._out_size = step_size(2 * h, 2 * h, h)
        # the fast steps' arguments and result live in these arrays, bound once to each step
        # function's buffer: a call then converts nothing (DM(par), call() and full() cost
        # ~3x the compiled step itself)
        self._in_prev = np.zeros(self._out_size)
        self._in_par = np.zeros(9)
        self._in_bounds = np.concatenate([self._lbx, self._ubx, self._lbg, self._ubg])
        self._res = np.zeros(self._out_size)
        self._buffers: dict[str, tuple[Any, Any]] = {}
        if self.fast:
            for key in ("fast", "aug", "nonconvex"):
                if key in self._solvers:
                    buf, call = self._solvers[key].buffer()
                    for i, arr in enumerate((self._in_prev, self._in_par, self._in_bounds)):
                        buf.set_arg(i, memoryview(arr))
                    buf.set_res(0, memoryview(self._res))
                    self._buffers[key] = (buf, call)
        # condensed dynamics (dynamics.rollout): p_k = p0 + k dt v0 + C a, v_k = v0 + dt L a
        k = np.arange(1, h + 1)[:, None]
        j = np.arange(h)[None, :]
        self._cp = self.dt * self.dt * np.where(j < k, k - j - 0.5, 0.0)
        self._cv = self.dt * (j < k).astype(float)
        self._kdt = self.dt * np.arange(h + 1)

    def reset(self) -> None:
        """Forget the warm start (a new run, or a different HDV to consider)."""
        self._x = self._lam_x = self._lam_g = self._prev = None

    @staticmethod
    def _shift(arr: np.ndarray, blocks: int, h: int) -> np.ndarray:
        out = arr.copy()
        for b in range(blocks):
            seg = arr[b * h:(b + 1) * h]
            out[b * h:(b + 1) * h - 1] = seg[1:]
            out[(b + 1) * h - 1] = seg[-1]
        return out

    def _predict(self, x: np.ndarray, state: np.ndarray) -> tuple[np.ndarray, ...]:
        h = self.horizon
        p1 = np.empty(h + 1)
        v1 = np.empty(h + 1)
        p2 = np.empty(h + 1)
        v2 = np.empty(h + 1)
        p1[0], v1[0], p2[0], v2[0] = state
        a1, a2 = x[:h], x[h:2 * h]
        p1[1:] = state[0] + self._kdt[1:] * state[1] + self._cp @ a1
        v1[1:] = state[1] + self._cv @ a1
        p2[1:] = state[2] + self._kdt[1:] * state[3] + self._cp @ a2
        v2[1:] = state[3] + self._cv @ a2
        return p1, v1, p2, v2

    def first_step_unsafe(self, state: np.ndarray) -> bool:
        """Whether no inputs within their bounds (widened by ``FEAS_TOL``) keep the first
        predicted step within ``FEAS_TOL`` of the safety constraint eq. (8): then every try of
        the hard problem would be rejected (the fast ones and IPOPT's alike accept a solution
        only within ``FEAS_TOL``), so :meth:`solve` goes straight to the slack problem — the
        same solution, without the ~50 IPOPT iterations that prove the problem infeasible.

        ``d² = p1'² + p2'²`` with ``p' = p + dt v + ½ dt² a`` is separable and convex in each
        input, so its maximum over the input box is at the box's ends, car by car. This is
        when both cars stand inside ``r`` of each other (a deadlock before the conflict
        point): measured, such a step 140 ms before, the slack solve's ~20–40 ms after. The
        step's ``iterations`` are then the slack solve's alone.
        """
        half = 0.5 * self.dt * self.dt
        lo, hi = self.u_min - FEAS_TOL, self.u_max + FEAS_TOL
        d2 = 0.0
        for p, v in ((state[0], state[1]), (state[2], state[3])):
            base = p + self.dt * v
            d2 += max((base + half * lo) ** 2, (base + half * hi) ** 2)
        return bool(self.r ** 2 - d2 > 2 * FEAS_TOL)  # 2×: the solver's rounding is far below

    def violation(self, x: np.ndarray, state: np.ndarray) -> float:
        """Largest violation of the bounds eq. (7) and the safety constraint eq. (8)."""
        h = self.horizon
        p1, v1, p2, v2 = self._predict(x, state)
        viol = [
            np.max(self.u_min - x[:2 * h]), np.max(x[:2 * h] - self.u_max),
            np.max(self.v_min - v1[1:]), np.max(v1[1:] - self.v_max),
            np.max(self.r ** 2 - (p1[1:] ** 2 + p2[1:] ** 2)),
        ]
        return float(max(0.0, *viol))

    def solve(self, state: np.ndarray | list[float], w1: np.ndarray | list[float],
              w2: np.ndarray | list[float]) -> MPCSolution:
        """Solve eq. (14) from ``state = [p1, v1, p2, v2]`` with ``ω1``, ``ω2`` (linear weights).

        Never raises: see the module docstring for the slack and default fallbacks.

        A cold step (no warm start: the first of a run, or after a fallback's reset) is a
        function of its inputs alone, so one whose state and weights equal the last cold step's
        bit for bit gets that step's result again (``reuse_cold``), the counters and the warm
        start it left included: the same solution, status, mode and iterations, only
        ``solve_ms`` is this call's own. That is the deadlock in which both cars stand still
        before the conflict point: every step is then the same slack solve (after
        :meth:`first_step_unsafe`; before it, also the fast tries and IPOPT's infeasibility
        verdict, ~100 ms a step) for up to ``max_steps`` steps (measured: one such run of the
        paper study 20.3 s before both, 0.23 s after).
        """
        t0 = time.perf_counter()
        if self._x is not None or not self.reuse_cold:
            return self._solve(state, w1, w2)
        key = np.concatenate([np.asarray(state, float).ravel(), np.asarray(w1, float).ravel(),
                              np.asarray(w2, float).ravel()]).tobytes()  # w12: fixed per MPC
        last = self._last_cold
        if last is not None and last[0] == key:
            _, sol, warm, counts = last
            self._x, self._lam_x, self._lam_g, self._prev = warm
            self.fast_steps += counts[0]
            self.nonconvex_steps += counts[1]
            self.cold_fast_steps += counts[2]
            self.restart_steps += counts[3]
            return replace(sol, solve_ms=(time.perf_counter() - t0) * 1e3)
        before = self._counts()
        sol = self._solve(state, w1, w2)
        counts = tuple(a - b for a, b in zip(self._counts(), before, strict=True))
        warm = tuple(None if a is None else a.copy()
                     for a in (self._x, self._lam_x, self._lam_g, self._prev))
        self._last_cold = (key, sol, warm, counts)
        return sol

    def _counts(self) -> tuple[int, int, int, int]:
        return self.fast_steps, self.nonconvex_steps, self.cold_fast_steps, self.restart_steps

    def _solve(self, state: np.ndarray | list[float], w1: np.ndarray | list[float],
               w2: np.ndarray | list[float]) -> MPCSolution:
        h = self.horizon
        state = np.asarray(state, float)
        t0 = time.perf_counter()
        par = self._in_par
        par[:4] = state
        par[4:6] = w1
        par[6:8] = w2
        par[8] = self.w12
        warm = self._x is not None
        unsafe = self.first_step_unsafe(state)
        if self._buffers and not unsafe:
            for key, prev, status in self._fast_tries(state, warm):
                out = self._try_fast(key, prev)
                if out is not None:
                    self.fast_steps += 1
                    self.nonconvex_steps += key == "nonconvex"
                    self.cold_fast_steps += status == "cold"
                    self.restart_steps += status == "restart"
                    key = status
                    n = 2 * h  # out = [x; lam_x; lam_g; kkt; viol; p1; v1; p2; v2]
                    self._x, self._lam_x, self._lam_g = out[:n], out[n:2 * n], out[2 * n:3 * n]
                    p1, v1, p2, v2 = (out[3 * n + 2 + i * (h + 1):3 * n + 2 + (i + 1) * (h + 1)]
                                      for i in range(4))
                    return MPCSolution(out[:h].copy(), out[h:n].copy(), p1, v1, p2, v2, key,
                                       "hard", (time.perf_counter() - t0) * 1e3, 0)
        par = par.copy()  # IPOPT's argument: not the buffer the next step overwrites
        mode = "hard"
        if unsafe:  # no acceptable hard solution exists: the slack problem's turn
            ok, x, lam_x, lam_g, iters = False, None, None, None, 0
        else:
            ok, status, x, lam_x, lam_g, iters = self._hard_ipopt(state, par, warm)
        if ok:
            self._x, self._lam_x, self._lam_g, self._prev = x, lam_x, lam_g, None
        else:
            mode = "slack"
            x0 = np.zeros(2 * h + 1)
            if self._x is not None:
                x0[:2 * h] = self._shift(self._x, 2, h)
            args = {"x0": x0, "p": par, "lbx": np.append(self._lbx, 0.0),
                    "ubx": np.append(self._ubx, np.inf), "lbg": self._lbg, "ubg": self._ubg}
            status, xs, _, _, iters2 = self._call(self._solvers["slack"], args)
            iters += iters2
            if xs is not None and status in _OK:
                x = xs[:2 * h]
            else:
                mode = "default"
                x = self._default(state)
            self.reset()  # do not warm-start the hard problem from a softened solution
        ms = (time.perf_counter() - t0) * 1e3
        p1, v1, p2, v2 = self._predict(x, state)
        return MPCSolution(x[:h].copy(), x[h:2 * h].copy(), p1, v1, p2, v2, status, mode, ms,
                           iters)

    def _hard_ipopt(self, state: np.ndarray, par: np.ndarray,
                    warm: bool) -> tuple[bool, str, Any, Any, Any, int]:
        """IPOPT on the hard problem, warm-started when ``warm``, retried cold if that fails:
        ``(ok, status, x, lam_x, lam_g, iterations)``, ``ok`` when the solution is accepted."""
        h = self.horizon
        cold = {"x0": np.zeros(2 * h), "p": par, "lbx": self._lbx, "ubx": self._ubx,
                "lbg": self._lbg, "ubg": self._ubg}
        tries = [("cold", cold)]
        if warm:  # a poor warm start: retry cold before softening the problem
            tries.insert(0, ("warm", {**cold, "x0": self._shift(self._x, 2, h),
                                      "lam_x0": self._shift(self._lam_x, 2, h),
                                      "lam_g0": self._shift(self._lam_g, 2, h)}))
        iters = 0
        for key, args in tries:
            status, x, lam_x, lam_g, n = self._call(self._solvers[key], args)
            iters += n
            ok = x is not None and status in _OK and self.violation(x, state) <= FEAS_TOL
            if ok:
                break
        return ok, status, x, lam_x, lam_g, iters

    def _fast_tries(self, state: np.ndarray,
                    warm: bool) -> Iterator[tuple[str, np.ndarray | None, str]]:
        """``(solver key, prev or None for the warm start, status)`` of the SQP tries, in order:
        with a warm start the compiled SQP and the compiled SQP on the augmented NLP; then the
        compiled SQP from each of :meth:`_cold_starts`' guesses (status ``"cold"``, or
        ``"restart"`` on a warm step); then, with a warm start, the ``ipqp`` SQP; last the
        ``ipqp`` SQP from each guess. A restart may take another local optimum than IPOPT's
        warm solve: on the 156 warm steps of 200 seeded runs that IPOPT solved after the three
        warm-started tries failed, the compiled SQP's restarts solved 103, 29 with IPOPT's
        input and 71 of the other 74 at a lower MPC cost. The restarts come before the warm
        ``ipqp`` SQP because they cost 0.1–0.2 ms a try against its ~2 ms: the p99 of the MPC
        step over those runs 2.24 -> 1.48 ms (40 of the 160 steps the ``ipqp`` SQP solved are
        restarts then)."""
        status = "restart" if warm else "cold"
        if warm:
            for key in ("fast", "aug"):
                yield key, None, key
        guesses = self._cold_starts(state)
        for guess in guesses:
            yield "fast", guess, status
        if warm:
            yield "nonconvex", None, "nonconvex"
        for guess in guesses:
            yield "nonconvex", guess, status

    def _cold_starts(self, state: np.ndarray) -> list[np.ndarray]:
        """The cold SQP's initial guesses, in the layout of :func:`checked_step`'s ``prev``
        (pre-shifted: its shift is the guess), tried in this order: both cars coast (the
        IPOPT cold start), the HDV brakes to a stop while the CAV coasts, the CAV brakes to a
        stop while the HDV coasts (multipliers zero). From a coasting guess that brings both
        cars near the conflict point together the Hessian of the log barrier is indefinite
        and ``daqp`` fails; a guess in which one car yields usually avoids that. Measured on
        the first steps of 200 seeded runs: 182 accepted (74 from the first guess, 0.1–0.2 ms
        a try against ~7 ms for IPOPT's cold solve); 177 are IPOPT's solution (within its
        tolerance), 5 another local optimum, each with a lower MPC cost than IPOPT's."""
        h = self.horizon
        guesses = []
        for stops in (None, 1, 0):  # the car index (0: CAV, 1: HDV) that brakes, if any
            buf = np.zeros(self._out_size)
            if stops is not None:
                v = state[2 * stops + 1]
                seg = buf[stops * h:(stops + 1) * h]
                for k in range(1, h):  # seg[k] is step k-1 of the guess (pre-shifted)
                    seg[k] = max(self.u_min, -v / self.dt)
                    v += self.dt * seg[k]
                seg[0] = seg[1]
            guesses.append(buf)
        return guesses

    def _try_fast(self, key: str, prev: np.ndarray | None = None) -> np.ndarray | None:
        """A checked SQP step of ``fast.py`` (``key``: the compiled ``fast`` or ``aug`` one or
        the ``nonconvex`` one) from ``prev`` (default: the warm start): its output if finite,
        feasible and KKT to tolerance, else None."""
        if prev is None:
            prev = self._prev
        if prev is None:  # the last step was IPOPT's: its solution in checked_step's layout
            assert self._x is not None and self._lam_x is not None and self._lam_g is not None
            prev = np.zeros(self._out_size)
            n = self._x.size
            prev[:n], prev[n:2 * n], prev[2 * n:2 * n + self._lam_g.size] = (
                self._x, self._lam_x, self._lam_g)
        self._in_prev[:] = prev
        buf, call = self._buffers[key]
        try:
            if key == "nonconvex":
                with quiet_stderr():  # ipqp's LDLᵀ warns on exact zero pivots (fast.py)
                    call()
            else:
                call()
        except Exception:  # noqa: BLE001 - the IPOPT path takes over
            return None
        if buf.ret() != 0:  # an evaluation error (the result buffer is not written then)
            return None
        res = self._res
        n = 6 * self.horizon
        # NaN fails both comparisons, so a non-finite KKT error or violation is rejected too
        if not (res[n] <= KKT_TOL and res[n + 1] <= FEAS_TOL and np.isfinite(res).all()):
            return None
        out = res.copy()
        self._prev = out
        return out

    def _default(self, state: np.ndarray) -> np.ndarray:
        """Safe default inputs: the CAV brakes at ``u_min`` (speed kept ≥ v_min), HDV coasts."""
        h = self.horizon
        x = np.zeros(2 * h)
        v = state[1]
        for k in range(h):
            a = max(self.u_min, (self.v_min - v) / self.dt)
            x[k] = min(a, self.u_max)
            v = v + self.dt * x[k]
        return x

    @staticmethod
    def _call(solver: Any, args: dict[str, Any]) -> tuple[str, Any, Any, Any, int]:
        try:
            out = solver(**args)
            st = solver.stats()
            x = np.asarray(out["x"]).ravel()
            if not np.all(np.isfinite(x)):
                return "nonfinite", None, None, None, int(st.get("iter_count", 0))
            return (str(st.get("return_status", "")), x, np.asarray(out["lam_x"]).ravel(),
                    np.asarray(out["lam_g"]).ravel(), int(st.get("iter_count", 0)))
        except Exception as exc:  # noqa: BLE001 - a solver error becomes a fallback
            return f"error: {exc}", None, None, None, 0
