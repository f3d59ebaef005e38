"""Shared settings. Integration fixtures for services live in tests/service_fixtures.py.

Tests run at torch's own default dtype (float32): ctxcore must not depend on the caller's.
"""

from __future__ import annotations

import os

# Small matrices: one intra-op thread is faster and keeps timings stable on 2 shared cores.
os.environ.setdefault("CTX_TORCH_THREADS", "1")
