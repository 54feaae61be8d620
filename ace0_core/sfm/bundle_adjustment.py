"""Robust Levenberg-Marquardt on the bundle structure: cameras and a shared focal, points eliminated by their Schur complement."""

from __future__ import annotations

import numpy as np
from scipy.sparse import bsr_matrix, coo_matrix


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
