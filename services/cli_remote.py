"""``ctx`` commands that talk to a running service over REST (:class:`ctxcore.client.StudyClient`).

``ctx submit SPEC.yaml [--watch]`` · ``ctx studies`` · ``ctx status ID [--watch]`` ·
``ctx pause|resume|cancel ID`` · ``ctx policy ID --context a,b [--version N]`` ·
``ctx download ID --out DIR``. The server is ``--url`` or ``$CTX_URL`` (default
``http://127.0.0.1:8000``); the token for writes is ``$CTX_API_TOKEN``. ``--json`` prints
machine-readable output on stdout (an error too: ``{"error": {...}}``); messages and progress go
to stderr. ``--watch`` draws a progress bar on a terminal and plain lines elsewhere, polling.

Exit codes (:data:`EXIT_CODES`): 0 success (the study completed, when the command waits for
it or reports a finished one), 1 the study failed, 2 bad input (an unreadable spec, a refused
body: the field errors are printed, a bad ``--context``), 3 the study was cancelled, 4 the
study is paused (a watch ends there), 5 unauthorized (token missing or wrong), 6 no such study,
7 conflict (the study's state does not allow it, or it has no policy yet), 8 the server is
unreachable (refused, lost, timed out, or 5xx after retries), 130 interrupted (Ctrl-C; the study
keeps running on the server).
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

if TYPE_CHECKING:
    from ctxcore.client import ClientError, StudyClient
    from ctxcore.rest import StudyPublic

app = typer.Typer()

EXIT_CODES = {"ok": 0, "failed": 1, "usage": 2, "cancelled": 3, "paused": 4,
              "unauthorized": 5, "not_found": 6, "conflict": 7, "unreachable": 8,
              "interrupted": 130}
#: Exit code of a study's status when a command reports it (queued, running: 0).
STATUS_EXIT = {"completed": 0, "failed": 1, "cancelled": 3, "paused": 4}

Url = Annotated[str, typer.Option("--url", envvar="CTX_URL", show_envvar=True,
                                  help="the ctx service")]
Json = Annotated[bool, typer.Option("--json", help="machine-readable output on stdout")]
Timeout = Annotated[float, typer.Option("--timeout", min=0.1, help="seconds per request")]
Watch = Annotated[bool, typer.Option("--watch", help="follow the study until it completes, "
                                     "fails, is cancelled or paused")]
StudyId = Annotated[str, typer.Argument(help="the study id")]
DEFAULT_URL = "http://127.0.0.1:8000"


def _exit_code(exc: ClientError) -> int:
    from ctxcore import client

    for cls, name in ((client.Unreachable, "unreachable"), (client.ServerError, "unreachable"),
                      (client.Unauthorized, "unauthorized"), (client.NotFound, "not_found"),
                      (client.Conflict, "conflict")):
        if isinstance(exc, cls):
            return EXIT_CODES[name]
    return EXIT_CODES["usage"]


def _fail(message: str, code: int, as_json: bool, lines: tuple[str, ...] = (),
          error: dict[str, Any] | None = None) -> NoReturn:
    """A user error: one line (plus one per field error) on stderr, no traceback; with
    ``--json`` also ``{"error": error or {"message": message}}`` on stdout."""
    if as_json:
        typer.echo(json.dumps({"error": error or {"message": message}}))
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    for line in lines:
        typer.echo(f"  {line}", err=True)
    raise typer.Exit(code)


@contextlib.contextmanager
def _client(url: str, timeout: float, as_json: bool) -> Iterator[StudyClient]:
    """A :class:`StudyClient` on ``url`` with ``$CTX_API_TOKEN``; every client error becomes a
    message and its exit code."""
    from ctxcore.client import ClientError, ServiceError, StudyClient

    try:
        with StudyClient(url, token=os.environ.get("CTX_API_TOKEN") or None,
                         timeout=timeout) as c:
            yield c
    except ClientError as exc:
        if not isinstance(exc, ServiceError):
            _fail(str(exc), _exit_code(exc), as_json)
        fields = tuple(f"{e.field}: {e.message}" for e in exc.errors)
        head = (f"invalid request ({exc.status_code}):" if fields
                else f"{exc.message} ({exc.status_code})")
        _fail(head, _exit_code(exc), as_json, fields,
              {"message": exc.message, "status_code": exc.status_code,
               "errors": [e.model_dump() for e in exc.errors]})
    except KeyboardInterrupt:
        typer.echo("interrupted (the study keeps running on the server)", err=True)
        raise typer.Exit(EXIT_CODES["interrupted"]) from None


def _show(st: StudyPublic, as_json: bool) -> None:
    """A study's state on stdout."""
    if as_json:
        typer.echo(st.model_dump_json())
        return
    p = st.progress
    best = "–" if st.best_value is None else f"{st.best_value:.6g}"
    typer.echo(f"study {st.id} ({st.name}): {st.status}")
    typer.echo(f"  outer {p.outer}/{p.outer_total}, inner {p.inner}/{p.inner_total}, "
               f"evaluations {p.evaluations}/{p.evaluations_total}, "
               f"runs {p.simulations}/{p.simulations_total}, best {best}, "
               f"policy version {st.policy_version}")
    if st.error:
        typer.echo(f"  error: {st.error}")


def _outcome(c: StudyClient, study_id: str, watch: bool, as_json: bool) -> NoReturn:
    """Show the study (after following it with ``watch``) and exit with its status's code."""
    st = c.wait(study_id) if watch else c.get(study_id)
    _show(st, as_json)
    raise typer.Exit(STATUS_EXIT.get(st.status, 0))


@app.command()
def submit(spec: Annotated[Path, typer.Argument(help="study spec (YAML)")],
           watch: Watch = False, url: Url = DEFAULT_URL, as_json: Json = False,
           timeout: Timeout = 30.0) -> None:
    """Submit a study spec to the service (validated there: bad fields are listed).

    Exit code: 0 submitted (with --watch: completed), 1 failed, 2 refused spec, 3 cancelled,
    4 paused, 5 unauthorized, 8 server unreachable.
    """
    if not spec.is_file():
        _fail(f"no spec file {spec}", EXIT_CODES["usage"], as_json)
    with _client(url, timeout, as_json) as c:
        st = c.submit(spec)
        typer.echo(f"submitted study {st.id} ({st.name}) to {c.url}", err=True)
        if not watch:
            _show(st, as_json)
            return
        _outcome(c, st.id, watch, as_json)


@app.command()
def studies(url: Url = DEFAULT_URL, as_json: Json = False, timeout: Timeout = 30.0) -> None:
    """List the service's studies, newest first."""
    from rich.console import Console
    from rich.table import Table

    with _client(url, timeout, as_json) as c:
        rows = c.list()
    if as_json:
        typer.echo(json.dumps([s.model_dump(mode="json") for s in rows]))
        return
    table = Table("id", "name", "status", "evaluations", "policy", "best", "created")
    for s in rows:
        best = "–" if s.best_value is None else f"{s.best_value:.4g}"
        table.add_row(s.id, s.name, s.status,
                      f"{s.progress.evaluations}/{s.progress.evaluations_total}",
                      f"v{s.policy_version}", best, f"{s.created_at:%Y-%m-%d %H:%M:%S}")
    console = Console()
    if not console.is_terminal:
        console.width = 200  # a pipe: never cut the ids
    console.print(table)


@app.command()
def status(study_id: StudyId, watch: Watch = False, url: Url = DEFAULT_URL,
           as_json: Json = False, timeout: Timeout = 30.0) -> None:
    """Show a study's status and progress (exit code by status).

    Exit code: 0 completed (or still queued/running, without --watch), 1 failed, 3 cancelled,
    4 paused; 5 unauthorized, 6 no such study, 8 server unreachable.
    """
    with _client(url, timeout, as_json) as c:
        _outcome(c, study_id, watch, as_json)


def _lifecycle(action: str, study_id: str, url: str, as_json: bool, timeout: float) -> None:
    with _client(url, timeout, as_json) as c:
        _show(getattr(c, action)(study_id), as_json)


@app.command()
def pause(study_id: StudyId, url: Url = DEFAULT_URL, as_json: Json = False,
          timeout: Timeout = 30.0) -> None:
    """Pause a queued or running study (after the evaluation in flight)."""
    _lifecycle("pause", study_id, url, as_json, timeout)


@app.command()
def resume(study_id: StudyId, url: Url = DEFAULT_URL, as_json: Json = False,
           timeout: Timeout = 30.0) -> None:
    """Resume a paused study."""
    _lifecycle("resume", study_id, url, as_json, timeout)


@app.command()
def cancel(study_id: StudyId, url: Url = DEFAULT_URL, as_json: Json = False,
           timeout: Timeout = 30.0) -> None:
    """Cancel a study at once (it cannot resume)."""
    _lifecycle("cancel", study_id, url, as_json, timeout)


@app.command()
def policy(study_id: StudyId,
           context: Annotated[str, typer.Option("--context", help="the context θ, "
                                                "comma-separated in the spec's order")],
           version: Annotated[int | None, typer.Option(
               "--version", min=0, help="a policy version (default latest)")] = None,
           url: Url = DEFAULT_URL, as_json: Json = False, timeout: Timeout = 30.0) -> None:
    """Print the adapted variables and their std at a context.

    The study's policy artifact is downloaded and evaluated here with numpy (the numbers
    /policy serves, without its token).
    """
    from ctxcore.errors import SpecError
    from ctxcore.rest import policy_answers

    try:
        theta = [float(v) for v in context.split(",")]
    except ValueError:
        _fail(f"--context {context!r} is not a comma-separated list of numbers",
              EXIT_CODES["usage"], as_json)
    with _client(url, timeout, as_json) as c:
        pol = c.policy(study_id, version)
    try:
        answer = policy_answers(pol, study_id, [theta])[0]
    except SpecError as exc:
        _fail(f"--context: {exc}", EXIT_CODES["usage"], as_json)
    if as_json:
        typer.echo(answer.model_dump_json())
        return
    where = ", ".join(f"{k}={v:g}" for k, v in answer.context.items())
    box = "inside" if answer.in_domain else "OUTSIDE"
    typer.echo(f"study {study_id} policy v{answer.policy_version} at {where} "
               f"({box} the context box)")
    for name, value in answer.variables.items():
        typer.echo(f"  {name} = {value:.6g} ± {answer.std[name]:.3g}")


@app.command()
def download(study_id: StudyId,
             out: Annotated[Path, typer.Option("--out", help="directory to write into")],
             url: Url = DEFAULT_URL, as_json: Json = False, timeout: Timeout = 60.0) -> None:
    """Download a study's files: policy.json, surrogate.json, policy.png, summary.json."""
    with _client(url, timeout, as_json) as c:
        written = c.download(study_id, out)
    if as_json:
        typer.echo(json.dumps({name: str(path) for name, path in written.items()}))
        return
    for path in written.values():
        typer.echo(f"{path} ({path.stat().st_size} bytes)")
    missing = [name for name, _, _ in c.FILES if name not in written]
    if missing:
        typer.echo(f"not available yet: {', '.join(missing)}", err=True)
