"""The training buffer: encoder features at random pixels of the mapping images, augmented.

Each pass over the mapping images warps every image with a random similarity (scale 2/3 to
3/2, in-plane rotation up to 15 degrees) and a brightness/contrast jitter, encodes it, and
keeps `samples_per_image` random cells (of those inside the image's mask, where it has one). An entry stores its fp16 feature, the index of its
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

from ace0_core.common.console import progress_bar
from ace0_core.common.encoder import cell_centers
from ace0_core.common.features import EncodedImages
from ace0_core.scr.precision import Precision, autocast


@dataclass(frozen=True)
class BufferConfig:
    """How the training buffer is filled."""

    samples_per_image: int = 1024
    """Features kept per image per pass."""
    max_passes: int = 10
    """Augmented passes over each mapping image."""
    max_entries: int = 8_000_000
    """Cap on the buffer size (fewer entries per image for large mapping sets: adaptive sampling)."""
    scale_range: tuple[float, float] = (2 / 3, 3 / 2)
    """Random rescaling of the image (the network then sees other scales)."""
    max_rotation_deg: float = 15.0
    """Random in-plane rotation."""
    photometric: float = 0.1
    """Random brightness and contrast change, as a fraction."""
    precision: Precision = "fp32"
    """The encoder's precision in the augmented passes: bf16 autocast or fp32 (the loop sets it from
    --precision). The un-augmented features the head registers images from stay fp32."""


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


def _sample_image(
    images: EncodedImages, index: int, passes: int, per_image: int, rng: np.random.Generator, config: BufferConfig
) -> tuple[torch.Tensor, np.ndarray]:
    """`passes` augmented encodings of one image: (features (K, C) fp16, original pixels (K, 2))."""
    feats, pixels = [], []
    image, _ = images.image(index)
    height, width = image.shape[:2]
    margin = images.encoder.stride / 2
    mask = images.mask(index)  # (H, W) bool or None: masked-out pixels give no entries
    for _ in range(passes):
        affine, size = _augmentation(rng, width, height, config)
        augmented = _jitter(_warp(image, affine, size), rng, config.photometric)
        with autocast(images.device, config.precision):
            fmap = images.encode(augmented)  # (C, h, w) fp32
        centres = cell_centers(fmap.shape[1], fmap.shape[2], images.encoder.stride)  # augmented pixels
        inverse = cv2.invertAffineTransform(affine)
        original = centres @ inverse[:, :2].T + inverse[:, 2]
        inside = np.flatnonzero(
            (original[:, 0] >= margin)
            & (original[:, 0] <= width - margin)
            & (original[:, 1] >= margin)
            & (original[:, 1] <= height - margin)
        )
        if mask is not None:
            px = np.clip(original[inside].astype(int), 0, [width - 1, height - 1])
            inside = inside[mask[px[:, 1], px[:, 0]]]
        pick = rng.choice(inside, size=min(per_image, len(inside)), replace=False)
        feats.append(fmap.flatten(1).T[torch.from_numpy(pick)].to("cpu", torch.float16))
        pixels.append(original[pick].astype(np.float32))
    return torch.cat(feats), np.concatenate(pixels)


class TrainingBufferCache:
    """Buffer entries per image, sampled once and reused by every later mapping round.

    An entry does not depend on poses (feature, pixel, image), so re-sampling it each round
    would only cost encoder time. Each image's entries come from its own random stream
    (seed, image index): the buffer of a mapping set is the same whatever the order in
    which images joined, which makes resumed runs identical to uninterrupted ones.
    """

    def __init__(self, images: EncodedImages, config: BufferConfig = BufferConfig(), seed: int = 0) -> None:
        self.images = images
        self.config = config
        self.seed = seed
        self._entries: dict[int, tuple[torch.Tensor, np.ndarray]] = {}
        self._cut: set[int] = set()  # images whose stored entries were cut to a later, larger set's share

    def build(self, mapping_indices: Sequence[int], depth_maps: dict[int, np.ndarray] | None = None) -> TrainingBuffer:
        """The buffer of a mapping set (indices into the images; entries' image_index is the slot).

        `depth_maps` optionally gives, for some mapping images, an (H, W) depth at the network
        resolution (NaN or <= 0 where unknown); entries of those images carry the depth prior.
        """
        cfg = self.config
        n = len(mapping_indices)
        # Adaptive sampling: keep at most max_entries, the same share of every image.
        keep = max(1, cfg.max_entries // max(1, n))
        # An image cut shorter than this set's share is sampled again: its own random stream gives
        # the same entries, so the buffer does not depend on the sets built before.
        missing = [
            i for i in mapping_indices if i not in self._entries or (i in self._cut and len(self._entries[i][1]) < keep)
        ]
        with progress_bar() as bar:
            task = bar.add_task("filling training buffer", total=len(missing), info=f"{cfg.max_passes} passes")
            for index in missing:
                rng = np.random.default_rng([self.seed, index])
                self._entries[index] = _sample_image(
                    self.images, index, cfg.max_passes, cfg.samples_per_image, rng, cfg
                )
                self._cut.discard(index)
                bar.advance(task)
        feats, pixels, owners, depths = [], [], [], []
        for slot, index in enumerate(mapping_indices):
            f, p = self._entries[index]
            if len(p) > keep:  # store only this share: the sets grow, and memory stays near max_entries
                f, p = f[:keep].clone(), p[:keep].copy()
                self._entries[index] = f, p
                self._cut.add(index)
            feats.append(f)
            pixels.append(p)
            owners.append(np.full(len(p), slot, dtype=np.int64))
            if depth_maps is not None:
                depth = np.full(len(p), np.nan, dtype=np.float32)
                if index in depth_maps:
                    d = depth_maps[index]
                    px = np.clip(p.astype(int), 0, [d.shape[1] - 1, d.shape[0] - 1])
                    depth = d[px[:, 1], px[:, 0]].astype(np.float32)
                    depth[~(depth > 0)] = np.nan
                depths.append(depth)
        return TrainingBuffer(
            features=torch.cat(feats),
            pixels=torch.from_numpy(np.concatenate(pixels)),
            image_index=torch.from_numpy(np.concatenate(owners)),
            depth=torch.from_numpy(np.concatenate(depths)) if depth_maps is not None else None,
        )


def build_training_buffer(
    images: EncodedImages,
    mapping_indices: Sequence[int],
    config: BufferConfig = BufferConfig(),
    seed: int = 0,
    depth_maps: dict[int, np.ndarray] | None = None,
) -> TrainingBuffer:
    """Fill a buffer once from the mapping images (see `TrainingBufferCache.build`)."""
    return TrainingBufferCache(images, config, seed).build(mapping_indices, depth_maps)
