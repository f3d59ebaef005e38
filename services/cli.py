"""The ``ctx`` command line (Typer).

Commands import their heavy dependencies inside the function body so ``ctx --help`` stays fast.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path
from typing import NoReturn

import typer

app = typer.Typer(help="ctx: learn and serve controller adaptation policies with contextual BO.",
                  no_args_is_help=True, add_completion=False)


@app.callback()
def main() -> None:
    """ctx: learn and serve controller adaptation policies with contextual BO."""


def _fail(message: str, code: int = 2) -> NoReturn:
    """Print a user error (no traceback) and exit."""
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(code)


@app.command()
def serve(host: str = typer.Option(None, help="bind address (default CTX_HOST or 127.0.0.1)"),
          port: int = typer.Option(None, help="port (default CTX_PORT or 8000)"),
          log_level: str = typer.Option("info", help="uvicorn log level")) -> None:
    """Serve the REST API (uvicorn); configuration from the CTX_* environment."""
    import uvicorn
    from pydantic import ValidationError

    from services.api.settings import Settings

    try:
        settings = Settings()
    except ValidationError as exc:
        _fail(f"bad configuration: {exc}")
    uvicorn.run("services.api.main:serve_app", factory=True, host=host or settings.host,
                port=port or settings.port, log_level=log_level)


@app.command()
def worker(concurrency: int = typer.Option(None, "-c", "--concurrency",
                                           help="worker processes (default: CPU count)"),
           loglevel: str = typer.Option("INFO", help="Celery log level"),
           name: str = typer.Option(None, "-n", "--hostname", help="Celery node name")) -> None:
    """Run a Celery worker on CTX_BROKER_URL (stateless: broker only, no database)."""
    import os

    from services.api.settings import DEFAULT_BROKER_URL, Settings

    if not Settings().broker_url:
        typer.echo(f"CTX_BROKER_URL is not set; using {DEFAULT_BROKER_URL}", err=True)
    from services.worker.celery_app import app as celery_app

    argv = ["worker", "--loglevel", loglevel, "--pool", "prefork",
            "-n", name or f"ctx-{os.getpid()}@%h"]
    if concurrency:
        argv += ["-c", str(concurrency)]
    celery_app.worker_main(argv)


db_app = typer.Typer(help="Database schema (Alembic migrations).", no_args_is_help=True)
app.add_typer(db_app, name="db")


@db_app.command("upgrade")
def db_upgrade(url: str = typer.Option(None, help="database URL (default CTX_DATABASE_URL)"),
               revision: str = typer.Option("head", help="target revision")) -> None:
    """Migrate the database to the latest schema."""
    from services.api.db import upgrade
    from services.api.settings import Settings

    target = url or Settings().database_url
    upgrade(target, revision)
    typer.echo(f"database at {_redact(target)} is at revision {revision}")


def _redact(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


@app.command()
def run(spec_path: Path = typer.Argument(..., help="study spec (YAML)"),
        out: Path = typer.Option(None, "--out", help="output directory (default runs/NAME)"),
        workers: int = typer.Option(None, "--workers", help="local worker processes "
                                    "(default: CPU count; 0 runs in this process)")) -> None:
    """Run a study embedded (SQLite under DIR, local process pool) with a progress bar.

    Writes policy.json, policy.png and summary.json into DIR. Ctrl-C (or SIGTERM) leaves the
    study paused; the same command with the same --out resumes it.
    """
    from ctxcore.errors import CtxError
    from ctxcore.spec import StudySpec
    from services.embedded import EmbeddedRun, RunConflict

    try:
        spec = StudySpec.from_yaml(spec_path)
    except CtxError as exc:
        _fail(str(exc))
    out_dir = out or Path("runs") / spec.name
    try:
        embedded = EmbeddedRun(spec, out_dir, workers)
    except RunConflict as exc:
        _fail(str(exc))
    code = embedded.run()
    raise typer.Exit(code)


@app.command()
def evaluate(
    study: str = typer.Option(None, "--study", help="study id in the store (CTX_DATABASE_URL)"),
    policy: Path = typer.Option(None, "--policy", help="policy artifact (policy.json)"),
    surrogate: Path = typer.Option(None, "--surrogate", help="surrogate.json (adaptive #2)"),
    runs: int = typer.Option(10000, "--runs", min=1, help="randomized scenarios"),
    workers: int = typer.Option(None, "--workers", help="local worker processes "
                                "(default: CPU count; 0 runs in this process)"),
    out: Path = typer.Option(Path("runs/evaluate"), "--out", help="output directory"),
    seed: int = typer.Option(0, "--seed", help="seed of the scenario list"),
    batch_size: int = typer.Option(2, "--batch-size", min=1, help="runs per worker task"),
    max_new_runs: int = typer.Option(None, "--max-new-runs", min=0,
                                     help="stop after this many new runs (resume later)"),
    controllers: str = typer.Option(None, "--controllers",
                                    help="comma-separated subset, e.g. adaptive1,fixed_time"),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="heat maps, trajectories"),
    argmax_tol: float = typer.Option(1e-3, "--argmax-tol", min=0.0,
                                     help="adaptive #2 reuses z while θ̂ moved at most this "
                                     "(log10; 0: re-solve on any change of θ̂)"),
) -> None:
    """Table II of the paper: adapted and fixed MPCs on one list of randomized scenarios.

    Resumable: runs are appended to DIR/runs.jsonl; the same command skips stored runs.
    With CTX_BROKER_URL set the runs go to Celery workers (ctx worker), --workers tasks at once.
    """
    from services.api.settings import Settings
    from services.evaluate import EvaluateError, load_files, load_study
    from services.evaluate import evaluate as run_eval

    if (study is None) == (policy is None):
        _fail("give exactly one of --study ID or --policy policy.json")
    try:
        inputs = load_study(study) if study else load_files(policy, surrogate)
        code = run_eval(inputs, runs=runs, out=out, workers=workers, seed=seed,
                        batch_size=batch_size, max_new_runs=max_new_runs,
                        controllers=controllers.split(",") if controllers else None,
                        figures=figures, argmax_tol=argmax_tol,
                        broker_url=Settings().broker_url)
    except EvaluateError as exc:
        _fail(str(exc))
    raise typer.Exit(code)


BENCH_DIR = Path(__file__).resolve().parent.parent / "bench"


@app.command()
def bench(name: str = typer.Argument(..., help="benchmark name: bench/bench_NAME.py"),
          args: list[str] = typer.Argument(None, help="arguments passed to the benchmark")) -> None:
    """Run one benchmark from bench/ (it prints its figures and writes bench/results/NAME.json)."""
    script = BENCH_DIR / f"bench_{name}.py"
    if not script.exists():
        available = sorted(p.stem.removeprefix("bench_") for p in BENCH_DIR.glob("bench_*.py"))
        typer.echo(f"no benchmark {name!r}; available: {', '.join(available) or 'none'}",
                   err=True)
        raise typer.Exit(2)
    sys.argv = [str(script), *(args or [])]
    sys.path.insert(0, str(BENCH_DIR.parent))
    runpy.run_path(str(script), run_name="__main__")


# submit, studies, status, pause, resume, cancel, policy, download: against a server over REST
from services.cli_remote import app as remote_app  # noqa: E402 - after app exists, on purpose
from services.cli_sim import sim  # noqa: E402 - the CAV simulator's command (imports it lazily)

app.add_typer(remote_app)

app.command("sim")(sim)


if __name__ == "__main__":
    app()
