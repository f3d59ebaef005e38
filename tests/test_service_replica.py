"""A serving-only replica (CTX_ORCHESTRATE=false) beside an orchestrating one (DESIGN.md §7)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ctxcore import Policy, StudySpec
from services.api.main import start_runtime
from services.api.settings import Settings

SPEC = {
    "name": "replica",
    "objective": {"name": "synthetic.quadratic1d", "simulations": 2, "batch_size": 1},
    "contexts": [{"name": "t", "low": 0, "high": 2}],
    "variables": [{"name": "z", "low": -1, "high": 2}],
    "outer": {"iterations": 2, "initial": 1}, "inner": {"iterations": 2, "initial": 2},
}


def test_serving_replica_drives_nothing_and_serves_the_policy(tmp_path: Path):
    url = f"sqlite:///{tmp_path / 'ctx.db'}"
    serving = start_runtime(Settings(database_url=url, orchestrate=False, workers=0,
                                    lease_ttl=1.5, policy_cache_ttl=0.0))
    orchestrating = None
    try:
        study = serving.service.create(StudySpec.model_validate(SPEC))
        time.sleep(1.5)  # a serving replica never picks it up
        assert serving.service.get(study.id).status == "queued"
        assert serving.orchestrator.runner(study.id) is None

        orchestrating = start_runtime(Settings(database_url=url, workers=0, lease_ttl=1.5),
                                     migrate=False)
        deadline = time.monotonic() + 120
        while serving.service.get(study.id).status != "completed":
            assert time.monotonic() < deadline, serving.service.get(study.id)
            time.sleep(0.2)
        row = orchestrating.store.get_study(study.id)
        assert row.lease_owner in (None, orchestrating.orchestrator.owner)

        artifact = serving.service.policy_artifact(study.id, None)
        answer = serving.service.predict(study.id, [[0.7], [1.9]])
        expected = Policy(artifact).predict(np.array([[0.7], [1.9]]))
        assert answer.policy_version == row.policy_version == 2
        got = np.array([[r.variables["z"]] for r in answer.results])
        np.testing.assert_allclose(got, expected.mean, atol=1e-12)
    finally:
        serving.close()
        if orchestrating is not None:
            orchestrating.close()
