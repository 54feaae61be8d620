"""Pose estimation methods as small plug-ins, each run once per scene and cached on disk.

A method turns a scene's images into per-image poses (engine convention: camera-to-world,
OpenCV axes), intrinsics and confidences, for the images of its largest component. Its result
goes to `OUT/<scene>/<method>/result.json`, written atomically and last, so a rerun that finds
it (for the same images and method settings) skips the method; anything else the method
writes lives beside it in that folder.

`run_method(..., isolate=True)` runs the method in a child process instead: its peak memory
(resident set size of the whole process tree, sampled twice a second, and at least the
method process's own peak) is measured and kept in
the result's details, and with a time budget a method still running when it is spent is
stopped and reported as over budget (`OverBudget`), remembered in `over_budget.json` so that a
rerun with the same budget does not spend it again.
"""

from __future__ import annotations

import json
import multiprocessing
import resource
import signal
import threading
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import Intrinsics
from ace0_core.io.files import atomic_write_text
from benchmark.report import code_commit
from benchmark.scenes import Scene, scene_masks

RESULT_FILE = "result.json"
OVER_BUDGET_FILE = "over_budget.json"
CHILD_ERROR_FILE = "child_error.json"
CHILD_RESULT_FILE = "child_result.json"
RSS_INTERVAL_S = 0.5
"""How often the memory of an isolated method is sampled."""
SPARSE_DEPTH_PERCENTILE = 99.0
"""`sparse_depth`: this percentile of the camera-space depths of the method's sparse points."""
SPARSE_DEPTH_POINTS = 20000
"""`sparse_depth` looks at most this many of the points (an evenly spaced subset)."""
SPARSE_DEPTH_MIN_OBSERVATIONS = 100
"""`sparse_depth` gives no depth from fewer observations (point in front of a camera, inside its image)."""


class OverBudget(Exception):
    """An isolated method was stopped at its time budget."""

    def __init__(self, seconds: float, budget: float, peak_rss_bytes: int | None, cached: bool = False) -> None:
        super().__init__(f"over its time budget of {budget:.0f} s (stopped after {seconds:.0f} s)")
        self.seconds, self.budget, self.peak_rss_bytes, self.cached = seconds, budget, peak_rss_bytes, cached


class NotRun(Exception):
    """A report-only run found no cached result."""


class MethodFailed(Exception):
    """An isolated method raised: its one-line error, with the child's traceback kept."""

    def __init__(self, message: str, traceback_text: str) -> None:
        super().__init__(message)
        self.traceback_text = traceback_text


@dataclass
class MethodResult:
    """What a method found for one scene: only the images it posed appear in `poses`."""

    method: str
    """The method's name."""
    names: list[str]
    """Every image of the scene, posed or not."""
    poses: dict[str, np.ndarray]
    """Image name -> camera-to-world pose (4, 4), OpenCV axes, for the posed images."""
    intrinsics: dict[str, Intrinsics]
    """Image name -> camera at the image's original resolution, for the posed images."""
    reliable: dict[str, bool]
    """Image name -> whether the pose is good enough to train a NeRF on, for the posed images."""
    confidence: dict[str, float] = field(default_factory=dict)
    """Image name -> the method's confidence (ACE0: inliers, COLMAP: observed 3D points), where it gives one."""
    seconds: float = 0.0
    """Wall time of the method's run."""
    details: dict = field(default_factory=dict)
    """Method-specific facts (e.g. COLMAP's number of models), JSON-serialisable."""
    radial: float = 0.0
    """The cameras' radial distortion k1 (`ace0_core.io.poses.PosedFrame.radial`); 0: pinhole."""

    def to_json(self) -> dict:
        frames = [
            {
                "name": name,
                "c2w": self.poses[name].tolist(),
                "intrinsics": self.intrinsics[name].vector.tolist()
                + [self.intrinsics[name].width, self.intrinsics[name].height],
                "reliable": bool(self.reliable[name]),
                **({"confidence": float(self.confidence[name])} if name in self.confidence else {}),
            }
            for name in self.names
            if name in self.poses
        ]
        return {
            "method": self.method,
            "names": self.names,
            "seconds": self.seconds,
            "details": self.details,
            "radial": self.radial,
            "frames": frames,
        }

    @classmethod
    def from_json(cls, data: dict) -> "MethodResult":
        frames = data["frames"]
        return cls(
            method=data["method"],
            names=list(data["names"]),
            poses={f["name"]: np.asarray(f["c2w"], dtype=np.float64) for f in frames},
            intrinsics={
                f["name"]: Intrinsics(*f["intrinsics"][:4], int(f["intrinsics"][4]), int(f["intrinsics"][5]))
                for f in frames
            },
            reliable={f["name"]: bool(f["reliable"]) for f in frames},
            confidence={f["name"]: float(f["confidence"]) for f in frames if "confidence" in f},
            seconds=float(data["seconds"]),
            details=dict(data["details"]),
            radial=float(data.get("radial", 0.0)),
        )


def sparse_depth(
    points: np.ndarray, poses: dict[str, np.ndarray], intrinsics: dict[str, Intrinsics], reliable: dict[str, bool]
) -> float | None:
    """How deep a method's own scene reaches, in its world units: the `SPARSE_DEPTH_PERCENTILE`th
    percentile of the depths of its sparse points (N, 3) over every reliably posed camera
    (camera-to-world, OpenCV axes) that has them in front of it and inside its image; None with
    fewer than `SPARSE_DEPTH_MIN_OBSERVATIONS` such observations. The view synthesis sets
    Nerfacto's far plane from it (`benchmark.nerf.far_plane`)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    points = points[np.all(np.isfinite(points), axis=1)]
    if len(points) > SPARSE_DEPTH_POINTS:
        points = points[np.linspace(0, len(points) - 1, SPARSE_DEPTH_POINTS).astype(int)]
    depths = []
    for name, c2w in poses.items():
        if not reliable.get(name, False):
            continue
        w2c = np.linalg.inv(c2w)
        local = points @ w2c[:3, :3].T + w2c[:3, 3]
        z = local[:, 2]
        front = z > 1e-9
        k = intrinsics[name]
        u = k.fx * local[front, 0] / z[front] + k.cx
        v = k.fy * local[front, 1] / z[front] + k.cy
        inside = (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
        depths.append(z[front][inside])
    depths = np.concatenate(depths) if depths else np.zeros(0)
    if len(depths) < SPARSE_DEPTH_MIN_OBSERVATIONS:
        return None
    return float(np.percentile(depths, SPARSE_DEPTH_PERCENTILE))


class Method(Protocol):
    """A pose estimation method: `run` poses a scene's images, writing what it needs into `workdir`."""

    name: str

    def settings(self) -> dict:
        """The options that change its result; a cached result with other settings is redone."""

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        """Pose `scene.images`; `workdir` exists and may hold an interrupted earlier run."""


def run_method(
    method: Method,
    scene: Scene,
    folder: Path,
    isolate: bool = False,
    time_budget: float | None = None,
    cached_only: bool = False,
) -> tuple[MethodResult, bool]:
    """`method`'s result for `scene`, from `folder/result.json` if it is there for the same
    images and settings, else by running it (timed) and writing that file. -> (result, cached).

    isolate: run it in a child process and measure its peak memory (details["peak_rss_bytes"]);
    time_budget (seconds, isolated runs only): stop it then and raise `OverBudget`.
    cached_only: never run; without a cached result raise `NotRun` (or the remembered `OverBudget`).
    """
    fingerprint = {"method": method.name, "settings": method.settings(), "names": scene.names}
    marker = folder / RESULT_FILE
    if data := read_fingerprinted(marker, fingerprint):
        return MethodResult.from_json(data), True
    over = folder / OVER_BUDGET_FILE
    if cached_only:
        if remembered := _remembered_over_budget(over, fingerprint, None):
            raise remembered
        raise NotRun(f"no cached result in {folder}")
    folder.mkdir(parents=True, exist_ok=True)
    if not isolate:
        return _run_and_write(method, scene, folder, fingerprint), False
    if time_budget is not None and (remembered := _remembered_over_budget(over, fingerprint, time_budget)):
        raise remembered
    seconds, peak, finished = _run_isolated(method, scene, folder, fingerprint, time_budget)
    if not finished:
        record = {"fingerprint": fingerprint, "budget_s": time_budget, "seconds": seconds, "peak_rss_bytes": peak}
        atomic_write_text(over, json.dumps(record, indent=1) + "\n")
        raise OverBudget(seconds, time_budget, peak)
    error = folder / CHILD_ERROR_FILE
    if error.is_file():
        data = json.loads(error.read_text(encoding="utf-8"))
        error.unlink()
        raise MethodFailed(data["message"], data["traceback"])
    pending = folder / CHILD_RESULT_FILE
    if not pending.is_file():
        raise MethodFailed(f"the method's process ended after {seconds:.0f} s without a result (killed?)", "")
    # The cached result is written once, with its peak memory: a parent killed before this line
    # leaves no result.json without it (the rerun runs the method again).
    data = json.loads(pending.read_text(encoding="utf-8"))
    data["details"]["peak_rss_bytes"] = max(peak, data["details"].get("peak_rss_bytes", 0))
    atomic_write_text(marker, json.dumps(data, indent=1) + "\n")
    pending.unlink()
    over.unlink(missing_ok=True)
    return MethodResult.from_json(data), False


def _remembered_over_budget(path: Path, fingerprint: dict, budget: float | None) -> OverBudget | None:
    """The over-budget record at `path` for this fingerprint, if its budget was at least `budget`
    (None: any budget), as a cached `OverBudget`; else None."""
    data = read_fingerprinted(path, fingerprint)
    if not data or (budget is not None and data["budget_s"] < budget):
        return None
    return OverBudget(data["seconds"], data["budget_s"], data.get("peak_rss_bytes"), cached=True)


def read_fingerprinted(path: Path, fingerprint) -> dict:
    """The JSON object at `path` if it carries `fingerprint` (a cache file of the benchmark), else {}
    (also when absent or unreadable)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) and data.get("fingerprint") == fingerprint else {}


def _run_and_write(method: Method, scene: Scene, folder: Path, fingerprint: dict) -> MethodResult:
    result = _run_timed(method, scene, folder)
    _write_result(folder / RESULT_FILE, fingerprint, result)
    return result


def _run_timed(method: Method, scene: Scene, folder: Path) -> MethodResult:
    start = time.perf_counter()
    result = method.run(scene, folder)
    result.seconds = time.perf_counter() - start
    result.details["commit"] = code_commit()  # the report names it where a later run reads this cache
    return result


def _write_result(path: Path, fingerprint: dict, result: MethodResult) -> None:
    atomic_write_text(path, json.dumps({"fingerprint": fingerprint, **result.to_json()}, indent=1) + "\n")


def _child(method: Method, scene: Scene, folder: Path, fingerprint: dict) -> None:
    """The child process of an isolated run: the result goes to child_result.json (the parent adds the
    tree's peak memory and writes result.json), an error to child_error.json."""
    try:
        result = _run_timed(method, scene, folder)
        # The process's own peak, which the parent's sampling can miss for a short run.
        result.details["peak_rss_bytes"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        _write_result(folder / CHILD_RESULT_FILE, fingerprint, result)
    except BaseException as err:  # noqa: BLE001 (reported to the parent, which decides)
        message = f"{type(err).__name__}: {' '.join(str(err).split())}"
        record = {"message": message, "traceback": "".join(traceback.format_exception(err))}
        atomic_write_text(folder / CHILD_ERROR_FILE, json.dumps(record) + "\n")
        raise SystemExit(1) from None


def _run_isolated(method, scene, folder, fingerprint, time_budget) -> tuple[float, int, bool]:
    """Run `_child` in a fresh process, sampling its tree's memory. -> (seconds, peak RSS bytes, finished)."""
    import psutil

    process = multiprocessing.get_context("spawn").Process(target=_child, args=(method, scene, folder, fingerprint))
    start = time.perf_counter()
    process.start()
    peak, done = 0, threading.Event()

    def sample() -> None:
        nonlocal peak
        try:
            root = psutil.Process(process.pid)
        except psutil.NoSuchProcess:
            return
        while not done.is_set():
            peak = max(peak, tree_rss(root))
            done.wait(RSS_INTERVAL_S)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    try:
        process.join(time_budget)
    except BaseException:  # Ctrl-C, or SIGTERM turned into SystemExit (exit_on_sigterm): the child goes too
        done.set()
        kill_tree(process.pid)
        raise
    finished = not process.is_alive()
    if not finished:
        kill_tree(process.pid)
        process.join()
    seconds = time.perf_counter() - start
    done.set()
    sampler.join()
    return seconds, peak, finished


def tree_rss(root) -> int:
    """Resident set size (bytes) of a psutil process and all its descendants (0 for those gone)."""
    import psutil

    total = 0
    try:
        members = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return 0
    for member in members:
        try:
            total += member.memory_info().rss
        except psutil.NoSuchProcess:
            pass
    return total


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit(143) in this (main) process, so that an isolated method's
    process tree is killed with it instead of running on orphaned."""

    def handler(signum, frame) -> None:
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)


def kill_tree(pid: int) -> None:
    """Kill a process and its descendants."""
    import psutil

    try:
        root = psutil.Process(pid)
        members = [*root.children(recursive=True), root]
    except psutil.NoSuchProcess:
        return
    for member in members:
        try:
            member.kill()
        except psutil.NoSuchProcess:
            pass
    psutil.wait_procs(members, timeout=30)


# --- the methods ------------------------------------------------------------------------------


@dataclass
class ReferenceMethod:
    """The scene's own reference poses: an upper bound for view synthesis and a check of the benchmark."""

    name: str = "reference"

    def settings(self) -> dict:
        return {}

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        if scene.reference is None:
            raise Ace0Error(f"scene {scene.name} has no reference.json, so the reference method has no poses")
        frames = scene.reference
        return MethodResult(
            self.name,
            scene.names,
            {f.name: f.c2w for f in frames},
            {f.name: f.intrinsics for f in frames},
            {f.name: True for f in frames},
        )


@dataclass
class Ace0Method:
    """ACE0 with the engine's default reconstruction config; an interrupted run resumes."""

    device: str
    """Torch device of the engine."""
    name: str = "ace0"
    depth_prior: str = "two-view"
    """The seed's depth prior (`ace0 reconstruct --depth-prior`)."""
    polish: bool = True
    """Bundle-adjust the final poses on keypoint tracks (`ace0 reconstruct --no-polish` when False)."""
    match_register: bool = False
    """Register images from keypoint matches to mapped images during the loop (`--match-register`)."""
    short_side: int | None = None
    """The network's working resolution (`ace0 reconstruct --short-side`; None: the engine's default)."""
    masks: bool = False
    """Use the scene's masks/ folder (`ace0 reconstruct --masks`)."""
    extend: bool = True
    """Continue the model with COLMAP's incremental registration (`ace0 reconstruct --no-extend` when False)."""
    short_rounds: bool = True
    """Shorter schedules for rounds that map few new images (the engine's default; `ace0 reconstruct --no-short-rounds` when False)."""
    min_new_share: float | None = None
    """End the loop after a round that registers fewer new images than this share of the images to pose
    (`ace0 reconstruct --min-new-share`; None: the preset's)."""

    def settings(self) -> dict:
        extra = {"match_register": True} if self.match_register else {}  # earlier caches stay valid
        extra.update({"short_side": self.short_side} if self.short_side is not None else {})
        extra.update({"masks": True} if self.masks else {})
        extra.update({"extend": False} if not self.extend else {})
        extra.update({"short_rounds": True} if self.short_rounds else {})  # full rounds: no key, as before
        share = self._config().engine.min_new_share  # the preset's where not given: caches of another rerun
        extra.update({"min_new_share": share} if share else {})
        return {"device": self.device, "depth_prior": self.depth_prior, "polish": self.polish, **extra}

    def _config(self, masks: Path | None = None):
        """The reconstruction config of this variant (`masks`: the scene's mask folder, where it uses one)."""
        from ace0_core.config import ReconstructionConfig

        return ReconstructionConfig(
            device=self.device,
            depth_prior=self.depth_prior,
            polish=self.polish,
            match_register=self.match_register,
            masks=masks,
            extend=self.extend,
            short_rounds=self.short_rounds,
            min_new_share=self.min_new_share,
            **({"short_side": self.short_side} if self.short_side is not None else {}),
        )

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        from ace0_core.checkpoint import STATE_DIR
        from ace0_core.reconstruct import run_reconstruction

        output = workdir / "reconstruction"
        resumed = (output / STATE_DIR).is_dir()
        masks = scene_masks(scene, self.name) if self.masks else None
        rec = run_reconstruction(scene.images, output, self._config(masks), resume=True)
        return reconstruction_result(self.name, rec, {"resumed": resumed})


def extension_parts(rounds: list[dict]) -> dict[str, float]:
    """Where the extension's seconds went (`ExtendStats.parts`), summed over its growths."""
    parts: dict[str, float] = {}
    for entry in rounds:
        if entry.get("round") == "extend":
            for part, seconds in (entry.get("parts") or {}).items():
                parts[part] = parts.get(part, 0.0) + seconds
    return parts


def reconstruction_result(name: str, rec, details: dict) -> MethodResult:
    """An ACE0 `Reconstruction` as a method result."""
    posed = [i for i in range(len(rec)) if rec.registered[i]]
    poses = {rec.names[i]: rec.poses[i] for i in posed}
    intrinsics = {rec.names[i]: rec.intrinsics[i] for i in posed}
    reliable = {rec.names[i]: bool(rec.reliable[i]) for i in posed}
    return MethodResult(
        name,
        list(rec.names),
        poses=poses,
        intrinsics=intrinsics,
        reliable=reliable,
        confidence={rec.names[i]: float(rec.confidence[i]) for i in posed},
        details={
            "sparse_depth": sparse_depth(rec.points, poses, intrinsics, reliable),
            "reliable": int(rec.reliable.sum()),
            "rounds": len(rec.rounds),
            "stage_posed": rec.stage_posed,
            "focal_source": rec.focal_source,
            "checks": rec.checks,
            "stage_seconds": {k: v for k, v in rec.run.get("seconds", {}).items() if k != "total"},
            "extend_seconds": extension_parts(rec.rounds),
            **details,
        },
        radial=rec.radial,
    )
