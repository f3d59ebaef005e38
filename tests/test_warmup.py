"""The orchestrator's start-up warm-up (ctxcore.warmup, Settings.warm_up)."""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from ctxcore.driver import StudyDriver
from ctxcore.objectives import get
from ctxcore.spec import StudySpec
from ctxcore.warmup import warm_up

ROOT = Path(__file__).resolve().parents[1]

SPEC = {
    "name": "after-warm-up",
    "objective": {"name": "synthetic.smooth", "simulations": 1},
    "contexts": [{"name": "t1", "low": 0, "high": 1}, {"name": "t2", "low": 0, "high": 1}],
    "variables": [{"name": f"z{i}", "low": -3, "high": 5} for i in (1, 2, 3)],
    "outer": {"iterations": 3, "initial": 2},
    "inner": {"iterations": 2, "initial": 3},
    "seed": 5,
}


def _asked(spec: dict) -> list[tuple[tuple[float, ...], tuple[float, ...]]]:
    """Every (θ, z) a study asks, told the objective's noiseless value."""
    sp = StudySpec.model_validate(spec)
    f = get(sp.objective.name).objective()
    driver, asked = StudyDriver(sp), []
    while (req := driver.ask()) is not None:
        driver.tell(req, float(f.noiseless([req.z], [req.theta])[0]))
        asked.append((req.theta, req.z))
    return asked


def test_the_warm_up_drives_its_study_to_the_end_and_changes_no_later_study() -> None:
    before = _asked(SPEC)
    torch_state, np_state = torch.random.get_rng_state(), np.random.get_state()
    seconds = warm_up()
    assert seconds > 0
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    assert all(np.array_equal(a, b) for a, b in zip(np.random.get_state(), np_state, strict=True))
    assert _asked(SPEC) == before  # bit for bit, θ and z


#: A fresh interpreter: start an orchestrating runtime, wait for its warm-up, then run one
#: study (batches in the orchestrator thread) and report which model modules it imported.
SCRIPT = textwrap.dedent("""
    import json, sys, time
    from services.api.main import start_runtime
    from services.api.settings import Settings
    from ctxcore.spec import StudySpec

    MODEL = ("sympy", "mpmath", "scipy.stats", "torch", "gpytorch", "botorch", "linear_operator")
    settings = Settings(database_url="sqlite:///" + sys.argv[1], broker_url=None, workers=0,
                        resume_on_start=False, warm_up=sys.argv[2] == "on")
    rt = start_runtime(settings, scan_orphans=False)
    assert rt.warmed.wait(120), "warm-up did not end"
    before = set(sys.modules)
    sp = StudySpec.model_validate(json.loads(sys.argv[3]))
    sid = rt.service.create(sp).id
    deadline = time.monotonic() + 300
    while rt.service.get(sid).status in ("queued", "running") and time.monotonic() < deadline:
        time.sleep(0.05)
    status = rt.service.get(sid).status
    rt.close()
    new = sorted(m for m in set(sys.modules) - before if m.startswith(MODEL))
    print(json.dumps({"status": status, "new": new, "sympy_at_start": "sympy" in before}))
""")


@pytest.mark.parametrize("mode", ["on", "off"])
def test_a_warmed_orchestrator_runs_its_first_study_without_importing_the_model_stack(
        tmp_path: Path, mode: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "CTX_TORCH_THREADS": "1"}
    env.pop("CTX_WARM_UP", None)
    out = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "ctx.db"), mode,
                          json.dumps(SPEC)], capture_output=True, text=True, env=env,
                         timeout=600, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["status"] == "completed"
    if mode == "on":
        assert report["sympy_at_start"]
        assert report["new"] == []
    else:  # the reference: without the warm-up the first study imports them itself
        assert not report["sympy_at_start"]
        assert "sympy" in report["new"] and "scipy.stats" in report["new"]


def test_a_failing_warm_up_is_logged_and_still_marks_the_runtime_warmed(
        monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture) -> None:
    import ctxcore.warmup
    from services.api import main

    def broken() -> float:
        raise RuntimeError("no BLAS today")

    monkeypatch.setattr(ctxcore.warmup, "warm_up", broken)
    done = threading.Event()
    with caplog.at_level(logging.WARNING, logger="ctx.api"):
        main._warm_up(done)
    assert done.is_set()
    assert "warm-up failed" in caplog.text and "no BLAS today" in caplog.text
