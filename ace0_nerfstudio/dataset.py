"""A reconstruction as a nerfstudio dataset (and as a COLMAP model), the way nerfstudio's own
converters lay one out:

    OUT/transforms.json          OpenGL camera-to-world, shared intrinsics, per-frame confidence
    OUT/images/<original name>   the images, as the reconstruction saw them
    OUT/images_2/, images_4/...  each halved again, floor(size / factor) as nerfstudio expects
    OUT/masks/<image stem>.png   with masks: each frame's `mask_path`, 8-bit 0 (ignore) or 255 (keep)
    OUT/masks_2/, masks_4/...    the masks at the size of images_2/, images_4/...
    OUT/colmap/sparse/0/         optional, cameras/images/points3D for COLMAP, hloc and gsplat

Only the frames meant for training are written: the reliable ones, or with `keep_unreliable`
every registered one. A frame that never registered has no pose and is always left out.
"""

from __future__ import annotations

import os
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from io import BytesIO
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from ace0_core.common.console import progress_bar
from ace0_core.common.errors import Ace0Error
from ace0_core.io.files import atomic_write_bytes
from ace0_core.io.images import mask_files, read_image, read_mask
from ace0_core.io.poses import PosedFrame, write_colmap_model, write_transforms
from ace0_core.io.result import TRANSFORMS_FILE, Reconstruction

IMAGES_FOLDER = "images"
MASKS_FOLDER = "masks"
"""nerfstudio's dataparser finds a mask's downscaled copies in masks_2/, masks_4/... beside it."""
COLMAP_MODEL_FOLDER = Path("colmap") / "sparse" / "0"
"""Where nerfstudio's ColmapDataParser looks by default, relative to the dataset."""

# nerfstudio reads pixels with a plain PIL open: no EXIF rotation, and palette, CMYK, 16-bit
# or alpha images would not be the RGB the reconstruction saw. Only these modes, unrotated,
# are copied byte for byte; every other image is written again as 8-bit RGB.
_COPYABLE_MODES = ("RGB", "L")
_EXIF_ORIENTATION = 0x0112
_JPEG_QUALITY = 95


def training_frames(reconstruction: Reconstruction, keep_unreliable: bool = False) -> list[PosedFrame]:
    """The frames a NeRF should train on, with `file_path` "images/<original name>"."""
    keep = reconstruction.registered if keep_unreliable else reconstruction.reliable
    indices = np.flatnonzero(np.asarray(keep, dtype=bool))
    if len(indices) == 0:
        registered = int(np.count_nonzero(reconstruction.registered))
        hint = (
            "pass --keep-unreliable to use them anyway" if registered else "check the images overlap, or pass --focal"
        )
        raise Ace0Error(
            f"no frame of {len(reconstruction)} is {'registered' if keep_unreliable else 'reliable'} ({registered} registered): {hint}"
        )
    return [
        PosedFrame(
            name=reconstruction.names[i],
            file_path=f"{IMAGES_FOLDER}/{reconstruction.names[i]}",
            c2w=reconstruction.poses[i],
            intrinsics=reconstruction.intrinsics[i],
            radial=reconstruction.radial,
            confidence=float(reconstruction.confidence[i]),
        )
        for i in indices
    ]


def write_nerfstudio_dataset(
    reconstruction: Reconstruction,
    output_dir: Path,
    *,
    num_downscales: int = 3,
    keep_unreliable: bool = False,
    ply: Path | None = None,
    masks: Path | None = None,
) -> Path:
    """Write the nerfstudio dataset of `reconstruction` into `output_dir` -> its transforms.json.

    Images keep their original file names. `ply` is the point cloud for `ply_file_path`:
    referenced where it lies if that is inside `output_dir`, else copied there as
    `point_cloud.ply`; without it the dataset has no point cloud. `masks` is the folder of the
    reconstruction's masks (`io.images.mask_files`); each frame then gets a `mask_path`. Files of
    the same names are replaced; nothing else in `output_dir` is touched, so callers check that
    it may be written.
    """
    output_dir = Path(output_dir)
    frames = training_frames(reconstruction, keep_unreliable)
    smallest = min(min(frame.intrinsics.width, frame.intrinsics.height) for frame in frames)
    if smallest < 2**num_downscales:
        raise Ace0Error(
            f"images of {smallest} pixels cannot be halved {num_downscales} times: pass a smaller --num-downscales"
        )

    sources = {name: Path(path) for name, path in zip(reconstruction.names, reconstruction.paths)}
    images = [sources[frame.name] for frame in frames]
    mask_sources: list[Path | None] = [None] * len(frames)
    if masks is not None:
        mask_sources = list(mask_files(masks, images))
        for frame, name in zip(frames, _mask_names([frame.name for frame in frames])):
            frame.extra["mask_path"] = f"{MASKS_FOLDER}/{name}"
    with progress_bar() as progress, ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        task = progress.add_task("Writing images", total=len(frames), info="")
        jobs = [
            pool.submit(_write_frame, image, mask, frame, output_dir, num_downscales)
            for image, mask, frame in zip(images, mask_sources, frames)
        ]
        for job in jobs:
            job.result()
            progress.advance(task)

    # Our world frame is the saved one: without this, nerfstudio assumes COLMAP's axis swap
    # whenever colmap/sparse/0 exists next to transforms.json.
    top_level: dict = {"applied_transform": np.eye(4)[:3].tolist()}
    if ply is not None:
        top_level["ply_file_path"] = _place_point_cloud(Path(ply), output_dir)
    transforms = output_dir / TRANSFORMS_FILE
    write_transforms(transforms, frames, extra_top_level=top_level)
    return transforms


def write_colmap_export(reconstruction: Reconstruction, output_dir: Path, *, keep_unreliable: bool = False) -> Path:
    """The same frames as `write_nerfstudio_dataset`, as a binary COLMAP model -> its folder.

    The model goes to `output_dir/colmap/sparse/0`, image names are the original file names
    (the images are `output_dir/images`), and points3D is the reconstruction's point cloud.
    """
    folder = Path(output_dir) / COLMAP_MODEL_FOLDER
    points = reconstruction.points if len(reconstruction.points) else None
    colors = reconstruction.colors if len(reconstruction.colors) else None
    write_colmap_model(folder, training_frames(reconstruction, keep_unreliable), points, colors)
    return folder


def _write_frame(source: Path, mask: Path | None, frame: PosedFrame, output_dir: Path, num_downscales: int) -> None:
    """images/<name> and its downscales of one frame, and with `mask` its mask_path and the
    mask's downscales, each written atomically."""
    pixels = read_image(source)  # (H, W, 3) uint8, as displayed
    height, width = pixels.shape[:2]
    intrinsics = frame.intrinsics
    if (width, height) != (intrinsics.width, intrinsics.height):
        raise Ace0Error(
            f"image {source} is {width}x{height} but was reconstructed at {intrinsics.width}x{intrinsics.height}: it changed since, run the reconstruction again"
        )
    target = output_dir / IMAGES_FOLDER / source.name
    if _copyable(source):
        if not (target.exists() and os.path.samefile(source, target)):
            atomic_write_bytes(target, source.read_bytes())
    else:
        atomic_write_bytes(target, _encode(pixels, source.suffix))
    for level in range(1, num_downscales + 1):
        small = _downscaled(pixels, 2**level)
        atomic_write_bytes(output_dir / f"{IMAGES_FOLDER}_{2**level}" / source.name, _encode(small, source.suffix))
    if mask is None:
        return
    keep = read_mask(mask, (width, height)).astype(np.float32)  # (H, W), 1 = keep
    atomic_write_bytes(output_dir / frame.extra["mask_path"], _encode_mask(keep))
    name = Path(frame.extra["mask_path"]).name
    for level in range(1, num_downscales + 1):
        # A pixel is kept where most of what it covers is: the mask stays 0/255, as nerfstudio reads it.
        small = _downscaled(keep, 2**level)
        atomic_write_bytes(output_dir / f"{MASKS_FOLDER}_{2**level}" / name, _encode_mask(small))


def _downscaled(pixels: np.ndarray, factor: int) -> np.ndarray:
    """(H, W, ...) -> (H // factor, W // factor, ...), the size nerfstudio scales its cameras to;
    INTER_AREA averages without aliasing."""
    height, width = pixels.shape[:2]
    return cv2.resize(pixels, (width // factor, height // factor), interpolation=cv2.INTER_AREA)


def _mask_names(names: list[str]) -> list[str]:
    """The file name in masks/ of each image `names`: <stem>.png, or <name>.png where stems clash."""
    stems = [Path(name).stem for name in names]
    count = Counter(stems)
    return [f"{stem}.png" if count[stem] == 1 else f"{name}.png" for stem, name in zip(stems, names)]


def _copyable(path: Path) -> bool:
    """Whether nerfstudio reads the file's bytes as the same RGB image that `read_image` gives."""
    with Image.open(path) as image:
        return image.mode in _COPYABLE_MODES and image.getexif().get(_EXIF_ORIENTATION, 1) == 1


def _encode(pixels: np.ndarray, suffix: str) -> bytes:
    """(H, W, 3) uint8 RGB or (H, W) grey -> the bytes of an image file in the format its suffix names."""
    image_format = Image.registered_extensions()[suffix.lower()]
    buffer = BytesIO()
    options = {"quality": _JPEG_QUALITY} if image_format == "JPEG" else {}
    Image.fromarray(pixels).save(buffer, format=image_format, **options)
    return buffer.getvalue()


def _encode_mask(keep: np.ndarray) -> bytes:
    """(H, W) float, 1 = keep -> a one-channel 8-bit PNG, 255 where at least half kept, else 0."""
    return _encode(np.where(keep >= 0.5, 255, 0).astype(np.uint8), ".png")


def _place_point_cloud(ply: Path, output_dir: Path) -> str:
    """`ply_file_path` for `ply`: its path inside `output_dir`, copying it there if outside."""
    if not ply.is_file():
        raise Ace0Error(f"point cloud {ply} does not exist: pass the reconstruction's point_cloud.ply, or none")
    try:
        return ply.resolve().relative_to(output_dir.resolve()).as_posix()
    except ValueError:
        atomic_write_bytes(output_dir / "point_cloud.ply", ply.read_bytes())
        return "point_cloud.ply"
