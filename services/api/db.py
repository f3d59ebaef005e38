"""Engine, the one transaction idiom, and schema migrations (Alembic).

``make_engine(url)`` serves SQLite and PostgreSQL alike; ``Database.session`` commits, rolls back
on error and always closes; ``upgrade(url)`` brings a database to the head revision.

SQLite: pysqlite opens a transaction only before a data-changing statement, so a read followed
by a write is not atomic. The engine therefore takes over transaction control (SQLAlchemy's
"serializable isolation / savepoints" recipe for pysqlite: ``isolation_level=None`` on connect,
our own ``BEGIN`` on SQLAlchemy's ``begin`` event), and ``Database.session(write=True)`` begins
with ``BEGIN IMMEDIATE``: the write lock is taken before the first read, so two writers run one
after the other. Read-only sessions begin deferred (WAL readers never wait for a writer).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

MIGRATIONS = Path(__file__).resolve().parents[2] / "migrations"


def make_engine(url: str, idle_in_transaction_timeout: float | None = None) -> Engine:
    """An engine for ``url``; SQLite gets WAL, a busy timeout and foreign keys.

    ``idle_in_transaction_timeout`` (seconds, PostgreSQL only): the server ends a session of
    this engine that sits inside a transaction without a statement for that long, which
    releases its row locks. A process frozen or cut off inside a write transaction (SIGSTOP, a
    paused VM, a partition) otherwise keeps the study row it locked (``Store._lock_study``)
    until its connection is torn down, and every other orchestrator's lease takeover waits on
    that lock, however long ago the lease expired. The service sets it to the lease TTL
    (:func:`services.api.main.start_runtime`): a holder that cannot reach its next statement
    within a lease has lost the lease anyway, and its late commit fails."""
    kwargs: dict[str, Any] = {"future": True}
    if url.startswith("sqlite"):
        kwargs["connect_args"] = {"check_same_thread": False, "timeout": 30}
    else:
        kwargs.update(pool_pre_ping=True, pool_size=10, max_overflow=20)
        if idle_in_transaction_timeout is not None:
            ms = max(1, round(1000 * idle_in_transaction_timeout))
            kwargs["connect_args"] = {
                "options": f"-c idle_in_transaction_session_timeout={ms}"}
    engine = create_engine(url, **kwargs)
    if url.startswith("sqlite"):
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "begin", _sqlite_begin)
    return engine


def _sqlite_pragmas(dbapi_conn: Any, _record: Any) -> None:
    cur = dbapi_conn.cursor()
    cur.execute("PRAGMA journal_mode=WAL")
    cur.execute("PRAGMA busy_timeout=30000")
    cur.execute("PRAGMA foreign_keys=ON")
    cur.close()
    dbapi_conn.isolation_level = None  # pysqlite issues no BEGIN of its own; _sqlite_begin does


#: Execution option of a connection whose transactions begin ``IMMEDIATE`` (SQLite only).
IMMEDIATE = "ctx_sqlite_immediate"


def _sqlite_begin(conn: Any) -> None:
    immediate = conn.get_execution_options().get(IMMEDIATE, False)
    conn.connection.dbapi_connection.execute("BEGIN IMMEDIATE" if immediate else "BEGIN")


class Database:
    """An engine and its session factory, with the one transaction idiom."""

    def __init__(self, url: str, idle_in_transaction_timeout: float | None = None) -> None:
        self.url = url
        self.engine = make_engine(url, idle_in_transaction_timeout)
        self._sessions = sessionmaker(self.engine, expire_on_commit=False)

    @contextmanager
    def session(self, write: bool = False) -> Iterator[Session]:
        """A transaction: commit on success, roll back on error, always close.

        ``write=True``: the transaction reads then writes and must be atomic; on SQLite it
        begins ``IMMEDIATE`` (see the module docstring); PostgreSQL needs nothing more (the
        store locks the rows it reads before writing)."""
        session = self._sessions()
        if write and self.engine.dialect.name == "sqlite":
            session.connection(execution_options={IMMEDIATE: True})
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise
        finally:
            session.close()

    def dispose(self) -> None:
        self.engine.dispose()


def alembic_config(url: str) -> Any:
    """The Alembic config for ``url`` with the repository's ``migrations/`` scripts."""
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def upgrade(url: str, revision: str = "head") -> None:
    """Migrate the database at ``url`` to ``revision`` (``ctx db upgrade``)."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str = "base") -> None:
    """Migrate the database at ``url`` down to ``revision``."""
    from alembic import command

    command.downgrade(alembic_config(url), revision)
