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

The same construction registers, during the loop, images the head cannot register at all
(`--match-register`, also not in the paper): where a collection's views are far apart, the head's
predictions for an unmapped view are too poor for RANSAC, but its keypoint matches to a mapped
neighbour still fix the rotation, and the head's coordinates of the neighbour the centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics, invert_pose, make_pose, project, rotation_angle_deg
from ace0_core.scr.head import SceneCoordinateHead
from ace0_core.sfm.matching import KeypointMatcher, relative_pose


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
    register_min_support: int = 50
    """`--match-register`: a pose from keypoint matches needs this many of them within `reprojection_px`."""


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


@dataclass
class MatchRegistration:
    """Images posed from keypoint matches to mapped images (`TwoViewChecker.register`)."""

    poses: np.ndarray
    """(Q, 4, 4) camera-to-world of the candidates; as given where not posed."""
    support: np.ndarray
    """(Q,) matches within the reprojection threshold of the chosen pose (0: not posed)."""

    @property
    def posed(self) -> np.ndarray:
        """(Q,) bool."""
        return self.support > 0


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
        sims = images.similarity()
        grids: dict[int, np.ndarray] = {}  # a partner often serves several new images
        for q, index in enumerate(new):
            partner = int(mapped[np.argmax(sims[index, mapped])])
            pair = self._two_view(images, poses, partner, int(index), focal_scale)
            if pair is None:
                continue
            rotation = pair[0]
            disagreement[q] = float(rotation_angle_deg(rotation, invert_pose(poses[index])[:3, :3]))
            if disagreement[q] <= config.max_rotation_deg:
                continue
            solved = self._centre(head, images, grids, partner, int(index), pair, focal_scale)
            if solved is not None:
                out[q], corrected[q] = solved[0], True
        return TwoViewCheck(out, corrected, disagreement)

    def register(
        self,
        head: SceneCoordinateHead,
        images: EncodedImages,
        poses: np.ndarray,
        candidates: np.ndarray,
        mapped: np.ndarray,
        focal_scale: float,
        partners: int = 3,
    ) -> MatchRegistration:
        """Pose images the head could not register from keypoint matches to mapped images.

        For each candidate, its `partners` most similar mapped images (global descriptors) are
        tried: the two-view rotation to a partner with `min_inliers` verified matches, and the
        centre solved for it from those matches whose 3D positions the head predicts in the
        partner (a view it was trained on). The partner giving the most matches within
        `reprojection_px` wins. Returns the poses and which candidates were posed.
        """
        out = poses[candidates].copy()
        support = np.zeros(len(candidates), int)
        if len(mapped) == 0 or len(candidates) == 0:
            return MatchRegistration(out, support)
        sims = images.similarity()
        grids: dict[int, np.ndarray] = {}
        for q, index in enumerate(candidates):
            order = mapped[np.argsort(-sims[index, mapped])[:partners]]
            for partner in order:
                pair = self._two_view(images, poses, int(partner), int(index), focal_scale)
                if pair is None:
                    continue
                solved = self._centre(
                    head, images, grids, int(partner), int(index), pair, focal_scale, self.config.register_min_support
                )
                if solved is not None and solved[1] > support[q]:
                    out[q], support[q] = solved
        return MatchRegistration(out, support)

    def _two_view(
        self,
        images: EncodedImages,
        poses: np.ndarray,
        partner: int,
        index: int,
        focal_scale: float,
    ):
        """World-to-camera rotation of `index` from its verified matches to `partner`, with the
        matched pixels in both -> (rotation, uv_partner, uv_index), or None below `min_inliers`."""
        config = self.config
        got = relative_pose(images, self.matcher, partner, index, focal_scale, config.epipolar_px, config.min_inliers)
        if got is None or got[1].sum() < config.min_inliers:
            return None
        relative, inliers, i_partner, i_new = got
        rotation = relative[:3, :3] @ invert_pose(poses[partner])[:3, :3]
        uv_partner = self.matcher.pixels(images, partner, i_partner[inliers])
        return rotation, uv_partner, self.matcher.pixels(images, index, i_new[inliers])

    def _centre(
        self,
        head,
        images: EncodedImages,
        grids: dict,
        partner: int,
        index: int,
        pair,
        focal_scale: float,
        min_support: int | None = None,
    ):
        """The camera-to-world pose of `index` for the two-view rotation, its centre solved from the
        head's scene coordinates at the partner's matched pixels -> (pose, matches that fit), or
        None where fewer than `min_support` (default: half of `min_inliers`) fit."""
        rotation, uv_partner, uv_new = pair
        if partner not in grids:
            grids[partner] = _coordinate_grid(head, images, partner)
        points = _bilinear(grids[partner], uv_partner, images.encoder.stride)
        k = images.intrinsics(index).with_focal_scale(focal_scale)
        solved = translation_for_rotation(rotation, uv_new, points, k, self.config.reprojection_px)
        min_support = self.config.min_inliers // 2 if min_support is None else min_support
        if solved is None or solved[1] < min_support:
            return None
        return invert_pose(make_pose(rotation, solved[0])), solved[1]
