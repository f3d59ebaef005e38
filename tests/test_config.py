"""ctxcore's settings: read from CTX_* once, overridden for a block."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from ctxcore import config
from ctxcore.errors import field_errors, validation_message
from ctxcore.models.common import torch_threads
from ctxcore.objectives.cav import fast


def test_override_nests_and_restores():
    before = config.settings()
    with config.override(cache_dir="/tmp/ctx-x", torch_threads=0):
        assert fast.cache_dir() == Path("/tmp/ctx-x/cav")
        assert torch_threads() == 1  # below 1 counts as 1
        with config.override(cav_fast=False):
            assert not fast.fast_enabled()
            assert config.settings().cache_dir == Path("/tmp/ctx-x")  # the outer block's
        assert fast.fast_enabled()
    assert config.settings() is before


def test_environment_is_read_with_the_ctx_prefix(monkeypatch):
    monkeypatch.setenv("CTX_CAV_COMPILE", "0")
    monkeypatch.setenv("CTX_CACHE_DIR", "")
    s = config.CoreSettings()
    assert s.cav_compile is False and s.cache_dir is None
    with pytest.raises(ValidationError), config.override(torch_threads="many"):
        pass
    assert not config._overrides  # the failed override left nothing behind


def test_field_errors_name_the_field():
    with pytest.raises(ValidationError) as info:
        config.CoreSettings(torch_threads="many")
    assert field_errors(info.value)[0]["field"] == "torch_threads"
    assert validation_message(info.value, "x").startswith("x.torch_threads: ")
