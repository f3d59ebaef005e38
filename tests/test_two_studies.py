"""Two studies driven at once in one process (issue 14, item 10): the model code mutates
process-wide torch state (default dtype, thread count, global generator), so every model block
holds ``ctxcore.seeding.TORCH_STATE_LOCK`` and a driver step holds it whole. Two runner threads
stepping two studies must then ask exactly what each asks alone (``run_study``), and a thread at
torch's float32 default doing model work meanwhile must not disturb them."""

from __future__ import annotations

import threading
import time

import pytest
import torch

import ctxcore
from ctxcore.spec import StudySpec
from services.api.main import start_runtime
from services.api.settings import Settings


def _spec(seed: int, name: str) -> dict:
    return {
        "name": name,
        "objective": {"name": "synthetic.smooth", "simulations": 2, "batch_size": 1},
        "contexts": [{"name": "t1", "low": 0.0, "high": 10.0},
                     {"name": "t2", "low": -1.0, "high": 1.0}],
        "variables": [{"name": "z1", "low": -1.0, "high": 1.0},
                      {"name": "z2", "low": -1.0, "high": 1.0},
                      {"name": "z3", "low": -1.0, "high": 1.0}],
        "outer": {"iterations": 3, "initial": 2},
        "inner": {"iterations": 3, "initial": 2},
        "seed": seed,
    }


@pytest.mark.timeout(300)
def test_two_studies_at_once_ask_what_each_asks_alone(tmp_path) -> None:
    specs = [_spec(1, "a"), _spec(2, "b")]
    refs = [ctxcore.run_study(StudySpec.model_validate(s)) for s in specs]
    stop = threading.Event()

    def float32_model_work() -> None:  # another caller of the model code, at float32
        from ctxcore.models.surrogate import Surrogate

        torch.set_default_dtype(torch.float32)
        try:
            while not stop.is_set():
                s = Surrogate.from_dict(refs[0].surrogate.to_dict())
                s.predict([[0.0, 0.0, 0.0]], [[5.0, 0.0]])
        finally:
            torch.set_default_dtype(torch.float64)

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'ctx.db'}", workers=0,
                        resume_on_start=False)
    rt = start_runtime(settings, scan_orphans=False)
    noise = threading.Thread(target=float32_model_work, daemon=True)
    noise.start()
    try:
        t0 = time.monotonic()
        ids = [rt.service.create(StudySpec.model_validate(s)).id for s in specs]
        deadline = time.monotonic() + 240
        while any(rt.service.get(i).status in ("queued", "running") for i in ids):
            assert time.monotonic() < deadline
            time.sleep(0.1)
        both = time.monotonic() - t0
        evs = [rt.service.all_evaluations(i) for i in ids]
        assert [rt.service.get(i).status for i in ids] == ["completed", "completed"]
    finally:
        stop.set()
        noise.join(30)
        rt.close()
    for got, ref in zip(evs, refs, strict=True):
        assert [e.value for e in got] == [e.value for e in ref.evaluations]
        assert [list(e.variables.values()) for e in got] == \
            [list(e.request.z) for e in ref.evaluations]
    alone = sum(r.seconds for r in refs)
    print(f"two studies at once: {both:.1f} s; one after the other (run_study): {alone:.1f} s")
