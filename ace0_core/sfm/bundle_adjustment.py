"""Robust Levenberg-Marquardt on the bundle structure: cameras and a shared focal, points eliminated by their Schur complement."""

from __future__ import annotations

import numpy as np
from scipy.sparse import bsr_matrix, coo_matrix
from scipy.spatial.transform import Rotation


def skew(v):
    """Cross-product matrices (M, 3, 3) of vectors (M, 3)."""
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2], out[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    out[..., 1, 0], out[..., 2, 0], out[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return out


def soft_l1(res: np.ndarray, scale: float) -> tuple[float, np.ndarray]:
    """Robust cost sum 2 s^2 (sqrt(1 + r^2 / s^2) - 1) over residual components, and the IRLS weights."""
    z = 1.0 + (res / scale) ** 2
    return float((2 * scale**2 * (np.sqrt(z) - 1)).sum()), 1.0 / np.sqrt(z)


def levenberg_marquardt(blocks, x, cols, track, m, p, robust_px, max_evaluations):
    """Robust Levenberg-Marquardt on the bundle structure (x: 6m camera parameters, 3p point
    coordinates, the log focal), each step solved on the reduced camera system (Schur complement
    of the points' 3x3 blocks). Returns the final x and residuals (M, 2)."""
    size = 6 * m + 2  # cameras, the focal, a spare column for fixed cameras (dropped)
    red = np.r_[np.arange(6 * m), 6 * m + 3 * p]  # positions of the reduced parameters in x
    res, camera, d_focal, point = blocks(x)
    cost, weight = soft_l1(res, robust_px)
    lam, evaluations = 1e-3, 1
    while evaluations < max_evaluations:
        jr = np.concatenate([camera, d_focal[:, :, None]], axis=2)  # (M, 2, 7)
        u_blocks = np.einsum("mki,mk,mkj->mij", jr, weight, jr)
        u = np.bincount(
            (cols[:, :, None] * size + cols[:, None, :]).ravel(), u_blocks.ravel(), minlength=size * size
        ).reshape(size, size)
        v = np.zeros((p, 3, 3))
        np.add.at(v, track, np.einsum("mki,mk,mkj->mij", point, weight, point))
        w_blocks = np.einsum("mki,mk,mkj->mij", jr, weight, point)  # (M, 7, 3)
        b_red = -np.bincount(cols.ravel(), np.einsum("mki,mk,mk->mi", jr, weight, res).ravel(), minlength=size)
        b_pt = np.zeros((p, 3))
        np.add.at(b_pt, track, -np.einsum("mki,mk,mk->mi", point, weight, res))
        w_sparse = coo_matrix(
            (
                w_blocks.ravel(),
                (
                    np.repeat(cols, 3, axis=1).ravel(),
                    (3 * track[:, None, None] + np.arange(3)[None, None]).repeat(7, 1).ravel(),
                ),
            ),
            shape=(size, 3 * p),
        ).tocsr()
        while True:
            v_damped = v + lam * (v * np.eye(3)) + 1e-9 * np.eye(3)
            v_inv = np.linalg.inv(v_damped)
            v_inv_sparse = bsr_matrix((v_inv, np.arange(p), np.arange(p + 1)), shape=(3 * p, 3 * p))
            t = (w_sparse @ v_inv_sparse).tocsr()
            schur = u + lam * np.diag(np.diag(u)) - (t @ w_sparse.T).toarray()
            rhs = b_red - t @ b_pt.ravel()
            schur, rhs = schur[:-1, :-1], rhs[:-1]  # without the spare column
            schur[np.diag_indices_from(schur)] += 1e-9
            try:
                d_red = np.linalg.solve(schur, rhs)
            except np.linalg.LinAlgError:
                d_red = np.linalg.lstsq(schur, rhs, rcond=None)[0]
            d_red_full = np.r_[d_red, 0.0]
            back = b_pt.copy()
            np.add.at(back, track, -np.einsum("mij,mi->mj", w_blocks, d_red_full[cols]))
            d_pt = np.einsum("pij,pj->pi", v_inv, back)
            step = np.zeros_like(x)
            step[red] = d_red
            step[6 * m : 6 * m + 3 * p] = d_pt.ravel()
            x_new = x + step
            got = blocks(x_new)
            evaluations += 1
            new_cost, new_weight = soft_l1(got[0], robust_px)
            if new_cost < cost:
                break
            lam *= 10.0
            if lam > 1e8 or evaluations >= max_evaluations:
                return x, res
        converged = cost - new_cost < 1e-7 * cost
        x, cost, weight = x_new, new_cost, new_weight
        res, camera, d_focal, point = got
        lam = max(lam / 10.0, 1e-7)
        if converged:
            break
    return x, res


def own_bundle_adjust(
    w2c: np.ndarray,
    points: np.ndarray,
    track: np.ndarray,
    image: np.ndarray,
    uv: np.ndarray,
    focal: np.ndarray,
    principal: np.ndarray,
    free: np.ndarray,
    refine_focal: bool,
    robust_px: float,
    max_evaluations: int,
) -> tuple[np.ndarray, np.ndarray, float]:
    """Refine the `free` world-to-camera poses, all points and (optionally) one factor on every
    focal length by `levenberg_marquardt` on pinhole pixels: the counterpart of
    `colmap_ba.colmap_bundle_adjust`, dense in the cameras (a step costs the cube of the free images).

    w2c: (N, 4, 4); points: (P, 3); per observation (M,): track, image, pixel uv (M, 2), focal
    (M, 2) and principal point (M, 2). Returns the poses, the points and the focal factor.
    """
    n, m, p = len(w2c), len(free), len(points)
    slot = np.full(n, -1)
    slot[free] = np.arange(m)
    s = slot[image]
    moving = s >= 0
    # Parameters: per free image a rotation vector (a delta on its rotation) and its translation,
    # the points, and the log of the focal factor.
    x = np.concatenate([np.zeros(3 * m), w2c[free, :3, 3].ravel(), points.ravel(), [0.0]])

    def unpack(x):
        out = w2c.copy()
        out[free, :3, :3] = Rotation.from_rotvec(x[: 3 * m].reshape(m, 3)).as_matrix() @ w2c[free, :3, :3]
        out[free, :3, 3] = x[3 * m : 6 * m].reshape(m, 3)
        return out, x[6 * m : 6 * m + 3 * p].reshape(p, 3), (x[-1] if refine_focal else 0.0)

    def blocks(x):
        """Residuals (M, 2) and their Jacobian blocks per observation: camera (M, 2, 6; zero for a
        fixed camera), focal (M, 2) and point (M, 2, 3). d exp(phi) R0 X / d phi = -[R X]x J_l(phi)."""
        poses, pts, log_f = unpack(x)
        rot, trans = poses[image, :3, :3], poses[image, :3, 3]
        rotated = np.einsum("mij,mj->mi", rot, pts[track])
        cam = rotated + trans
        z = np.where(np.abs(cam[:, 2]) < 1e-12, 1e-12, cam[:, 2])
        f = focal * np.exp(log_f)
        normalized = cam[:, :2] / z[:, None]
        d_cam = np.zeros((len(track), 2, 3))  # d proj / d camera point
        d_cam[:, 0, 0] = f[:, 0] / z
        d_cam[:, 1, 1] = f[:, 1] / z
        d_cam[:, :, 2] = -f * normalized / z[:, None]
        phi = x[: 3 * m].reshape(m, 3)[s[moving]]
        theta = np.linalg.norm(phi, axis=1)[:, None, None]
        small = theta < 1e-8
        theta = np.where(small, 1.0, theta)
        hat = skew(phi)
        left = (
            np.eye(3)[None]
            + np.where(small, 0.5, (1 - np.cos(theta)) / theta**2) * hat
            + np.where(small, 1.0 / 6.0, (theta - np.sin(theta)) / theta**3) * hat @ hat
        )
        camera = np.zeros((len(track), 2, 6))
        camera[moving, :, :3] = d_cam[moving] @ (-skew(rotated[moving]) @ left)
        camera[moving, :, 3:] = d_cam[moving]
        d_focal = f * normalized if refine_focal else np.zeros((len(track), 2))
        return f * normalized + principal - uv, camera, d_focal, d_cam @ rot

    # Per observation its 7 columns in the reduced (camera + focal) system; a fixed camera's: a spare column.
    spare = 6 * m + 1
    cols = np.empty((len(image), 7), np.int64)
    for d in range(3):
        cols[:, d] = np.where(moving, 3 * s + d, spare)
        cols[:, 3 + d] = np.where(moving, 3 * m + 3 * s + d, spare)
    cols[:, 6] = 6 * m if refine_focal else spare
    x, _ = levenberg_marquardt(blocks, x, cols, track, m, p, robust_px, max_evaluations)
    poses, pts, log_f = unpack(x)
    return poses, pts, float(np.exp(log_f))
