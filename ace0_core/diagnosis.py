"""Checks of a reconstruction as a whole, and why each image that is not reliably posed failed.

A reconstruction can register every image and still be wrong: a turntable's still room instead
of its turning object, a focal the SIFT tracks reject. These checks run before the poses are
written as reliable; what they find is said in plain words, with what to do.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STILL_ROTATION_DEG = 2.0
"""Cameras whose viewing directions spread less than this (90th percentile from their mean) ...
(the least of the shared scenes' references: 7 deg, a small-baseline desk video)"""

STILL_BASELINE = 0.05
"""... and whose centres spread less than this share of the scene's depth stand still: their images
can only change because the subject moved (a turntable)."""

SPOT_BASELINE = 0.01
"""Cameras that turn but whose centres spread less than this share of the scene's depth turn on the
spot: without parallax, the scene's depth is not observed (a hand-held video turning on the spot
moves about 10%)."""

FOCAL_REJECTED = 1.5
"""The polish's tracks reject a focal they would move by more than this factor at a lower error."""

LOW_TEXTURE_SHARE = 0.25
"""An image with fewer keypoints than this share of the collection's median has too little texture."""


@dataclass(frozen=True)
class CameraMotion:
    """How far the posed cameras move and turn."""

    baseline: float
    """The largest distance between two camera centres over the scene's median depth."""
    rotation_deg: float
    """The 90th percentile angle between a camera's viewing direction and their mean."""


def camera_motion(c2w: np.ndarray, points: np.ndarray) -> CameraMotion | None:
    """The motion of cameras `c2w` (N, 4, 4) around `points` (P, 3) (their depth: the median over the
    cameras of the points' median depth in front of them); None with fewer than 3 cameras or no points."""
    if len(c2w) < 3 or len(points) == 0:
        return None
    centres, forward = c2w[:, :3, 3], c2w[:, :3, 2]
    sample = points[:: max(1, len(points) // 5000)]
    depth = np.einsum("npk,nk->np", sample[None] - centres[:, None], forward)  # (N, P)
    depths = [np.median(d[d > 0]) for d in depth if (d > 0).any()]
    if not depths:
        return None
    span = np.linalg.norm(centres[:, None] - centres[None], axis=2).max()
    mean = forward.mean(axis=0)
    mean /= max(np.linalg.norm(mean), 1e-12)
    angles = np.degrees(np.arccos(np.clip(forward @ mean, -1.0, 1.0)))
    return CameraMotion(float(span / np.median(depths)), float(np.percentile(angles, 90)))


def still_cameras(motion: CameraMotion | None, masked: bool) -> str | None:
    """The problem, in words, when the cameras barely move while their images change; None otherwise."""
    if motion is None:
        return None
    seen = f"the cameras move {motion.baseline:.1%} of the scene's depth and turn {motion.rotation_deg:.1f} deg"
    if motion.rotation_deg < STILL_ROTATION_DEG and motion.baseline < STILL_BASELINE:
        what = (
            f"{seen} while the images change: the subject moved in front of a still camera (a turntable?), "
            "and the still background was reconstructed, not the subject"
        )
    elif motion.baseline < SPOT_BASELINE:
        what = f"{seen}: the camera turned on the spot, and without parallax the scene's depth is not observed"
    else:
        return None
    fix = (
        "check that the masks leave out all of the still background"
        if masked
        else "give --masks with one mask per image that keeps only the subject"
    )
    return f"{what}; these poses are not reliable: {fix}"


def focal_rejected(tracks_scale: float) -> str | None:
    """The problem, in words, when the polish's SIFT tracks reject the focal (`FOCAL_REJECTED`); None otherwise."""
    if max(tracks_scale, 1.0 / tracks_scale) <= FOCAL_REJECTED:
        return None
    return (
        f"the SIFT tracks reject the focal: refined on them it would move x{tracks_scale:.2f} at a lower error, so "
        "the poses were found with a wrong camera and are not reliable: give the focal with --focal (in pixels of "
        "the original images) if you know it"
    )


def failure_reason(
    keypoints: int,
    median_keypoints: float,
    posed: bool,
    part_size: int,
    overlaps: bool,
    inliers: float,
    thresholds: tuple[float, float],
) -> str:
    """Why one image is not reliably posed, in one line.

    keypoints: its keypoint count, against the collection's `median_keypoints`; posed: it has a pose
    (not reliable); part_size: the size of the separate part it belongs to (0: none); overlaps: it has
    verified matches with a reliably posed image; inliers: its last registration's inlier count;
    thresholds: (register, reliable) inlier thresholds for it.
    """
    register, reliable = thresholds
    if posed:
        return f"registered with {inliers:.0f} inliers, below the {reliable:.0f} a reliable pose needs"
    if part_size:
        return f"a separate part: {part_size} images that share verified matches only among themselves"
    if keypoints < LOW_TEXTURE_SHARE * median_keypoints:
        return f"too little texture, or blur: {keypoints} keypoints (the collection's median: {median_keypoints:.0f})"
    if not overlaps:
        return "no overlap with any posed image: no verified matches with one among its most similar images"
    return f"registration below the threshold: {inliers:.0f} inliers, {register:.0f} needed"


FAILURES_SHOWN = 20
"""Lines of a failure table on the console; stats.json has them all."""


def failure_lines(failures: dict[str, str], more: str) -> list[str]:
    """The failure table for the console: a heading, one line per image (the first `FAILURES_SHOWN`),
    and where `more` (e.g. the stats.json path) lists the rest; no lines without failures."""
    if not failures:
        return []
    shown = list(failures.items())[:FAILURES_SHOWN]
    width = max(len(name) for name, _ in shown)
    lines = [f"not reliably posed ({len(failures)}):"] + [f"  {name:<{width}}  {why}" for name, why in shown]
    if len(failures) > len(shown):
        lines.append(f"  ... and {len(failures) - len(shown)} more, see {more} (failures)")
    return lines
