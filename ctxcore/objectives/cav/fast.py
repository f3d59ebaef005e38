"""The fast warm-start path of the MPC: an SQP solver compiled to C, verified by a KKT check.

IPOPT costs ~1 ms per call before its first iteration (it rebuilds its algorithm objects and the
MUMPS instance on every solve), more than the whole step budget of a paper-scale study. Warm
steps therefore first try CasADi's ``sqpmethod`` (exact Hessian, ``daqp`` QPs) from the shifted
previous primal–dual solution; it typically converges in 1–2 iterations. Its answer is accepted
only if it passes :func:`kkt_residual` — stationarity of the Lagrangian, sign and complementarity
of the multipliers (scaled like IPOPT's ``tol``) — and the MPC's own feasibility check; anything
else (a failed or indefinite QP, typically next to the conflict point) goes to the IPOPT path
unchanged. So every accepted input is a KKT point of eq. (14) within ``KKT_TOL``, the same
local solution the IPOPT warm start converges to, which the 100-run equality check of
``bench/bench_cav.py`` verifies on the metrics.

**Compilation.** The SQP solver (with ``daqp``) is generated as C by CasADi, compiled with
``gcc -O2`` against CasADi's static ``daqp`` library into a shared object cached per user
(``$CTX_CACHE_DIR`` or ``~/.cache/ctx/cav``, one file per hash of the generated source and the
compiler flags) and loaded with ``casadi.external``. The build writes to a temporary name and
renames atomically, so concurrent processes can build the same cache. If compilation or loading
fails the uncompiled ``sqpmethod`` is used instead (one warning); ``CTX_CAV_COMPILE=0`` skips
compilation and ``CTX_CAV_FAST=0`` disables the SQP path entirely (IPOPT only).
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

KKT_TOL = 1e-6
SQP_OPTS: dict[str, Any] = {"tol_pr": 1e-9, "tol_du": 1e-9, "max_iter": 20,
                            "min_step_size": 1e-14}
CFLAGS = ["-O2", "-fPIC", "-shared"]
_WARNED: set[str] = set()


def _warn_once(msg: str) -> None:
    if msg not in _WARNED:
        _WARNED.add(msg)
        warnings.warn(msg, RuntimeWarning, stacklevel=3)


def fast_enabled() -> bool:
    """The SQP path is on unless ``CTX_CAV_FAST=0``."""
    return os.environ.get("CTX_CAV_FAST", "1") != "0"


def cache_dir() -> Path:
    """Per-user build cache: ``$CTX_CACHE_DIR/cav`` or ``~/.cache/ctx/cav``."""
    base = os.environ.get("CTX_CACHE_DIR")
    root = Path(base) if base else Path.home() / ".cache" / "ctx"
    return root / "cav"


def build_sqp(nlp: dict[str, Any], name: str = "cav_mpc_fast") -> Any:
    """The uncompiled CasADi ``sqpmethod`` (``daqp``) for the NLP dict ``nlp``."""
    opts: dict[str, Any] = {"qpsol": "daqp", "print_header": False, "print_iteration": False,
                            "print_status": False, "print_time": False, "error_on_fail": False,
                            "qpsol_options": {"error_on_fail": False}}
    opts.update(SQP_OPTS)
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


def fast_solver(nlp: dict[str, Any]) -> tuple[Any, str]:
    """``(solver, kind)``: the compiled SQP (``"compiled"``), else the plain one (``"sqp"``)."""
    sqp = build_sqp(nlp)
    if os.environ.get("CTX_CAV_COMPILE", "1") == "0":
        return sqp, "sqp"
    try:
        return compile_solver(sqp), "compiled"
    except Exception as exc:  # noqa: BLE001 - any build problem means the uncompiled solver
        _warn_once(f"ctx.cav: compiling the MPC's SQP solver failed ({exc}); using the "
                   "uncompiled CasADi sqpmethod")
        return sqp, "sqp"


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
