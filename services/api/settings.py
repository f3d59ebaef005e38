"""Service configuration from the environment (``CTX_*``), validated at start-up."""

from __future__ import annotations

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """Everything the service reads from its environment.

    ``CTX_DATABASE_URL`` picks the store (SQLite or ``postgresql+psycopg://``), ``CTX_BROKER_URL``
    the executor: unset runs batches in a local process pool, set sends them to Celery workers.
    """

    model_config = SettingsConfigDict(env_prefix="CTX_", extra="ignore")

    database_url: str = "sqlite:///ctx.db"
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
    #: Attempts of one batch before the study fails (a lost worker, a broken pool).
    batch_attempts: int = Field(default=3, ge=1, le=100)
    #: Resume studies left running (by this or a dead process) when the app starts.
    resume_on_start: bool = True

    @field_validator("database_url")
    @classmethod
    def _known_scheme(cls, v: str) -> str:
        if not v.startswith(("sqlite", "postgresql")):
            raise ValueError("CTX_DATABASE_URL must be a sqlite:/// or postgresql+psycopg:// URL")
        return v

    @field_validator("broker_url", "result_backend", "api_token", "policy_token", mode="before")
    @classmethod
    def _empty_is_unset(cls, v: object) -> object:
        return None if v == "" else v
