"""Focal self-calibration before the seed: one focal length from many image pairs.

ACE0 refines one shared focal length during mapping, starting from a guess (70% of the image
diagonal when nothing is known). That guess can be far off, and at the cpu preset's short
schedules the refiner does not close the gap, and a wrong focal skews every pose. So before the
seed round the engine estimates the focal from two-view geometry:

- pairs: every image with its most similar others (global descriptor of its features);
- per pair: XFeat mutual-nearest-neighbour matches and poselib's shared-focal relative pose
  (6-point minimal solver in LO-RANSAC, principal point at the image centre), which gives the
  focal that makes the pair's epipolar geometry a rigid motion;
- aggregate: the median over the pairs, used only when the pairs agree (interquartile range
  within `max_spread` of the median).

Pairs disagree where the problem is ill-conditioned: narrow fields of view (a 1520 px focal
on 640 px images), near-pure forward motion or rotation, near-planar scenes, and above all
optical axes that meet (an orbit around an object: the classic degeneracy of the focal from
one fundamental matrix). Then a multi-view sweep takes over (`multiview_focal`): in a few
clusters of similar images, SIFT keypoint tracks (verified by fundamental matrices, so no
focal is assumed; sub-pixel keypoints, as the score is a reprojection error) are reconstructed
at each focal of a geometric grid (relative pose of the best pair, PnP of the others, bundle
adjustment at that fixed focal), and the focal whose adjustment leaves the smallest (truncated)
reprojection error wins, refined by a parabola in log focal. Three or more views of an orbit
fix the focal where two cannot. If the clusters do not agree either, the guess is kept and the
refiner alone moves the focal. The estimate is the refiner's starting point, not a fixed value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib

from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import camera_centers, invert_pose, make_pose
from ace0_core.sfm.matching import (
    KeypointMatcher,
    SiftMatcher,
    keypoint_tracks,
    likely_neighbours,
    ransac_options,
)
from ace0_core.sfm.polish import PolishConfig, bundle_adjust
from ace0_core.sfm.triangulation import pixel_rays, project_points, triangulate_rays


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
    multiview: bool = True
    """Where the pairs disagree (or too few give an estimate), try the multi-view sweep."""


@dataclass(frozen=True)
class MultiViewConfig:
    """Settings of the multi-view focal sweep (`multiview_focal`)."""

    clusters: int = 3
    """Clusters of similar images, each giving one estimate (centres spread over the collection)."""
    cluster_size: int = 6
    """Images per cluster: the centre and its most similar others (global descriptor)."""
    min_focal: float = 0.4
    """Smallest focal of the grid, as a share of the image diagonal (a 102 deg diagonal field of view)."""
    max_focal: float = 4.0
    """Largest focal of the grid, as a share of the diagonal (14 deg)."""
    steps: int = 9
    """Grid points (geometric, ratio 1.33 at the defaults)."""
    max_tracks: int = 600
    """Tracks used per cluster, the longest first (the adjustment's cost grows with them)."""
    min_inliers: int = 30
    """A pair adds its matches to the tracks if its fundamental matrix has this many inliers."""
    verify_px: float = 1.5
    """Epipolar threshold (network pixels) of the fundamental matrix and of the relative pose."""
    pnp_px: float = 4.0
    """Reprojection threshold of the PnP that adds the cluster's other images."""
    truncate_px: float = 2.0
    """The score is the mean squared reprojection error with each error capped here."""
    max_evaluations: int = 50
    """Cap on residual evaluations per least-squares pass of each adjustment."""
    max_ransac_iterations: int = 5000
    """Cap on RANSAC iterations (fundamental matrix, relative and absolute pose)."""
    agreement: float = 0.2
    """The median of the clusters' estimates is used if at least two lie within this share of it."""
    min_contrast: float = 0.9
    """A cluster gives an estimate only if its best score is below this share of the better end of
    the grid: a flat score (as on a planar facade) says the tracks do not fix the focal."""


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
    multiview: tuple[float, ...] | None = None
    """Per-cluster focal estimates (share of the diagonal) of the multi-view sweep, if it ran."""

    def describe(self, start: FocalStart, diagonal: float) -> str:
        """One line for the console: the evidence and the `start` chosen from it, focal lengths in
        pixels of an image with this diagonal."""
        focal = f"focal: {start.per_diagonal * diagonal:.1f} px from {start.source}"
        if self.multiview is None and self.focal_per_diagonal is not None:
            return f"{focal} ({self.num_pairs} pairs, spread {self.spread:.0%})"
        if self.median_per_diagonal is None:
            pairs = f"only {self.num_pairs} image pairs gave an estimate"
        else:
            pairs = (
                f"{self.num_pairs} image pairs disagree (median {self.median_per_diagonal * diagonal:.1f} px, "
                f"spread {self.spread:.0%})"
            )
        if self.multiview is not None:
            if not np.isfinite(self.multiview).any():
                pairs += f", none of the multi-view sweep's {len(self.multiview)} clusters gave an estimate"
            else:
                clusters = ", ".join(f"{r * diagonal:.0f}" if np.isfinite(r) else "none" for r in self.multiview)
                pairs += (
                    f", the multi-view sweep's clusters {'agree' if start.from_sweep else 'disagree'} ({clusters} px)"
                )
        return f"{focal} ({pairs})" + (
            "; uncertain: a second start follows if the tracks reject it" if start.uncertain else ""
        )


PLAUSIBLE_PER_LONG_SIDE = (0.4, 3.0)
"""Focal lengths over the longer image side of the cameras SfM collections come from (a 103 to 19 deg field
of view; the narrowest shared scene is 2.4):
a median of disagreeing pairs outside is no evidence."""

DEFAULT_PER_LONG_SIDE = 1.2
"""The start where nothing is known: COLMAP's default guess, 1.2 times the longer side (the paper's 70%
of the diagonal is 0.88 of the longer side at 4:3, too short for the narrow fields of view of a
museum object or a statue from afar)."""


@dataclass(frozen=True)
class FocalStart:
    """The loop's initial focal and where it came from."""

    per_diagonal: float | None
    """Initial focal over the image diagonal (None: the collection's own, i.e. --focal)."""
    source: str
    """"--focal", "EXIF", "image pairs", "multi-view sweep", "image pairs, disagreeing", "default guess"
    or "the first pass's polish"."""
    from_sweep: bool = False
    """Only the multi-view sweep fixed it: mapping keeps it (`reconstruct._mapping_settings`)."""
    uncertain: bool = False
    """No two pieces of evidence agree on it (disagreeing pairs, or the default guess): mapping keeps it too,
    and a second pass follows where the tracks would move it beyond x1.2 (`reconstruct._second_start`)."""


def choose_start(estimate: "FocalEstimate", width: int, height: int) -> FocalStart:
    """The initial focal from self-calibration: the pairs where they agree, else the sweep, else the
    median of the disagreeing pairs where it is plausible (`PLAUSIBLE_PER_LONG_SIDE`), else COLMAP's
    default guess (`DEFAULT_PER_LONG_SIDE`); the last two are uncertain."""
    diagonal, long_side = float(np.hypot(width, height)), float(max(width, height))
    if estimate.focal_per_diagonal is not None:
        sweep = estimate.multiview is not None
        return FocalStart(estimate.focal_per_diagonal, "multi-view sweep" if sweep else "image pairs", sweep)
    median = estimate.median_per_diagonal
    low, high = PLAUSIBLE_PER_LONG_SIDE
    if median is not None and low <= median * diagonal / long_side <= high:
        return FocalStart(median, "image pairs, disagreeing", uncertain=True)
    return FocalStart(DEFAULT_PER_LONG_SIDE * long_side / diagonal, "default guess", uncertain=True)


def pair_focal(x1: np.ndarray, x2: np.ndarray, principal: np.ndarray, config: CalibrationConfig) -> float | None:
    """Shared focal length (pixels) of two views of one camera from matches (M, 2) in each, or None."""
    if len(x1) < config.min_inliers:
        return None
    ransac = ransac_options(
        config.max_ransac_iterations, max_epipolar_error=config.max_epipolar_error, real_focal_check=True
    )
    pair, info = poselib.estimate_shared_focal_relative_pose(x1, x2, principal, ransac, {})
    focal = float(pair.camera1.focal())
    if info["num_inliers"] < config.min_inliers or not np.isfinite(focal) or focal <= 0:
        return None
    return focal


def self_calibrate(
    images: EncodedImages,
    matcher: KeypointMatcher,
    config: CalibrationConfig = CalibrationConfig(),
    multiview: MultiViewConfig = MultiViewConfig(),
    track_matcher: KeypointMatcher | None = None,
) -> FocalEstimate:
    """Estimate one focal length (as a share of the image diagonal) from pairs of the collection.

    `matcher` matches the pairs; the multi-view sweep's tracks use `track_matcher` (default SIFT:
    its score is a reprojection error, which XFeat's whole-pixel keypoints bias; SIFT's are sub-pixel)."""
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
    median = spread = None
    if len(ratios) >= config.min_pairs:
        median = float(np.median(ratios))
        q1, q3 = np.percentile(ratios, [25, 75])
        spread = float((q3 - q1) / median)
        if spread <= config.max_spread:
            return FocalEstimate(median, median, spread, len(ratios))
    if not config.multiview:
        return FocalEstimate(None, median, spread, len(ratios))
    estimate, per_cluster = multiview_focal(images, track_matcher or SiftMatcher(), multiview)
    return FocalEstimate(estimate, median, spread, len(ratios), per_cluster)


def _clusters(images: EncodedImages, config: MultiViewConfig) -> list[list[int]]:
    """Up to `config.clusters` groups of similar images of one size: a centre and its nearest others."""
    n = len(images)
    if n < 3:
        return []
    sims = images.similarity()
    sizes = [(images.intrinsics(i).width, images.intrinsics(i).height) for i in range(n)]
    centres = np.unique(np.linspace(0, n - 1, config.clusters + 2)[1:-1].round().astype(int))
    out = []
    for c in centres:
        others = [int(j) for j in np.argsort(-sims[c], kind="stable") if j != c and sizes[j] == sizes[c]]
        if len(others) >= 2:
            out.append([int(c)] + others[: config.cluster_size - 1])
    return out


def _reconstruct_at(
    focal: float, tracks, cluster: list[int], camera: tuple[float, float, int, int], config: MultiViewConfig
) -> float:
    """Score of one focal (network pixels) on a cluster's tracks: the truncated mean squared
    reprojection error after a small reconstruction and bundle adjustment at that fixed focal.
    tracks: `_ClusterTracks` (what does not depend on the focal, prepared once per cluster)."""
    track, image, uv = tracks.track, tracks.image, tracks.uv
    cx, cy, width, height = camera
    cam = {"model": "SIMPLE_PINHOLE", "width": width, "height": height, "params": [focal, cx, cy]}
    ransac = ransac_options(config.max_ransac_iterations)
    num_tracks = int(track.max()) + 1
    n = int(image.max()) + 1
    c2w = np.tile(np.eye(4), (n, 1, 1))
    first, second = tracks.pair
    pose, info = poselib.estimate_relative_pose(
        tracks.pair_x1, tracks.pair_x2, cam, cam, dict(ransac, max_epipolar_error=config.verify_px), {}
    )
    if info["num_inliers"] < config.min_inliers:
        return float("inf")
    c2w[second] = invert_pose(make_pose(pose.R, pose.t))
    posed = [first, second]
    focal_pp = lambda m: (np.full((m, 2), focal), np.tile([cx, cy], (m, 1)))

    def triangulate(c2w, posed):
        sel = np.isin(image, posed)
        rays = pixel_rays(image[sel], uv[sel], c2w, focal_pp(int(sel.sum())))
        points = triangulate_rays(track[sel], rays, camera_centers(c2w)[image[sel]], num_tracks)
        points[np.bincount(track[sel], minlength=num_tracks) < 2] = np.nan
        return points

    while len(posed) < len(cluster):
        points = triangulate(c2w, posed)
        best = None
        for c in cluster:
            if c in posed:
                continue
            ts, rows = tracks.seen[c]
            ok = np.isfinite(points[ts, 0])
            if ok.sum() < config.min_inliers:
                continue
            absolute, ainfo = poselib.estimate_absolute_pose(
                uv[rows[ok]], points[ts[ok]], cam, dict(ransac, max_reproj_error=config.pnp_px), {}
            )
            if ainfo["num_inliers"] >= config.min_inliers and (best is None or ainfo["num_inliers"] > best[1]):
                best = (c, ainfo["num_inliers"], absolute)
        if best is None:
            break
        c2w[best[0]] = invert_pose(make_pose(best[2].R, best[2].t))
        posed.append(best[0])
    if len(posed) < 3:
        return float("inf")
    sel = np.isin(image, posed)
    intrinsics = np.tile([focal, focal, cx, cy], (n, 1))
    adjusted = bundle_adjust(
        c2w,
        intrinsics,
        track[sel],
        image[sel],
        uv[sel],
        refine_focal=False,
        quiet=True,
        config=PolishConfig(min_observations=10, min_images=2, max_evaluations=config.max_evaluations),
    )
    # Every observation of the cluster counts, an image that did not register with the full cap.
    points = triangulate(adjusted.poses, posed)
    proj, depth = project_points(points[track[sel]], invert_pose(adjusted.poses)[image[sel]], focal, np.array([cx, cy]))
    err = np.linalg.norm(proj - uv[sel], axis=1)
    err = np.where(np.isfinite(err) & (depth > 0), err, np.inf)
    capped = np.minimum(err, config.truncate_px) ** 2
    missing = (len(cluster) - len(posed)) * len(track) / max(len(cluster), 1) / max(len(posed), 1)
    return float((capped.sum() + missing * config.truncate_px**2) / (len(capped) + missing))


@dataclass
class _ClusterTracks:
    """A cluster's tracks and what the sweep needs of them at every focal."""

    track: np.ndarray
    image: np.ndarray
    uv: np.ndarray
    seen: dict
    """Per image: (its track ids, sorted; the rows of those observations)."""
    pair: tuple[int, int]
    """The pair with the most shared tracks: it starts each reconstruction."""
    pair_x1: np.ndarray
    pair_x2: np.ndarray
    """Pixels of the pair's shared tracks in its first and second image."""

    @classmethod
    def prepare(cls, track, image, uv, cluster: list[int]) -> "_ClusterTracks":
        seen = {}
        for c in cluster:
            rows = np.flatnonzero(image == c)
            order = np.argsort(track[rows], kind="stable")
            seen[c] = (track[rows][order], rows[order])
        pairs = [(a, b) for ai, a in enumerate(cluster) for b in cluster[ai + 1 :]]
        pair = max(pairs, key=lambda p: len(np.intersect1d(seen[p[0]][0], seen[p[1]][0])))
        (t1, r1), (t2, r2) = seen[pair[0]], seen[pair[1]]
        _, i1, i2 = np.intersect1d(t1, t2, assume_unique=True, return_indices=True)
        return cls(track, image, uv, seen, pair, uv[r1[i1]], uv[r2[i2]])


def cluster_focal(
    images: EncodedImages, matcher: KeypointMatcher, cluster: list[int], config: MultiViewConfig = MultiViewConfig()
) -> tuple[float | None, np.ndarray]:
    """The focal (share of the diagonal) that best explains one cluster's keypoint tracks, or None
    if the best grid focal is at the grid's end or the scores are flat; also each grid focal's score."""
    grid = np.geomspace(config.min_focal, config.max_focal, config.steps)
    pairs = [(a, b) for ai, a in enumerate(cluster) for b in cluster[ai + 1 :]]
    tracks = keypoint_tracks(
        images, matcher, pairs, config.min_inliers, config.verify_px, None, max_iterations=config.max_ransac_iterations
    )
    scores = np.full(len(grid), np.inf)
    if tracks is None:
        return None, scores
    track, image, uv = tracks
    length = np.bincount(track)
    order = np.lexsort((np.arange(len(length)), -length))  # the longest tracks first, ties by id
    sel = np.isin(track, order[: config.max_tracks])  # every track has two or more observations
    _, track = np.unique(track[sel], return_inverse=True)
    tracks = _ClusterTracks.prepare(track, image[sel], uv[sel], cluster)
    k = images.intrinsics(cluster[0])
    diagonal = float(np.hypot(k.width, k.height))
    for g, ratio in enumerate(grid):
        scores[g] = _reconstruct_at(ratio * diagonal, tracks, cluster, (k.cx, k.cy, k.width, k.height), config)
    best = int(np.argmin(scores))
    if not np.isfinite(scores[best]) or best in (0, len(grid) - 1):
        return None, scores
    if scores[best] > config.min_contrast * min(scores[0], scores[-1]):
        return None, scores
    # Parabola through the best score and its neighbours, in log focal (the grid is geometric).
    s0, s1, s2 = scores[best - 1 : best + 2]
    curvature = s0 - 2 * s1 + s2
    step = 0.5 * (s0 - s2) / curvature if curvature > 0 else 0.0
    return float(grid[best] * (grid[1] / grid[0]) ** np.clip(step, -0.5, 0.5)), scores


def multiview_focal(
    images: EncodedImages, matcher: KeypointMatcher, config: MultiViewConfig = MultiViewConfig()
) -> tuple[float | None, tuple[float, ...]]:
    """Focal (share of the diagonal) from clusters of similar images (see the module docstring):
    the median of the clusters' estimates if at least two agree, else None; also each cluster's."""
    per_cluster = []
    for cluster in _clusters(images, config):
        estimate, _ = cluster_focal(images, matcher, cluster, config)
        per_cluster.append(np.nan if estimate is None else estimate)
    found = np.array([r for r in per_cluster if np.isfinite(r)])
    if len(found) < 2:
        return None, tuple(per_cluster)
    median = float(np.median(found))
    agree = np.abs(found / median - 1) <= config.agreement
    return (median if agree.sum() >= 2 else None), tuple(per_cluster)
