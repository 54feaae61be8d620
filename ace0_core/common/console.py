"""Console output for the whole project: one rich console, one progress style on and off a terminal."""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

CONSOLE = Console(stderr=True, highlight=False, soft_wrap=True)
"""soft_wrap: a message is one line in a log file (off a terminal rich would wrap it at 80 columns)."""


def log(message: str) -> None:
    """A message with the time of day in front, on one line (rich's `Console.log` wraps it at 80 columns off a terminal)."""
    CONSOLE.print(f"[dim]{time.strftime('%H:%M:%S')}[/dim] {message}")


LOG_INTERVAL_S = 30.0
"""Off a terminal, a running task prints a progress line at most this often."""


@dataclass
class _Task:
    description: str
    total: float | None
    info: str = ""
    completed: float = 0.0
    start: float = field(default_factory=time.monotonic)
    last_line: float = field(default_factory=time.monotonic)


class LineProgress:
    """The subset of rich's `Progress` the project uses, for a log file, CI or a notebook: a task that
    runs longer than `interval` prints one line (description, count, info, elapsed) every `interval`."""

    def __init__(self, console: Console = CONSOLE, interval: float = LOG_INTERVAL_S, clock=time.monotonic) -> None:
        self.console, self.interval, self.clock = console, interval, clock
        self.tasks: dict[int, _Task] = {}

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.tasks.clear()

    def add_task(self, description: str, total: float | None = None, info: str = "", **_) -> int:
        now = self.clock()
        self.tasks[len(self.tasks)] = _Task(description, total, info, start=now, last_line=now)
        return len(self.tasks) - 1

    def update(
        self,
        task_id: int,
        *,
        total: float | None = None,
        completed: float | None = None,
        advance: float | None = None,
        info: str | None = None,
        **_,
    ) -> None:
        task = self.tasks.get(task_id)
        if task is None:
            return
        if total is not None:
            task.total = total
        if completed is not None:
            task.completed = completed
        if advance is not None:
            task.completed += advance
        if info is not None:
            task.info = info
        self._maybe_print(task)

    def advance(self, task_id: int, advance: float = 1) -> None:
        self.update(task_id, advance=advance)

    def remove_task(self, task_id: int) -> None:
        self.tasks.pop(task_id, None)

    def _maybe_print(self, task: _Task) -> None:
        now = self.clock()
        if now - task.last_line < self.interval:
            return
        task.last_line = now
        count = f"{task.completed:.0f}/{task.total:.0f}" if task.total else f"{task.completed:.0f}"
        self.console.print(f"{task.description}: {count} {task.info} ({now - task.start:.0f} s)".replace("  ", " "))


def progress_bar(transient: bool = True, disable: bool = False) -> Progress | LineProgress:
    """A progress bar with a free-text `info` field, e.g. `loss 3.1 inliers 64%`; off a terminal a line
    every 30 s instead (none if `disable`)."""
    if not CONSOLE.is_terminal and not disable:
        return LineProgress()
    return Progress(
        TextColumn("[bold blue]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=CONSOLE,
        transient=transient,
        disable=disable,
    )
