"""`ace0-benchmark`: pose methods compared on scene folders, by pose accuracy and view synthesis.

For every scene and method: pose the images (cached in OUT/<scene>/<method>/), measure the
poses against the scene's reference.json, draw the aligned trajectory, and with a NeRF
preset train Nerfacto on the poses and score the test views (cached in
OUT/<scene>/<method>/nerf-<preset>/). The report (results.json, results.md, plots/) is
rewritten after every step, so an interrupted run leaves a report of what it finished,
and a rerun skips everything that is done.
"""

from __future__ import annotations

import traceback
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
import torch
import tyro
from rich.table import Table

from ace0_core.common.console import CONSOLE, log, progress_bar
from ace0_core.common.device import default_device
from ace0_core.common.errors import Ace0Error, exit_on_user_error
from ace0_core.config import help_default
from ace0_core.io.files import atomic_write_text
from benchmark.accuracy import method_agreement, pose_accuracy
from benchmark.methods import Method, MethodFailed, NotRun, OverBudget, exit_on_sigterm, run_method
from benchmark.nerf import PRESETS, NerfPreset, run_view_synthesis
from benchmark.registry import make_methods, methods_help
from benchmark.report import PLOTS, RESULTS_MD, machine_description, plot_trajectory, write_report
from benchmark.scenes import Scene, load_scene, subset_scene


@tyro.conf.configure(tyro.conf.DisallowNone)
@dataclass
class BenchmarkConfig:
    """Compare pose estimators on scene folders: pose accuracy against each scene's reference.json
    and Nerfacto view synthesis at each method's own poses (the ACE0 paper's protocol).
    Writes OUT/results.json, OUT/results.md and OUT/plots/; a rerun skips finished work."""

    scenes: tuple[Path, ...]
    """Scene folders, each with images/ and optionally reference.json (reference poses) and split.json (own train/test split)."""
    output: Path
    """Output folder: the report, plots/, and per scene and method the cached poses and NeRF runs."""
    methods: Annotated[tuple[str, ...], tyro.conf.arg(help=methods_help())] = ("ace0", "colmap")
    nerf_preset: Literal["none", "cpu-quick", "paper"] = "none"
    """View synthesis: none (pose accuracy only); cpu-quick (reduced Nerfacto, 3000 iterations, 320 px, CPU, sized for about 30 min per scene and method on 2 free cores); paper (Nerfacto, 30k iterations, 640 px, GPU)."""
    device: Annotated[str, help_default("cuda if available, else cpu")] = field(default_factory=default_device)
    """Torch device of ACE0."""
    nerf_scenes: Annotated[Optional[tuple[str, ...]], help_default("every scene", "NAME [NAME ...]")] = None
    """Train Nerfacto only on these scenes (folder names). The others get pose accuracy only."""
    nerf_device: Annotated[Optional[str], help_default("the preset's", "STR")] = None
    """Nerfacto's device: cuda or cpu."""
    nerf_iterations: Annotated[Optional[int], help_default("the preset's", "INT")] = None
    """Nerfacto's training iterations."""
    nerf_threads: Annotated[Optional[int], help_default("the preset's: 1 for cpu-quick, else torch's", "INT")] = None
    """torch CPU threads for Nerfacto."""
    test_interval: int = 8
    """Without a split.json, every this-many-th image (by sorted name, starting with the first) is a test image."""
    max_test_views: int = 2000
    """Larger test sets are sub-sampled evenly to this many views."""
    sizes: Annotated[Optional[tuple[int, ...]], help_default("off, every scene whole", "INT [INT ...]")] = None
    """Scaling run: benchmark each scene at these image counts instead (evenly spaced subsets by sorted name, reported as <scene>@<count>), each method in its own process with its peak memory measured; the report adds time and memory against the image count (table, log-log plot, fitted slopes)."""
    report_only: bool = False
    """Run nothing: write the report from what earlier runs into --output cached (poses, NeRF metrics, over-budget records); the rest is reported as not run. Assembles the report of runs made by several processes."""
    time_budget: Annotated[Optional[float], help_default("none", "SECONDS")] = None
    """Stop a method still running after this many seconds and report it as over budget with the time it ran (a rerun with the same budget does not retry it). Runs each method in its own process, as --sizes does."""

    def nerf(self) -> NerfPreset | None:
        """The NeRF preset with the overrides applied; None for "none"."""
        preset = PRESETS[self.nerf_preset]
        if preset is None:
            return None
        if self.nerf_device is not None:
            preset = replace(preset, device=self.nerf_device)
        if self.nerf_iterations is not None:
            if self.nerf_iterations < 1:
                raise Ace0Error(f"--nerf-iterations {self.nerf_iterations} is not positive: pass at least 1")
            preset = replace(preset, iterations=self.nerf_iterations)
        if self.nerf_threads is not None:
            if self.nerf_threads < 1:
                raise Ace0Error(f"--nerf-threads {self.nerf_threads} is not positive: pass at least 1")
            preset = replace(preset, threads=self.nerf_threads)
        if preset.device not in ("cpu", "cuda"):
            raise Ace0Error(f"NeRF device {preset.device!r} is not cpu or cuda: pass --nerf-device cpu or cuda")
        if preset.device == "cuda" and not torch.cuda.is_available():
            raise Ace0Error(
                f"--nerf-preset {preset.name} trains on a CUDA GPU and none is available: use --nerf-preset cpu-quick or --nerf-device cpu"
            )
        return preset


def describe(preset: NerfPreset | None) -> str:
    """The preset in one line, for the report."""
    if preset is None:
        return "none"
    threads = "" if preset.threads is None else f", {preset.threads} thread{'s' if preset.threads > 1 else ''}"
    return (
        f"Nerfacto preset {preset.name} ({preset.iterations} iterations, {preset.rays_per_batch} rays per batch, "
        f"longest side <= {preset.max_side} px, {preset.device}{threads})"
    )


def run_benchmark(config: BenchmarkConfig) -> dict:
    """Run every method on every scene and write the report; returns the results dictionary."""
    if config.max_test_views < 1:
        raise Ace0Error(f"--max-test-views {config.max_test_views} is not positive: pass at least 1")
    if not config.scenes:
        raise Ace0Error("no scenes given: pass --scenes with one or more scene folders")
    if config.time_budget is not None and config.time_budget <= 0:
        raise Ace0Error(f"--time-budget {config.time_budget} is not positive: pass seconds, e.g. 3600")
    if config.sizes is not None and (not config.sizes or len(set(config.sizes)) != len(config.sizes)):
        raise Ace0Error("--sizes needs distinct image counts, e.g. --sizes 90 180 360")
    methods = make_methods(config.methods, config.device)
    preset = config.nerf()
    scenes = [load_scene(folder, config.test_interval, config.max_test_views) for folder in config.scenes]
    if config.sizes is not None:
        scenes = [
            subset_scene(scene, size, config.test_interval, config.max_test_views)
            for scene in scenes
            for size in sorted(config.sizes)
        ]
    isolate = config.sizes is not None or config.time_budget is not None
    names = [scene.name for scene in scenes]
    if len(set(names)) != len(names):
        raise Ace0Error(
            f"two scene folders share a name ({', '.join(sorted({n for n in names if names.count(n) > 1}))}): "
            "scenes are told apart by folder name, rename one"
        )
    nerf_scenes = set(names) if config.nerf_scenes is None else set(config.nerf_scenes)
    unknown = sorted(nerf_scenes - set(names))
    if unknown:
        raise Ace0Error(
            f"--nerf-scenes names {', '.join(unknown)}, not among --scenes ({', '.join(names)}): "
            "pass scene folder names"
        )
    output = config.output
    if output.exists() and not output.is_dir():
        raise Ace0Error(f"output {output} exists and is not a folder: choose another --output")
    output.mkdir(parents=True, exist_ok=True)

    results = {
        "benchmark": {
            "methods": list(config.methods),
            "nerf": describe(preset),
            "nerf_preset": config.nerf_preset,
            "device": config.device,
            "machine": machine_description(config.device),
            "started": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "sizes": None if config.sizes is None else sorted(config.sizes),
            "time_budget_s": config.time_budget,
        },
        "scenes": {},
    }
    if preset is not None:
        results["benchmark"]["nerf_scenes"] = [name for name in names if name in nerf_scenes]
    with progress_bar(transient=False) as progress:
        steps = [2 if preset is not None and scene.name in nerf_scenes else 1 for scene in scenes]
        overall = progress.add_task("benchmark", total=sum(steps) * len(methods), info="")
        for scene, steps_per_pair in zip(scenes, steps):
            scene_preset = preset if scene.name in nerf_scenes else None
            entries, posed = {}, {}
            results["scenes"][scene.name] = scene_entry = scene_summary(scene, entries)
            for method in methods:
                progress.update(overall, info=f"{scene.name} / {method.name}")
                entries[method.name], poses = benchmark_method(
                    scene, method, scene_preset, output, progress, isolate, config.time_budget, config.report_only
                )
                if poses is not None:  # its agreement with each method before it; earlier pairs are kept
                    for earlier, their_poses in posed.items():
                        pair = f"{earlier} / {method.name}"
                        scene_entry.setdefault("agreement", {})[pair] = method_agreement(their_poses, poses)
                    posed[method.name] = poses
                progress.advance(overall, steps_per_pair)
                write_report(results, output)
    print_summary(results, output)
    return results


def scene_summary(scene: Scene, entries: dict) -> dict:
    """A scene's part of results.json; `entries` (method -> entry) fills as methods finish."""
    return {
        "folder": str(scene.folder),
        **({"subset_of": scene.subset_of} if scene.subset_of else {}),
        "num_images": len(scene.images),
        "reference": scene.reference is not None,
        "reference_source": scene.reference_source,
        "metric": scene.metric,
        "split": {"source": scene.split_source, "train": len(scene.train), "test": len(scene.test)},
        "methods": entries,
    }


def benchmark_method(
    scene: Scene,
    method: Method,
    preset: NerfPreset | None,
    output: Path,
    progress,
    isolate: bool = False,
    time_budget: float | None = None,
    cached_only: bool = False,
) -> tuple[dict, dict[str, np.ndarray] | None]:
    """One method on one scene: poses (cached), pose accuracy, trajectory plot, view synthesis (cached).

    A method or NeRF that fails is recorded with its error (traceback in error.log beside its
    cache) and the benchmark goes on; so is a method stopped at its time budget (isolated runs).

    Returns (the method's entry in results.json, its poses: None where it posed nothing).
    """
    folder = output / scene.name / method.name
    label = f"{scene.name} / {method.name}"
    try:
        result, cached = run_method(method, scene, folder, isolate, time_budget, cached_only)
    except NotRun:
        log(f"{label}: not run (--report-only, nothing cached)")
        return {"status": "not_run"}, None
    except OverBudget as over:
        log(f"[yellow]{label}[/yellow]: {over}{' (cached)' if over.cached else ''}")
        return {
            "status": "over_budget",
            "cached": over.cached,
            "seconds": over.seconds,
            "budget_s": over.budget,
            "peak_rss_bytes": over.peak_rss_bytes,
        }, None
    except Exception as err:  # noqa: BLE001 (any method failure is a result, not the benchmark's end)
        return {"status": "failed", "error": _failure(err, folder, label)}, None

    entry = {
        "status": "ok",
        "cached": cached,
        "seconds": result.seconds,
        "num_posed": len(result.poses),
        "num_reliable": sum(result.reliable.values()),
        "details": result.details,
        "poses": None,
        "nerf": None,
    }
    line = f"{len(result.poses)}/{len(scene.images)} posed in {result.seconds:.0f} s{' (cached)' if cached else ''}"
    if peak := result.details.get("peak_rss_bytes"):
        line += f", peak memory {peak / (1 << 30):.2f} GiB"
    reference = scene.reference_poses
    aligned = None
    if reference:
        metrics, failure = pose_accuracy(result.poses, reference, scene.metric)
        entry["poses"] = {**metrics.to_dict(), **({"alignment_failed": failure} if failure else {})}
        line += f" | {metrics.summary()}"
        aligned = None if failure else metrics
    plot_trajectory(
        label, result.poses, reference, aligned, output / PLOTS / f"trajectory_{scene.name}_{method.name}.png"
    )
    log(f"{label}: {line}")

    if preset is not None:
        nerf_task = progress.add_task(f"{label} nerfacto", total=preset.iterations, info="")

        def report(phase: str, done: int, total: int) -> None:
            progress.update(nerf_task, completed=done, total=total, info=phase)

        nerf_folder = folder / f"nerf-{preset.name}"
        try:
            entry["nerf"], cached = run_view_synthesis(
                scene,
                folder,
                preset,
                nerf_folder,
                output / scene.name / f"images-{preset.max_side}",
                report,
                cached_only,
            )
        except Exception as err:  # noqa: BLE001
            entry["nerf"] = {"preset": preset.name, "error": _failure(err, nerf_folder, f"{label} nerfacto")}
        finally:
            progress.remove_task(nerf_task)
        nerf = entry["nerf"]
        if "psnr" in nerf:
            lpips = "unavailable" if nerf["lpips"] is None else f"{nerf['lpips']:.3f}"
            log(
                f"{label}: PSNR {nerf['psnr']:.2f} dB, SSIM {nerf['ssim']:.3f}, LPIPS {lpips}"
                f"{' (cached)' if cached else ''}"
            )
        elif "skipped" in nerf:
            log(f"{label}: view synthesis skipped: {nerf['skipped']}")
    return entry, (result.poses or None)


def _failure(err: Exception, folder: Path, label: str) -> str:
    """Log a failure and keep its traceback in folder/error.log -> the one-line error."""
    if isinstance(err, MethodFailed):  # raised in the method's own process: its message and traceback
        message, trace = str(err), err.traceback_text
    else:
        message, trace = f"{type(err).__name__}: {' '.join(str(err).split())}", "".join(traceback.format_exception(err))
    atomic_write_text(folder / "error.log", trace)
    log(f"[red]{label} failed[/red]: {message} (traceback in {folder / 'error.log'})")
    return message


def print_summary(results: dict, output: Path) -> None:
    """A table of the headline numbers, and where the report is."""
    table = Table(show_edge=False)
    for column in ("scene", "method", "registered", "5°/5%", "PSNR", "time"):
        table.add_column(column)
    for scene_name, scene in results["scenes"].items():
        for method, entry in scene["methods"].items():
            if entry["status"] != "ok":
                status = {"over_budget": "[yellow]over budget[/yellow]", "not_run": "not run"}.get(
                    entry["status"], "[red]failed[/red]"
                )
                seconds = f"{entry['seconds']:.0f} s" if entry.get("seconds") is not None else ""
                table.add_row(scene_name, method, status, "", "", seconds)
                continue
            poses, nerf = entry["poses"], entry["nerf"] or {}
            table.add_row(
                scene_name,
                method,
                f"{entry['num_posed']}/{scene['num_images']}",
                "–" if poses is None else f"{100 * poses['share_5deg_5pct']:.0f}%",
                f"{nerf['psnr']:.2f}" if "psnr" in nerf else "–",
                f"{entry['seconds']:.0f} s",
            )
    CONSOLE.rule("ace0-benchmark")
    CONSOLE.print(table)
    CONSOLE.print(f"report: {output / RESULTS_MD}")


@exit_on_user_error
def entrypoint() -> None:
    """Console entry point of `ace0-benchmark`."""
    exit_on_sigterm()
    results = run_benchmark(tyro.cli(BenchmarkConfig))
    failed = [
        f"{s}/{m}"
        for s, scene in results["scenes"].items()
        for m, e in scene["methods"].items()
        if e["status"] == "failed" or "error" in (e.get("nerf") or {})
    ]
    if failed:
        raise SystemExit(f"{len(failed)} run(s) failed: {', '.join(failed)}; see the report")


if __name__ == "__main__":
    entrypoint()
