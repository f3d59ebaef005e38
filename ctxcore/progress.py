"""Showing a study's progress while it runs: one display for ``ctx run`` (embedded),
``ctx submit/status --watch`` and :meth:`ctxcore.client.StudyClient.wait` (over REST).

:func:`follow` polls a callable that returns the study's state (a
:class:`ctxcore.rest.StudyPublic`) until the study leaves ``queued``/``running``. On a terminal
it draws a rich progress bar (outer j/J, inner k/K, evaluations, runs, best value); elsewhere (a
log file, CI) it prints a plain line whenever the progress changed, at most every
``line_every`` seconds, and always the first and the last state.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from ctxcore.rest import ACTIVE_STATUSES, StudyPublic

if TYPE_CHECKING:
    from rich.console import Console


def _best_text(st: StudyPublic) -> str:
    """The study's best value so far, for display."""
    return "–" if st.best_value is None else f"{st.best_value:.4g}"


def describe(st: StudyPublic) -> str:
    """One line: ``NAME status outer j/J inner k/K evaluations e/E runs r/R best b``."""
    p = st.progress
    return (f"{st.name} {st.status} outer {p.outer}/{p.outer_total} inner "
            f"{p.inner}/{p.inner_total} evaluations {p.evaluations}/{p.evaluations_total} "
            f"runs {p.simulations}/{p.simulations_total} best {_best_text(st)}")


def follow(poll: Callable[[], StudyPublic], *, console: Console | None = None,
           interval: float = 0.5, line_every: float = 5.0) -> StudyPublic:
    """Poll every ``interval`` seconds and show the progress until the status is not
    ``queued``/``running``; return that last state. Exceptions of ``poll`` (and Ctrl-C)
    propagate after the display is closed."""
    from rich.console import Console

    console = console or Console(stderr=True)
    if console.is_terminal:
        return _bar(poll, console, interval)
    return _lines(poll, console, interval, line_every)


def _bar(poll: Callable[[], StudyPublic], console: Console, interval: float) -> StudyPublic:
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        TextColumn,
        TimeElapsedColumn,
    )
    from rich.progress import Progress as RichProgress  # not ctxcore.rest.Progress

    columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn("{task.fields[info]}"), TimeElapsedColumn())
    with RichProgress(*columns, console=console) as bar:
        task = None
        while True:
            st = poll()
            p = st.progress
            if task is None:
                task = bar.add_task(st.name, total=p.evaluations_total, info="")
            bar.update(task, completed=p.evaluations,
                       description=f"outer {p.outer}/{p.outer_total} inner "
                                   f"{p.inner}/{p.inner_total}",
                       info=f"runs {p.simulations}/{p.simulations_total} best {_best_text(st)}"
                            + ("" if st.status == "running" else f" [{st.status}]"))
            if st.status not in ACTIVE_STATUSES:
                return st
            time.sleep(interval)


def _lines(poll: Callable[[], StudyPublic], console: Console, interval: float,
           line_every: float) -> StudyPublic:
    last_line, last_at = None, -float("inf")
    while True:
        st = poll()
        line = describe(st)
        done = st.status not in ACTIVE_STATUSES
        now = time.monotonic()
        if line != last_line and (done or last_line is None or now - last_at >= line_every):
            console.print(line, markup=False, highlight=False, soft_wrap=True)
            last_line, last_at = line, now
        if done:
            return st
        time.sleep(interval)


@contextmanager
def counter(total: int, description: str, *, console: Console | None = None,
            line_every: float = 5.0) -> Iterator[Callable[[int, str], None]]:
    """Show a count of ``total`` items while the block runs (``ctx evaluate``'s runs): yields
    ``update(done, info)``. A rich bar with elapsed and remaining time on a terminal; elsewhere
    a plain line ``DESCRIPTION done/total info`` whenever the count changed, at most every
    ``line_every`` seconds, and always the first and the last."""
    from rich.console import Console

    console = console or Console(stderr=True)
    if console.is_terminal:
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeElapsedColumn,
            TimeRemainingColumn,
        )

        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                   TextColumn("{task.fields[info]}"), TimeElapsedColumn(),
                   TimeRemainingColumn())
        with Progress(*columns, console=console) as bar:
            task = bar.add_task(description, total=total, info="")
            yield lambda done, info: bar.update(task, completed=done, info=info)
        return
    state = {"line": None, "at": -float("inf"), "done": 0, "info": ""}

    def show(force: bool) -> None:
        line = f"{description} {state['done']}/{total} {state['info']}".rstrip()
        now = time.monotonic()
        if line != state["line"] and (force or now - state["at"] >= line_every):
            console.print(line, markup=False, highlight=False, soft_wrap=True)
            state["line"], state["at"] = line, now

    def update(done: int, info: str) -> None:
        state["done"], state["info"] = done, info
        show(state["line"] is None or done >= total)

    try:
        yield update
    finally:
        show(True)
