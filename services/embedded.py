"""``ctx run``: one study embedded in this process, on the service's own orchestrator and store.

The database is a SQLite file ``DIR/ctx.db``; batches run in a local process pool. Ctrl-C pauses
the study (batches already stored are kept) and the same command resumes it; so does SIGTERM
(``kill``, ``docker stop``, ``systemctl stop``), sent to this process or to its whole group.
At the end the directory holds ``policy.json`` (the artifact), ``surrogate.json`` (the final
surrogate, for ``ctx evaluate``'s adaptive #2), ``policy.png`` and ``summary.json``.
"""

from __future__ import annotations

import json
import os
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from rich.console import Console
from rich.table import Table

from ctxcore.errors import CtxError
from ctxcore.plots import policy_png
from ctxcore.policy import Policy
from ctxcore.progress import follow
from ctxcore.spec import StudySpec
from services.api.main import ServiceRuntime, start_runtime
from services.api.models import ACTIVE_STATUSES
from services.api.settings import Settings


class RunConflict(Exception):
    """The output directory holds another study, or one that cannot resume."""


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived: handled as Ctrl-C is (the study paused, the command resumes it)."""


@contextmanager
def sigterm_pauses() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` in the main thread, so a process
    manager's stop pauses the study as Ctrl-C does, instead of the default action's kill
    mid-step (after which the next run resumes the study as after a crash: by replay, from an
    active status). Outside the block a second SIGTERM kills as usual. A no-op off the main
    thread, where handlers cannot be set."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handle(signum: int, frame: object) -> None:
        raise Terminated

    previous = signal.signal(signal.SIGTERM, handle)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


class EmbeddedRun:
    """Create or resume the study of ``spec`` in ``out_dir`` and drive it in the foreground."""

    def __init__(self, spec: StudySpec, out_dir: Path, workers: int | None = None) -> None:
        self.spec = spec
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        n = (os.cpu_count() or 1) if workers is None else workers
        self.settings = Settings(database_url=f"sqlite:///{(self.out / 'ctx.db').resolve()}",
                                 broker_url=None, workers=n, lease_ttl=10.0,
                                 resume_on_start=False, warm_up=False)
        self.console = Console(stderr=True)
        self.runtime: ServiceRuntime = start_runtime(self.settings, resume=False,
                                                     scan_orphans=False)
        try:
            self.study_id = self._find_or_create()
        except BaseException:
            self.runtime.close()
            raise

    def _find_or_create(self) -> str:
        store, service = self.runtime.store, self.runtime.service
        rows, _ = store.list_studies(limit=10, offset=0)
        wanted = self.spec.model_dump(mode="json")
        for row in rows:
            if self._normalized(row.spec) != wanted:
                raise RunConflict(f"{self.out} holds study {row.name!r} with another spec; "
                                  "use another --out")
            if row.status in ("failed", "cancelled"):
                raise RunConflict(f"study in {self.out} is {row.status}"
                                  f"{': ' + row.error if row.error else ''}; use another --out")
            if row.status == "paused":
                store.transition(row.id, ("paused",), "queued")
            if row.status != "completed":
                self.console.print(f"resuming study {row.id} ({row.evaluations_done} "
                                   "evaluations stored)")
                self.runtime.orchestrator.drive(row.id)
            return row.id
        return service.create(self.spec).id

    @staticmethod
    def _normalized(stored: dict) -> dict:
        """A stored spec as this version dumps it: a study stored before a field with a
        default was added (e.g. ``objective.outcomes.*.level``) is still the same study."""
        try:
            return StudySpec.model_validate(stored).model_dump(mode="json")
        except (ValueError, CtxError):  # not valid today: only an identical dump matches
            return stored

    def run(self) -> int:
        """Show progress until the study ends; write the outputs. Returns the exit code."""
        try:
            with sigterm_pauses():
                status = self._follow()
        except KeyboardInterrupt as exc:
            terminated = isinstance(exc, Terminated)
            how = "terminated" if terminated else "interrupted"
            self.runtime.store.transition(self.study_id, ACTIVE_STATUSES, "paused")
            self.runtime.orchestrator.interrupt(self.study_id, how)
            self.runtime.close()
            self.console.print(f"[yellow]{how}[/]: the study is paused in {self.out}; run "
                               "the same command again to resume it")
            return 128 + (signal.SIGTERM if terminated else signal.SIGINT)
        try:
            if status != "completed":
                error = self.runtime.service.get(self.study_id).error
                self.console.print(f"[red]study {status}[/]: {error}")
                self._write_outputs()
                return 1
            self._write_outputs()
            self._print_policy()
            self.console.print("[green]done[/]: wrote policy.json, surrogate.json, policy.png "
                               f"and summary.json to {self.out}")
            return 0
        finally:
            self.runtime.close()

    def _follow(self) -> str:
        return follow(lambda: self.runtime.service.get(self.study_id), console=self.console,
                      interval=0.25).status

    def _print_policy(self) -> None:
        """The learned policy at each sampled context beside the inner loop's solution there."""
        row = self.runtime.store.policy(self.study_id)
        if row is None:
            return
        policy = Policy(row.artifact)
        thetas, z_star = policy.solutions
        pred = policy.predict(thetas)
        table = Table(title=f"policy v{policy.version}: μ_s(θ) ± σ at the sampled contexts, "
                            "beside the inner loop's z*")
        for name in policy.contexts.names:
            table.add_column(name, justify="right")
        for name in policy.variables.names:
            table.add_column(f"{name} policy", justify="right")
            table.add_column(f"{name} z*", justify="right")
        for theta, zs, mean, std in zip(thetas, z_star, pred.mean, pred.std, strict=True):
            cells = [f"{t:.3g}" for t in theta]
            for m, sd, z in zip(mean, std, zs, strict=True):
                cells += [f"{m:.3f} ± {sd:.3f}", f"{z:.3f}"]
            table.add_row(*cells)
        self.console.print(table)

    def _write_surrogate(self) -> None:
        """``surrogate.json``: the final ``Surrogate.to_dict()`` (adaptive #2 of ``ctx evaluate``),
        rebuilt from the stored evaluations and the last checkpoint without refitting."""
        from services.api.service import study_surrogate

        try:
            surrogate = study_surrogate(self.runtime.store, self.study_id, self.spec)
        except Exception as exc:  # never lose the other outputs over it
            self.console.print(f"[yellow]surrogate.json not written[/]: {exc}")
            return
        if surrogate is not None:
            (self.out / "surrogate.json").write_text(json.dumps(surrogate))

    def _write_outputs(self) -> None:
        store, service = self.runtime.store, self.runtime.service
        row = store.policy(self.study_id)
        if row is not None:
            (self.out / "policy.json").write_text(json.dumps(row.artifact))
            policy_png(Policy(row.artifact), self.out / "policy.png")
        self._write_surrogate()
        summary = service.summary(self.study_id).model_dump(mode="json")
        (self.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
