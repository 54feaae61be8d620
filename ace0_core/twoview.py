"""Two-view check of new registrations (an addition, not in the paper).

An image the map has not been trained on is registered from the head's predictions for its
pixels: where it sees the scene from a new side, those are extrapolations, and RANSAC-PnP can
place it near the mapped views with many inliers; mapping then bakes that in (on an orbit, the
arc comes out compressed towards the seed). The relative rotation of a calibrated two-view pose
(keypoint matches, poselib RANSAC) to the most similar mapped image extrapolates nothing, so it
stays accurate for such views.

So each new registration is compared with that two-view rotation. Where they disagree by more
than `max_rotation_deg` and the pair has `min_inliers` verified matches, the two-view rotation
replaces ACE0's, and the camera centre is solved for that rotation from the verified matches
whose 3D positions the head predicts in the mapped image (a view it was trained on).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics, invert_pose, make_pose, project, rotation_angle_deg
from ace0_core.scr.head import SceneCoordinateHead
from ace0_core.sfm.matching import KeypointMatcher, descriptor_similarity, relative_pose


@dataclass(frozen=True)
class TwoViewCheckConfig:
    """When a new registration's rotation is replaced by the two-view one."""

    min_inliers: int = 200
    """The pair needs this many verified keypoint matches (of 2048 keypoints) to overrule ACE0."""
    max_rotation_deg: float = 3.0
    """A larger disagreement between ACE0's and the two-view relative rotation is corrected (a margin
    over the two-view rotation's own error)."""
    epipolar_px: float = 2.0
    """Epipolar threshold of the two-view RANSAC (network pixels)."""
    reprojection_px: float = 10.0
    """Matches farther than this from the corrected pose do not count towards its centre."""


@dataclass
class TwoViewCheck:
    """The checks of one registration pass: what was corrected and by how much."""

    poses: np.ndarray
    """(Q, 4, 4) camera-to-world of the checked images, corrected or as given."""
    corrected: np.ndarray
    """(Q,) bool."""
    disagreement_deg: np.ndarray
    """(Q,) rotation between ACE0's and the two-view relative pose; NaN where not checked."""

    def describe(self) -> str:
        checked = np.isfinite(self.disagreement_deg)
        if not self.corrected.any():
            return f"two-view check: {int(checked.sum())} new registrations agree with their most similar mapped image"
        return (
            f"two-view check: {int(self.corrected.sum())} of {int(checked.sum())} new registrations turned to "
            f"their most similar mapped image's two-view rotation (they were "
            f"{np.median(self.disagreement_deg[self.corrected]):.1f} deg off, median)"
        )


def _coordinate_grid(head: SceneCoordinateHead, images: EncodedImages, index: int) -> np.ndarray:
    """(h, w, 3) scene coordinates the head predicts for the cells of an image."""
    feats = images.features(index)  # (C, h, w)
    with torch.no_grad():
        return head.predict_map(feats).float().cpu().numpy().reshape(feats.shape[1], feats.shape[2], 3)


def _bilinear(grid: np.ndarray, uv: np.ndarray, stride: int) -> np.ndarray:
    """Values (M, 3) of a (h, w, 3) cell grid at pixels uv (M, 2), bilinear between cell centres."""
    h, w = grid.shape[:2]
    x = np.clip(uv[:, 0] / stride - 0.5, 0, w - 1 - 1e-6)
    y = np.clip(uv[:, 1] / stride - 0.5, 0, h - 1 - 1e-6)
    x0, y0 = x.astype(int), y.astype(int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    return (1 - ay) * ((1 - ax) * grid[y0, x0] + ax * grid[y0, x1]) + ay * ((1 - ax) * grid[y1, x0] + ax * grid[y1, x1])


def translation_for_rotation(
    rotation: np.ndarray,
    pixels: np.ndarray,
    points: np.ndarray,
    intrinsics: Intrinsics,
    max_error_px: float,
    iterations: int = 5,
) -> tuple[np.ndarray, int] | None:
    """World-to-camera translation (3,) for a known world-to-camera rotation from 2D-3D matches.

    Linear least squares of x_hat x (R X + t) = 0, repeated on the matches within `max_error_px`
    of the last solution. Returns (t, inlier count) or None if fewer than 3 matches fit.
    """
    k_inv = np.linalg.inv(intrinsics.matrix)
    rays = np.c_[pixels, np.ones(len(pixels))] @ k_inv.T  # (M, 3), z = 1
    rotated = points @ rotation.T
    keep = np.isfinite(rotated).all(axis=1)
    t = None
    for _ in range(iterations):
        if keep.sum() < 3:
            return None
        r = rays[keep]
        # Rows 1 and 2 of [r]x (t + RX) = 0: -t_z r_y + t_y = r_y RX_z - RX_y, t_z r_x - t_x = RX_x - r_x RX_z.
        a = np.zeros((2 * len(r), 3))
        a[0::2, 1], a[0::2, 2] = 1.0, -r[:, 1]
        a[1::2, 0], a[1::2, 2] = -1.0, r[:, 0]
        rx = rotated[keep]
        b = np.empty(2 * len(r))
        b[0::2] = r[:, 1] * rx[:, 2] - rx[:, 1]
        b[1::2] = rx[:, 0] - r[:, 0] * rx[:, 2]
        t = np.linalg.lstsq(a, b, rcond=None)[0]
        proj, depth = project(points, invert_pose(make_pose(rotation, t)), intrinsics)
        err = np.linalg.norm(proj - pixels, axis=1)
        fits = np.isfinite(err) & (err < max_error_px) & (depth > 0)
        if (fits == keep).all():
            break
        keep = fits
    return t, int(keep.sum())


class TwoViewChecker:
    """Checks new registrations against the most similar mapped image (see the module docstring)."""

    def __init__(self, matcher: KeypointMatcher, config: TwoViewCheckConfig = TwoViewCheckConfig()):
        self.matcher, self.config = matcher, config
        self._similarity: np.ndarray | None = None  # of the global descriptors: the same for every focal

    def similarity(self, images: EncodedImages) -> np.ndarray:
        if self._similarity is None or len(self._similarity) != len(images):
            self._similarity = descriptor_similarity(images)
        return self._similarity

    def check(
        self,
        head: SceneCoordinateHead,
        images: EncodedImages,
        poses: np.ndarray,
        new: np.ndarray,
        mapped: np.ndarray,
        focal_scale: float,
    ) -> TwoViewCheck:
        """Check the registrations of images `new` (Q,) against the mapped images `mapped`.

        poses: (N, 4, 4) camera-to-world of all images (the new ones as just registered, the
        mapped ones as mapped). Returns the new images' poses, corrected where needed.
        """
        config = self.config
        out = poses[new].copy()
        corrected = np.zeros(len(new), bool)
        disagreement = np.full(len(new), np.nan)
        if len(mapped) == 0:
            return TwoViewCheck(out, corrected, disagreement)
        sims = self.similarity(images)
        grids: dict[int, np.ndarray] = {}  # a partner often serves several new images
        for q, index in enumerate(new):
            partner = int(mapped[np.argmax(sims[index, mapped])])
            got = relative_pose(
                images, self.matcher, partner, int(index), focal_scale, config.epipolar_px, config.min_inliers
            )
            if got is None or got[1].sum() < config.min_inliers:
                continue
            relative, inliers, i_partner, i_new = got
            w2c_partner = invert_pose(poses[partner])
            rotation = relative[:3, :3] @ w2c_partner[:3, :3]  # the new image's world-to-camera rotation
            disagreement[q] = float(rotation_angle_deg(rotation, invert_pose(poses[index])[:3, :3]))
            if disagreement[q] <= config.max_rotation_deg:
                continue
            uv_partner = self.matcher.pixels(images, partner, i_partner[inliers])
            uv_new = self.matcher.pixels(images, int(index), i_new[inliers])
            if partner not in grids:
                grids[partner] = _coordinate_grid(head, images, partner)
            points = _bilinear(grids[partner], uv_partner, images.encoder.stride)
            k = images.intrinsics(int(index)).with_focal_scale(focal_scale)
            solved = translation_for_rotation(rotation, uv_new, points, k, config.reprojection_px)
            if solved is None or solved[1] < config.min_inliers // 2:
                continue
            out[q], corrected[q] = invert_pose(make_pose(rotation, solved[0])), True
        return TwoViewCheck(out, corrected, disagreement)
