"""A real ``ctx worker`` re-checks ``CTX_OBJECTIVE_MODULES`` before importing an import-path
objective (issue 14): a module outside its allowlist is an objective error, never imported;
registered names always run; its pool processes start with the built-in objectives imported."""

from __future__ import annotations

import os
import signal
import uuid
from pathlib import Path

import pytest
from service_fixtures import (
    CTX,
    REDIS_HOST,
    REDIS_PORT,
    ROOT,
    require_service,
    start_process,
    wait_worker_ready,
)

from ctxcore.errors import ObjectiveError
from ctxcore.executors import Batch
from ctxcore.objectives.registry import ObjectiveHandle

REDIS_DB = 6  # this file's Redis database (9, 12, 13 belong to other tests and benchmarks)

#: Two modules written into a temporary directory on the worker's PYTHONPATH; importing one
#: touches ``<marks>/<module>`` so the test sees whether the worker imported it.
MODULE_TEXT = '''
import os
import sys
from pathlib import Path

Path(os.environ["CTX_TEST_IMPORTS"], __name__).touch()


def f(z, theta, seed):
    return {"value": float(z[0]) + float(theta[0]) + seed}


def preloaded(z, theta, seed):
    """1 when the built-in objectives' modules were imported before this batch reached the
    pool process (nothing on an import-path objective's way imports them)."""
    return {"value": float(all(m in sys.modules for m in (
        "ctxcore.objectives.synthetic", "ctxcore.objectives.cav.sim", "scipy.special")))}
'''


@pytest.fixture
def worker(tmp_path: Path):
    require_service("Redis", REDIS_HOST, REDIS_PORT)
    import redis

    redis.Redis(host=REDIS_HOST, port=REDIS_PORT, db=REDIS_DB).flushdb()
    mods, marks = tmp_path / "mods", tmp_path / "imports"
    mods.mkdir()
    marks.mkdir()
    for name in ("ctx_allowed_mod", "ctx_refused_mod"):
        (mods / f"{name}.py").write_text(MODULE_TEXT)
    broker = f"redis://{REDIS_HOST}:{REDIS_PORT}/{REDIS_DB}"
    log = tmp_path / "worker.log"
    proc = start_process([CTX, "worker", "-c", "1", "-n", f"allow-{uuid.uuid4().hex[:6]}@%h"],
                         {"PYTHONPATH": f"{mods}{os.pathsep}{ROOT}", "CTX_BROKER_URL": broker,
                          "CTX_OBJECTIVE_MODULES": "ctx_allowed_mod",
                          "CTX_TEST_IMPORTS": str(marks)}, log)
    try:
        wait_worker_ready(proc, log)
        yield broker, marks
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


@pytest.mark.timeout(120)
def test_worker_refuses_import_path_outside_its_allowlist(worker) -> None:
    from services.api.executors import CeleryExecutor

    broker, marks = worker
    executor = CeleryExecutor(broker)
    try:
        def run(name: str):
            # a handle built here would import the module in this process: send the bare name
            batch = Batch.repeat(ObjectiveHandle(name, {}), [0.25], [1.0], [3])
            return executor.submit(batch).result(60)

        with pytest.raises(ObjectiveError) as info:
            run("ctx_refused_mod:f")
        msg = str(info.value)
        assert "'ctx_refused_mod:f' is not allowed" in msg, msg
        assert "only modules under ctx_allowed_mod are allowed (CTX_OBJECTIVE_MODULES)" in msg
        assert sorted(p.name for p in marks.iterdir()) == []  # never imported
        assert run("ctx_allowed_mod:f").runs == [{"value": 0.25 + 1.0 + 3}]
        assert sorted(p.name for p in marks.iterdir()) == ["ctx_allowed_mod"]
        # a registered name always runs
        out = run("synthetic.quadratic1d")
        assert len(out.runs) == 1 and isinstance(out.runs[0]["value"], float)
        assert sorted(p.name for p in marks.iterdir()) == ["ctx_allowed_mod"]
    finally:
        executor.close()


@pytest.mark.timeout(120)
def test_the_pool_processes_start_with_the_builtin_objectives_imported(worker) -> None:
    """The worker's parent imports them before Celery forks its pool, so no child spends its
    first batch importing SciPy and CasADi (docs/scaling.md)."""
    from services.api.executors import CeleryExecutor

    broker, _ = worker
    executor = CeleryExecutor(broker)
    try:
        batch = Batch.repeat(ObjectiveHandle("ctx_allowed_mod:preloaded", {}), [0.0], [0.0], [1])
        assert executor.submit(batch).result(60).runs == [{"value": 1.0}]
    finally:
        executor.close()


def test_objective_refusal_messages() -> None:
    from services.api.limits import objective_refusal

    assert objective_refusal("synthetic.smooth", ()) is None
    assert objective_refusal("a.b.c:f", ("a.b",)) is None
    assert "only modules under a.b are allowed" in objective_refusal("a.bc:f", ("a.b",))
    assert "disabled on this worker" in objective_refusal("os:system", (), where="worker")
