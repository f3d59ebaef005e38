"""The fast warm-start path of the MPC: SQP solvers called as one checked step, the first
compiled to C.

IPOPT costs ~1 ms per call before its first iteration (it rebuilds its algorithm objects and the
MUMPS instance on every solve), more than the whole step budget of a paper-scale study. Warm steps
therefore first try CasADi's ``sqpmethod`` (exact Hessian, ``daqp`` QPs) from the shifted previous
primal–dual solution; it typically converges in 1–2 iterations. About 13 % of warm steps fail there
because the Hessian of the Lagrangian is indefinite (``daqp`` needs a convex QP); those try the same
compiled SQP on :func:`augmented_nlp` (the constraints active in the warm start penalized: same
solution, positive definite Hessian; 87 % of them succeed), and the rest the SQP with ``ipqp`` QPs
(:func:`nonconvex_step`); cold steps, and warm steps whose two compiled tries fail, also start the
SQPs from a few fixed initial guesses (``CavMPC._cold_starts`` and ``CavMPC._fast_tries`` in
``mpc.py``), which leaves IPOPT 0.2 % of the steps. Each try is one call of :func:`checked_step`,
which shifts the warm start, solves, and computes the answer's KKT error — stationarity of the
Lagrangian, sign and complementarity of the multipliers, scaled like IPOPT's ``tol``
(:func:`kkt_residual` is the same formula in numpy) — its largest constraint violation and the
predicted trajectories, so Python makes one call per try (through a function buffer bound to numpy
arrays, ``CavMPC.__post_init__``: nothing converted). An answer is accepted only at a KKT point
within ``KKT_TOL`` that is feasible; anything else goes to the IPOPT path unchanged. So every
accepted input is a KKT point of eq. (14) within ``KKT_TOL``; ``bench/bench_cav.py`` compares the
metrics of 200 seeded runs with the code before.

**Compilation.** The SQP solver (with ``daqp``) is generated as C by CasADi, compiled with
``gcc -O2`` against CasADi's static ``daqp`` library into a shared object cached per user
(``$CTX_CACHE_DIR`` or ``~/.cache/ctx/cav``, one file per hash of the generated source and the
compiler flags) and loaded with ``casadi.external``. The build writes to a temporary name and
renames atomically, so concurrent processes can build the same cache. If compilation or loading
fails the uncompiled ``sqpmethod`` is used instead (one warning); ``CTX_CAV_COMPILE=0`` skips
compilation and ``CTX_CAV_FAST=0`` disables the SQP path entirely (IPOPT only).
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ctxcore.config import settings

KKT_TOL = 1e-6
# The SQPs stop at primal/dual infeasibility 1e-7, ten times tighter than the KKT check their
# answers must pass (KKT_TOL); 1e-9 spent time on digits that check does not need. Against 1e-9
# on 200 seeded runs (``python -m bench.bench_cav --baseline 54d17c4 --runs 200``, side by
# side): MPC step median 0.249 vs 0.271 ms, run median 0.0264 vs 0.0297 s; 199 runs give every
# metric within 1e-6 relative, the other one travel time 7e-4 relative; the same IPOPT,
# fallback and safety counts.
SQP_OPTS: dict[str, Any] = {"tol_pr": 1e-7, "tol_du": 1e-7, "max_iter": 20,
                            "min_step_size": 1e-14}
CFLAGS = ["-O2", "-fPIC", "-shared"]
_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def fast_enabled() -> bool:
    """The SQP path is on unless ``CTX_CAV_FAST=0`` (``CoreSettings.cav_fast``)."""
    return settings().cav_fast


def cache_dir() -> Path:
    """Per-user build cache: ``$CTX_CACHE_DIR/cav`` or ``~/.cache/ctx/cav``."""
    root = settings().cache_dir or Path.home() / ".cache" / "ctx"
    return root / "cav"


# Iteration caps of the ipqp SQP: a step it does not solve quickly goes to IPOPT (2–10 ms)
# rather than through up to 20 SQP iterations of up to 1000 QP iterations (16 ms a try on the
# worst run of 200 measured). Over those 200 runs: 8 / 25 send 0.9 % of warm steps to IPOPT
# (5 / 25: 1.3 %, 3 / 50: 2.7 %) and cut the time spent in this solver by 2.9x.
NONCONVEX_SQP_ITER = 8
NONCONVEX_QP_ITER = 25
QPSOL_OPTS: dict[str, dict[str, Any]] = {
    "daqp": {},
    "ipqp": {"print_iter": False, "print_header": False, "print_info": False,
             "max_iter": NONCONVEX_QP_ITER},
}


def build_sqp(nlp: dict[str, Any], name: str = "cav_mpc_fast", qpsol: str = "daqp",
              **sqp_opts: Any) -> Any:
    """The uncompiled CasADi ``sqpmethod`` (QPs by ``qpsol``) for the NLP dict ``nlp``;
    ``sqp_opts`` override :data:`SQP_OPTS`."""
    opts: dict[str, Any] = {"qpsol": qpsol, "print_header": False, "print_iteration": False,
                            "print_status": False, "print_time": False, "error_on_fail": False,
                            "show_eval_warnings": False,
                            "qpsol_options": {"error_on_fail": False, **QPSOL_OPTS[qpsol]}}
    opts.update(SQP_OPTS)
    opts.update(sqp_opts)
    return ca.nlpsol(name, "sqpmethod", nlp, opts)


def compile_solver(solver: Any, directory: Path | None = None) -> Any:
    """``solver`` generated as C, compiled (cached) and loaded; raises if anything fails."""
    directory = cache_dir() if directory is None else Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    casadi_dir = Path(ca.__file__).parent
    inc = casadi_dir / "include"
    lib = casadi_dir / "libdaqpstat.a"
    with tempfile.TemporaryDirectory(dir=directory, prefix=".gen-") as tmp:
        src = Path(tmp) / f"{solver.name()}.c"
        cg = ca.CodeGenerator(src.name, {"with_header": False})
        cg.add(solver)
        cg.generate(tmp + os.sep)
        text = src.read_bytes()
        key = hashlib.sha256(text + " ".join(CFLAGS).encode()
                             + ca.__version__.encode()).hexdigest()[:16]
        so = directory / f"{solver.name()}-{key}.so"
        if not so.exists():
            out = Path(tmp) / "out.so"
            cmd = ["gcc", *CFLAGS, str(src), "-o", str(out), f"-I{inc}", f"-I{inc / 'daqp'}",
                   str(lib), "-lm"]
            res = subprocess.run(cmd, capture_output=True, text=True, check=False)
            if res.returncode != 0:
                raise RuntimeError(f"gcc failed: {res.stderr[-2000:]}")
            os.replace(out, so)  # atomic: concurrent builders of one key write the same file
    return ca.external(solver.name(), str(so))


def step_size(nx: int, ng: int, horizon: int) -> int:
    """Length of :func:`checked_step`'s ``prev`` input and ``out`` output."""
    return 2 * nx + ng + 2 + 4 * (horizon + 1)


def augmented_nlp(nlp: dict[str, Any]) -> dict[str, Any]:
    """``nlp`` with ``½ Σ ρ_i (x_i − t_i)² + ½ Σ σ_j (g_j − s_j)²`` added to its objective;
    ``p = [p; ρ; t; σ; s]``. With ``t``, ``s`` the bounds of the constraints active at a
    solution, that solution stays a KKT point with the same multipliers (the added terms and
    their gradients vanish there), and their Hessian ``Σ σ_j ∇g_j ∇g_jᵀ`` (+ ``ρ`` on the
    diagonal) makes the Hessian of the Lagrangian positive definite for large enough weights
    wherever it is so on the active constraints' null space: an augmented-Lagrangian
    convexification that keeps the solution, which ``daqp`` (convex QPs only) can then solve.
    """
    x, g = nlp["x"], nlp["g"]
    nx, ng = x.shape[0], g.shape[0]
    rho, t, sig, s = (ca.SX.sym(n, m) for n, m in (("rho", nx), ("t", nx), ("sig", ng),
                                                    ("s", ng)))
    f = nlp["f"] + 0.5 * ca.dot(rho, (x - t) ** 2) + 0.5 * ca.dot(sig, (g - s) ** 2)
    return {"x": x, "p": ca.vertcat(nlp["p"], rho, t, sig, s), "f": f, "g": g}


def checked_step(solver: Any, nlp: dict[str, Any], horizon: int, dt: float, name: str,
                 penalty: float | None = None) -> Any:
    """One warm MPC step as a single function, so that Python calls it once per step.

    ``(prev, p, bounds) -> out``: ``prev`` is the previous step's ``out`` (only its leading
    ``[x; lam_x; lam_g]`` is read, each a pair of ``horizon`` blocks); it is shifted one step
    (the last entry repeated) and warm-starts ``solver`` on the NLP ``nlp`` with parameters
    ``p`` and ``bounds = [lbx; ubx; lbg; ubg]``;
    ``out = [x; lam_x; lam_g; kkt; viol; p1; v1; p2; v2]`` adds the solution's scaled KKT error
    (:func:`kkt_residual`, same formula), its largest bound or constraint violation and the
    predicted trajectories ``(horizon + 1,)`` of both cars (initial state first, sampling
    time ``dt``). With ``penalty``, ``solver`` solves :func:`augmented_nlp` of ``nlp`` with
    weight ``penalty`` on every constraint whose warm-start multiplier exceeds ``1e-6`` (its
    target the bound of the multiplier's sign); the KKT error is always that of ``nlp``.
    """
    h = horizon
    nx, ng = nlp["x"].shape[0], nlp["g"].shape[0]
    prev = ca.MX.sym("prev", step_size(nx, ng, h))  # a previous ``out``: fed back unconverted
    par = ca.MX.sym("p", nlp["p"].shape[0])
    bounds = ca.MX.sym("bounds", 2 * nx + 2 * ng)

    def shift(v: Any) -> Any:
        return ca.vertcat(*[ca.vertcat(v[b * h + 1:(b + 1) * h], v[(b + 1) * h - 1])
                            for b in range(v.shape[0] // h)])

    lbx, ubx = bounds[:nx], bounds[nx:2 * nx]
    lbg, ubg = bounds[2 * nx:2 * nx + ng], bounds[2 * nx + ng:]
    lam_x0, lam_g0 = shift(prev[nx:2 * nx]), shift(prev[2 * nx:2 * nx + ng])
    p_solver = par
    if penalty is not None:
        def active(lam: Any, lo: Any, hi: Any) -> tuple[Any, Any]:
            weight = ca.if_else(ca.fabs(lam) > 1e-6, penalty, 0.0)
            # finite targets: an infinite bound is never the active one (weight 0 there)
            return weight, ca.if_else(lam > 0, ca.fmin(hi, 1e3), ca.fmax(lo, -1e3))
        rho, t = active(lam_x0, lbx, ubx)
        sig, s = active(lam_g0, lbg, ubg)
        p_solver = ca.vertcat(par, rho, t, sig, s)
    sol = solver(x0=shift(prev[:nx]), p=p_solver, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg,
                 lam_x0=lam_x0, lam_g0=lam_g0)
    x, lam_x, lam_g = sol["x"], sol["lam_x"], sol["lam_g"]
    grad, g = kkt_function(nlp)(x, par, lam_g)
    grad = grad + lam_x
    scale = ca.fmax(1.0, ca.mmax(ca.fabs(lam_x)) + ca.mmax(ca.fabs(lam_g)))
    res = ca.mmax(ca.fabs(grad)) / scale
    for val, lam, lo, hi in ((x, lam_x, lbx, ubx), (g, lam_g, lbg, ubg)):
        up = ca.if_else(lam > 0, lam * ca.fmin(hi - val, 1e3), 0.0)
        dn = ca.if_else(lam < 0, -lam * ca.fmin(val - lo, 1e3), 0.0)
        res = ca.fmax(res, ca.fmax(ca.mmax(ca.fabs(up)), ca.mmax(ca.fabs(dn))))
    viol = ca.fmax(0.0, ca.mmax(ca.vertcat(lbx - x, x - ubx, lbg - g, g - ubg)))
    # predicted trajectories, eq. (6) (the same condensed form as CavMPC._predict)
    traj = []
    for car in range(2):
        pk, vk = par[2 * car], par[2 * car + 1]
        ps, vs = [pk], [vk]
        for k in range(h):
            a = x[car * h + k]
            pk, vk = pk + dt * vk + 0.5 * dt * dt * a, vk + dt * a
            ps.append(pk)
            vs.append(vk)
        traj += [ca.vertcat(*ps), ca.vertcat(*vs)]
    out = ca.vertcat(x, lam_x, lam_g, res, viol, *traj)
    return ca.Function(name, [prev, par, bounds], [out])


# weight of the augmented NLP's penalties: on the failed steps of 40 runs 1e1–1e3 rescued about as
# many (1e3 slightly most), 1e4 fewer (the QPs get ill-conditioned)
AUG_PENALTY = 1e3


def fast_solver(nlp: dict[str, Any], horizon: int, dt: float,
                penalty: float | None = None) -> tuple[Any, str]:
    """``(step, kind)``: the :func:`checked_step` of the ``daqp`` SQP (on the
    :func:`augmented_nlp` with ``penalty``, if given), compiled (``"compiled"``), else
    uncompiled (``"sqp"``)."""
    if penalty is None:
        step = checked_step(build_sqp(nlp), nlp, horizon, dt, "cav_mpc_fast_step")
    else:
        step = checked_step(build_sqp(augmented_nlp(nlp), "cav_mpc_aug"), nlp, horizon, dt,
                            "cav_mpc_aug_step", penalty)
    if not settings().cav_compile:
        return step, "sqp"
    try:
        return compile_solver(step), "compiled"
    except Exception as exc:  # noqa: BLE001 - any build problem means the uncompiled solver
        _warn_once(f"ctx.cav: compiling the MPC's SQP solver failed ({exc}); using the "
                   "uncompiled CasADi sqpmethod")
        return step, "sqp"


_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def quiet_stderr() -> Any:
    """File descriptor 2 to /dev/null for the duration (C stdio flushed on both ends).

    For :func:`nonconvex_step` calls only: CasADi's LDLᵀ inside ``ipqp`` prints "LDL
    factorization has zeros in D" to the C-level stderr whenever a pivot is exactly zero — on
    about one such call in ten, i.e. hundreds of lines a minute in a study — and there is no
    option to turn it off. The step's own result is checked (KKT, feasibility) regardless.
    Whatever another thread writes to fd 2 during the ~1 ms call is lost too; the simulations
    run single-threaded in their processes.
    """
    try:
        saved = os.dup(2)
    except OSError:  # no stderr: nothing to silence
        yield
        return
    try:
        _LIBC.fflush(None)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 2)
        os.close(null)
        yield
    finally:
        _LIBC.fflush(None)
        os.dup2(saved, 2)
        os.close(saved)


def nonconvex_step(nlp: dict[str, Any], horizon: int, dt: float) -> Any:
    """The :func:`checked_step` of ``sqpmethod`` with ``ipqp`` QPs: the last try before IPOPT
    when the compiled SQPs fail.

    Near the conflict point and for small weights the Hessian of the Lagrangian is indefinite
    (the log barrier of eq. 11 curves down across the line of equal distance; 97 % of the
    compiled SQP's failures), and ``daqp`` only solves strictly convex QPs, so that SQP stops
    at its first QP. CasADi's interior-point ``ipqp`` still returns the KKT point of such a QP
    (its linear solver is an LDLᵀ without inertia requirements), so the SQP converges to the
    same local solution where the reduced Hessian is positive definite. Measured on the steps of
    40 runs the plain compiled SQP failed: 142 of 150 accepted by the KKT check (qpOASES: as
    many, but its hot start carries state from one call to the next, which breaks determinism
    per seed; IPOPT warm: ~2 ms). ``ipqp`` cannot be generated as C, so this one runs
    uncompiled (~0.8 ms; call it inside :func:`quiet_stderr`).

    Measured, rejected (2026-12-20, the steps of 30 Table II scenarios × 6 controllers, where
    this SQP ran 415 times at 1.8–4.3 ms a try, 19 % of the wall time): a compiled ``daqp`` SQP
    with ``sqpmethod``'s ``convexify_strategy`` tried before this one (``eigen-clip`` and
    ``eigen-reflect`` 1.0–1.8 ms a try, converging linearly; ``regularize`` solved none), and
    this SQP with its functions JIT-compiled (``jit`` with the shell compiler: 12 % faster
    tries, ~2 % of a run, for a compiler run in every process).
    """
    return checked_step(build_sqp(nlp, "cav_mpc_nonconvex", "ipqp", max_iter=NONCONVEX_SQP_ITER),
                        nlp, horizon, dt, "cav_mpc_nonconvex_step")


def kkt_function(nlp: dict[str, Any]) -> Any:
    """``(x, p, lam_g) -> (∇_x L, g)`` with ``L = f + lam_gᵀ g`` (CasADi sign convention)."""
    x, p, g = nlp["x"], nlp["p"], nlp["g"]
    lam = ca.SX.sym("lam_g", g.shape[0])
    grad = ca.gradient(nlp["f"] + ca.dot(lam, g), x)
    return ca.Function("cav_kkt", [x, p, lam], [grad, g])


def kkt_residual(kkt: Any, x: np.ndarray, par: np.ndarray, lam_x: np.ndarray,
                 lam_g: np.ndarray, lbx: np.ndarray, ubx: np.ndarray, lbg: np.ndarray,
                 ubg: np.ndarray) -> float:
    """Scaled KKT error of ``(x, lam_x, lam_g)``: stationarity, multiplier signs and
    complementarity (CasADi convention: ``lam > 0`` at an upper bound, ``< 0`` at a lower one).
    """
    grad, g = kkt(x, par, lam_g)
    grad = np.asarray(grad).ravel() + lam_x
    g = np.asarray(g).ravel()
    scale = max(1.0, float(np.abs(lam_x).max(initial=0.0) + np.abs(lam_g).max(initial=0.0)))
    stat = float(np.abs(grad).max()) / scale
    comp = 0.0
    for val, lam, lo, hi in ((x, lam_x, lbx, ubx), (g, lam_g, lbg, ubg)):
        up = np.where(lam > 0, lam * np.minimum(hi - val, 1e3), 0.0)
        dn = np.where(lam < 0, -lam * np.minimum(val - lo, 1e3), 0.0)
        comp = max(comp, float(np.abs(up).max(initial=0.0)), float(np.abs(dn).max(initial=0.0)))
    return max(stat, comp)
