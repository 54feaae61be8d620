"""View synthesis: Nerfacto trained on a method's poses, test views rendered at its own poses.

The protocol (ACE0_SPEC.md, "The benchmark protocol"):
- Training frames: the scene's training images that the method posed reliably.
- Test frames: every test image, at the method's pose; one it did not pose gets the identity
  pose of the method's world (and so renders poorly).
- Train and test frames share one pose normalisation: nerfstudio's own (`auto_orient_and_center_poses`
  with "up" and "poses", then the largest camera coordinate scaled to 1), computed here from the
  frames the method posed, so that identity poses of unposed views do not shift it, and written
  into one transforms.json with the split as `train_filenames` / `val_filenames` / `test_filenames`;
  the dataparser then applies no normalisation of its own.
- Nerfacto's far plane is `FAR_MARGIN` times the method's own scene depth (`sparse_depth` in the
  result's details: a high percentile of its sparse points' depths), in the normalised units;
  nerfstudio's default of 1000 only where the method has no sparse points. On an inward-facing
  ring before a plain backdrop the default lets each view be painted on a background no other
  camera sees, and the test views then measure that, not the poses (docs/experiments.md).
- Images are resized once per scene so that their longest side is at most `max_side` pixels.
- nerfstudio's Nerfacto model and Trainer, with camera optimisation off: it would move the
  training cameras but not the test cameras, so test views would be rendered in a world
  that no longer matches the training views, and it would hide the very pose errors measured.
- Metrics per test view are Nerfacto's own (`get_image_metrics_and_images`): PSNR, SSIM and
  torchmetrics' standard AlexNet LPIPS. LPIPS needs torchvision's ImageNet AlexNet weights;
  where they are neither in the torch hub cache nor downloadable, LPIPS is reported as
  unavailable with the reason, and no other weights are ever used.

A run writes `metrics.json` last, holding a fingerprint of the method's result, the preset
and the split, so a rerun with the same inputs skips it. An interrupted run resumes: training
from nerfstudio's latest checkpoint (one every tenth of the iterations, recorded in
`training.json` once it is complete), rendering after the views already scored (`views.json`);
both files carry the same fingerprint, and state of other inputs is discarded.
"""

from __future__ import annotations

import copy
import hashlib
import io
import json
import math
import os
import time
import warnings
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import torch
from PIL import Image

from ace0_core.common.geometry import Intrinsics, c2w_to_nerfstudio
from ace0_core.io.files import atomic_write_bytes, atomic_write_text
from ace0_core.io.images import read_image
from ace0_core.io.poses import PosedFrame, write_transforms
from benchmark.methods import RESULT_FILE, MethodResult, read_fingerprinted
from benchmark.scenes import Scene

METRICS_FILE = "metrics.json"
TRANSFORMS_FILE = "transforms.json"
TRAINING_FILE = "training.json"
"""The last complete checkpoint of an unfinished NeRF: step, training seconds, fingerprint."""
VIEWS_FILE = "views.json"
"""The test views scored so far by a trained NeRF, with their fingerprint."""
CHECKPOINTS_PER_TRAINING = 10
"""nerfstudio saves a checkpoint this many times over a training, for an interrupted run to resume."""


@dataclass(frozen=True)
class NerfPreset:
    """How long and how big a Nerfacto to train."""

    name: str
    """The preset's name, part of the output folder's name."""
    iterations: int
    """Training iterations."""
    rays_per_batch: int
    """Training rays per iteration."""
    max_side: int
    """Images are resized so that their longest side is at most this many pixels."""
    device: str
    """nerfstudio's machine.device_type: cuda or cpu."""
    model: dict = field(default_factory=dict)
    """Overrides of NerfactoModelConfig fields (beyond camera optimisation off)."""
    eval_rays_per_chunk: int = 1 << 15
    """Rays rendered at once for a test view."""
    threads: int | None = None
    """torch's CPU threads while the NeRF trains and renders (None: torch's default)."""


PRESETS: dict[str, NerfPreset | None] = {
    "none": None,
    "paper": NerfPreset("paper", iterations=30000, rays_per_batch=4096, max_side=640, device="cuda"),
    # Nerfacto with a quarter of its samples per ray (64/32 proposal, 24 NeRF) and an 8-level
    # 2^15 hash grid up to 512, at 1024 rays per batch and 320 px, on one thread: sized for a
    # 2-core machine. One thread: a second gains little on idle cores and, with other jobs on
    # the cores, slows training many times over.
    "cpu-quick": NerfPreset(
        "cpu-quick",
        iterations=3000,
        rays_per_batch=1024,
        max_side=320,
        device="cpu",
        model={
            "num_proposal_samples_per_ray": (64, 32),
            "num_nerf_samples_per_ray": 24,
            "num_levels": 8,
            "max_res": 512,
            "log2_hashmap_size": 15,
        },
        eval_rays_per_chunk=1 << 12,
        threads=1,
    ),
}
"""`--nerf-preset` name -> preset; "none" skips view synthesis."""


FAR_MARGIN = 4.0
"""Nerfacto's far plane is this many times the method's scene depth (see the module docstring)."""


# --- the training data ------------------------------------------------------------------------


def resized_images(scene: Scene, max_side: int, folder: Path) -> dict[str, Path]:
    """Copies of the scene's images with the longest side at most `max_side` px, in `folder`.

    PNG (lossless), written once per scene and resolution and shared by all methods.
    """
    paths = {}
    for path in scene.images:
        target = folder / png_name(path.name)
        if not target.is_file():
            image = read_image(path)
            height, width = image.shape[:2]
            new_width, new_height = resized_size(width, height, max_side)
            if (new_width, new_height) != (width, height):
                image = cv2.resize(image, (new_width, new_height), interpolation=cv2.INTER_AREA)
            buffer = io.BytesIO()
            Image.fromarray(image).save(buffer, format="PNG")
            atomic_write_bytes(target, buffer.getvalue())
        paths[path.name] = target
    return paths


def png_name(name: str) -> str:
    """The file name under which an image is kept as PNG ("a.jpg" -> "a.jpg.png", "b.png" stays)."""
    return name if name.lower().endswith(".png") else f"{name}.png"


def resized_size(width: int, height: int, max_side: int) -> tuple[int, int]:
    """(width, height) scaled so that the longer side is at most `max_side`, aspect kept."""
    scale = min(1.0, max_side / max(width, height))
    return max(1, round(width * scale)), max(1, round(height * scale))


def normalisation(c2w: np.ndarray) -> tuple[np.ndarray, float]:
    """nerfstudio's default pose normalisation of camera-to-world poses (N, 4, 4), OpenCV axes.

    Returns (T (4, 4), s): a pose P becomes T @ P with its centre then multiplied by s.
    The rotation and centring are `auto_orient_and_center_poses(method="up", center_method="poses")`
    and s makes the largest absolute camera coordinate 1, as `NerfstudioDataParser` does.
    """
    from nerfstudio.cameras.camera_utils import auto_orient_and_center_poses

    poses = torch.from_numpy(c2w_to_nerfstudio(c2w)).float()  # nerfstudio computes in float32
    oriented, transform = auto_orient_and_center_poses(poses, method="up", center_method="poses")
    extent = float(torch.max(torch.abs(oriented[:, :3, 3])))
    matrix = np.eye(4)
    matrix[:3] = transform.numpy()
    return matrix, 1.0 / extent if extent > 0 else 1.0


def far_plane(result: MethodResult, scale: float) -> float | None:
    """Nerfacto's far plane for `result` in the normalised units (poses scaled by `scale`, see
    `normalisation`): `FAR_MARGIN` times its `sparse_depth`; None (Nerfacto's default) without one."""
    depth = result.details.get("sparse_depth")
    return None if depth is None else FAR_MARGIN * float(depth) * scale


def nerf_frames(
    scene: Scene, result: MethodResult, images: dict[str, Path], folder: Path
) -> tuple[list[PosedFrame], list[str], list[str], float]:
    """The frames of the NeRF's transforms.json in `folder` -> (frames, train names, test names,
    the normalisation's scale).

    Training frames are the scene's training images that the method posed reliably; test
    frames are all test images, with the identity pose where the method gave none. Poses
    are normalised (see `normalisation`), intrinsics scaled to the resized images.
    """
    train = [name for name in scene.train if result.reliable.get(name, False)]
    test = list(scene.test)
    posed = [name for name in train + test if name in result.poses]
    transform, scale = normalisation(np.stack([result.poses[name] for name in posed]))
    # One focal for unposed views: the method's, relative to the image width.
    focal_per_width = float(np.median([k.fx / k.width for k in result.intrinsics.values()]))

    frames = []
    for name in train + test:
        with Image.open(images[name]) as image:
            width, height = image.size
        if name in result.poses:
            intrinsics = result.intrinsics[name].resized(width, height)
            c2w = transform @ result.poses[name]
        else:
            intrinsics = Intrinsics.centered(focal_per_width * width, width, height)
            c2w = transform.copy()  # the identity pose, moved like every other pose
        c2w[:3, 3] *= scale
        frames.append(
            PosedFrame(
                name,
                os.path.relpath(images[name], folder),
                c2w,
                intrinsics,
                radial=result.radial,
                extra={"posed": name in result.poses},
            )
        )
    return frames, train, test, scale


def trainer_config(preset: NerfPreset, transforms: Path, folder: Path, far: float | None = None):
    """nerfstudio's nerfacto TrainerConfig for `preset`, on `transforms`, writing into `folder`;
    `far`: the model's far plane (None: Nerfacto's default)."""
    from nerfstudio.cameras.camera_optimizers import CameraOptimizerConfig
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.datamanagers.base_datamanager import VanillaDataManagerConfig
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    from benchmark.nerfacto import BenchmarkNerfactoModel

    config = copy.deepcopy(method_configs["nerfacto"])
    config.output_dir, config.experiment_name, config.timestamp = folder, "nerfstudio", "run"
    config.max_num_iterations = preset.iterations
    # A checkpoint every tenth of the training, for an interrupted run to resume; the
    # benchmark deletes each once the next is complete.
    config.steps_per_save = max(1, preset.iterations // CHECKPOINTS_PER_TRAINING)
    config.save_only_latest_checkpoint = False
    # No evaluation while training: the test views are rendered once, at the end.
    config.steps_per_eval_batch = config.steps_per_eval_image = config.steps_per_eval_all_images = 0
    config.vis = "tensorboard"
    config.machine.device_type = preset.device
    config.logging.local_writer.enable = False
    config.logging.profiler = "none"
    # The in-process data manager: no worker processes to compete for a few CPU cores.
    config.pipeline.datamanager = VanillaDataManagerConfig(
        dataparser=NerfstudioDataParserConfig(
            data=transforms,
            downscale_factor=1,
            orientation_method="none",
            center_method="none",
            auto_scale_poses=False,
            load_3D_points=False,
        ),
        train_num_rays_per_batch=preset.rays_per_batch,
        eval_num_rays_per_batch=preset.rays_per_batch,
    )
    model = config.pipeline.model
    model._target = BenchmarkNerfactoModel
    model.camera_optimizer = CameraOptimizerConfig(mode="off")
    model.eval_num_rays_per_chunk = preset.eval_rays_per_chunk
    for key, value in preset.model.items():
        setattr(model, key, value)
    if far is not None:
        model.far_plane = far
    return config


# --- training and evaluation ------------------------------------------------------------------

ProgressCallback = Callable[[str, int, int], None]
"""Called with (phase, done, total) as a NeRF trains ("train") and renders ("render")."""


def run_view_synthesis(
    scene: Scene,
    result_folder: Path,
    preset: NerfPreset,
    folder: Path,
    images_folder: Path,
    progress: ProgressCallback | None = None,
    cached_only: bool = False,
) -> tuple[dict, bool]:
    """Train Nerfacto on the poses in `result_folder/result.json` and score the test views.

    Reuses `folder/metrics.json` when it was made from the same result, preset and split;
    cached_only: without it, report the view synthesis as not run instead of training.
    Returns (metrics, cached); metrics has "skipped" with a reason when there is nothing to train on.
    """
    result_text = (result_folder / RESULT_FILE).read_text(encoding="utf-8")
    settings = {key: value for key, value in asdict(preset).items() if key != "threads"}  # speed only
    settings["far_margin"] = FAR_MARGIN
    fingerprint = hashlib.sha256(json.dumps([result_text, settings, scene.train, scene.test]).encode()).hexdigest()
    marker = folder / METRICS_FILE
    if cached := read_fingerprinted(marker, fingerprint):
        return cached["metrics"], True
    if cached_only:
        return {"preset": preset.name, "skipped": "not run (--report-only)"}, False

    result = MethodResult.from_json(json.loads(result_text))
    if not any(result.reliable.get(name, False) for name in scene.train):
        metrics = {"preset": preset.name, "skipped": "the method posed no training image reliably"}
    else:
        metrics = train_and_evaluate(scene, result, preset, folder, images_folder, progress, fingerprint)
    _write_json(marker, {"fingerprint": fingerprint, "metrics": metrics})
    return metrics, False


def train_and_evaluate(
    scene: Scene,
    result: MethodResult,
    preset: NerfPreset,
    folder: Path,
    images_folder: Path,
    progress: ProgressCallback | None = None,
    fingerprint: str = "",
) -> dict:
    """Write the NeRF's transforms.json into `folder`, train Nerfacto, render and score the test views.

    Resumes the training and the scoring of an interrupted call with the same `fingerprint`.
    """
    folder.mkdir(parents=True, exist_ok=True)
    with _nerfstudio_output_to(folder / "nerfstudio.log"), _torch_threads(preset.threads):
        from benchmark.nerfacto import UnavailableLPIPS

        images = resized_images(scene, preset.max_side, images_folder)
        frames, train, test, scale = nerf_frames(scene, result, images, folder)
        far = far_plane(result, scale)
        transforms = folder / TRANSFORMS_FILE
        files = {frame.name: frame.file_path for frame in frames}
        write_transforms(
            transforms,
            frames,
            {
                "train_filenames": [files[n] for n in train],
                "val_filenames": [files[n] for n in test],
                "test_filenames": [files[n] for n in test],
            },
        )

        config = trainer_config(preset, transforms, folder, far)
        trainer, training = _train(config, preset, folder, fingerprint, progress)
        per_view, eval_seconds = _score(
            trainer.pipeline, {Path(files[n]).name: n for n in test}, folder, fingerprint, progress
        )
        for name, view in per_view.items():
            view["posed"] = name in result.poses
        lpips_model = trainer.pipeline.model.lpips

    def mean(key: str) -> float:
        return float(np.mean([view[key] for view in per_view.values()]))

    unavailable = isinstance(lpips_model, UnavailableLPIPS)
    return {
        "preset": preset.name,
        "psnr": mean("psnr"),
        "ssim": mean("ssim"),
        "lpips": None if unavailable else mean("lpips"),
        **({"lpips_unavailable": lpips_model.reason} if unavailable else {}),
        "num_train": len(train),
        "num_train_unreliable": sum(1 for n in scene.train if n in result.poses and not result.reliable[n]),
        "num_train_unposed": sum(1 for n in scene.train if n not in result.poses),
        "num_test": len(test),
        "num_test_unposed": sum(1 for n in test if n not in result.poses),
        "far_plane": config.pipeline.model.far_plane,
        "iterations": preset.iterations,
        "rays_per_batch": preset.rays_per_batch,
        "max_side": preset.max_side,
        "device": preset.device,
        "threads": torch.get_num_threads() if preset.threads is None else preset.threads,
        "train_seconds": training["train_seconds"],
        **({"train_resumed_at": training["resumed_at"]} if training["resumed_at"] else {}),
        "eval_seconds": eval_seconds,
        "iterations_per_second": preset.iterations / training["train_seconds"],
        "per_view": per_view,
    }


def _train(config, preset: NerfPreset, folder: Path, fingerprint: str, progress: ProgressCallback | None):
    """Set up nerfstudio's Trainer for `config` and train it, from the checkpoint an interrupted
    run with the same `fingerprint` left -> (the trainer, the training's state: "train_seconds"
    over all runs, "resumed_at")."""
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation

    state = _resume_training(config, folder / TRAINING_FILE, fingerprint, preset.iterations)
    done_step, seconds_before = state["step"], state["train_seconds"]
    config.save_config()
    with _nerfstudio_writers():
        trainer = config.setup(local_rank=0, world_size=1)
        with _full_checkpoint_loads():  # nerfstudio's checkpoints hold more than weights
            trainer.setup()
        start = time.perf_counter()
        if done_step + 1 < preset.iterations:
            if done_step >= 0:
                state["resumed_at"].append(done_step + 1)
            if progress is not None:
                trainer.callbacks.append(
                    TrainingCallback(
                        [TrainingCallbackLocation.AFTER_TRAIN_ITERATION],
                        lambda step: progress("train", step + 1, preset.iterations),
                        update_every_num_iters=max(1, preset.iterations // 200),
                    )
                )

            def complete(step: int) -> None:  # the checkpoint of `step` is written: record it, drop older ones
                state.update(step=step, train_seconds=seconds_before + time.perf_counter() - start)
                _write_json(folder / TRAINING_FILE, state)
                _keep_checkpoint(config, step)

            def record(step: int) -> None:  # before `step`, the checkpoint of `step - 1` is complete
                if step > done_step + 1 and (step - 1) % config.steps_per_save == 0:
                    complete(step - 1)

            trainer.callbacks.append(TrainingCallback([TrainingCallbackLocation.BEFORE_TRAIN_ITERATION], record))
            trainer.train()
            complete(preset.iterations - 1)
    return trainer, state


def _score(
    pipeline, name_of_file: dict[str, str], folder: Path, fingerprint: str, progress: ProgressCallback | None
) -> tuple[dict[str, dict], float]:
    """`render_test_views` into `folder/renders`, after the views an interrupted run with the same
    `fingerprint` scored -> (scores per view, rendering seconds over all runs)."""
    views_file = folder / VIEWS_FILE
    views = read_fingerprinted(views_file, fingerprint) or {
        "fingerprint": fingerprint,
        "eval_seconds": 0.0,
        "per_view": {},
    }
    start, seconds_before = time.perf_counter(), views["eval_seconds"]

    def save(per_view: dict[str, dict]) -> None:
        views["per_view"], views["eval_seconds"] = per_view, seconds_before + time.perf_counter() - start
        _write_json(views_file, views)

    per_view = render_test_views(pipeline, name_of_file, folder / "renders", progress, views["per_view"], save)
    return per_view, seconds_before + time.perf_counter() - start


@torch.no_grad()
def render_test_views(
    pipeline,
    name_of_file: dict[str, str],
    renders: Path,
    progress: ProgressCallback | None = None,
    scored: dict[str, dict] | None = None,
    save: Callable[[dict[str, dict]], None] | None = None,
) -> dict[str, dict]:
    """Render every view of the pipeline's eval set, score it with the model's own metrics and
    save ground truth | rendering side by side into `renders`.

    name_of_file maps the file names nerfstudio loads to the scene's image names; views in
    `scored` (image name -> scores) are kept, not rendered again; `save` is called with the
    scores so far after each view.
    Returns image name -> {"psnr", "ssim", "lpips" (None when unavailable)}.
    """
    renders.mkdir(parents=True, exist_ok=True)
    pipeline.eval()
    datamanager = pipeline.datamanager
    files = [Path(path).name for path in datamanager.eval_dataset.image_filenames]
    per_view = dict(scored or {})
    for camera, batch in datamanager.fixed_indices_eval_dataloader:
        name = name_of_file[files[int(batch["image_idx"])]]
        if name not in per_view:
            outputs = pipeline.model.get_outputs_for_camera(camera=camera)
            scores, images = pipeline.model.get_image_metrics_and_images(outputs, batch)
            _save_image(images["img"], renders / png_name(name))
            per_view[name] = {
                "psnr": float(scores["psnr"]),
                "ssim": float(scores["ssim"]),
                "lpips": _finite(scores["lpips"]),
            }
            if save is not None:
                save(per_view)
        if progress is not None:
            progress("render", len(per_view), len(files))
    return per_view


def _resume_training(config, state_file: Path, fingerprint: str, iterations: int) -> dict:
    """Point `config` at the checkpoint an interrupted training of the same `fingerprint` left
    and shorten its run to the iterations left -> the training's state: "step" of the
    checkpoint, "train_seconds" so far, "resumed_at" (the steps earlier runs resumed at);
    step -1 and no checkpoints kept when there is none to resume."""
    checkpoints = config.get_checkpoint_dir()
    state = read_fingerprinted(state_file, fingerprint)
    if state and (checkpoints / f"step-{state['step']:09d}.ckpt").is_file():
        config.load_dir, config.load_step = checkpoints, state["step"]
        config.max_num_iterations = max(0, iterations - state["step"] - 1)
        return state
    _keep_checkpoint(config, None)  # the benchmark's own checkpoints, of other inputs or unrecorded
    return {"fingerprint": fingerprint, "step": -1, "train_seconds": 0.0, "resumed_at": []}


def _keep_checkpoint(config, step: int | None) -> None:
    """Delete the checkpoints of `config`'s training but the one of `step` (None: all)."""
    checkpoints = config.get_checkpoint_dir()
    if checkpoints.is_dir():
        for path in checkpoints.glob("step-*.ckpt"):
            if step is None or path.name != f"step-{step:09d}.ckpt":
                path.unlink()


def _write_json(path: Path, data: dict) -> None:
    atomic_write_text(path, json.dumps(data, indent=1, allow_nan=False) + "\n")


def _finite(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def _save_image(image: torch.Tensor, path: Path) -> None:
    """An (H, W, 3) float image in [0, 1] as a PNG, atomically."""
    pixels = (image.detach().clamp(0, 1).cpu().numpy() * 255 + 0.5).astype(np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, format="PNG")
    atomic_write_bytes(path, buffer.getvalue())


@contextmanager
def _torch_threads(threads: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to `threads` (None: unchanged) while the block runs."""
    before = torch.get_num_threads()
    if threads is not None:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


@contextmanager
def _full_checkpoint_loads() -> Iterator[None]:
    """torch.load unpickles whole files, not only weights, while the block runs: nerfstudio's
    checkpoints hold numpy scalars, which torch's weights-only default refuses. Used only for
    the checkpoints this benchmark wrote itself."""
    variable = "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD"
    before = os.environ.get(variable)
    os.environ[variable] = "1"
    try:
        yield
    finally:
        if before is None:
            del os.environ[variable]
        else:
            os.environ[variable] = before


@contextmanager
def _nerfstudio_writers() -> Iterator[None]:
    """Close and forget the event writers a Trainer registers in nerfstudio's module-level
    lists, so that the next NeRF of this process does not also write into this one's logs."""
    from nerfstudio.utils import profiler, writer

    try:
        yield
    finally:
        for event_writer in writer.EVENT_WRITERS:
            if hasattr(event_writer, "tb_writer"):
                event_writer.tb_writer.close()
        writer.EVENT_WRITERS.clear()
        writer.EVENT_STORAGE.clear()
        profiler.PROFILER.clear()


@contextmanager
def _nerfstudio_output_to(log_path: Path) -> Iterator[None]:
    """Send nerfstudio's console output and Python warnings to a log file while a NeRF trains,
    so that they do not tear the benchmark's progress display."""
    from nerfstudio.utils.rich_utils import CONSOLE as NERFSTUDIO_CONSOLE

    with open(log_path, "a", encoding="utf-8") as log, warnings.catch_warnings():
        warnings.simplefilter("default")
        warnings.showwarning = lambda message, category, filename, lineno, file=None, line=None: log.write(
            warnings.formatwarning(message, category, filename, lineno, line)
        )
        before = NERFSTUDIO_CONSOLE.file
        NERFSTUDIO_CONSOLE.file = log
        try:
            yield
        finally:
            NERFSTUDIO_CONSOLE.file = before
