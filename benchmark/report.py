"""The benchmark's report: results.json, results.md and plots (matplotlib, Agg backend).

`results` is the dictionary `benchmark.cli.run_benchmark` builds:
{"benchmark": {...settings...}, "scenes": {scene: {..., "methods": {method: entry}}}}, where an
entry has "status" ("ok", "failed", "over_budget": stopped at --time-budget, or "not_run": nothing cached for
--report-only), "error", "seconds", "num_posed", "num_reliable",
"poses" (`PoseMetrics.to_dict()` or None without a reference) and "nerf" (the metrics of
`benchmark.nerf.run_view_synthesis` or None without view synthesis).
"""

from __future__ import annotations

import io
import json
import math
import subprocess
from collections import Counter
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
import torch  # noqa: E402

from ace0_core.common.device import cpu_kernels, device_name  # noqa: E402
from ace0_core.common.evaluation import PoseMetrics  # noqa: E402
from ace0_core.common.geometry import camera_centers  # noqa: E402
from ace0_core.io.files import atomic_write_bytes, atomic_write_text  # noqa: E402
from benchmark import scaling  # noqa: E402

RESULTS_JSON = "results.json"
RESULTS_MD = "results.md"
PLOTS = "plots"

BAR_METRICS = {
    "psnr": ("PSNR (dB)", lambda e: (e.get("nerf") or {}).get("psnr")),
    "ssim": ("SSIM", lambda e: (e.get("nerf") or {}).get("ssim")),
    "lpips": ("LPIPS (lower is better)", lambda e: (e.get("nerf") or {}).get("lpips")),
    "registration_rate": ("registered (%)", lambda e: _percent((e.get("poses") or {}).get("registration_rate"))),
    "share_5deg_5pct": ("within 5 deg / 5% (%)", lambda e: _percent((e.get("poses") or {}).get("share_5deg_5pct"))),
    "share_2deg_2pct": ("within 2 deg / 2% (%)", lambda e: _percent((e.get("poses") or {}).get("share_2deg_2pct"))),
    "share_5cm_5deg": ("within 5 cm / 5 deg (%)", lambda e: _percent((e.get("poses") or {}).get("share_5cm_5deg"))),
    "median_rotation_deg": ("median rotation error (deg)", lambda e: (e.get("poses") or {}).get("median_rotation_deg")),
    "median_centre_error": (
        "median centre error (% of scene size)",
        lambda e: _percent((e.get("poses") or {}).get("median_centre_error")),
    ),
    "seconds": ("method wall time (s)", lambda e: e.get("seconds")),
}
"""Bar chart name -> (axis label, value of a method entry or None)."""


def _percent(value: float | None) -> float | None:
    return None if value is None else 100.0 * value


def code_commit() -> str:
    """The short commit of the code that runs ("unknown" outside a git checkout)."""
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).resolve().parent,
            timeout=10,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return commit or "unknown"


def machine_description(device: str) -> dict:
    """Where a benchmark ran: CPU model or GPU, threads, torch version and the code's commit."""
    return {
        "device": device,
        "hardware": device_name(device),
        "cpu": device_name("cpu"),
        "cpu_kernels": cpu_kernels(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "commit": code_commit(),
    }


def write_report(results: dict, output: Path) -> None:
    """results.json, results.md and the bar charts into `output` (trajectories are drawn as
    the methods finish, by `plot_trajectory`)."""
    summary = scaling.summary(results)
    if summary:
        results["scaling"] = summary
    atomic_write_text(output / RESULTS_JSON, json.dumps(results, indent=1, allow_nan=False) + "\n")
    atomic_write_text(output / RESULTS_MD, results_markdown(results))
    for name in BAR_METRICS:
        plot_bars(results, name, output / PLOTS / f"{name}.png")
    for scene, methods in summary.items():
        plot_scaling(scene, methods, output / PLOTS / f"scaling_{scene}.png")


# --- markdown -----------------------------------------------------------------------------------


def _fmt(value: float | None, digits: int = 2, suffix: str = "") -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:.{digits}f}{suffix}"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "–"
    if seconds < 120:
        return f"{seconds:.0f} s"
    return f"{seconds / 60:.1f} min" if seconds < 7200 else f"{seconds / 3600:.1f} h"


def _resumed(entry: dict) -> bool:
    """Whether the method's run continued an interrupted one (its time counts only the last run's part)."""
    return bool((entry.get("details") or {}).get("resumed"))


def _method_time(entry: dict) -> str:
    """The method's wall time, marked where `_resumed` (the report's header says what that means)."""
    return _duration(entry["seconds"]) + (" (resumed)" if _resumed(entry) else "")


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
        *("| " + " | ".join(row) + " |" for row in rows),
    ]


def _entries(results: dict):
    """(scene name, scene, method name, entry) for every method of every scene, in run order."""
    for scene_name, scene in results["scenes"].items():
        for method, entry in scene["methods"].items():
            yield scene_name, scene, method, entry


def _summary_cell(entry: dict, num_images: int) -> str:
    if entry["status"] == "over_budget":
        return f"over budget ({_duration(entry['seconds'])})"
    if entry["status"] == "not_run":
        return "not run"
    if entry["status"] != "ok":
        return "failed"
    parts = []
    nerf = entry.get("nerf")
    if nerf and "psnr" in nerf:
        parts.append(f"**{nerf['psnr']:.2f} dB** / {nerf['ssim']:.3f} / {_fmt(nerf['lpips'], 3)}")
    poses = entry.get("poses")
    if poses:
        parts.append(f"5°/5% {100 * poses['share_5deg_5pct']:.0f}%")
    parts.append(f"{entry['num_posed']}/{num_images} reg.")
    parts.append(_method_time(entry))
    return " · ".join(parts)


def _run_commits(results: dict, report_commit: str) -> str | None:
    """A line naming the commits the methods' cached poses were computed at, where any differs
    from the report's (a rerun or --report-only reads poses computed by earlier code)."""
    counts = Counter(
        (entry.get("details") or {}).get("commit", "unknown")
        for scene in results["scenes"].values()
        for entry in scene["methods"].values()
        if entry.get("status") == "ok"
    )
    if not counts or set(counts) == {report_commit}:
        return None
    named = ", ".join(f"{commit} ({n} run{'s' if n > 1 else ''})" for commit, n in sorted(counts.items()))
    return f"The poses were computed at commit {named}; the report was written at {report_commit}."


def results_markdown(results: dict) -> str:
    """The report: a summary like the paper's (scenes x methods), then pose accuracy, view synthesis and failures."""
    settings = results["benchmark"]
    methods = settings["methods"]
    lines = ["# ACE0 benchmark", "", f"Methods: {', '.join(methods)}. View synthesis: {settings['nerf']}.", ""]
    if machine := settings.get("machine"):
        lines += [
            f"Run {settings.get('started', '')} at commit {machine['commit']} on {machine['hardware']}; "
            f"{machine['device']}, {machine['threads']} threads, torch {machine['torch']}"
            + (f", CPU kernels {machine['cpu_kernels']}" if machine.get("cpu_kernels") else "")
            + ".",
            "",
        ]
        if runs := _run_commits(results, machine["commit"]):
            lines += [runs, ""]
    if any(_resumed(entry) for *_, entry in _entries(results) if entry.get("status") == "ok"):
        lines += [
            "A time marked (resumed) is that of a run which continued an interrupted one from its saved "
            "state: it leaves out the time spent before the interruption.",
            "",
        ]

    lines += [
        "## Summary",
        "",
        "Nerfacto's PSNR / SSIM / LPIPS on the test views (where view synthesis ran), the share of poses within "
        "5°/5% of the reference (where there is one), registered images and the method's wall time.",
        "",
    ]
    lines += _table(
        ["Scene", *methods],
        [
            [
                name,
                *(
                    _summary_cell(scene["methods"][m], scene["num_images"]) if m in scene["methods"] else "–"
                    for m in methods
                ),
            ]
            for name, scene in results["scenes"].items()
        ],
    )

    lines += ["", "## Scenes", ""]
    lines += _table(
        ["Scene", "Images", "Train / test", "Split", "Reference", "Metric"],
        [
            [
                name,
                str(s["num_images"]),
                f"{s['split']['train']} / {s['split']['test']}",
                s["split"]["source"],
                s["reference_source"] or ("yes" if s["reference"] else "none"),
                "yes" if s["metric"] else "no",
            ]
            for name, s in results["scenes"].items()
        ],
    )

    pose_rows = [
        [
            name,
            method,
            f"{p['num_registered']}/{p['num_reference']} ({100 * p['registration_rate']:.0f}%)",
            _fmt(p["median_rotation_deg"]),
            _fmt(None if p["median_centre_error"] is None else 100 * p["median_centre_error"], 2, "%"),
            _fmt(p["median_centre_error_abs"], 3),
            _fmt(100 * p["share_5deg_5pct"], 1, "%"),
            _fmt(100 * p["share_2deg_2pct"], 1, "%"),
            "–" if p["share_5cm_5deg"] is None else _fmt(100 * p["share_5cm_5deg"], 1, "%"),
            _method_time(entry),
        ]
        for name, _, method, entry in _entries(results)
        if (p := entry.get("poses"))
    ]
    if pose_rows:
        lines += [
            "",
            "## Pose accuracy",
            "",
            "Against reference.json after a robust similarity alignment; every reference frame counts, an unposed one "
            "as a failure. Centre errors in % of the scene size (median camera distance to the centroid) and in "
            "reference units; 5 cm / 5° only for metric references.",
            "",
        ]
        lines += _table(
            ["Scene", "Method", "Registered", "Rot. (°)", "Centre", "Centre (abs)", "5°/5%", "2°/2%", "5cm/5°", "Time"],
            pose_rows,
        )

    lines += agreement_markdown(results)
    lines += stages_markdown(results)

    nerf_rows = []
    for name, _, method, entry in _entries(results):
        nerf = entry.get("nerf")
        if not nerf:
            continue
        if "psnr" not in nerf:
            why = f"skipped: {nerf['skipped']}" if "skipped" in nerf else "failed"
            nerf_rows.append([name, method, *["–"] * 6, why])
            continue
        nerf_rows.append(
            [
                name,
                method,
                _fmt(nerf["psnr"]),
                _fmt(nerf["ssim"], 3),
                _fmt(nerf["lpips"], 3),
                f"{nerf['num_train']}",
                f"{nerf['num_test']} ({nerf['num_test_unposed']} unposed)",
                _fmt(nerf.get("far_plane"), 1),
                f"{_duration(nerf['train_seconds'] + nerf['eval_seconds'])}, {nerf['iterations_per_second']:.2f} it/s",
            ]
        )
    if nerf_rows:
        lines += [
            "",
            f"## View synthesis ({settings['nerf']})",
            "",
            "Nerfacto trained on the reliably posed training images, test views rendered at the method's own "
            "poses (identity where it gave none). Far: Nerfacto's far plane in the normalised units (the largest "
            "camera coordinate is 1), from the method's own sparse points (docs/benchmark.md).",
            "",
        ]
        lines += _table(
            ["Scene", "Method", "PSNR ↑", "SSIM ↑", "LPIPS ↓", "Train", "Test", "Far", "NeRF time"], nerf_rows
        )
        reasons = sorted(
            {n["lpips_unavailable"] for *_, e in _entries(results) if (n := e.get("nerf")) and "lpips_unavailable" in n}
        )
        lines += [""] + [f"LPIPS unavailable: {reason}" for reason in reasons]

    lines += scaling_markdown(results.get("scaling") or {})
    failures = [
        f"- {name} / {method}: {entry['error']}"
        for name, _, method, entry in _entries(results)
        if entry["status"] == "failed"
    ]
    failures += [
        f"- {name} / {method}: over its time budget of {_duration(entry['budget_s'])} (stopped after "
        f"{_duration(entry['seconds'])})"
        for name, _, method, entry in _entries(results)
        if entry["status"] == "over_budget"
    ]
    failures += [
        f"- {name} / {method} view synthesis: {nerf['error']}"
        for name, _, method, entry in _entries(results)
        if (nerf := entry.get("nerf")) and "error" in nerf
    ]
    if failures:
        lines += ["", "## Failures", "", *failures]
    return "\n".join(lines) + "\n"


def _stage_seconds(stages: dict[str, float], extend_parts: dict[str, float]) -> str:
    """ "calibrate 9, ..., extend 94 (SIFT 28, matching 63, ...), ...": seconds per stage, the extension's split."""
    split = " (" + ", ".join(f"{part} {s:.0f}" for part, s in extend_parts.items()) + ")" if extend_parts else ""
    return ", ".join(f"{stage} {s:.0f}" + (split if stage == "extend" else "") for stage, s in stages.items())


def stages_markdown(results: dict) -> list[str]:
    """What each of ACE0's stages posed, where its focal started, what its checks found, and its
    seconds per stage (`benchmark.methods.reconstruction_result`'s details)."""
    rows, checks = [], []
    for name, _, method, entry in _entries(results):
        details = entry.get("details") or {}
        if "stage_posed" not in details:
            continue
        posed = details["stage_posed"]
        seconds = _stage_seconds(details.get("stage_seconds", {}), details.get("extend_seconds") or {})
        rows.append(
            [
                name,
                method,
                *(str(posed.get(stage, 0)) for stage in ("loop", "polish", "extension")),
                str(entry.get("num_reliable", "–")),
                details.get("focal_source") or "–",
                seconds or "–",
            ]
        )
        checks += [f"- {name} / {method}: {check}" for check in details.get("checks", [])]
    if not rows:
        return []
    lines = [
        "",
        "## ACE0's stages",
        "",
        "Images posed by ACE0's loop (seed, rounds and refit), by the polish (PnP on its SIFT tracks) and by the "
        "extension (COLMAP's incremental registration); where the loop's focal started; seconds per stage "
        "(the extension's split into COLMAP's SIFT, its matching and verification, and its loop, adjustment and checks).",
        "",
    ]
    lines += _table(["Scene", "Method", "Loop", "Polish", "Extension", "Reliable", "Focal from", "Seconds"], rows)
    if checks:
        lines += ["", "What the checks found:", "", *checks]
    return lines


def agreement_markdown(results: dict) -> list[str]:
    """The methods' agreement with each other (`benchmark.accuracy.method_agreement`), beside each
    one's median rotation error against the reference; [] where no scene has two posed methods."""
    rows = []
    for name, scene in results["scenes"].items():
        for pair, agreement in (scene.get("agreement") or {}).items():
            if agreement is None:
                rows.append([name, pair, *["–"] * 6])
                continue
            against = [
                _fmt(p["median_rotation_deg"]) if (p := scene["methods"][m].get("poses")) else "–"
                for m in pair.split(" / ")
            ]
            rows.append(
                [
                    name,
                    pair,
                    str(agreement["num_common"]),
                    _fmt(agreement["median_rotation_deg"]),
                    _fmt(100 * agreement["median_centre_error"], 2, "%"),
                    _fmt(100 * agreement["share_2deg_2pct"], 1, "%"),
                    _fmt(100 * agreement["share_5deg_5pct"], 1, "%"),
                    " / ".join(against),
                ]
            )
    if not rows:
        return []
    return [
        "",
        "## Agreement between methods",
        "",
        "One method's poses aligned to the other's on the frames both posed, as against a reference; centres in % "
        "of the second method's scene size. Where two methods agree far more closely than either does with the "
        "reference, the error they have in common lies in the reference or in a bias both share.",
        "",
        *_table(
            [
                "Scene",
                "Methods",
                "Common",
                "Rot. between (°)",
                "Centre between",
                "2°/2%",
                "5°/5%",
                "Rot. vs reference (°)",
            ],
            rows,
        ),
    ]


# --- plots --------------------------------------------------------------------------------------


def plot_bars(results: dict, metric: str, path: Path) -> bool:
    """A grouped bar chart of one metric (scenes x methods); False if no method has it, and
    then a chart of an earlier run at `path` is removed rather than left to mislead."""
    label, value_of = BAR_METRICS[metric]
    methods = results["benchmark"]["methods"]
    scenes = list(results["scenes"])
    values = np.array(
        [[_value(value_of, results["scenes"][s]["methods"].get(m)) for m in methods] for s in scenes], dtype=float
    )
    if not np.isfinite(values).any():
        path.unlink(missing_ok=True)
        return False
    width = 0.8 / len(methods)
    fig, ax = plt.subplots(figsize=(max(4.0, 2.0 + 0.6 * len(scenes) * len(methods)), 3.6))
    x = np.arange(len(scenes))
    for j, method in enumerate(methods):
        ax.bar(x + (j - (len(methods) - 1) / 2) * width, np.nan_to_num(values[:, j]), width, label=method)
    ax.set_xticks(x, scenes, rotation=20, ha="right")
    ax.set_ylabel(label)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    _save(fig, path)
    return True


def _value(value_of, entry: dict | None) -> float:
    if entry is None or entry["status"] != "ok":
        return math.nan
    value = value_of(entry)
    return math.nan if value is None else float(value)


def top_view_axes(c2w: np.ndarray) -> np.ndarray:
    """Two world axes (2, 3) that look down on cameras (N, 4, 4): orthogonal to their mean up
    direction (-y of OpenCV cameras), the first along the centres' largest horizontal spread."""
    up = -c2w[:, :3, 1].mean(axis=0)
    up = up / np.linalg.norm(up) if np.linalg.norm(up) > 1e-9 else np.array([0.0, 0.0, 1.0])
    spread = camera_centers(c2w) - camera_centers(c2w).mean(axis=0)
    spread -= np.outer(spread @ up, up)
    first = np.linalg.eigh(spread.T @ spread)[1][:, -1]
    first -= up * (first @ up)
    if np.linalg.norm(first) < 1e-6:  # no horizontal spread: any horizontal axis will do
        first = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(up, first)])


def plot_trajectory(
    title: str,
    estimate: dict[str, np.ndarray],
    reference: dict[str, np.ndarray],
    metrics: PoseMetrics | None,
    path: Path,
) -> None:
    """Top view of the camera centres: reference (black) and the estimate aligned onto it by
    the similarity of `metrics` (coloured), with a red line from each estimate to its reference.

    Without a reference or an alignment (`metrics` None), the estimate is drawn alone in its own world.
    """
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    if reference and metrics is not None:
        names = sorted(reference)
        ref = np.stack([reference[n] for n in names])
        axes = top_view_axes(ref)
        ref_xy = camera_centers(ref) @ axes.T
        ax.plot(ref_xy[:, 0], ref_xy[:, 1], "-", color="0.75", lw=0.8, zorder=1)
        ax.scatter(ref_xy[:, 0], ref_xy[:, 1], s=10, c="k", label="reference", zorder=2)
        posed = sorted(estimate)
        if posed:
            est_xy = camera_centers(metrics.similarity.apply_to_poses(np.stack([estimate[n] for n in posed]))) @ axes.T
            for name, xy in zip(posed, est_xy):
                if name in reference:
                    r = ref_xy[names.index(name)]
                    ax.plot([xy[0], r[0]], [xy[1], r[1]], "-", color="tab:red", lw=0.8, zorder=3)
            ax.scatter(est_xy[:, 0], est_xy[:, 1], s=12, c="tab:blue", label="estimate (aligned)", zorder=4)
        subtitle = (
            f"registered {metrics.num_registered}/{metrics.num_reference}, 5°/5% {100 * metrics.share_5deg_5pct:.0f}%, "
            f"median {metrics.median_rotation_deg:.3g}° / {100 * metrics.median_centre_error:.3g}%"
        )
    else:
        est = np.stack([estimate[n] for n in sorted(estimate)]) if estimate else np.zeros((0, 4, 4))
        if len(est):
            xy = camera_centers(est) @ top_view_axes(est).T
            ax.scatter(xy[:, 0], xy[:, 1], s=12, c="tab:blue", label="estimate")
        subtitle = f"{len(est)} posed, " + ("too few to align to the reference" if reference else "no reference")
    ax.set_title(f"{title}\n{subtitle}", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def plot_scaling(scene: str, methods: dict, path: Path) -> None:
    """Time and peak memory against the image count, log-log, one line per method (its slope in the
    legend); over-budget runs drawn as open markers at the time they had run."""
    fig, axes = plt.subplots(1, 2, figsize=(10.0, 4.0))
    for (method, data), colour in zip(methods.items(), plt.rcParams["axes.prop_cycle"].by_key()["color"] * 4):
        rows = data["rows"]
        for ax, key, slope in (
            (axes[0], "seconds", data["time_slope"]),
            (axes[1], "peak_rss_gib", data["memory_slope"]),
        ):
            done = [(r["n"], r[key]) for r in rows if r["status"] == "ok" and r[key]]
            over = [(r["n"], r[key]) for r in rows if r["status"] == "over_budget" and r[key]]
            label = method if slope is None else f"{method} (slope {slope:.2f})"
            if done:
                ax.plot(*zip(*done), "o-", color=colour, label=label)
            if over:
                ax.plot(*zip(*over), "o", color=colour, mfc="none", label=f"{method} over budget")
    for ax, label in ((axes[0], "wall time (s)"), (axes[1], "peak memory, process tree RSS (GiB)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("images")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, which="both")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7)
    fig.suptitle(f"{scene}: time and memory against the number of images")
    fig.tight_layout()
    _save(fig, path)


def scaling_markdown(summary_: dict) -> list[str]:
    """The report's scaling section (empty without a scaling run)."""
    if not summary_:
        return []
    lines = [
        "",
        "## Scaling",
        "",
        "Each method at each size in its own process: wall time, peak memory (resident set size of its whole "
        "process tree, sampled every 0.5 s), registered images and accuracy against the reference. Slopes are "
        "least-squares fits of log(time) and log(memory) against log(images) over the finished sizes "
        "(1: linear, 2: quadratic).",
    ]
    for scene, methods in summary_.items():
        lines += ["", f"### {scene}", ""]
        rows = []
        for method, data in methods.items():
            for row in data["rows"]:
                status = {"ok": "", "over_budget": " (over budget)", "failed": " (failed)"}.get(row["status"], "")
                rows.append(
                    [
                        method,
                        str(row["n"]),
                        _duration(row["seconds"]) + status,
                        _fmt(row["peak_rss_gib"]),
                        "–" if row["registered"] is None else f"{row['registered']}/{row['n']}",
                        _fmt(_percent(row["share_5cm_5deg"]), 1, "%"),
                        _fmt(_percent(row["share_5deg_5pct"]), 1, "%"),
                        _fmt(row["median_rotation_deg"]),
                        _fmt(row["median_centre_error_abs"], 3),
                    ]
                )
        header = ["Method", "Images", "Time", "Peak RSS (GiB)", "Registered", "5cm/5°", "5°/5%", "Rot. (°)"]
        lines += _table([*header, "Centre (abs)"], rows)
        lines += [""]
        lines += _table(
            ["Method", "Time slope", "without the smallest", "Memory slope", "without the smallest"],
            [
                [
                    method,
                    _fmt(data["time_slope"]),
                    _fmt(data["time_slope_without_smallest"]),
                    _fmt(data["memory_slope"]),
                    _fmt(data["memory_slope_without_smallest"]),
                ]
                for method, data in methods.items()
            ],
        )
        lines += ["", f"![scaling](plots/scaling_{scene}.png)"]
    return lines


def _save(fig, path: Path) -> None:
    """Save a figure atomically, so a reader never sees half a PNG."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=120)
    plt.close(fig)
    atomic_write_bytes(path, buffer.getvalue())
