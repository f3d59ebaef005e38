"""A private PostgreSQL server for fault tests: initdb into a temporary directory, started and
stopped (or frozen with SIGSTOP) by the test, on a free port, without touching the machine's
own server. Runs the server as the ``postgres`` user when the tests run as root (PostgreSQL
refuses root)."""

from __future__ import annotations

import glob
import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import psycopg
from service_fixtures import fail_or_skip, free_port


def _bin(name: str) -> str | None:
    found = shutil.which(name) or sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found if isinstance(found, str) else (found[-1] if found else None)


class PrivatePostgres:
    """``start()``, ``stop()`` (fast shutdown: every connection dropped), ``freeze()`` /
    ``thaw()`` (SIGSTOP/SIGCONT: a stalled server), ``close()``, ``url`` (SQLAlchemy, database
    ``postgres``)."""

    def __init__(self) -> None:
        self.initdb, self.postgres = _bin("initdb"), _bin("postgres")
        if not (self.initdb and self.postgres):
            fail_or_skip("PostgreSQL's initdb/postgres binaries are not installed")
        # directly under /tmp: the postgres user cannot enter pytest's 0700 directories
        directory = Path(tempfile.mkdtemp(prefix="ctx-pg-"))
        self.dir = directory
        self.data = directory / "data"
        self.port = free_port()
        self.proc: subprocess.Popen[bytes] | None = None
        self._as = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
        if self._as:
            shutil.chown(directory, "postgres")
        subprocess.run([*self._as, self.initdb, "-D", str(self.data), "-A", "trust", "-U",
                        "postgres", "--no-sync", "-E", "UTF8"], check=True,
                       capture_output=True)

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def start(self, timeout: float = 30.0) -> None:
        log = (self.dir / "postgres.log").open("ab")
        self.proc = subprocess.Popen(
            [*self._as, self.postgres, "-D", str(self.data), "-p", str(self.port), "-k",
             str(self.dir), "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off"],
            stdout=log, stderr=log, start_new_session=True)
        deadline = time.monotonic() + timeout
        while True:
            try:
                psycopg.connect(f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres",
                                connect_timeout=2).close()
                return
            except psycopg.OperationalError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise AssertionError("private PostgreSQL did not start: "  # noqa: B904
                                         + (self.dir / "postgres.log").read_text()[-2000:])
                time.sleep(0.2)

    def pids(self) -> list[int]:
        """The postmaster and its children (backends, checkpointer, ...)."""
        master = self._postmaster_pid()
        children = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == master:
                children.append(int(stat.parent.name))
        return [master, *children]

    def signal(self, sig: int) -> list[int]:
        """Send ``sig`` to the postmaster and each of its children; returns their pids."""
        pids = self.pids()
        for pid in pids:
            os.kill(pid, sig)
        return pids

    def _signal_all(self, sig: int) -> None:
        assert self.proc is not None
        os.killpg(self.proc.pid, sig)  # the postmaster and every backend

    def stop(self) -> None:
        """Fast shutdown (SIGINT to the postmaster): clients see their connections dropped."""
        if self.proc is not None and self.proc.poll() is None:
            self._signal_all(signal.SIGCONT)
            os.kill(self._postmaster_pid(), signal.SIGINT)
            self.proc.wait(30)
        self.proc = None

    def _postmaster_pid(self) -> int:
        return int((self.data / "postmaster.pid").read_text().split()[0])

    def freeze(self) -> None:
        self._signal_all(signal.SIGSTOP)

    def thaw(self) -> None:
        self._signal_all(signal.SIGCONT)

    def close(self) -> None:
        """Stop the server and delete its directory."""
        try:
            self.stop()
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
