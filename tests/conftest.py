"""Shared settings. Integration fixtures for services live in tests/service_fixtures.py.

Tests run at torch's own default dtype (float32): ctxcore must not depend on the caller's.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from types import ModuleType

import pytest

# Small matrices: one intra-op thread is faster and keeps timings stable on 2 shared cores.
os.environ.setdefault("CTX_TORCH_THREADS", "1")
# The start-up warm-up (services.api.settings.Settings.warm_up) would add ~2 s of one core to
# every service a test starts (34 of them), beside the test's own study; tests/test_warmup.py
# turns it on and tests it.
os.environ.setdefault("CTX_WARM_UP", "0")


@pytest.fixture
def run_tool(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
             ) -> Callable[..., str]:
    """Run a command-line tool's ``main()`` (a module of bench/) with ``argv``; its stdout."""
    def run(module: ModuleType, *argv: str) -> str:
        monkeypatch.setattr(sys, "argv", [f"{module.__name__.rsplit('.', 1)[-1]}.py", *argv])
        module.main()
        return capsys.readouterr().out
    return run
