"""Service configuration from the environment (``CTX_*``), validated at start-up."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator
from pydantic_core import PydanticUseDefault
from pydantic_settings import BaseSettings, SettingsConfigDict

#: The broker a Celery worker connects to when ``CTX_BROKER_URL`` is unset.
DEFAULT_BROKER_URL = "redis://127.0.0.1:6379/0"


class Settings(BaseSettings):
    """Everything the service reads from its environment.

    ``CTX_DATABASE_URL`` picks the store (SQLite or ``postgresql+psycopg://``), ``CTX_BROKER_URL``
    the executor: unset runs batches in a local process pool, set sends them to Celery workers.
    """

    model_config = SettingsConfigDict(env_prefix="CTX_", extra="ignore")

    database_url: str = "sqlite:///ctx.db"
    #: Celery broker; unset: the service runs batches in a local process pool, and a worker
    #: (``ctx worker``) connects to :data:`DEFAULT_BROKER_URL`.
    broker_url: str | None = None
    #: Celery result backend; defaults to the broker URL (Redis).
    result_backend: str | None = None
    api_token: SecretStr | None = None
    policy_token: SecretStr | None = None
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=1, le=65535)

    #: Local process-pool size when no broker is set (0: run batches in the orchestrator thread).
    workers: int = Field(default=2, ge=0, le=512)
    #: Seconds an orchestrator lease lasts without renewal; renewed every third of it.
    lease_ttl: float = Field(default=30.0, gt=0.5, le=3600)
    #: Seconds between checks of the database for a newer policy version on the /policy path.
    policy_cache_ttl: float = Field(default=1.0, ge=0.0, le=3600)
    #: Attempts of one batch (an objective error, NaN/inf, a timeout, a lost worker) before its
    #: evaluation is marked failed with the last reason (its point is skipped; the study goes on).
    batch_attempts: int = Field(default=3, ge=1, le=100)
    #: Seconds one batch may run (unset: no limit). Celery gets it as the task's
    #: ``soft_time_limit`` (and ``time_limit`` = this + ``batch_timeout_grace``); the
    #: orchestrator stops waiting on a batch that has run ``batch_timeout + 2 ×
    #: batch_timeout_grace`` seconds since it started (any executor) and counts a failed attempt
    #: "batch timed out".
    batch_timeout: float | None = Field(default=None, gt=0, le=7 * 24 * 3600)
    #: Seconds added to ``batch_timeout`` for the hard limits (the task's ``time_limit``, the wait).
    batch_timeout_grace: float = Field(default=5.0, ge=0, le=3600)
    #: Worker side: seconds an unacknowledged batch stays invisible before Redis redelivers it
    #: to another worker (default 6 h). Keep it above the longest batch (and above
    #: ``batch_timeout``), or a slow batch runs twice. A batch whose worker *process* died is
    #: requeued at once (``task_reject_on_worker_lost``); one whose whole worker host vanished
    #: waits for this timeout.
    visibility_timeout: float = Field(default=6 * 3600, gt=0)
    #: Largest request body accepted (bytes); a larger one gets 413.
    max_body_bytes: int = Field(default=1 << 20, ge=1024, le=1 << 30)
    #: Comma-separated module prefixes from which ``objective.name = "module:callable"`` is
    #: allowed through the REST API (an import path runs that module's code on the workers).
    #: Unset or empty: no import-path objective is accepted over REST; registered names always are.
    objective_modules: str = ""
    #: Resume studies left running (by this or a dead process) when the app starts.
    resume_on_start: bool = True
    #: False makes a serving-only replica (DESIGN.md §7): it answers every endpoint, /policy
    #: from its cache, but drives no study; studies it creates or resumes wait for an
    #: orchestrating replica's supervisor to pick them up (within a third of the lease TTL).
    orchestrate: bool = True
    #: An orchestrating process drives a tiny study on a background thread at start-up (1–2.6
    #: s of one core; ``ctxcore.warmup``), so that its first study does not pay the model
    #: stack's one-time imports and first calls (1–2 s) on its critical path.
    #: ``ServiceRuntime.warmed`` is set once it ended. ``ctx run`` (one study, started at
    #: once) skips it.
    warm_up: bool = True

    @property
    def objective_module_prefixes(self) -> tuple[str, ...]:
        """``objective_modules`` split on commas, blanks dropped."""
        return tuple(p.strip() for p in self.objective_modules.split(",") if p.strip())

    @field_validator("database_url")
    @classmethod
    def _known_scheme(cls, v: str) -> str:
        if not v.startswith(("sqlite", "postgresql")):
            raise ValueError("CTX_DATABASE_URL must be a sqlite:/// or postgresql+psycopg:// URL")
        return v

    @field_validator("broker_url", "result_backend", "api_token", "policy_token",
                     "batch_timeout", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v

    @field_validator("visibility_timeout", mode="before")
    @classmethod
    def _empty_is_default(cls, v: object) -> object:
        if v == "":
            raise PydanticUseDefault()
        return v
