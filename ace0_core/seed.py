"""Seeding the reconstruction: one image at the identity pose and a depth prior for it.

Depth priors behind one interface, `DepthPrior`: given the encoded images and the seed's
index, return the mapping images of the seed round (seed first, identity pose), their poses
and per-image depth maps at the network resolution (NaN where unknown).

- `TwoViewPrior` (default): match the seed to its best partner with XFeat keypoints (mutual
  nearest neighbours), solve the relative pose (poselib), triangulate, and map the pair
  jointly with the triangulated depths. Needs no network beyond the encoder.
- `ConstantDepthPrior`: the seed alone with a constant depth everywhere.
- `MonocularDepthPrior`: a user-supplied callable image -> depth (e.g. ZoeDepth, as in the
  paper); no weights are shipped.
"""

from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from ace0_core.common.console import CONSOLE
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import invert_pose
from ace0_core.sfm.matching import KeypointMatcher, relative_pose
from ace0_core.sfm.triangulation import triangulate_pair

# The seed's depths are scaled to this median (scene units), so the mapping's absolute
# thresholds (0.1 minimum depth) mean the same in every reconstruction.
SEED_MEDIAN_DEPTH = 3.0


@dataclass
class SeedPrior:
    """What a depth prior gives the seed round."""

    indices: list[int]
    """Mapping images of the seed round; the seed first."""
    poses: np.ndarray
    """(len(indices), 4, 4) camera-to-world; the seed's is the identity."""
    depth_maps: dict[int, np.ndarray]
    """Per image index, (H, W) depth at the network resolution, NaN where unknown."""
    info: str = ""
    """How the seed was initialised, for the log (e.g. its partner, inliers and angle)."""


class DepthPrior(abc.ABC):
    name: str

    @abc.abstractmethod
    def __call__(self, images: EncodedImages, seed: int) -> SeedPrior | None:
        """The seed round's mapping set, or None if this seed cannot be initialised."""


class ConstantDepthPrior(DepthPrior):
    """The seed alone, every pixel at the same depth."""

    name = "constant"

    def __call__(self, images: EncodedImages, seed: int) -> SeedPrior:
        image, _ = images.image(seed)
        depth = np.full(image.shape[:2], SEED_MEDIAN_DEPTH, dtype=np.float32)
        return SeedPrior([seed], np.eye(4)[None], {seed: depth})


class MonocularDepthPrior(DepthPrior):
    """A user-supplied monocular depth network: `estimate(image (H, W, 3) uint8) -> (H, W) depth`.

    Its scale is irrelevant (the depths are rescaled to a fixed median); invalid pixels may be
    NaN or <= 0.
    """

    name = "monocular"

    def __init__(self, estimate: Callable[[np.ndarray], np.ndarray]) -> None:
        self.estimate = estimate

    def __call__(self, images: EncodedImages, seed: int) -> SeedPrior:
        image, _ = images.image(seed)
        depth = np.asarray(self.estimate(image), dtype=np.float32)
        if depth.shape != image.shape[:2]:
            depth = cv2.resize(depth, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
        depth = np.where(depth > 0, depth, np.nan)
        depth *= SEED_MEDIAN_DEPTH / np.nanmedian(depth)
        return SeedPrior([seed], np.eye(4)[None], {seed: depth})


def _splat_depth(shape: tuple[int, int], pixels: np.ndarray, depths: np.ndarray, radius: int) -> np.ndarray:
    """Sparse depths at pixels -> (H, W) map with each depth on a small disc, NaN elsewhere."""
    depth = np.full(shape, np.nan, dtype=np.float32)
    order = np.argsort(-depths)  # nearer points drawn last win
    for (x, y), d in zip(pixels[order], depths[order]):
        cv2.circle(depth, (int(x), int(y)), radius, float(d), thickness=-1)
    return depth


class TwoViewPrior(DepthPrior):
    """Seed + its best-matching partner, relative pose and triangulated depths."""

    name = "two-view"

    def __init__(
        self,
        max_candidates: int = 11,
        min_inliers: int = 60,
        min_angle_deg: float = 1.0,
        good_angle_deg: float = 5.0,
        splat_radius: int = 6,
        matcher: KeypointMatcher | None = None,
    ) -> None:
        self.max_candidates = max_candidates
        self.min_inliers = min_inliers
        self.min_angle_deg = min_angle_deg
        self.good_angle_deg = good_angle_deg
        self.splat_radius = splat_radius
        self.matcher = matcher or KeypointMatcher()

    def _pair(self, images: EncodedImages, seed: int, other: int):
        got = relative_pose(images, self.matcher, seed, other, min_matches=self.min_inliers)
        if got is None or got[1].sum() < self.min_inliers:
            return None
        w2c2, inl, i1, i2 = got
        x1, x2 = self.matcher.pixels(images, seed, i1), self.matcher.pixels(images, other, i2)
        k1, k2 = images.intrinsics(seed), images.intrinsics(other)
        pts = triangulate_pair(x1[inl], x2[inl], k1, k2, w2c2)
        z1 = pts[:, 2]
        z2 = (pts @ w2c2[:3, :3].T + w2c2[:3, 3])[:, 2]
        c2 = invert_pose(w2c2)[:3, 3]
        ray1 = pts / np.linalg.norm(pts, axis=1, keepdims=True)
        ray2 = (pts - c2) / np.linalg.norm(pts - c2, axis=1, keepdims=True)
        angle = np.degrees(np.arccos(np.clip((ray1 * ray2).sum(1), -1, 1)))
        good = (z1 > 0) & (z2 > 0) & (angle > 0.25 * self.min_angle_deg)
        if good.sum() < self.min_inliers or np.median(angle[good]) < self.min_angle_deg:
            return None
        return dict(
            other=other,
            w2c2=w2c2,
            x1=x1[inl][good],
            x2=x2[inl][good],
            z1=z1[good],
            z2=z2[good],
            inliers=int(good.sum()),
            angle=float(np.median(angle[good])),
        )

    def __call__(self, images: EncodedImages, seed: int) -> SeedPrior | None:
        order = [int(i) for i in np.argsort(-images.similarity()[seed]) if i != seed]
        usable = lambda candidates: [p for p in (self._pair(images, seed, c) for c in candidates) if p is not None]
        pairs = usable(order[: self.max_candidates])
        if not pairs:
            # In a dense video the most similar images are the nearest frames, all with too short a
            # baseline: try farther ones, at doubling ranks of similarity.
            ranks = 2 ** np.arange(int(np.log2(self.max_candidates)) + 1, 12)
            pairs = usable([order[r] for r in ranks if r < len(order)])
        if not pairs:
            CONSOLE.print(f"  seed {images.names[seed]}: no partner with a usable relative pose")
            return None
        # The partner with the most inliers is often the nearest frame, whose short baseline
        # triangulates a distorted seed geometry; below `good_angle_deg` of median triangulation
        # angle a pair's inliers count proportionally less.
        best = max(pairs, key=lambda p: p["inliers"] * min(1.0, p["angle"] / self.good_angle_deg))
        scale = SEED_MEDIAN_DEPTH / float(np.median(best["z1"]))
        w2c2 = best["w2c2"].copy()
        w2c2[:3, 3] *= scale
        shape = lambda i: images.image(i)[0].shape[:2]
        depth_maps = {
            seed: _splat_depth(shape(seed), best["x1"], best["z1"] * scale, self.splat_radius),
            best["other"]: _splat_depth(shape(best["other"]), best["x2"], best["z2"] * scale, self.splat_radius),
        }
        poses = np.stack([np.eye(4), invert_pose(w2c2)])
        return SeedPrior(
            [seed, best["other"]],
            poses,
            depth_maps,
            f"with {images.names[best['other']]} ({best['inliers']} inliers, median triangulation angle {best['angle']:.1f} deg)",
        )


DEPTH_PRIORS = {"two-view": TwoViewPrior, "constant": ConstantDepthPrior}
