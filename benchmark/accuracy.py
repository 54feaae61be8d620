"""Pose accuracy of a method against a scene's reference, also when nothing can be aligned."""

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
