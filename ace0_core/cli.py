"""`ace0`: the engine's command line (map from known poses, relocalize, reconstruct)."""

from __future__ import annotations

import dataclasses
import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Annotated, Literal, Optional, Union

import tyro

from ace0_core.common.console import CONSOLE
from ace0_core.common.device import check_device
from ace0_core.common.errors import Ace0Error, exit_on_user_error
from ace0_core.common.geometry import Intrinsics
from ace0_core.config import OPTION_GROUPS, ComputeOptions, ReconstructionConfig, StartOptions
from ace0_core.io.files import prepare_output_folder
from ace0_core.io.images import load_image_collection, with_cameras
from ace0_core.io.poses import PosedFrame, read_poses, write_transforms
from ace0_core.presets import PRESETS
from ace0_core.reconstruct import require_reliable, run_reconstruction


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
    """cpu: 128-wide head and a 10x shorter schedule (minutes on a CPU); paper: the published settings."""
    compute: Annotated[ComputeOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=ComputeOptions)
    seed: int = 0
    """Random seed (buffer sampling, initialisation)."""
    skip_unposed: bool = False
    """Leave out images the pose file lacks instead of stopping."""
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""
    overwrite: bool = False
    """Allow writing into a non-empty output folder."""

    def main(self) -> None:
        from ace0_core.scr.relocalizer import map_scene

        check_device(self.compute.device)
        frames = {f.name: f for f in read_poses(self.poses)}
        collection = load_image_collection(self.images, skip_corrupt=self.skip_corrupt)
        unposed = [n for n in collection.names if n not in frames]
        if unposed and not self.skip_unposed:
            raise Ace0Error(
                f"{len(unposed)} of {len(collection)} images have no pose in {self.poses} "
                f"(e.g. {unposed[0]}): add them, or pass --skip-unposed"
            )
        if unposed:
            posed = [p for p in collection.paths if p.name in frames]
            collection = load_image_collection(posed, skip_corrupt=self.skip_corrupt)
        collection = with_cameras(collection, {n: f.intrinsics for n, f in frames.items()})
        output = prepare_output_folder(self.output, self.overwrite)
        precision, encoder, device = self.compute.resolve(), self.compute.resolve_encoder(), self.compute.device
        CONSOLE.print(
            f"mapping {len(collection)} images with known poses (preset {self.preset}, {device}, head {precision}, "
            f"buffer's encoder {encoder})"
        )
        preset = PRESETS[self.preset].for_map().with_precision(precision, encoder)
        start = time.perf_counter()
        model, result = map_scene(collection, {n: f.c2w for n, f in frames.items()}, preset, device, self.seed)
        path = model.save(output)
        CONSOLE.print(
            f"trained {result.iterations} iterations in {time.perf_counter() - start:.0f} s, "
            f"{result.inlier_share:.0%} of reprojection errors < 10 px; model: {path}"
        )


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
    compute: Annotated[ComputeOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=ComputeOptions)
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""
    overwrite: bool = False
    """Allow replacing an existing output file."""

    def main(self) -> None:
        from ace0_core.scr.relocalizer import SceneModel, relocalize

        if self.output.exists() and not self.overwrite:
            raise Ace0Error(f"{self.output} exists: choose another --output, or pass --overwrite")
        check_device(self.compute.device)
        model = SceneModel.load(self.model, self.compute.device)
        collection = load_image_collection(
            self.images, short_side=model.short_side, focal=self.focal, skip_corrupt=self.skip_corrupt, min_images=1
        )
        if self.focal is None:
            collection = with_cameras(
                collection,
                {
                    n: Intrinsics.centered(model.focal_per_height * h, w, h)
                    for n, (w, h) in zip(collection.names, collection.sizes)
                },
            )
        precision = self.compute.resolve()
        model = replace(model, registration=replace(model.registration, precision=precision))
        result = relocalize(model, collection, self.compute.device)
        out_dir = self.output.resolve().parent
        frames = [
            PosedFrame(
                name=name,
                file_path=os.path.relpath(path.resolve(), out_dir),
                c2w=result.poses[q],
                intrinsics=collection.intrinsics(q),
                confidence=float(result.inliers[q]),
                extra={"registered": bool(result.registered[q]), "reliable": bool(result.reliable[q])},
            )
            for q, (name, path) in enumerate(zip(collection.names, collection.paths))
        ]
        write_transforms(self.output, frames)
        CONSOLE.print(
            f"{int(result.registered.sum())} of {len(frames)} queries registered "
            f"({int(result.reliable.sum())} reliable), {1000 * result.seconds_per_image:.0f} ms per image "
            f"(encoding excluded); poses: {self.output}"
        )


@dataclass
class Reconstruct:
    """Pose an unordered folder of images with ACE0 (no pose priors, no network access)."""

    images: Path
    """Folder of images (jpg, png, bmp, tif), not searched recursively."""
    output: Path
    """Folder for transforms.json, poses.txt, scene_model.pt, point_cloud.ply, cameras.ply, reconstruction.png."""
    engine: Annotated[ReconstructionConfig, tyro.conf.arg(name="")] = field(default_factory=ReconstructionConfig)
    start: Annotated[StartOptions, tyro.conf.arg(name="")] = field(default_factory=StartOptions)

    def main(self) -> None:
        rec = run_reconstruction(self.images, self.output, self.engine, **dataclasses.asdict(self.start.check()))
        require_reliable(rec, self.engine.allow_partial)


Commands = Union[
    Annotated[Map, tyro.conf.subcommand(name="map")],
    Annotated[Relocalize, tyro.conf.subcommand(name="relocalize")],
    Annotated[Reconstruct, tyro.conf.subcommand(name="reconstruct")],
]


@exit_on_user_error
def entrypoint() -> None:
    """Console entry point of `ace0`."""
    tyro.cli(Commands, registry=OPTION_GROUPS).main()


if __name__ == "__main__":
    entrypoint()
