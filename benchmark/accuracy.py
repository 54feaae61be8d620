"""Pose accuracy of a method against a scene's reference, also when nothing can be aligned, and
how closely two methods agree with each other."""

from __future__ import annotations

import numpy as np

from ace0_core.common.evaluation import PoseMetrics, Similarity, evaluate_poses


def pose_accuracy(
    estimate: dict[str, np.ndarray], reference: dict[str, np.ndarray], metric: bool
) -> tuple[PoseMetrics, str | None]:
    """`evaluate_poses`, or, where no similarity can be fit (fewer than 2 reference frames
    posed, degenerate centres), the metrics of a method that got every frame wrong.

    Returns (metrics, None) or (all-failed metrics, why the alignment failed).
    """
    try:
        return evaluate_poses(estimate, reference, metric_reference=metric), None
    except ValueError as err:
        reason = str(err)
    registered = sum(1 for name in reference if name in estimate)
    return PoseMetrics(
        num_reference=len(reference),
        num_registered=registered,
        registration_rate=registered / len(reference),
        median_rotation_deg=np.inf,
        median_centre_error=np.inf,
        median_centre_error_abs=np.inf,
        share_5deg_5pct=0.0,
        share_2deg_2pct=0.0,
        share_5cm_5deg=0.0 if metric else None,
        auc_5=0.0,
        auc_10=0.0,
        per_frame={name: (np.inf, np.inf, np.inf) for name in reference},
        similarity=Similarity(1.0, np.eye(3), np.zeros(3)),
    ), reason


def method_agreement(first: dict[str, np.ndarray], second: dict[str, np.ndarray]) -> dict | None:
    """How closely two methods' poses (name -> camera-to-world) agree on the frames both posed.

    `first` is aligned to `second` by the same robust similarity as against a reference
    (`evaluate_poses`); centre differences are shares of `second`'s scene size. Where two
    methods agree with each other far more closely than either does with the reference, the
    error they have in common lies in the reference or in a bias both methods share.

    Returns None where fewer than 2 frames are common or no similarity can be fit, else
    {"num_common", "median_rotation_deg", "median_centre_error", "share_2deg_2pct", "share_5deg_5pct"}
    (shares of the common frames).
    """
    common = sorted(set(first) & set(second))
    try:
        metrics = evaluate_poses({n: first[n] for n in common}, {n: second[n] for n in common})
    except ValueError:
        return None
    return {
        "num_common": len(common),
        "median_rotation_deg": metrics.median_rotation_deg,
        "median_centre_error": metrics.median_centre_error,
        "share_2deg_2pct": metrics.share_2deg_2pct,
        "share_5deg_5pct": metrics.share_5deg_5pct,
    }
