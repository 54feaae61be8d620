"""Console output for the whole project: one rich console, one progress bar style."""

from __future__ import annotations

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

CONSOLE = Console(stderr=True, highlight=False)


def progress_bar(transient: bool = True, disable: bool = False) -> Progress:
    """A progress bar with a free-text `info` field, e.g. `loss 3.1 inliers 64%` (none off a terminal or if `disable`)."""
    return Progress(
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=CONSOLE,
        transient=transient,
        disable=disable or not CONSOLE.is_terminal,
    )
