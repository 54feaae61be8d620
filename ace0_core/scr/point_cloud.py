"""The scene's point cloud: the head's scene coordinates of well-posed images that reproject under their pose."""

from __future__ import annotations

import numpy as np
import torch

from ace0_core.common.encoder import cell_centers
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import invert_pose
from ace0_core.scr.head import SceneCoordinateHead


def scene_point_cloud(
    head: SceneCoordinateHead,
    images: EncodedImages,
    indices,
    poses: np.ndarray,
    focal_scale: float,
    max_error_px: float = 10.0,
    max_points: int = 500_000,
    seed: int = 0,
    min_texture: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Predicted scene coordinates of images that reproject within `max_error_px` under their pose,
    leaving out cells flatter than `min_texture` (see `RegistrationConfig.min_cell_texture`) or outside the images' masks.

    Returns (points (P, 3), colours (P, 3) uint8), sub-sampled to at most `max_points`.
    """
    points, colors = [], []
    for index in indices:
        feats = images.features(int(index))
        with torch.no_grad():
            xyz = head.predict_map(feats).float().cpu().numpy().astype(np.float64)
        pixels = cell_centers(feats.shape[1], feats.shape[2], images.encoder.stride)
        k = images.intrinsics(int(index)).with_focal_scale(focal_scale)
        w2c = invert_pose(poses[int(index)])
        cam = xyz @ w2c[:3, :3].T + w2c[:3, 3]
        z = np.maximum(cam[:, 2], 1e-9)
        proj = np.stack([k.fx * cam[:, 0] / z + k.cx, k.fy * cam[:, 1] / z + k.cy], 1)
        good = (cam[:, 2] > 0) & (np.linalg.norm(proj - pixels, axis=1) < max_error_px)
        good &= (images.texture(int(index)) >= min_texture) & images.cell_mask(int(index))
        image, _ = images.image(int(index))
        px = pixels[good].astype(int)
        points.append(xyz[good])
        colors.append(image[px[:, 1], px[:, 0]])
    if not points:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.uint8)
    points, colors = np.concatenate(points), np.concatenate(colors)
    if len(points) > max_points:
        keep = np.random.default_rng(seed).choice(len(points), max_points, replace=False)
        points, colors = points[keep], colors[keep]
    return points, colors
