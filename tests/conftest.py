"""Shared settings. Integration fixtures for services live in tests/service_fixtures.py.

Tests run at torch's own default dtype (float32): ctxcore must not depend on the caller's.
"""

from __future__ import annotations

import os

# Small matrices: one intra-op thread is faster and keeps timings stable on 2 shared cores.
os.environ.setdefault("CTX_TORCH_THREADS", "1")
# The start-up warm-up (services.api.settings.Settings.warm_up) would add ~2 s of one core to
# every service a test starts (34 of them), beside the test's own study; tests/test_warmup.py
# turns it on and tests it.
os.environ.setdefault("CTX_WARM_UP", "0")
