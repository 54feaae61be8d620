"""Relocalization: register images against the scene model with RANSAC + PnP.

Every cell centre of an image's 1/8 feature map gets the head's predicted scene coordinate;
poselib's LO-RANSAC (minimal P3P hypotheses, non-linear refinement on the growing inlier
set) solves the camera pose from these 2D-3D correspondences. Confidence = inlier count.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import poselib
import torch

from ace0_core.common.console import progress_bar
from ace0_core.common.encoder import cell_centers
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics, invert_pose, make_pose, project
from ace0_core.scr.head import SceneCoordinateHead
from ace0_core.scr.precision import Precision, autocast

# The paper's inlier thresholds are counts for 640x480 images at 1/8: 80 x 60 = 4800 cells.
REFERENCE_CELLS = 4800
REFERENCE_SHORT_SIDE = 480


@dataclass(frozen=True)
class RegistrationConfig:
    """RANSAC-PnP settings and the confidence thresholds."""

    inlier_threshold_px: float = 10.0
    """Reprojection error below which a correspondence is an inlier, for a 480 px short side."""
    min_hypotheses: int = 32
    """Minimal-sample hypotheses RANSAC draws at least."""
    max_hypotheses: int = 1000
    """Cap on hypotheses (RANSAC stops earlier once it is confident)."""
    ransac_max_points: int = 2500
    """RANSAC draws and scores its hypotheses on at most this many evenly spaced correspondences;
    the winner is then refined on, and its inliers counted over, all of them, so the confidence
    keeps its meaning."""
    register_inliers: float = 500
    """An image with more inliers is registered (joins mapping), for 4800 cells."""
    reliable_inliers: float = 1000
    """An image with more inliers has a reliable pose (used for NeRF training), for 4800 cells."""
    min_cell_texture: float = 0.5
    """Cells whose mean intensity gradient is below this (grey levels per pixel) stay out of RANSAC:
    a flat background (a uniform backdrop, a clear sky) says nothing about the pose, yet the head
    gives it coordinates that can out-vote the object's."""
    scale_thresholds_with_resolution: bool = True
    """Scale both inlier-count thresholds by sqrt(image cells / 4800), i.e. with the image side, and
    the pixel threshold with the short side / 480: the paper's numbers hold at 640x480, and a small
    image must explain a larger share of its cells (a linear scaling let wrong poses register)."""

    precision: Precision = "fp32"
    """The head's precision when predicting: bf16 autocast or fp32 (the loop sets it from --precision)."""

    def pixel_threshold(self, width: int, height: int) -> float:
        """The inlier threshold in pixels for a `width` x `height` image."""
        factor = min(width, height) / REFERENCE_SHORT_SIDE if self.scale_thresholds_with_resolution else 1.0
        return self.inlier_threshold_px * factor

    def thresholds(self, num_cells: int) -> tuple[float, float]:
        """(register, reliable) inlier thresholds for an image with `num_cells` feature cells."""
        factor = (num_cells / REFERENCE_CELLS) ** 0.5 if self.scale_thresholds_with_resolution else 1.0
        return self.register_inliers * factor, self.reliable_inliers * factor


@dataclass
class RegistrationResult:
    """Poses of the queried images, in query order."""

    indices: np.ndarray
    """(Q,) image indices."""
    poses: np.ndarray
    """(Q, 4, 4) camera-to-world; identity where RANSAC found nothing."""
    inliers: np.ndarray
    """(Q,) inlier counts (the confidence)."""
    num_cells: np.ndarray
    """(Q,) feature cells per image inside its mask (the thresholds scale with it)."""
    registered: np.ndarray
    """(Q,) bool: inliers above the registration threshold."""
    reliable: np.ndarray
    """(Q,) bool: inliers above the reliable threshold."""
    seconds_per_image: float
    """Head inference + RANSAC time per image, encoding excluded."""


def solve_pose(
    pixels: np.ndarray, points: np.ndarray, intrinsics: Intrinsics, config: RegistrationConfig = RegistrationConfig()
) -> tuple[np.ndarray, int]:
    """RANSAC-PnP on (M, 2) pixels and (M, 3) world points -> (camera-to-world (4, 4), inliers)."""
    finite = np.isfinite(points).all(axis=1)
    if finite.sum() < 4:
        return np.eye(4), 0
    pixels = pixels[finite].astype(np.float64)
    points = points[finite].astype(np.float64)
    threshold = config.pixel_threshold(intrinsics.width, intrinsics.height)
    camera = intrinsics.poselib_camera
    ransac = {
        "max_reproj_error": threshold,
        "min_iterations": config.min_hypotheses,
        "max_iterations": config.max_hypotheses,
    }
    stride = max(1, -(-len(points) // max(4, config.ransac_max_points)))
    try:
        pose, info = poselib.estimate_absolute_pose(pixels[::stride], points[::stride], camera, ransac, {})
        inliers = int(info.get("num_inliers", 0))
        if stride > 1 and inliers >= 4:
            mask = _inlier_mask(pose, pixels, points, intrinsics, threshold)
            if mask.sum() >= 4:
                pose, _ = poselib.refine_absolute_pose(
                    pixels[mask], points[mask], pose, camera, {"loss_type": "TRUNCATED", "loss_scale": threshold}
                )
            inliers = int(_inlier_mask(pose, pixels, points, intrinsics, threshold).sum())
    except RuntimeError:
        return np.eye(4), 0
    if inliers < 4:
        return np.eye(4), 0
    return _camera_to_world(pose), inliers


def _camera_to_world(pose) -> np.ndarray:
    """poselib's world-to-camera pose as an engine camera-to-world (4, 4)."""
    return invert_pose(make_pose(np.asarray(pose.R), np.asarray(pose.t)))


def _inlier_mask(pose, pixels: np.ndarray, points: np.ndarray, intrinsics: Intrinsics, threshold: float) -> np.ndarray:
    """Correspondences in front of poselib's world-to-camera `pose` that reproject within `threshold` px."""
    projected, depth = project(points, _camera_to_world(pose), intrinsics)
    return (depth > 0) & (np.linalg.norm(projected - pixels, axis=1) < threshold)


def register_images(
    head: SceneCoordinateHead,
    images: EncodedImages,
    indices: Sequence[int],
    focal_scale: float = 1.0,
    config: RegistrationConfig = RegistrationConfig(),
    description: str = "registering",
) -> RegistrationResult:
    """Estimate the pose of every image in `indices` against `head`.

    The intrinsics are each image's initial ones with the focal multiplied by `focal_scale`
    (the refined calibration).
    """
    indices = np.asarray(list(indices), dtype=np.int64)
    poses = np.tile(np.eye(4), (len(indices), 1, 1))
    inliers = np.zeros(len(indices), dtype=np.int64)
    cells = np.zeros(len(indices), dtype=np.int64)
    param = next(head.parameters())
    spent = 0.0
    with progress_bar() as bar:
        task = bar.add_task(description, total=len(indices), info="")
        for q, index in enumerate(indices):
            feats = images.features(int(index))  # (C, h, w)
            start = time.perf_counter()
            with torch.no_grad(), autocast(param.device, config.precision):
                points = head.predict_map(feats).float().cpu().numpy()  # (h*w, 3)
            pixels = cell_centers(feats.shape[1], feats.shape[2], images.encoder.stride)
            k = images.intrinsics(int(index)).with_focal_scale(focal_scale)
            inside = images.cell_mask(int(index))  # the thresholds scale with the cells the mask keeps
            used = inside & (images.texture(int(index)) >= config.min_cell_texture)
            poses[q], inliers[q] = solve_pose(pixels[used], points[used], k, config)
            cells[q] = int(inside.sum())
            spent += time.perf_counter() - start
            bar.advance(task)
            bar.update(task, info=f"{inliers[q]} inliers")
    thresholds = np.array([config.thresholds(int(c)) for c in cells]).reshape(-1, 2)
    return RegistrationResult(
        indices=indices,
        poses=poses,
        inliers=inliers,
        num_cells=cells,
        registered=inliers > thresholds[:, 0],
        reliable=inliers > thresholds[:, 1],
        seconds_per_image=spent / max(1, len(indices)),
    )
