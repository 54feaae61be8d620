"""The input images: finding them, decoding them to 8-bit RGB, and their initial cameras.

A collection is scanned once up front (every file is decoded, so a corrupt image fails at
the start rather than hours into a run) and afterwards keeps only paths and sizes: pixels are
decoded again on demand by `ImageCollection.load`, so thousands of images cost no memory.
Sizes are the displayed sizes, after the EXIF orientation has been applied.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from PIL import Image, ImageOps

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import Intrinsics, default_focal

LOGGER = logging.getLogger(__name__)

MIN_IMAGES = 2
"""Fewest images a reconstruction takes."""
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
"""File name endings read as images, compared case-insensitively."""

# What PIL raises for broken files, depending on the format plugin and where the data ends.
_DECODE_ERRORS = (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error, Image.DecompressionBombError)


def is_image_file(path: Path) -> bool:
    """Whether `path` has one of `IMAGE_EXTENSIONS` (any case) and is not a hidden file."""
    # Hidden files include macOS "._name.jpg" resource forks, which are not images.
    return path.suffix.lower() in IMAGE_EXTENSIONS and not path.name.startswith(".")


def list_images(source: Path | str | Sequence[Path | str], min_images: int = MIN_IMAGES) -> list[Path]:
    """The image files of a folder (not recursive, sorted by file name) or an explicit list.

    An explicit list keeps its order. File names must be unique, since they are the images'
    keys everywhere (pose files, transforms.json).
    """
    if isinstance(source, (str, os.PathLike)):
        folder = Path(source)
        if not folder.exists():
            raise Ace0Error(f"image folder {folder} does not exist: pass --images/--data with a folder of images")
        if not folder.is_dir():
            raise Ace0Error(f"{folder} is not a folder: pass --images/--data with a folder of images")
        paths = sorted((p for p in folder.iterdir() if is_image_file(p) and p.is_file()), key=lambda p: p.name)
        if not paths:
            raise Ace0Error(f"no images in {folder}: it needs files ending in {', '.join(IMAGE_EXTENSIONS)} (any case)")
        where = str(folder)
    else:
        paths = [Path(p) for p in source]
        for path in paths:
            if not path.is_file():
                raise Ace0Error(f"image file {path} does not exist: check the list of images")
            if not is_image_file(path):
                raise Ace0Error(f"{path} is not an image: only files ending in {', '.join(IMAGE_EXTENSIONS)} are read")
        first_with_name: dict[str, Path] = {}
        for path in paths:
            if path.name in first_with_name:
                raise Ace0Error(
                    f"two images are named {path.name} ({first_with_name[path.name]}, {path}): rename one, names must be unique"
                )
            first_with_name[path.name] = path
        where = "the list of images"
    if len(paths) < min_images:
        raise Ace0Error(f"found {len(paths)} image(s) in {where}: at least {min_images} are needed, add more images")
    return paths


def read_image(path: Path | str) -> np.ndarray:
    """Decode an image as displayed (EXIF orientation applied) -> (H, W, 3) uint8 RGB.

    Grayscale and palette images become three equal channels, alpha is dropped, and 16-bit
    grey values are scaled by 255/65535. (PIL itself reduces 48-bit RGB to the high byte of
    each channel, which is within one grey level of the same scaling.)
    """
    path = Path(path)
    if not path.is_file():
        raise Ace0Error(f"image file {path} does not exist: check the image folder")
    try:
        with Image.open(path) as img:
            img.load()
            return _to_rgb8(ImageOps.exif_transpose(img))
    except _DECODE_ERRORS as err:
        reason = (str(err).splitlines() or [type(err).__name__])[0]
        raise Ace0Error(
            f"cannot decode image {path} ({reason}): replace or remove it, or pass --skip-corrupt to skip unreadable images"
        ) from err


def _to_rgb8(img: Image.Image) -> np.ndarray:
    """Any PIL mode -> (H, W, 3) uint8 RGB (PIL's own conversions clip 16-bit values at 255)."""
    if img.mode.startswith("I"):  # I;16, I;16B, I;16L and I (how PIL holds 16-bit grey)
        grey = np.clip(np.asarray(img, dtype=np.float64), 0, 65535) * (255.0 / 65535.0)
        grey8 = np.floor(grey + 0.5).astype(np.uint8)
        return np.repeat(grey8[..., None], 3, axis=2)
    if img.mode == "F":
        raise ValueError("32-bit float pixels are not supported, convert the image to 8 or 16 bits")
    if img.mode == "P":  # a palette may carry transparency, which PIL only converts via RGBA
        img = img.convert("RGBA")
    return np.array(img.convert("RGB"), dtype=np.uint8)  # a copy: PIL's buffer is read-only


@dataclass(frozen=True)
class ImageCollection:
    """The images of one reconstruction: paths and displayed sizes, no pixels."""

    paths: tuple[Path, ...]
    """Image files, in the collection's order."""
    sizes: tuple[tuple[int, int], ...]
    """(width, height) of each image at its original resolution, after EXIF orientation."""
    short_side: int = 480
    """Shorter side in pixels of the images `load` returns (the network's working resolution).

    The paper resizes to 480 px height, assuming landscape images; the shorter side gives the
    same for landscape and keeps portrait images (phone videos) from losing 2/3 of their cells."""
    focal: float | None = None
    """Initial focal length in pixels of the original images; None: 70% of each diagonal."""
    skipped: tuple[Path, ...] = ()
    """Files left out because they could not be decoded (with `skip_corrupt`)."""
    cameras: tuple[Intrinsics | None, ...] | None = None
    """Known intrinsics per image (e.g. from a pose file), overriding the centred default."""
    masks: tuple[Path, ...] | None = None
    """Each image's mask file (white = keep, black = ignore), checked by `read_mask`; None: no masks."""

    @property
    def names(self) -> list[str]:
        """File names, the images' keys in every pose file."""
        return [p.name for p in self.paths]

    def __len__(self) -> int:
        return len(self.paths)

    def intrinsics(self, i: int) -> Intrinsics:
        """Initial camera of image `i` at its original resolution: known, else centred."""
        width, height = self.sizes[i]
        if self.cameras is not None and self.cameras[i] is not None:
            return self.cameras[i].resized(width, height)
        focal = self.focal if self.focal is not None else default_focal(width, height)
        return Intrinsics.centered(focal, width, height)

    def resized_intrinsics(self, i: int) -> Intrinsics:
        """Initial camera of image `i` as `load` returns it (shorter side `short_side`)."""
        width, height = self.sizes[i]
        scale = self.short_side / min(width, height)
        new_width, new_height = (max(1, int(v * scale + 0.5)) for v in (width, height))
        return self.intrinsics(i).resized(new_width, new_height)

    def subset(self, indices: Sequence[int]) -> "ImageCollection":
        """The images `indices` of this collection (already scanned: nothing is decoded again)."""
        pick = lambda values: None if values is None else tuple(values[i] for i in indices)
        return dataclasses.replace(
            self, paths=pick(self.paths), sizes=pick(self.sizes), cameras=pick(self.cameras), masks=pick(self.masks)
        )

    def load_mask(self, i: int) -> np.ndarray | None:
        """Image `i`'s mask at the size `load` returns, (H, W) bool (True = keep), or None without masks."""
        if self.masks is None:
            return None
        mask = read_mask(self.masks[i], self.sizes[i]).astype(np.float32)
        k = self.resized_intrinsics(i)
        if (k.width, k.height) != self.sizes[i]:
            interpolation = cv2.INTER_AREA if k.height < self.sizes[i][1] else cv2.INTER_LINEAR
            mask = cv2.resize(mask, (k.width, k.height), interpolation=interpolation)
        return mask >= 0.5

    def load(self, i: int) -> tuple[np.ndarray, Intrinsics]:
        """Image `i` resized so its shorter side is `short_side`, keeping its aspect ratio.

        Returns the image (H, W, 3) uint8 RGB and its intrinsics at that size.
        """
        image = read_image(self.paths[i])
        height, width = image.shape[:2]
        if (width, height) != self.sizes[i]:
            raise Ace0Error(f"image {self.paths[i]} changed size since it was scanned: restart the run")
        intrinsics = self.resized_intrinsics(i)
        if intrinsics.height != height:
            # INTER_AREA averages the pixels a shrunk pixel covers (no aliasing); it is
            # nearest-neighbour-like when enlarging, where bilinear is better.
            interpolation = cv2.INTER_AREA if intrinsics.height < height else cv2.INTER_LINEAR
            image = cv2.resize(image, (intrinsics.width, intrinsics.height), interpolation=interpolation)
        return image, intrinsics


_EXIF_IFD, _FOCAL_LENGTH, _FOCAL_LENGTH_35MM = 0x8769, 0x920A, 0xA405


def exif_focal(path: Path | str) -> float | None:
    """The focal length in pixels that the image's EXIF says, by COLMAP's rules (pycolmap: the 35 mm
    equivalent, else the focal length in mm with the sensor width from COLMAP's camera database or
    the focal plane resolution), or None where it says none."""
    try:
        with Image.open(path) as img:
            tags = img.getexif().get_ifd(_EXIF_IFD)
    except _DECODE_ERRORS:
        return None
    if not (tags.get(_FOCAL_LENGTH) or tags.get(_FOCAL_LENGTH_35MM)):
        return None  # decoding the image for pycolmap is the slow part: only where a tag is present
    import pycolmap

    bitmap = pycolmap.Bitmap.read(str(path), False)
    focal = bitmap.exif_focal_length() if bitmap is not None else None
    return float(focal) if focal is not None and np.isfinite(focal) and focal > 0 else None


MASK_HINT = "masks are one-channel PNGs of their image's size, <image stem>.png, white = keep, black = ignore"


def mask_files(folder: Path | str, images: Sequence[Path]) -> tuple[Path, ...]:
    """Each image's mask in `folder`: `<image stem>.png`, or COLMAP's `<image name>.png`."""
    folder = Path(folder)
    if not folder.is_dir():
        raise Ace0Error(f"mask folder {folder} does not exist: pass --masks with a folder of masks ({MASK_HINT})")
    found = []
    for image in images:
        candidates = (folder / f"{image.stem}.png", folder / f"{image.name}.png")
        match = next((c for c in candidates if c.is_file()), None)
        if match is None:
            raise Ace0Error(f"no mask for image {image.name}: add {candidates[0]} ({MASK_HINT}), or leave out --masks")
        found.append(match)
    return tuple(found)


def read_mask(path: Path, size: tuple[int, int]) -> np.ndarray:
    """The mask of an image of `size` (width, height) -> (H, W) bool, True where white (keep)."""
    try:
        with Image.open(path) as img:
            img.load()
            img = ImageOps.exif_transpose(img)
    except _DECODE_ERRORS as err:
        reason = (str(err).splitlines() or [type(err).__name__])[0]
        raise Ace0Error(f"cannot decode mask {path} ({reason}): replace it ({MASK_HINT})") from err
    if len(img.getbands()) != 1:
        raise Ace0Error(f"mask {path} has {len(img.getbands())} channels ({img.mode}): {MASK_HINT}")
    if img.size != tuple(size):
        raise Ace0Error(f"mask {path} is {img.size[0]}x{img.size[1]} but its image is {size[0]}x{size[1]}: {MASK_HINT}")
    if img.mode == "P":  # palette indices: their grey levels say what is white
        img = img.convert("L")
    values = np.asarray(img)
    white = 1 if img.mode == "1" else (65535 if img.mode.startswith("I") else 255)
    return values >= white / 2


def with_cameras(collection: ImageCollection, cameras: dict[str, Intrinsics]) -> ImageCollection:
    """The collection with known intrinsics for the images named in `cameras` (any resolution)."""
    return dataclasses.replace(collection, cameras=tuple(cameras.get(n) for n in collection.names))


def _displayed_size(path: Path) -> tuple[int, int] | Ace0Error:
    """(width, height) of a fully decoded image, or the error that decoding it raised."""
    try:
        height, width = read_image(path).shape[:2]
    except Ace0Error as err:
        return err
    return width, height


def load_image_collection(
    source: Path | str | Sequence[Path | str],
    short_side: int = 480,
    focal: float | None = None,
    skip_corrupt: bool = False,
    min_images: int = MIN_IMAGES,
    masks: Path | str | None = None,
) -> ImageCollection:
    """Find and validate the images of `source` (a folder or a list of files).

    Every image is decoded once to check it. An undecodable one stops with an `Ace0Error`,
    or with `skip_corrupt` is left out with a logged warning. `focal` is in pixels of the
    original images and is used for every image; by default each image gets 70% of its own
    diagonal, so images of different sizes get different focal lengths. `masks`: a folder with
    one mask per image (`mask_files`), each checked here (`read_mask`).
    """
    if short_side < 1:
        raise Ace0Error(f"the image size {short_side} is not positive: pass a size of at least 1 pixel")
    if focal is not None and not focal > 0:
        raise Ace0Error(
            f"the focal length {focal} is not positive: pass a focal length in pixels, or none for the default"
        )
    paths = list_images(source, min_images=min_images)
    # PIL releases the GIL while decoding, so threads scan in parallel.
    with ThreadPoolExecutor(max_workers=min(8, os.cpu_count() or 1)) as pool:
        results = list(pool.map(_displayed_size, paths))

    kept_paths, sizes, skipped = [], [], []
    for path, result in zip(paths, results):
        if isinstance(result, Ace0Error):
            if not skip_corrupt:
                raise result
            LOGGER.warning("skipping unreadable image %s (%s)", path, result.__cause__ or result)
            skipped.append(path)
        else:
            kept_paths.append(path)
            sizes.append(result)
    if skipped and len(kept_paths) < min_images:
        raise Ace0Error(
            f"only {len(kept_paths)} readable image(s) left after skipping {len(skipped)} unreadable: at least {min_images} are needed"
        )
    mask_paths = None
    if masks is not None:
        mask_paths = mask_files(masks, kept_paths)
        for path, size in zip(mask_paths, sizes):
            read_mask(path, size)
    return ImageCollection(tuple(kept_paths), tuple(sizes), int(short_side), focal, tuple(skipped), masks=mask_paths)
