"""Progress bars for anything that takes longer than a second.

Library functions take an optional ``progress: Callable[[int, int], None]`` (done, total);
:func:`progress_bar` makes one that draws a rich bar with ETA on an interactive terminal and
stays silent otherwise (CI, Prefect workers, pipes), so logs stay clean.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

ProgressFn = Callable[[int, int], None]


def interactive() -> bool:
    """True when a person is watching stderr (and OBJREG_NO_PROGRESS is not set)."""
    return sys.stderr.isatty() and not os.environ.get("OBJREG_NO_PROGRESS")


def make_progress(console: Console | None = None) -> Progress:
    """The one style of bar objreg draws: description, bar, n/N, elapsed, ETA."""
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        console=console or Console(stderr=True),
        transient=False,
    )


@contextmanager
def progress_bar(description: str, enabled: bool | None = None) -> Iterator[ProgressFn]:
    """Yield a ``progress(done, total)`` callback drawing one bar (or doing nothing)."""
    if not (interactive() if enabled is None else enabled):
        yield lambda done, total: None
        return
    with make_progress() as bar:
        task_id = bar.add_task(description, total=None)

        def update(done: int, total: int) -> None:
            bar.update(task_id, completed=done, total=total)

        yield update
