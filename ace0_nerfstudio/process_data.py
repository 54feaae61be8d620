"""`ns-process-data ace0`: pose images with ACE0 and write a nerfstudio dataset.

nerfstudio has no plugin hook for process-data subcommands, so this module's `entrypoint` is
a whole `ns-process-data`: nerfstudio's own subcommands (`images`, `video`, `polycam`, ...),
run exactly as nerfstudio runs them, plus `ace0`. The same entry point is installed as
`ns-process-data-ace0`, which keeps working when reinstalling nerfstudio puts its own
`ns-process-data` script back.
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Union

import numpy as np
import tyro
from nerfstudio.scripts import process_data as nerfstudio_process_data
from nerfstudio.utils.rich_utils import CONSOLE as NERFSTUDIO_CONSOLE
from rich.markup import escape
from typing_extensions import Annotated

from ace0_core.common.console import CONSOLE
from ace0_core.common.errors import Ace0Error, exit_on_user_error
from ace0_core.config import OPTION_GROUPS, ReconstructionConfig, StartOptions
from ace0_core.diagnosis import failure_lines
from ace0_core.io.images import list_images, load_image_collection, mask_files
from ace0_core.io.poses import read_poses
from ace0_core.io.result import POINT_CLOUD_FILE, STATS_FILE, Reconstruction
from ace0_core.reconstruct import require_reliable, run_reconstruction
from ace0_nerfstudio.dataset import COLMAP_MODEL_FOLDER, training_frames, write_colmap_export, write_nerfstudio_dataset

VIDEO_EXTENSIONS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v", ".mts")
"""File name endings `--data` reads as a video, compared case-insensitively."""

ENGINE_FOLDER = "ace0"
"""The reconstruction's own outputs (poses.txt, scene_model.pt, ...), inside the output folder."""

VIDEO_FRAMES_FOLDER = "video_frames"
"""Frames extracted from a video, inside the output folder."""

STAGE_NAMES = {"loop": "ACE0's loop", "polish": "the polish", "extension": "COLMAP's extension"}
"""How the summary names the stages of `Reconstruction.stage_posed`."""


@dataclass
class ProcessAce0:
    """Pose images with ACE0 (learning-based structure-from-motion) into a nerfstudio dataset.

    1. Extracts frames if --data is a video.
    2. Reconstructs the scene, poses, focal length and a point cloud, in OUTPUT_DIR/ace0: ACE0's
       loop (PyTorch), then COLMAP's parts through pycolmap: its bundle adjuster in the polish,
       and its SIFT features, matching and incremental registration for the images still left out.
    3. Writes transforms.json, images/ with downscaled copies (and masks/ with --masks) and the
       point cloud link in OUTPUT_DIR.
    """

    data: Path
    """Folder of images (not searched recursively), or a video file to extract frames from at --fps."""
    output_dir: Path
    """New or empty folder for the dataset; train on it with `ns-train nerfacto --data OUTPUT_DIR`."""
    engine: Annotated[ReconstructionConfig, tyro.conf.arg(name="")] = field(default_factory=ReconstructionConfig)
    start: Annotated[StartOptions, tyro.conf.arg(name="")] = field(default_factory=StartOptions)
    num_downscales: int = 3
    """Number of halved copies of the images (and masks): 3 writes images_2, images_4 and images_8."""
    keep_unreliable: bool = False
    """Also train on registered frames below the reliable confidence (left out by default)."""
    colmap_export: bool = False
    """Also write the result as a COLMAP sparse model in OUTPUT_DIR/colmap/sparse/0."""
    fps: float = 2.0
    """Frames per second extracted from a video --data."""

    def main(self) -> None:
        """Validate every input, reconstruct, then write the dataset and print a summary."""
        start = time.perf_counter()
        is_video, posed_names = self._check_inputs()
        output_dir = self.output_dir
        images: Path | list[Path] = (
            extract_video_frames(self.data, output_dir / VIDEO_FRAMES_FOLDER, self.fps) if is_video else self.data
        )
        image_names = {path.name for path in list_images(images)}
        if posed_names is not None and not posed_names & image_names:
            raise Ace0Error(
                f"--init-from {self.start.init_from} poses none of the {len(image_names)} images of --data: image file names must match"
            )
        if self.engine.skip_corrupt:
            images = list(load_image_collection(images, skip_corrupt=True).paths)

        engine_dir = output_dir / ENGINE_FOLDER
        reconstruction = run_reconstruction(
            images,
            engine_dir,
            self.engine,
            **dataclasses.asdict(self.start),
        )

        ply = engine_dir / POINT_CLOUD_FILE
        write_nerfstudio_dataset(
            reconstruction,
            output_dir,
            num_downscales=self.num_downscales,
            keep_unreliable=self.keep_unreliable,
            ply=ply if ply.is_file() else None,
            masks=self.engine.masks,
        )
        if self.colmap_export:
            write_colmap_export(reconstruction, output_dir, keep_unreliable=self.keep_unreliable)
        self._print_summary(reconstruction, time.perf_counter() - start)
        require_reliable(reconstruction, self.engine.allow_partial)

    def _check_inputs(self) -> tuple[bool, set[str] | None]:
        """Every check that needs no reconstruction, so that bad input fails at once.

        Returns whether --data is a video, and the image names --init-from poses (if given).
        """
        self.start.check()
        self.engine.check()
        if self.num_downscales < 0:
            raise Ace0Error(f"--num-downscales {self.num_downscales} is negative: pass 0 for no downscaled copies")
        if not self.fps > 0:
            raise Ace0Error(
                f"--fps {self.fps} is not positive: pass the number of frames to extract per second of video"
            )

        if not self.data.exists():
            raise Ace0Error(f"--data {self.data} does not exist: pass a folder of images or a video file")
        is_video = self.data.is_file()
        if is_video and self.data.suffix.lower() not in VIDEO_EXTENSIONS:
            raise Ace0Error(
                f"--data {self.data} is neither a folder of images nor a video ({', '.join(VIDEO_EXTENSIONS)})"
            )
        if not is_video:
            list_images(self.data)
        if self.engine.masks is not None:
            # The folder only: the engine checks each image's mask before it writes anything, and
            # a video's frames (frame_00001.jpg, ...) are not extracted yet.
            mask_files(self.engine.masks, [])
        posed_names = (
            None if self.start.init_from is None else {frame.name for frame in read_poses(self.start.init_from)}
        )

        out = self.output_dir
        if out.exists() and not out.is_dir():
            raise Ace0Error(f"--output-dir {out} is a file: pass a new or empty folder")
        if out.is_dir() and any(out.iterdir()) and not (self.start.resume or self.start.overwrite):
            raise Ace0Error(
                f"--output-dir {out} is not empty: pass a new or empty folder, --overwrite to write over it, or --resume to continue its run"
            )
        return is_video, posed_names

    def _print_summary(self, reconstruction: Reconstruction, seconds: float) -> None:
        """nerfstudio's closing rule: what was posed, what went wrong, and where everything is."""
        frames = training_frames(reconstruction, self.keep_unreliable)
        focals = sorted({round(frame.intrinsics.fx, 1) for frame in frames})
        focal = f"{focals[0]} px" if len(focals) == 1 else f"{focals[0]} to {focals[-1]} px"
        out = self.output_dir
        levels = range(1, self.num_downscales + 1)
        folders = ["images/", *(f"images_{2**level}" for level in levels)]
        if self.engine.masks is not None:
            folders += ["masks/", *(f"masks_{2**level}" for level in levels)]
        cpu_flag = "" if self.engine.device.startswith("cuda") else " --machine.device-type cpu"

        CONSOLE.rule("[bold green]:tada: ACE0 reconstruction done :tada:")
        CONSOLE.print(
            f"reliably posed {int(np.count_nonzero(reconstruction.reliable))} of {len(reconstruction)} images "
            f"({int(np.count_nonzero(reconstruction.registered))} registered); {len(frames)} in the dataset; "
            f"focal {focal}; {f'{seconds:.0f} s' if seconds < 120 else f'{seconds / 60:.1f} min'}"
        )
        if reconstruction.stage_posed:
            (first, count), *rest = reconstruction.stage_posed.items()
            CONSOLE.print(
                f"{STAGE_NAMES.get(first, first)} posed {count}"
                + "".join(f", {STAGE_NAMES.get(stage, stage)} {count}" for stage, count in rest)
            )
        for check in reconstruction.checks:
            CONSOLE.print(f"[yellow]warning:[/yellow] {escape(check)}")
        self._print_failures(reconstruction.failures)
        CONSOLE.print(f"dataset:      {out / 'transforms.json'}, {', '.join(folders)}")
        CONSOLE.print(f"ACE0 outputs: {out / ENGINE_FOLDER} (poses, scene model, point cloud, plot)")
        if self.colmap_export:
            CONSOLE.print(f"COLMAP model: {out / COLMAP_MODEL_FOLDER}")
        CONSOLE.print(f"train with:   ns-train nerfacto --data {out}{cpu_flag}")
        CONSOLE.rule()

    def _print_failures(self, failures: dict[str, str]) -> None:
        """Why images are not reliably posed: the engine's table (`diagnosis.failure_lines`)."""
        for line in failure_lines(failures, str(self.output_dir / ENGINE_FOLDER / STATS_FILE)):
            CONSOLE.print(escape(line))


def extract_video_frames(video: Path, folder: Path, fps: float) -> list[Path]:
    """Extract frames of `video` at `fps` into `folder` as frame_00001.jpg, ... -> their paths.

    Frames come out as displayed (ffmpeg applies the video's rotation). They are extracted
    into a fresh folder first, so that frames of an earlier extraction left in `folder`
    are never mistaken for this one's.
    """
    ffmpeg = shutil.which("ffmpeg")
    if ffmpeg is None:
        import imageio_ffmpeg  # a dependency that ships its own binary

        ffmpeg = imageio_ffmpeg.get_ffmpeg_exe()
    staging = folder.parent / f".{folder.name}.{os.getpid()}-{uuid.uuid4().hex[:8]}.tmp"
    staging.mkdir(parents=True)
    try:
        with CONSOLE.status(f"Extracting frames of {video} at {fps:g} fps"):
            command = [
                ffmpeg,
                "-nostdin",
                "-loglevel",
                "error",
                "-i",
                str(video),
                "-vf",
                f"fps={fps}",
                "-q:v",
                "2",
                str(staging / "frame_%05d.jpg"),
            ]
            result = subprocess.run(command, capture_output=True, text=True)
        if result.returncode != 0:
            reason = (result.stderr.strip().splitlines() or [f"exit status {result.returncode}"])[-1]
            raise Ace0Error(
                f"cannot extract frames from {video} ({reason}): pass a readable video or a folder of images"
            )
        extracted = sorted(staging.iterdir())
        if len(extracted) < 2:
            raise Ace0Error(
                f"{video} gave {len(extracted)} frame(s) at {fps:g} fps: pass a higher --fps or a longer video"
            )
        folder.mkdir(parents=True, exist_ok=True)
        frames = []
        for frame in extracted:
            os.replace(frame, folder / frame.name)
            frames.append(folder / frame.name)
        return frames
    finally:
        shutil.rmtree(staging, ignore_errors=True)


Commands = Union[
    nerfstudio_process_data.Commands,
    Annotated[ProcessAce0, tyro.conf.subcommand(name="ace0")],
]
"""nerfstudio's process-data subcommands plus `ace0`."""


@exit_on_user_error
def entrypoint() -> None:
    """`ns-process-data` and `ns-process-data-ace0`: nerfstudio's subcommands plus `ace0`."""
    tyro.extras.set_accent_color("bright_yellow")
    command = tyro.cli(Commands, registry=OPTION_GROUPS)
    if isinstance(command, ProcessAce0):
        command.main()
        return
    # nerfstudio's own entry point reports its converters' errors this way; keep it for them.
    try:
        command.main()
    except (RuntimeError, ValueError) as err:
        NERFSTUDIO_CONSOLE.log("[bold red]" + err.args[0])


if __name__ == "__main__":
    entrypoint()
