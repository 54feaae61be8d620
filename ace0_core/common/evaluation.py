"""Pose accuracy of a reconstruction against reference poses.

Structure-from-motion recovers poses only up to a similarity (scale, rotation, translation),
so the estimate is first aligned to the reference by a robust similarity fit, then each
frame's rotation and camera-centre errors are measured in the reference frame.

The rotation of the alignment comes from the camera orientations, not from a Kabsch fit on
the camera centres: centres on a straight line (a forward-moving camera) leave a Kabsch fit
free to spin about the line, while orientations pin the rotation down for any trajectory.
Scale and translation then come from the centres in closed form.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ace0_core.common.geometry import Similarity, camera_centers, fit_similarity, rotation_angle_deg

ALIGN_CENTRE_SHARE = 0.05
"""A frame supports the alignment within this share of the scene size (and 5 degrees)."""
METRIC_CENTRE_M = 0.05
"""... or, for a metric reference, within this many metres where that is more: the 5 cm of 5 cm / 5 deg."""


def scene_size(c2w: np.ndarray) -> float:
    """Median distance of the camera centres of poses (N, 4, 4) to their centroid."""
    centres = camera_centers(c2w)
    return float(np.median(np.linalg.norm(centres - centres.mean(axis=0), axis=1)))


def pose_errors(est_c2w: np.ndarray, ref_c2w: np.ndarray, similarity: Similarity) -> tuple[np.ndarray, np.ndarray]:
    """Errors of aligned estimated poses against reference poses, both (N, 4, 4).

    Returns (rotation error in degrees (N,), centre distance in reference units (N,)).
    """
    aligned = similarity.apply_to_poses(est_c2w)
    rot_deg = rotation_angle_deg(aligned[:, :3, :3], np.asarray(ref_c2w)[:, :3, :3])
    centre_dist = np.linalg.norm(camera_centers(aligned) - camera_centers(ref_c2w), axis=1)
    return rot_deg, centre_dist


def align_similarity(
    est_c2w: np.ndarray,
    ref_c2w: np.ndarray,
    *,
    rng_seed: int = 0,
    iterations: int = 256,
    rot_threshold_deg: float = 5.0,
    centre_threshold: float = ALIGN_CENTRE_SHARE,
    refits: int = 5,
) -> tuple[Similarity, np.ndarray]:
    """Robustly fit the similarity that maps estimated poses onto reference poses.

    RANSAC over frames: each hypothesis is fit to 2 frames (rotation from their
    orientations, scale and translation from their centres); a frame is an inlier when its
    rotation error is below `rot_threshold_deg` and its centre error below
    `centre_threshold` times the reference scene size (`scene_size`). The hypothesis with
    the most inliers is then refit by least squares to its inliers, and again to the
    refit's inliers, until the inlier set holds (at most `refits` times). When there are
    at most `iterations` frame pairs, all of them are tried; otherwise `iterations` random
    pairs drawn with `rng_seed`.

    Args:
        est_c2w: estimated camera-to-world poses (N, 4, 4).
        ref_c2w: reference poses of the same frames, in the same order (N, 4, 4).

    Returns:
        (similarity mapping the estimate onto the reference, inlier mask (N,) bool).

    Raises:
        ValueError: on fewer than 2 frames, mismatched shapes, identical reference centres
            (no scene size), or estimated centres that cannot fix a positive scale.
    """
    est_c2w = np.asarray(est_c2w, dtype=np.float64)
    ref_c2w = np.asarray(ref_c2w, dtype=np.float64)
    if est_c2w.shape != ref_c2w.shape or est_c2w.ndim != 3 or est_c2w.shape[1:] != (4, 4):
        raise ValueError(f"need two pose stacks of equal shape (N, 4, 4), got {est_c2w.shape} and {ref_c2w.shape}")
    n = len(est_c2w)
    if n < 2:
        raise ValueError(f"a similarity needs at least 2 frames, got {n}")
    size = scene_size(ref_c2w)
    if not size > 0.0:
        raise ValueError("all reference camera centres are identical: the scene has no size to measure errors by")
    max_dist = centre_threshold * size

    def inliers_of(sim: Similarity) -> np.ndarray:
        rot_deg, centre_dist = pose_errors(est_c2w, ref_c2w, sim)
        return (rot_deg < rot_threshold_deg) & (centre_dist < max_dist)

    if n * (n - 1) // 2 <= iterations:
        first, second = np.triu_indices(n, 1)
    else:
        rng = np.random.default_rng(rng_seed)
        first = rng.integers(n, size=iterations)
        second = (first + rng.integers(1, n, size=iterations)) % n

    best, best_inliers = None, None
    for i, j in zip(first, second):
        sim = fit_similarity(est_c2w[[i, j]], ref_c2w[[i, j]])
        if sim is None:
            continue
        inliers = inliers_of(sim)
        if best is None or inliers.sum() > best_inliers.sum():
            best, best_inliers = sim, inliers
    if best is None:
        raise ValueError(
            "no pair of frames gives a similarity with a positive scale: the estimated camera "
            "centres are identical or mirror the reference"
        )

    # Always keep the least-squares refit, even when it drops frames: a 2-frame hypothesis
    # can split a bad frame's error until it passes, and only the refit exposes it.
    for _ in range(refits):
        refit = fit_similarity(est_c2w[best_inliers], ref_c2w[best_inliers]) if best_inliers.sum() >= 2 else None
        if refit is None:
            break
        inliers = inliers_of(refit)
        converged = np.array_equal(inliers, best_inliers)
        best, best_inliers = refit, inliers
        if converged:
            break
    return best, best_inliers


def pose_auc(errors: np.ndarray, threshold: float) -> float:
    """Area under the recall curve of pose errors (N,) over thresholds 0..`threshold`, in [0, 1].

    The recall at tau is the share of errors below tau; its integral over [0, T] divided by
    T is exactly the mean of clip(1 - e / T, 0, 1), so no threshold grid is needed.
    Infinite errors (missing frames) contribute 0.
    """
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        return 0.0
    return float(np.mean(np.clip(1.0 - errors / threshold, 0.0, 1.0)))


def _none_if_inf(value: float | None) -> float | None:
    return None if value is None or not np.isfinite(value) else float(value)


@dataclass
class PoseMetrics:
    """Pose accuracy of an estimate against a reference, over all reference frames.

    Every share, median and AUC counts each reference frame once; a reference frame that
    the estimate did not pose has infinite error, so posing few frames cannot look good
    (a median is infinite once more than half of the frames are missing).
    Relative centre errors are fractions of the reference scene size (`scene_size` of all
    reference poses); absolute ones are in reference units.
    """

    num_reference: int
    """Frames in the reference."""
    num_registered: int
    """Reference frames that the estimate posed."""
    registration_rate: float
    """num_registered / num_reference."""
    median_rotation_deg: float
    """Median rotation error in degrees (missing frames at infinity)."""
    median_centre_error: float
    """Median centre error as a fraction of the reference scene size (missing at infinity)."""
    median_centre_error_abs: float
    """Median centre error in reference units (missing at infinity)."""
    share_5deg_5pct: float
    """Share of reference frames within 5 degrees and 5% of the scene size."""
    share_2deg_2pct: float
    """Share of reference frames within 2 degrees and 2% of the scene size."""
    share_5cm_5deg: float | None
    """Share within 5 degrees and 0.05 reference units (5 cm); None unless the reference is metric."""
    auc_5: float
    """AUC of max(rotation deg, 100 * relative centre error) over thresholds 0..5, in [0, 1]."""
    auc_10: float
    """The same AUC over thresholds 0..10."""
    per_frame: dict[str, tuple[float, float, float]] = field(repr=False)
    """Reference frame name -> (rotation deg, relative centre error, absolute centre error); inf if missing."""
    similarity: Similarity = field(repr=False)
    """The alignment used, mapping the estimate's world onto the reference world."""

    def to_dict(self) -> dict:
        """JSON-serialisable form; infinite errors (missing frames) become None."""
        return {
            "num_reference": self.num_reference,
            "num_registered": self.num_registered,
            "registration_rate": self.registration_rate,
            "median_rotation_deg": _none_if_inf(self.median_rotation_deg),
            "median_centre_error": _none_if_inf(self.median_centre_error),
            "median_centre_error_abs": _none_if_inf(self.median_centre_error_abs),
            "share_5deg_5pct": self.share_5deg_5pct,
            "share_2deg_2pct": self.share_2deg_2pct,
            "share_5cm_5deg": self.share_5cm_5deg,
            "auc_5": self.auc_5,
            "auc_10": self.auc_10,
            "per_frame": {name: [_none_if_inf(v) for v in errs] for name, errs in self.per_frame.items()},
            "similarity": self.similarity.to_dict(),
        }

    def summary(self) -> str:
        """One line for a log or a table caption."""
        metric = "" if self.share_5cm_5deg is None else f", 5cm/5deg {100 * self.share_5cm_5deg:.1f}%"
        if np.isfinite(self.median_centre_error):
            medians = (
                f"median rot {self.median_rotation_deg:.3g} deg, centre {100 * self.median_centre_error:.3g}%"
                f" ({self.median_centre_error_abs:.3g} units)"
            )
        else:  # unposed frames count as infinitely wrong
            medians = "median errors undefined (half the frames or more unposed)"
        return (
            f"registered {self.num_registered}/{self.num_reference} ({100 * self.registration_rate:.1f}%)"
            f" | {medians}"
            f" | 5deg/5% {100 * self.share_5deg_5pct:.1f}%, 2deg/2% {100 * self.share_2deg_2pct:.1f}%{metric}"
            f" | AUC@5 {self.auc_5:.3f}, AUC@10 {self.auc_10:.3f}"
        )


def evaluate_poses(
    estimate: dict[str, np.ndarray],
    reference: dict[str, np.ndarray],
    *,
    metric_reference: bool = False,
) -> PoseMetrics:
    """Align an estimate to a reference and measure every reference frame's pose error.

    Args:
        estimate: image name -> estimated camera-to-world pose (4, 4). Names absent from
            the reference are ignored.
        reference: image name -> reference camera-to-world pose (4, 4).
        metric_reference: the reference is in metres, so `share_5cm_5deg` is reported.

    Raises:
        ValueError: when fewer than 2 reference frames are posed or `align_similarity`
            cannot fit a similarity (see there).
    """
    if not reference:
        raise ValueError("the reference has no poses")
    common = [name for name in reference if name in estimate]
    if len(common) < 2:
        raise ValueError(f"only {len(common)} of {len(reference)} reference frames are posed; alignment needs 2")
    est_c2w = _stack_poses(estimate, common, "estimate")
    ref_c2w = _stack_poses(reference, common, "reference")
    # The alignment's inliers are frames a reported criterion calls right: within 5% of the scene,
    # or, in metres, within 5 cm where that is more (a camera turning on the spot spans a few cm,
    # and 5% of it would leave a handful of inliers to fit the alignment to).
    threshold = ALIGN_CENTRE_SHARE
    if metric_reference:
        threshold = max(threshold, METRIC_CENTRE_M / max(scene_size(ref_c2w), 1e-12))
    similarity, _ = align_similarity(est_c2w, ref_c2w, centre_threshold=threshold)
    size = scene_size(_stack_poses(reference, list(reference), "reference"))

    rot_deg, abs_err = pose_errors(est_c2w, ref_c2w, similarity)
    per_frame = {name: (np.inf, np.inf, np.inf) for name in reference}
    per_frame.update((name, (float(r), float(a / size), float(a))) for name, r, a in zip(common, rot_deg, abs_err))
    rot, rel, absolute = (np.array(column) for column in zip(*per_frame.values()))

    def share(max_rot: float, centre_err: np.ndarray, max_centre: float) -> float:
        return float(np.mean((rot < max_rot) & (centre_err < max_centre)))

    combined = np.maximum(rot, 100.0 * rel)
    return PoseMetrics(
        num_reference=len(reference),
        num_registered=len(common),
        registration_rate=len(common) / len(reference),
        median_rotation_deg=float(np.median(rot)),
        median_centre_error=float(np.median(rel)),
        median_centre_error_abs=float(np.median(absolute)),
        share_5deg_5pct=share(5.0, rel, 0.05),
        share_2deg_2pct=share(2.0, rel, 0.02),
        share_5cm_5deg=share(5.0, absolute, 0.05) if metric_reference else None,
        auc_5=pose_auc(combined, 5.0),
        auc_10=pose_auc(combined, 10.0),
        per_frame=per_frame,
        similarity=similarity,
    )


def _stack_poses(poses: dict[str, np.ndarray], names: list[str], what: str) -> np.ndarray:
    """Poses of `names` from a name -> (4, 4) dict as one (N, 4, 4) float64 array."""
    stacked = np.asarray([poses[name] for name in names], dtype=np.float64)
    if stacked.shape[1:] != (4, 4):
        raise ValueError(f"{what} poses must be 4x4 camera-to-world matrices, got shape {stacked.shape[1:]}")
    return stacked
