"""`ace0`: the engine's command line (map from known poses, relocalize, reconstruct)."""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import torch
import tyro

from ace0_core.console import CONSOLE
from ace0_core.errors import Ace0Error, exit_on_user_error
from ace0_core.geometry import Intrinsics
from ace0_core.images import load_image_collection, with_cameras
from ace0_core.io import PosedFrame, read_poses, write_transforms
from ace0_core.presets import PRESETS


def default_device() -> str:
    """cuda when a GPU is present, else cpu."""
    return "cuda" if torch.cuda.is_available() else "cpu"


def check_device(device: str) -> str:
    """Refuse a CUDA device on a machine without one, with the fix."""
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise Ace0Error(f"--device {device} asked for, but no CUDA GPU is available: pass --device cpu")
    return device


def prepare_output_folder(folder: Path, overwrite: bool, resume: bool = False) -> Path:
    """Create `folder`, refusing a non-empty one unless `overwrite` (or `resume`) is given."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise Ace0Error(f"output {folder} exists and is not a folder: choose another --output")
    if folder.is_dir() and any(folder.iterdir()) and not (overwrite or resume):
        raise Ace0Error(f"output folder {folder} is not empty: choose another, or pass --overwrite to write into it")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise Ace0Error(f"cannot create output folder {folder} ({err.strerror}): choose a writable --output") from None
    if not os.access(folder, os.W_OK):
        raise Ace0Error(f"output folder {folder} is not writable: choose a writable --output")
    return folder


@dataclass
class Map:
    """Train a scene model (supervised ACE) from images with known poses."""

    images: Path
    """Folder of images (jpg, png, bmp, tif)."""
    poses: Path
    """Their poses: a nerfstudio transforms.json or a COLMAP sparse model folder (intrinsics are taken from it)."""
    output: Path
    """Model folder to write (scene_model.pt)."""
    preset: Literal["cpu", "paper"] = "cpu"
    """cpu: 256-wide head and a 10x shorter schedule (minutes on a CPU); paper: the published settings."""
    device: str = default_device()
    """Torch device (cuda if available, else cpu)."""
    seed: int = 0
    """Random seed (buffer sampling, initialisation)."""
    skip_unposed: bool = False
    """Leave out images the pose file lacks instead of stopping."""
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""
    overwrite: bool = False
    """Allow writing into a non-empty output folder."""

    def main(self) -> None:
        from ace0_core.relocalizer import map_scene

        check_device(self.device)
        frames = {f.name: f for f in read_poses(self.poses)}
        collection = load_image_collection(self.images, skip_corrupt=self.skip_corrupt)
        unposed = [n for n in collection.names if n not in frames]
        if unposed and not self.skip_unposed:
            raise Ace0Error(f"{len(unposed)} of {len(collection)} images have no pose in {self.poses} "
                            f"(e.g. {unposed[0]}): add them, or pass --skip-unposed")
        if unposed:
            posed = [p for p in collection.paths if p.name in frames]
            collection = load_image_collection(posed, skip_corrupt=self.skip_corrupt)
        collection = with_cameras(collection, {n: f.intrinsics for n, f in frames.items()})
        output = prepare_output_folder(self.output, self.overwrite)
        CONSOLE.print(f"mapping {len(collection)} images with known poses (preset {self.preset}, {self.device})")
        start = time.perf_counter()
        model, result = map_scene(collection, {n: f.c2w for n, f in frames.items()}, PRESETS[self.preset],
                                  self.device, self.seed)
        path = model.save(output)
        CONSOLE.print(f"trained {result.iterations} iterations in {time.perf_counter() - start:.0f} s, "
                      f"{result.inlier_share:.0%} of reprojection errors < 10 px; model: {path}")


@dataclass
class Relocalize:
    """Estimate the poses of query images against a scene model."""

    model: Path
    """Model folder (from `ace0 map` or `ace0 reconstruct`) or its scene_model.pt."""
    images: Path
    """Folder of query images."""
    output: Path
    """nerfstudio-style transforms file to write (OpenGL c2w, intrinsics, per-frame confidence)."""
    focal: Optional[float] = None
    """Focal length of the queries in pixels; default: the model's focal, scaled to each query's height."""
    device: str = default_device()
    """Torch device (cuda if available, else cpu)."""
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""
    overwrite: bool = False
    """Allow replacing an existing output file."""

    def main(self) -> None:
        from ace0_core.relocalizer import SceneModel, relocalize

        check_device(self.device)
        if self.output.exists() and not self.overwrite:
            raise Ace0Error(f"{self.output} exists: choose another --output, or pass --overwrite")
        model = SceneModel.load(self.model, self.device)
        collection = load_image_collection(self.images, short_side=model.short_side, focal=self.focal,
                                           skip_corrupt=self.skip_corrupt, min_images=1)
        if self.focal is None:
            collection = with_cameras(collection, {
                n: Intrinsics.centered(model.focal_per_height * h, w, h) for n, (w, h) in zip(collection.names, collection.sizes)})
        result = relocalize(model, collection, self.device)
        out_dir = self.output.resolve().parent
        frames = [
            PosedFrame(name=name, file_path=os.path.relpath(path.resolve(), out_dir), c2w=result.poses[q],
                       intrinsics=collection.intrinsics(q), confidence=float(result.inliers[q]),
                       extra={"registered": bool(result.registered[q]), "reliable": bool(result.reliable[q])})
            for q, (name, path) in enumerate(zip(collection.names, collection.paths))
        ]
        write_transforms(self.output, frames)
        CONSOLE.print(f"{int(result.registered.sum())} of {len(frames)} queries registered "
                      f"({int(result.reliable.sum())} reliable), {1000 * result.seconds_per_image:.0f} ms per image "
                      f"(encoding excluded); poses: {self.output}")


@dataclass
class Reconstruct:
    """Pose an unordered folder of images with ACE0 (no pose priors, no network access)."""

    images: Path
    """Folder of images (jpg, png, bmp, tif), not searched recursively."""
    output: Path
    """Folder for transforms.json, poses.txt, scene_model.pt, point_cloud.ply, cameras.ply, reconstruction.png."""
    preset: Literal["cpu", "paper"] = "cpu"
    """cpu: 256-wide head, 10x shorter schedules, 3 seeds; paper: the published settings."""
    focal: Optional[float] = None
    """Initial focal length in pixels, refined unless --fixed-focal. Default: estimated from image pairs (self-calibration), or 70% of the image diagonal where the pairs disagree."""
    fixed_focal: bool = False
    """Keep the focal length fixed."""
    self_calibrate: bool = True
    """Without --focal, estimate the initial focal from image pairs before the seed (--no-self-calibrate: start from 70% of the diagonal)."""
    polish: bool = True
    """After ACE0, bundle-adjust the poses and focal on SIFT keypoint tracks (not in the paper; --no-polish keeps ACE0's own poses)."""
    polish_register: bool = True
    """The polish also poses the images ACE0 left unregistered, by PnP on its tracks' points, adjusted with the rest (not in the paper; --no-polish-register leaves them out)."""
    refine_poses: Optional[bool] = None
    """Train ACE0's pose refiner MLP jointly with the map (default: only with --refine-only; elsewhere it bent the two-view-checked registrations of an orbit)."""
    two_view_check: bool = True
    """Compare each new registration with a two-view relative pose (keypoint matches) to its most similar mapped image and take the two-view rotation where they disagree by more than 3 deg (not in the paper; --no-two-view-check keeps ACE0's registrations)."""
    max_images: Optional[int] = None
    """Use at most this many images, spread evenly over the sorted names."""
    depth_prior: Literal["two-view", "constant"] = "two-view"
    """Seed depth: triangulation with the best-matching partner image, or a constant depth."""
    device: str = default_device()
    """Torch device (cuda if available, else cpu)."""
    seed: int = 0
    """Random seed (seed images, buffer sampling, initialisation); the same seed on the same machine gives the same result."""
    init_from: Optional[Path] = None
    """Start from given poses: a COLMAP sparse model folder or a transforms.json. Its poses and intrinsics are kept as given (the map's anchors); the other images are registered onto it."""
    refine_only: bool = False
    """With --init-from: refine the given poses and focal (re-registering them) instead of keeping them; add no other images."""
    resume: bool = False
    """Continue a killed run from its last finished round."""
    overwrite: bool = False
    """Allow writing into a non-empty output folder."""
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""

    def main(self) -> None:
        from ace0_core.reconstruct import ReconstructionConfig, run_reconstruction

        if self.refine_only and self.init_from is None:
            raise Ace0Error("--refine-only needs --init-from with the poses to refine")
        config = ReconstructionConfig(preset=self.preset, focal=self.focal, fixed_focal=self.fixed_focal,
                                      max_images=self.max_images, device=check_device(self.device), seed=self.seed,
                                      depth_prior=self.depth_prior, skip_corrupt=self.skip_corrupt,
                                      self_calibrate=self.self_calibrate, polish=self.polish, polish_register=self.polish_register, two_view_check=self.two_view_check, refine_poses=self.refine_poses)
        run_reconstruction(self.images, self.output, config, init_from=self.init_from, refine_only=self.refine_only,
                           resume=self.resume, overwrite=self.overwrite)


Commands = Union[
    Annotated[Map, tyro.conf.subcommand(name="map")],
    Annotated[Relocalize, tyro.conf.subcommand(name="relocalize")],
    Annotated[Reconstruct, tyro.conf.subcommand(name="reconstruct")],
]


@exit_on_user_error
def entrypoint() -> None:
    """Console entry point of `ace0`."""
    tyro.cli(Commands).main()


if __name__ == "__main__":
    entrypoint()
