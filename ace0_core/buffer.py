"""The training buffer: encoder features at random pixels of the mapping images, augmented.

Each pass over the mapping images warps every image with a random similarity (scale 2/3 to
3/2, in-plane rotation up to 15 degrees) and a brightness/contrast jitter, encodes it, and
keeps `samples_per_image` random cells. An entry stores its fp16 feature, the index of its
mapping image, and its pixel position mapped back through the inverse augmentation into the
un-augmented image: that is where the scene coordinate must project under the image's pose,
so storing the mapped pixel is the inverse transform applied once instead of every batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import torch

from ace0_core.console import progress_bar
from ace0_core.encoder import cell_centers
from ace0_core.features import EncodedImages


@dataclass(frozen=True)
class BufferConfig:
    """How the training buffer is filled."""

    samples_per_image: int = 1024
    """Features kept per image per pass."""
    max_passes: int = 10
    """At most this many augmented passes over the mapping images."""
    max_entries: int = 8_000_000
    """Cap on the buffer size (fewer passes for large mapping sets: adaptive sampling)."""
    scale_range: tuple[float, float] = (2 / 3, 3 / 2)
    """Random rescaling of the image (the network then sees other scales)."""
    max_rotation_deg: float = 15.0
    """Random in-plane rotation."""
    photometric: float = 0.1
    """Random brightness and contrast change, as a fraction."""


@dataclass
class TrainingBuffer:
    """Entries for mapping; all tensors have M rows on the CPU."""

    features: torch.Tensor
    """(M, C) fp16 encoder features."""
    pixels: torch.Tensor
    """(M, 2) float32 pixel (x, y) in the un-augmented network-resolution image."""
    image_index: torch.Tensor
    """(M,) int64 index into the mapping set."""
    depth: torch.Tensor | None = None
    """(M,) float32 depth prior along the pixel's ray (NaN where unknown), for the seed."""

    def __len__(self) -> int:
        return len(self.image_index)


def _augmentation(rng: np.random.Generator, width: int, height: int, config: BufferConfig):
    """Random similarity A (2x3, original -> augmented pixel, +0.5-centre convention) and output size."""
    scale = float(np.exp(rng.uniform(np.log(config.scale_range[0]), np.log(config.scale_range[1]))))
    angle = np.radians(rng.uniform(-config.max_rotation_deg, config.max_rotation_deg))
    out_w = max(8, int(round(width * scale)) // 8 * 8)
    out_h = max(8, int(round(height * scale)) // 8 * 8)
    c, s = np.cos(angle) * scale, np.sin(angle) * scale
    rot = np.array([[c, -s], [s, c]])
    shift = np.array([out_w / 2.0, out_h / 2.0]) - rot @ np.array([width / 2.0, height / 2.0])
    return np.concatenate([rot, shift[:, None]], axis=1), (out_w, out_h)


def _warp(image: np.ndarray, affine: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    # OpenCV puts pixel centres at integers: shift by half a pixel on both sides.
    to_cv = affine.copy()
    to_cv[:, 2] += affine[:, :2] @ np.array([0.5, 0.5]) - 0.5
    interp = cv2.INTER_AREA if np.linalg.det(affine[:, :2]) < 1 else cv2.INTER_LINEAR
    return cv2.warpAffine(image, to_cv, size, flags=interp, borderMode=cv2.BORDER_CONSTANT)


def _jitter(image: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    contrast = 1.0 + rng.uniform(-amount, amount)
    brightness = rng.uniform(-amount, amount) * 255.0
    out = (image.astype(np.float32) - 127.5) * contrast + 127.5 + brightness
    return np.clip(out, 0, 255).astype(np.uint8)


def build_training_buffer(
    images: EncodedImages,
    mapping_indices: Sequence[int],
    config: BufferConfig = BufferConfig(),
    rng: np.random.Generator | None = None,
    depth_maps: dict[int, np.ndarray] | None = None,
) -> TrainingBuffer:
    """Fill a buffer from the mapping images (indices into `images`).

    `depth_maps` optionally gives, for some mapping images, an (H, W) depth at the network
    resolution (NaN or <= 0 where unknown); entries of those images carry the depth prior.
    """
    rng = rng or np.random.default_rng(0)
    n = len(mapping_indices)
    passes = int(np.clip(config.max_entries // max(1, n * config.samples_per_image), 1, config.max_passes))
    per_image = min(config.samples_per_image, config.max_entries // max(1, n * passes))
    feats, pixels, owners, depths = [], [], [], []
    with progress_bar() as bar:
        task = bar.add_task("filling training buffer", total=passes * n, info=f"{passes} passes")
        for _ in range(passes):
            for slot, index in enumerate(mapping_indices):
                image, _ = images.image(index)
                height, width = image.shape[:2]
                affine, size = _augmentation(rng, width, height, config)
                augmented = _jitter(_warp(image, affine, size), rng, config.photometric)
                fmap = images.encode(augmented)  # (C, h, w)
                rows, cols = fmap.shape[1:]
                centres = cell_centers(rows, cols, images.encoder.stride)  # augmented pixels
                inverse = cv2.invertAffineTransform(affine)
                original = centres @ inverse[:, :2].T + inverse[:, 2]
                margin = images.encoder.stride / 2
                inside = np.flatnonzero(
                    (original[:, 0] >= margin) & (original[:, 0] <= width - margin)
                    & (original[:, 1] >= margin) & (original[:, 1] <= height - margin)
                )
                pick = rng.choice(inside, size=min(per_image, len(inside)), replace=False)
                feats.append(fmap.flatten(1).T[torch.from_numpy(pick)].to("cpu", torch.float16))
                pixels.append(original[pick].astype(np.float32))
                owners.append(np.full(len(pick), slot, dtype=np.int64))
                if depth_maps is not None:
                    depth = np.full(len(pick), np.nan, dtype=np.float32)
                    if index in depth_maps:
                        px = np.clip(original[pick].astype(int), 0, [width - 1, height - 1])
                        depth = depth_maps[index][px[:, 1], px[:, 0]].astype(np.float32)
                        depth[~(depth > 0)] = np.nan
                    depths.append(depth)
                bar.advance(task)
    return TrainingBuffer(
        features=torch.cat(feats),
        pixels=torch.from_numpy(np.concatenate(pixels)),
        image_index=torch.from_numpy(np.concatenate(owners)),
        depth=torch.from_numpy(np.concatenate(depths)) if depth_maps is not None else None,
    )
