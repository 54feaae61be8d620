"""Triangulation shared by the focal sweep, the seed's depth prior and the polish: rays, points, projection."""

from __future__ import annotations

import numpy as np

from ace0_core.common.geometry import Intrinsics


def pixel_rays(image, uv, c2w, focal):
    """World ray directions (M, 3) of pixels uv in cameras c2w (M, 4, 4) with focal (M, 2) and principal (M, 2)."""
    f, c = focal
    d = np.concatenate([(uv - c) / f, np.ones((len(uv), 1))], axis=1)
    d = np.einsum("mij,mj->mi", c2w[image, :3, :3], d)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def triangulate_rays(track, rays, centres, num_tracks):
    """Least-squares point closest to each track's rays: sum_i (I - d d^T) X = sum_i (I - d d^T) C."""
    a = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
    lhs = np.zeros((num_tracks, 3, 3))
    rhs = np.zeros((num_tracks, 3))
    np.add.at(lhs, track, a)
    np.add.at(rhs, track, np.einsum("mij,mj->mi", a, centres))
    ok = np.linalg.det(lhs) > 1e-9
    points = np.full((num_tracks, 3), np.nan)
    points[ok] = np.linalg.solve(lhs[ok], rhs[ok][..., None])[..., 0]
    return points


def ray_spread(track, rays, num_tracks):
    """(num_tracks,) largest angle (deg) between a track's rays and their mean direction."""
    mean_ray = np.zeros((num_tracks, 3))
    np.add.at(mean_ray, track, rays)
    mean_ray /= np.maximum(np.linalg.norm(mean_ray, axis=1, keepdims=True), 1e-12)
    spread = np.zeros(num_tracks)
    np.maximum.at(spread, track, np.degrees(np.arccos(np.clip((rays * mean_ray[track]).sum(1), -1, 1))))
    return spread


def radial_distort(uv, focal, principal, k):
    """Pinhole pixels uv (M, 2) seen through one radial term k (COLMAP's SIMPLE_RADIAL): the normalized
    point x goes to x (1 + k |x|^2); focal and principal (M, 2) or (2,)."""
    x = (uv - principal) / focal
    return x * (1.0 + k * (x**2).sum(1, keepdims=True)) * focal + principal


def radial_undistort(uv, focal, principal, k, iterations: int = 20):
    """Inverse of `radial_distort` (fixed-point iterations; exact for k = 0)."""
    if k == 0.0:
        return np.array(uv, dtype=np.float64)
    d = (uv - principal) / focal
    x = d.copy()
    for _ in range(iterations):
        x = d / (1.0 + k * (x**2).sum(1, keepdims=True))
    return x * focal + principal


def project_points(points, w2c, focal, principal):
    """Pixels (M, 2) and depths (M,) of world points (M, 3) in cameras w2c (M, 4, 4) with focal and principal (M, 2)."""
    cam = np.einsum("mij,mj->mi", w2c[:, :3, :3], points) + w2c[:, :3, 3]
    z = cam[:, 2:]
    return cam[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z) * focal + principal, cam[:, 2]


def triangulate_pair(x1: np.ndarray, x2: np.ndarray, k1: Intrinsics, k2: Intrinsics, w2c2: np.ndarray) -> np.ndarray:
    """Linear triangulation of pixel pairs (M, 2) with camera 1 at the origin -> points (M, 3)."""
    p1 = k1.matrix @ np.eye(4)[:3]
    p2 = k2.matrix @ w2c2[:3]
    a = np.stack(
        [
            x1[:, 0:1] * p1[2] - p1[0],
            x1[:, 1:2] * p1[2] - p1[1],
            x2[:, 0:1] * p2[2] - p2[0],
            x2[:, 1:2] * p2[2] - p2[1],
        ],
        axis=1,
    )  # (M, 4, 4)
    _, _, vt = np.linalg.svd(a)
    h = vt[:, -1]
    return h[:, :3] / h[:, 3:4]
