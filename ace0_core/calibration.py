"""Focal self-calibration before the seed: one focal length from many image pairs.

ACE0 refines one shared focal length during mapping, starting from a guess (70% of the image
diagonal when nothing is known). That guess can be far off (fox: 12% long, kitti: 26% long),
and at the cpu preset's short schedules the refiner does not close the gap: fox ended 3% long,
which left every pose ~2-3 deg off. So before the seed round the engine estimates the focal
from two-view geometry:

- pairs: every image with its most similar others (global descriptor of its features);
- per pair: XFeat mutual-nearest-neighbour matches and poselib's shared-focal relative pose
  (6-point minimal solver in LO-RANSAC, principal point at the image centre), which gives the
  focal that makes the pair's epipolar geometry a rigid motion;
- aggregate: the median over the pairs, used only when the pairs agree (interquartile range
  within `max_spread` of the median).

Pairs disagree where the problem is ill-conditioned: narrow fields of view (a 1520 px focal
on 640 px images), near-pure forward motion or rotation, near-planar scenes. Then the guess
is kept and the refiner alone moves the focal. The estimate is the refiner's starting point,
not a fixed value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from ace0_core.features import EncodedImages
from ace0_core.matching import KeypointMatcher, likely_neighbours


@dataclass(frozen=True)
class CalibrationConfig:
    """Settings of the focal self-calibration."""

    neighbours: int = 2
    """Pairs per image: it and its most similar others."""
    max_pairs: int = 80
    """At most this many pairs (spread evenly over the candidate list)."""
    min_inliers: int = 100
    """A pair counts if its relative pose has at least this many inlier matches."""
    min_pairs: int = 5
    """Fewer usable pairs than this: no estimate."""
    max_spread: float = 0.25
    """Use the median only if the pairs' interquartile range is within this share of it."""
    max_epipolar_error: float = 1.5
    """RANSAC inlier threshold in pixels of the network-resolution images."""
    max_ransac_iterations: int = 5000
    """Cap on RANSAC iterations per pair (poselib's default is 100000)."""


@dataclass(frozen=True)
class FocalEstimate:
    """Outcome of `self_calibrate`."""

    focal_per_diagonal: float | None
    """The estimated focal length divided by the image diagonal (None: pairs disagree or too few)."""
    median_per_diagonal: float | None
    """Median of the per-pair estimates (also when not used)."""
    spread: float | None
    """Interquartile range of the per-pair estimates over their median."""
    num_pairs: int
    """Pairs that gave an estimate."""

    def describe(self, diagonal: float, fallback: float) -> str:
        """One line for the console, focal lengths in pixels of an image with this diagonal."""
        if self.focal_per_diagonal is not None:
            return (f"focal: {self.focal_per_diagonal * diagonal:.1f} px from {self.num_pairs} image pairs "
                    f"(spread {self.spread:.0%}; the default guess was {fallback:.1f} px)")
        if self.median_per_diagonal is None:
            return f"focal: only {self.num_pairs} image pairs gave an estimate; starting from {fallback:.1f} px"
        return (f"focal: {self.num_pairs} image pairs disagree (median {self.median_per_diagonal * diagonal:.1f} px, "
                f"spread {self.spread:.0%}); starting from {fallback:.1f} px")


def pair_focal(x1: np.ndarray, x2: np.ndarray, principal: np.ndarray, config: CalibrationConfig) -> float | None:
    """Shared focal length (pixels) of two views of one camera from matches (M, 2) in each, or None."""
    if len(x1) < config.min_inliers:
        return None
    ransac = {"max_epipolar_error": config.max_epipolar_error, "max_iterations": config.max_ransac_iterations,
              "real_focal_check": True}
    pair, info = poselib.estimate_shared_focal_relative_pose(x1, x2, principal, ransac, {})
    focal = float(pair.camera1.focal())
    if info["num_inliers"] < config.min_inliers or not np.isfinite(focal) or focal <= 0:
        return None
    return focal


def self_calibrate(images: EncodedImages, matcher: KeypointMatcher,
                   config: CalibrationConfig = CalibrationConfig()) -> FocalEstimate:
    """Estimate one focal length (as a share of the image diagonal) from pairs of the collection."""
    pairs = likely_neighbours(images, config.neighbours)
    if len(pairs) > config.max_pairs:
        pairs = [pairs[i] for i in np.linspace(0, len(pairs) - 1, config.max_pairs).round().astype(int)]
    ratios = []
    for i, j in pairs:
        ki, kj = images.intrinsics(i), images.intrinsics(j)
        if (ki.width, ki.height) != (kj.width, kj.height):
            continue  # the solver assumes one camera
        x1, x2 = matcher.match(images, i, j)
        focal = pair_focal(x1, x2, np.array([ki.cx, ki.cy]), config)
        if focal is not None:
            ratios.append(focal / np.hypot(ki.width, ki.height))
    if len(ratios) < config.min_pairs:
        return FocalEstimate(None, None, None, len(ratios))
    median = float(np.median(ratios))
    q1, q3 = np.percentile(ratios, [25, 75])
    spread = float((q3 - q1) / median)
    return FocalEstimate(median if spread <= config.max_spread else None, median, spread, len(ratios))
