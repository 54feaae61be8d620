"""The scaling run: subsets by image count, isolated methods (memory measured, time budget), the report.

A smoke test of `ace0-benchmark --sizes`: a synthetic 60-frame walk at two sizes, with the
reference and COLMAP's sequential pipeline, checked for the report's fields and measured memory.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from ace0_core.common.errors import Ace0Error
from benchmark import cli, scaling
from benchmark.methods import OVER_BUDGET_FILE, MethodFailed, MethodResult, OverBudget, ReferenceMethod, run_method
from benchmark.scenes import load_scene, subset_scene


@pytest.fixture(scope="module")
def walk_folder(synthetic_scene) -> Path:
    """60 frames of 160 x 120 walking along the synthetic room, exact poses in reference.json."""
    return synthetic_scene(60, 160, 120, name="walk60", trajectory="walk", seed=2)[1]


@dataclass
class SleepMethod:
    """Sleeps, holding `megabytes` of touched memory, then returns the reference poses (or raises)."""

    seconds: float = 0.0
    megabytes: int = 0
    fail: bool = False
    name: str = "sleep"

    def settings(self) -> dict:
        return {"seconds": self.seconds, "megabytes": self.megabytes, "fail": self.fail}

    def run(self, scene, workdir: Path) -> MethodResult:
        held = np.ones(self.megabytes << 17)  # 8 bytes each: `megabytes` MiB, every page written
        time.sleep(self.seconds)
        if self.fail:
            raise ValueError("the method gave up")
        (workdir / "ran").write_text(str(held.sum()))
        return ReferenceMethod().run(scene, workdir)


def test_subsets_are_evenly_spaced_with_their_own_reference_and_split(walk_folder):
    scene = load_scene(walk_folder)
    half = subset_scene(scene, 30)
    assert half.name == "walk60@30" and half.subset_of == "walk60" and len(half.images) == 30
    indices = [scene.names.index(n) for n in half.names]
    assert indices[0] == 0 and indices[-1] == 59 and set(np.diff(indices)) <= {2, 3}
    assert sorted(f.name for f in half.reference) == half.names  # only the subset's frames
    assert half.test == half.names[::8] and len(half.train) + len(half.test) == 30
    assert subset_scene(scene, 60).names == scene.names
    with pytest.raises(Ace0Error, match="pass sizes from 2 to 60"):
        subset_scene(scene, 61)


def test_loglog_slope():
    counts = [90, 180, 360, 720]
    assert scaling.loglog_slope(counts, [3.0 * n for n in counts]) == pytest.approx(1.0)
    assert scaling.loglog_slope(counts, [0.01 * n**2 for n in counts]) == pytest.approx(2.0)
    assert scaling.loglog_slope([90], [1.0]) is None
    assert scaling.loglog_slope(counts, [None, 2.0, None, None]) is None


def test_isolated_run_measures_memory_and_stops_at_its_budget(walk_folder, tmp_path):
    scene = subset_scene(load_scene(walk_folder), 10)
    small, _ = run_method(SleepMethod(1.0, 0), scene, tmp_path / "small", isolate=True)
    large, _ = run_method(SleepMethod(1.0, 5000), scene, tmp_path / "large", isolate=True)
    assert small.details["peak_rss_bytes"] > 10 << 20  # a Python process, measured
    # The 5000 MiB it held. Peaks do not add: the imports' own transient peak (1.7 GB here, 2.8 GB
    # seen on CI's machine) hides part of it, so the difference to the small run is bounded loosely.
    assert large.details["peak_rss_bytes"] > 5000 << 20
    assert large.details["peak_rss_bytes"] - small.details["peak_rss_bytes"] > 1500 << 20
    assert len(large.poses) == 10 and (tmp_path / "large" / "ran").is_file()
    # The child's pending result became result.json, written once with the peak; nothing else is left.
    assert sorted(p.name for p in (tmp_path / "large").iterdir()) == ["ran", "result.json"]
    written = json.loads((tmp_path / "large" / "result.json").read_text())
    assert written["details"]["peak_rss_bytes"] == large.details["peak_rss_bytes"]
    cached, was_cached = run_method(SleepMethod(1.0, 5000), scene, tmp_path / "large", isolate=True)
    assert was_cached and cached.details["peak_rss_bytes"] == large.details["peak_rss_bytes"]

    start = time.perf_counter()
    with pytest.raises(OverBudget) as over:
        run_method(SleepMethod(60.0), scene, tmp_path / "slow", isolate=True, time_budget=3.0)
    assert 3.0 <= over.value.seconds < 30 and time.perf_counter() - start < 40 and not over.value.cached
    assert not (tmp_path / "slow" / "ran").exists()
    assert json.loads((tmp_path / "slow" / OVER_BUDGET_FILE).read_text())["budget_s"] == 3.0
    with pytest.raises(OverBudget) as again:  # the same budget is not spent twice
        run_method(SleepMethod(60.0), scene, tmp_path / "slow", isolate=True, time_budget=3.0)
    assert again.value.cached

    with pytest.raises(MethodFailed, match="ValueError: the method gave up") as failed:
        run_method(SleepMethod(fail=True), scene, tmp_path / "failing", isolate=True)
    assert "Traceback" in failed.value.traceback_text


@pytest.mark.slow
def test_scaling_run_reports_time_memory_and_slopes(walk_folder, tmp_path):
    config = cli.BenchmarkConfig(
        scenes=(walk_folder,),
        output=tmp_path / "out",
        methods=("reference", "colmap-sequential"),
        sizes=(60, 30),
        time_budget=600.0,
    )
    results = cli.run_benchmark(config)
    assert list(results["scenes"]) == ["walk60@30", "walk60@60"]
    assert results["benchmark"]["sizes"] == [30, 60] and results["benchmark"]["time_budget_s"] == 600.0
    summary = results["scaling"]["walk60"]
    for method in ("reference", "colmap-sequential"):
        rows = summary[method]["rows"]
        assert [row["n"] for row in rows] == [30, 60] and all(row["status"] == "ok" for row in rows)
        assert all(row["peak_rss_gib"] > 0.01 and row["seconds"] >= 0 for row in rows)
    colmap = summary["colmap-sequential"]
    assert colmap["rows"][-1]["registered"] >= 55 and colmap["rows"][-1]["share_5deg_5pct"] >= 0.9
    assert colmap["time_slope"] is not None and colmap["memory_slope"] is not None

    out = tmp_path / "out"
    assert json.loads((out / "results.json").read_text())["scaling"] == results["scaling"]
    markdown = (out / "results.md").read_text()
    assert "## Scaling" in markdown and "| colmap-sequential | 60 |" in markdown
    assert (out / "plots" / "scaling_walk60.png").stat().st_size > 1000

    # --report-only assembles the report from the cache and runs nothing.
    again = cli.run_benchmark(
        cli.BenchmarkConfig(
            scenes=(walk_folder,),
            output=out,
            methods=("colmap-sequential", "colmap-global"),
            sizes=(30, 60),
            report_only=True,
        )
    )
    for scene in ("walk60@30", "walk60@60"):
        entries = again["scenes"][scene]["methods"]
        assert entries["colmap-sequential"]["cached"] and entries["colmap-global"] == {"status": "not_run"}
    assert not (out / "walk60@30" / "colmap-global").exists()
    assert "not run" in (out / "results.md").read_text()

    with pytest.raises(Ace0Error, match="--time-budget"):
        cli.run_benchmark(cli.BenchmarkConfig(scenes=(walk_folder,), output=out, methods=("reference",), time_budget=0))
    with pytest.raises(Ace0Error, match="distinct image counts"):
        cli.run_benchmark(cli.BenchmarkConfig(scenes=(walk_folder,), output=out, methods=("reference",), sizes=(5, 5)))


_SIGTERM_SCRIPT = '''
import os, sys, time
from pathlib import Path

from benchmark.methods import exit_on_sigterm, run_method
from benchmark.scenes import load_scene, subset_scene


class PidMethod:
    """Writes its process id, then sleeps far past the test."""

    name = "pid"

    def settings(self):
        return {}

    def run(self, scene, workdir):
        (workdir.parent / "child.pid").write_text(str(os.getpid()))
        time.sleep(300)


if __name__ == "__main__":
    exit_on_sigterm()
    scene = subset_scene(load_scene(Path(sys.argv[1])), 5)
    run_method(PidMethod(), scene, Path(sys.argv[2]) / "pid", isolate=True)
'''


def test_a_terminated_benchmark_takes_its_isolated_method_with_it(walk_folder, tmp_path):
    """SIGTERM to the benchmark (a `kill`, a CI timeout) also ends the method's own process, which
    would otherwise run on orphaned, holding cores and memory."""
    import os
    import signal
    import subprocess
    import sys

    import psutil

    script = tmp_path / "terminated.py"
    script.write_text(_SIGTERM_SCRIPT)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    parent = subprocess.Popen([sys.executable, str(script), str(walk_folder), str(tmp_path)], env=env)
    pid_file = tmp_path / "child.pid"
    deadline = time.monotonic() + 120
    while not pid_file.is_file() and time.monotonic() < deadline and parent.poll() is None:
        time.sleep(0.2)
    assert pid_file.is_file(), "the isolated method never started"
    child = psutil.Process(int(pid_file.read_text()))
    assert child.is_running()
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=60) == 128 + signal.SIGTERM
    gone, _ = psutil.wait_procs([child], timeout=30)
    assert gone, "the method's process outlived the terminated benchmark"
