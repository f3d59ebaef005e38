"""ctxcore's configuration from the environment (``CTX_*``), read once, on first use.

The service has its own settings (``services.api.settings.Settings``); ctxcore reads only what
the algorithms and objectives need. Tests change a value for a block with :func:`override`.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from pathlib import Path
from typing import Any

from pydantic import field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class CoreSettings(BaseSettings):
    """Everything ctxcore reads from its environment."""

    model_config = SettingsConfigDict(env_prefix="CTX_", extra="ignore")

    #: Intra-op torch threads for model work (``CTX_TORCH_THREADS``; below 1 counts as 1). Our
    #: matrices are small (at most a few thousand rows); with several threads torch spends more
    #: time synchronizing than computing, and far more when simulation workers share the cores
    #: (a 30-point DKL fit measured 1.7 s on one thread against 8.5 s on two, beside one busy
    #: core).
    torch_threads: int = 1
    #: The CAV MPC's SQP warm-step path (``CTX_CAV_FAST``; false: IPOPT only).
    cav_fast: bool = True
    #: Compile the CAV MPC's SQP solver to C (``CTX_CAV_COMPILE``; false: CasADi's uncompiled
    #: ``sqpmethod``).
    cav_compile: bool = True
    #: Per-user build cache root (``CTX_CACHE_DIR``; unset: ``~/.cache/ctx``); the CAV solver
    #: is cached in its ``cav`` folder.
    cache_dir: Path | None = None

    @field_validator("cache_dir", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v


_overrides: list[CoreSettings] = []


@cache
def _from_environment() -> CoreSettings:
    return CoreSettings()


def settings() -> CoreSettings:
    """The settings: the environment's as first read, or the innermost :func:`override`."""
    return _overrides[-1] if _overrides else _from_environment()


@contextmanager
def override(**values: Any) -> Iterator[CoreSettings]:
    """These settings for the block (validated; the others as they were: nested blocks add up)."""
    _overrides.append(CoreSettings(**{**settings().model_dump(), **values}))
    try:
        yield _overrides[-1]
    finally:
        _overrides.pop()
