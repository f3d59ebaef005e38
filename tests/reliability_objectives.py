"""Objectives for the fault tests, named by import path (``tests.reliability_objectives:NAME``).

Each wraps ``synthetic.quadratic1d`` so its values equal an undisturbed ``run_study`` of the
registered objective. Environment knobs (read at call time, inherited by worker processes):

* ``CTX_TEST_SLEEP``: seconds each run sleeps (so a test can kill a process mid-batch);
* ``CTX_TEST_MARKS``: a directory; each run writes ``<pid>-<seed>-<ns>`` there when it starts,
  so a test knows which process runs a batch right now;
* ``CTX_TEST_GATE`` (``gated``): a directory; the runs after the first ``CTX_TEST_GATE_FREE``
  write ``blocked`` there and wait (up to 120 s) until the test writes ``open``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from ctxcore.objectives import get

_BASE = get("synthetic.quadratic1d")
#: ``z`` above this fails in the faulty objectives (a part of the box the Sobol points reach).
FAIL_ABOVE = 1.0


def _mark(seed: int) -> None:
    marks = os.environ.get("CTX_TEST_MARKS")
    if marks:
        Path(marks, f"{os.getpid()}-{seed}-{time.time_ns()}").touch()


def slow(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """``synthetic.quadratic1d`` after ``CTX_TEST_SLEEP`` seconds."""
    _mark(seed)
    time.sleep(float(os.environ.get("CTX_TEST_SLEEP") or 0))
    return _BASE(z, theta, seed)


def gated(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """``synthetic.quadratic1d`` behind the ``CTX_TEST_GATE`` gate (see the module docstring):
    a test can stop a process at a known point of a study, whatever the machine's speed."""
    gate = os.environ.get("CTX_TEST_GATE")
    if gate:
        d = Path(gate)
        (d / f"run-{os.getpid()}-{time.time_ns()}").touch()
        if len(list(d.glob("run-*"))) > int(os.environ.get("CTX_TEST_GATE_FREE") or 0):
            (d / "blocked").touch()
            deadline = time.monotonic() + 120
            while not (d / "open").exists() and time.monotonic() < deadline:
                time.sleep(0.05)
    return _BASE(z, theta, seed)


def raises(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """Raises for ``z > FAIL_ABOVE``."""
    if z[0] > FAIL_ABOVE:
        raise ValueError(f"z={z[0]:.3f} is out of the model's range")
    return _BASE(z, theta, seed)


def returns_nan(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    """NaN for ``z > FAIL_ABOVE``."""
    return float("nan") if z[0] > FAIL_ABOVE else _BASE(z, theta, seed)["value"]


def returns_inf(z: np.ndarray, theta: np.ndarray, seed: int) -> float:
    """+inf for ``z > FAIL_ABOVE``."""
    return float("inf") if z[0] > FAIL_ABOVE else _BASE(z, theta, seed)["value"]


def hangs(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """Sleeps 60 s (past any test's batch timeout) for ``z > FAIL_ABOVE``."""
    if z[0] > FAIL_ABOVE:
        _mark(seed)
        time.sleep(60)
    return _BASE(z, theta, seed)


def constrained(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """``(z − θ)²`` with small noise and the outcome ``g = z``: under ``g <= 0.3`` the
    constrained optimum is ``min(θ, 0.3)`` (policy-quality tests of objective.constraints)."""
    rng = np.random.default_rng(seed)
    return {"value": float((z[0] - theta[0]) ** 2 + 0.01 * rng.normal()), "g": float(z[0])}


def nan_metric(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """``synthetic.quadratic1d``'s value with extra metrics: ``extra`` NaN for ``z >
    FAIL_ABOVE`` (else ``z``), ``blowup`` always +inf, ``fine`` always ``2z``."""
    value = _BASE(z, theta, seed)["value"]
    return {"value": value, "extra": float("nan") if z[0] > FAIL_ABOVE else float(z[0]),
            "blowup": float("inf"), "fine": 2.0 * float(z[0])}


def whoami(z: np.ndarray, theta: np.ndarray, seed: int) -> dict[str, float]:
    """The pid of the process that ran the run (pool-lifetime tests)."""
    return {"value": float(os.getpid())}
