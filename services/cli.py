"""The ``ctx`` command line (Typer).

Commands import their heavy dependencies inside the function body so ``ctx --help`` stays fast.
"""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import typer

app = typer.Typer(help="ctx: learn and serve controller adaptation policies with contextual BO.",
                  no_args_is_help=True, add_completion=False)



@app.callback()
def main() -> None:
    """ctx: learn and serve controller adaptation policies with contextual BO."""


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


def _register_optional() -> None:
    """Commands whose modules other parts of the project provide."""
    try:
        from services.cli_sim import sim
    except ImportError:  # the CAV simulator's command is not installed in this checkout
        return
    app.command("sim")(sim)


_register_optional()


if __name__ == "__main__":
    app()
