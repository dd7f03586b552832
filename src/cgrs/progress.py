"""Progress bars on stderr for long work (embedding, captioning, folds), shared by the CLI and the library."""

from __future__ import annotations

import contextlib
import sys
from typing import Callable, Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

WIDE = 1 << 16  # the width of redirected output: lines are never cut or wrapped
# User and model text is data: this console reads no markup.
console = Console(stderr=True, markup=False, emoji=False, highlight=False, soft_wrap=True, width=None if sys.stderr.isatty() else WIDE)


def _columns() -> tuple:
    return (TextColumn("{task.description:<16}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("eta"), TimeRemainingColumn())


@contextlib.contextmanager
def progress_bars() -> Iterator[Callable[[str, int], Callable[[int], None]]]:
    """A factory of progress bars: ``factory(label, total)`` returns an ``advance(n)`` callback."""
    with Progress(*_columns(), console=console, transient=False) as bars:
        def factory(label: str, total: int) -> Callable[[int], None]:
            if total <= 0:
                return lambda _n: None
            task = bars.add_task(label, total=total)
            return lambda n: bars.advance(task, n)

        yield factory


@contextlib.contextmanager
def stage_progress() -> Iterator[Callable[[str, int, int], None]]:
    """Progress bars driven by ``progress(stage, done, total)`` calls (one bar per stage)."""
    with Progress(*_columns(), console=console) as bars:
        tasks: dict[str, int] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = bars.add_task(stage, total=total)
            bars.update(tasks[stage], completed=done, total=total)

        yield update
