"""Off a terminal, long tasks still show progress: a line every interval, none for short tasks."""

from __future__ import annotations

import io

from rich.console import Console

from ace0_core.common.console import LineProgress


def test_a_long_task_prints_a_line_every_interval_and_a_short_one_none():
    out = io.StringIO()
    now = [0.0]
    progress = LineProgress(Console(file=out, width=200), interval=30.0, clock=lambda: now[0])
    with progress:
        short = progress.add_task("quick", total=10, info="")
        for _ in range(10):
            now[0] += 1.0
            progress.advance(short)
        long = progress.add_task("round 1: mapping 12 images", total=2500, info="")
        for it in range(100):
            now[0] += 1.0
            progress.update(long, completed=it + 1, info=f"loss {100 - it}")
    lines = out.getvalue().splitlines()
    assert len(lines) == 3, lines  # at 30, 60 and 90 s into the long task
    assert lines[0] == "round 1: mapping 12 images: 30/2500 loss 71 (30 s)"
    assert not any(line.startswith("quick") for line in lines)
