"""Pose evaluation on synthetic cameras with known answers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ace0_core.common.evaluation import (
    Similarity,
    align_similarity,
    evaluate_poses,
    pose_auc,
    pose_errors,
    scene_size,
)
from ace0_core.common.geometry import camera_centers, make_pose, quaternion_to_rotation, rotation_angle_deg

# rotation_angle_deg goes through arccos, whose slope at 0 turns round-off of 1e-16 into ~1e-6 deg.
ROT_EXACT_DEG = 1e-5


def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    return quaternion_to_rotation(rng.normal(size=(n, 4)))


def random_poses(rng: np.random.Generator, n: int, spread: float = 3.0) -> np.ndarray:
    return make_pose(random_rotations(rng, n), rng.uniform(-spread, spread, size=(n, 3)))


def random_similarity(rng: np.random.Generator) -> Similarity:
    return Similarity(float(rng.uniform(0.1, 10.0)), random_rotations(rng, 1)[0], rng.normal(scale=5.0, size=3))


def perturb(rng: np.random.Generator, c2w: np.ndarray, rot_deg: float, centre: float) -> np.ndarray:
    """Poses with a random rotation of exactly `rot_deg` and a centre shift of exactly `centre`."""
    axes = rng.normal(size=(len(c2w), 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    half = np.radians(rot_deg) / 2.0
    noise = quaternion_to_rotation(np.concatenate([np.full((len(c2w), 1), np.cos(half)), np.sin(half) * axes], 1))
    shifts = rng.normal(size=(len(c2w), 3))
    shifts *= centre / np.linalg.norm(shifts, axis=1, keepdims=True)
    return make_pose(c2w[:, :3, :3] @ noise, camera_centers(c2w) + shifts)


def assert_same_similarity(found: Similarity, true: Similarity, tol: float) -> None:
    assert found.scale == pytest.approx(true.scale, rel=tol)
    np.testing.assert_allclose(found.rotation, true.rotation, atol=tol)
    np.testing.assert_allclose(found.translation, true.translation, atol=tol * max(1.0, np.abs(true.translation).max()))


# --- Similarity ----------------------------------------------------------------------------


def test_similarity_keeps_poses_rigid_and_inverts():
    rng = np.random.default_rng(1)
    sim = random_similarity(rng)
    poses = random_poses(rng, 8)
    moved = sim.apply_to_poses(poses)

    rot = moved[:, :3, :3]
    np.testing.assert_allclose(rot @ np.swapaxes(rot, 1, 2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)
    np.testing.assert_array_equal(moved[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (8, 4)))
    np.testing.assert_allclose(camera_centers(moved), sim.apply_to_points(camera_centers(poses)), atol=1e-12)
    # A point seen by a camera keeps its camera coordinates up to the scale.
    point = rng.normal(size=3)
    local = np.linalg.solve(poses[0][:3, :3], point - poses[0][:3, 3])
    local_moved = np.linalg.solve(moved[0][:3, :3], sim.apply_to_points(point) - moved[0][:3, 3])
    np.testing.assert_allclose(local_moved, sim.scale * local, atol=1e-9)

    np.testing.assert_allclose(sim.inverse().apply_to_poses(moved), poses, atol=1e-9)
    np.testing.assert_allclose(sim.inverse().inverse().translation, sim.translation, atol=1e-12)


# --- align_similarity ----------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(5))
def test_recovers_random_similarity_exactly(seed):
    rng = np.random.default_rng(seed)
    true = random_similarity(rng)
    est = random_poses(rng, 30)
    ref = true.apply_to_poses(est)

    found, inliers = align_similarity(est, ref)

    assert inliers.all()
    assert_same_similarity(found, true, 1e-9)
    rot_deg, centre_dist = pose_errors(est, ref, found)
    assert rot_deg.max() < ROT_EXACT_DEG
    assert centre_dist.max() < 1e-9 * scene_size(ref)


def test_tolerates_30_percent_outliers():
    rng = np.random.default_rng(7)
    n, n_bad = 60, 18
    true = random_similarity(rng)
    est_clean = random_poses(rng, n)
    ref = true.apply_to_poses(est_clean)
    est_noisy = perturb(rng, est_clean, rot_deg=0.2, centre=0.002 * scene_size(est_clean))
    bad = np.zeros(n, dtype=bool)
    bad[rng.choice(n, n_bad, replace=False)] = True
    est = np.where(bad[:, None, None], random_poses(rng, n), est_noisy)

    found, inliers = align_similarity(est, ref)

    np.testing.assert_array_equal(inliers, ~bad)
    assert found.scale == pytest.approx(true.scale, rel=2e-3)
    assert rotation_angle_deg(found.rotation, true.rotation) < 0.1
    assert np.linalg.norm(found.translation - true.translation) < 2e-3 * scene_size(ref)

    names = [f"frame_{i:03d}" for i in range(n)]
    metrics = evaluate_poses(dict(zip(names, est)), dict(zip(names, ref)))
    assert metrics.registration_rate == 1.0
    assert metrics.share_5deg_5pct == pytest.approx(1 - n_bad / n)
    assert metrics.median_rotation_deg < 1.0


@pytest.mark.parametrize("constant_orientation", [False, True])
def test_straight_line_trajectory(constant_orientation):
    rng = np.random.default_rng(3)
    n = 25
    direction = rng.normal(size=3)
    centres = rng.normal(size=3) + np.linspace(-2.0, 5.0, n)[:, None] * direction / np.linalg.norm(direction)
    rotations = np.repeat(random_rotations(rng, 1), n, axis=0) if constant_orientation else random_rotations(rng, n)
    est = make_pose(rotations, centres)
    true = random_similarity(rng)
    ref = true.apply_to_poses(est)

    found, inliers = align_similarity(est, ref)

    assert inliers.all()
    assert_same_similarity(found, true, 1e-9)


def test_alignment_is_deterministic_given_seed():
    rng = np.random.default_rng(11)
    est = random_poses(rng, 80)  # more pairs than iterations: random sampling
    ref = perturb(rng, random_similarity(rng).apply_to_poses(est), rot_deg=1.0, centre=0.05)
    a, mask_a = align_similarity(est, ref, rng_seed=4, iterations=20)
    b, mask_b = align_similarity(est, ref, rng_seed=4, iterations=20)
    assert a.scale == b.scale
    np.testing.assert_array_equal(a.rotation, b.rotation)
    np.testing.assert_array_equal(mask_a, mask_b)


def test_degenerate_inputs_raise():
    rng = np.random.default_rng(5)
    poses = random_poses(rng, 4)
    with pytest.raises(ValueError, match="at least 2 frames"):
        align_similarity(poses[:1], poses[:1])
    with pytest.raises(ValueError, match="equal shape"):
        align_similarity(poses[:3], poses)
    same_centre = make_pose(poses[:, :3, :3], np.zeros((4, 3)))
    with pytest.raises(ValueError, match="reference camera centres are identical"):
        align_similarity(poses, same_centre)
    with pytest.raises(ValueError, match="positive scale"):
        align_similarity(same_centre, poses)


# --- pose_auc ------------------------------------------------------------------------------


def test_auc_matches_integrated_recall_curve():
    rng = np.random.default_rng(2)
    errors = np.concatenate([rng.exponential(3.0, size=200), [np.inf] * 20, [0.0] * 5])
    for threshold in (5.0, 10.0):
        taus = np.linspace(0.0, threshold, 20_001)
        recall = (errors[None, :] < taus[:, None]).mean(axis=1)
        slow = np.trapz(recall, taus) / threshold
        assert pose_auc(errors, threshold) == pytest.approx(slow, abs=1e-4)
    assert pose_auc(np.zeros(3), 5.0) == 1.0
    assert pose_auc(np.full(3, np.inf), 5.0) == 0.0


# --- evaluate_poses ------------------------------------------------------------------------


def symmetric_reference(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    """Poses whose centres come in antipodal pairs at `radius`: scene size exactly `radius`."""
    dirs = rng.normal(size=(n // 2, 3))
    dirs *= radius / np.linalg.norm(dirs, axis=1, keepdims=True)
    return make_pose(random_rotations(rng, n), np.concatenate([dirs, -dirs]))


def test_perfect_estimate_scores_full_marks():
    rng = np.random.default_rng(0)
    ref = random_poses(rng, 20)
    est = random_similarity(rng).inverse().apply_to_poses(ref)
    names = [f"{i}.jpg" for i in range(20)]

    metrics = evaluate_poses(dict(zip(names, est)), dict(zip(names, ref)), metric_reference=True)

    assert (metrics.num_reference, metrics.num_registered, metrics.registration_rate) == (20, 20, 1.0)
    assert metrics.share_5deg_5pct == metrics.share_2deg_2pct == metrics.share_5cm_5deg == 1.0
    assert metrics.auc_5 == pytest.approx(1.0, abs=1e-6)
    assert metrics.auc_10 == pytest.approx(1.0, abs=1e-6)
    assert metrics.median_rotation_deg < ROT_EXACT_DEG
    assert metrics.median_centre_error < 1e-9 and metrics.median_centre_error_abs < 1e-9


def test_missing_frames_count_as_failures():
    rng = np.random.default_rng(9)
    n = 20
    ref = symmetric_reference(rng, n, radius=0.5)
    names = [f"img_{i:02d}.png" for i in range(n)]
    est = dict(zip(names, random_similarity(rng).apply_to_poses(ref)))
    reference = dict(zip(names, ref))
    posed = names[:14]  # 6 of 20 missing

    metrics = evaluate_poses({k: est[k] for k in posed}, reference)

    assert (metrics.num_reference, metrics.num_registered) == (20, 14)
    assert metrics.registration_rate == pytest.approx(0.7)
    assert metrics.share_5deg_5pct == pytest.approx(0.7)
    assert metrics.share_2deg_2pct == pytest.approx(0.7)
    assert metrics.auc_5 == pytest.approx(0.7, abs=1e-6)
    assert metrics.share_5cm_5deg is None
    assert metrics.median_rotation_deg < ROT_EXACT_DEG  # 14 of 20 perfect: the median is finite
    assert all(metrics.per_frame[k] == (np.inf, np.inf, np.inf) for k in names[14:])
    assert metrics.per_frame[names[0]][1] < 1e-9

    few = evaluate_poses({k: est[k] for k in names[:9]}, reference)  # more than half missing
    assert few.median_rotation_deg == few.median_centre_error == few.median_centre_error_abs == np.inf
    assert few.share_5deg_5pct == pytest.approx(9 / 20)

    with pytest.raises(ValueError, match="only 1 of 20"):
        evaluate_poses({names[0]: est[names[0]]}, reference)


def test_metric_share_uses_absolute_centre_error():
    rng = np.random.default_rng(4)
    n = 20
    ref = symmetric_reference(rng, n, radius=0.5)  # 5% of the scene is 2.5 cm
    names = [f"{i}" for i in range(n)]
    est = ref.copy()
    est[0, :3, 3] += [0.04, 0.0, 0.0]  # 4 cm = 8% of the scene: metric inlier, relative failure
    est[1, :3, 3] += [0.0, 0.07, 0.0]  # 7 cm: fails both
    est = random_similarity(rng).apply_to_poses(est)

    metrics = evaluate_poses(dict(zip(names, est)), dict(zip(names, ref)), metric_reference=True)

    assert scene_size(ref) == pytest.approx(0.5)
    # Frame 0 is within 5 cm, so it also supports the alignment, which it pulls by a few millimetres.
    assert metrics.per_frame["0"][2] == pytest.approx(0.04, abs=0.005)
    assert metrics.per_frame["0"][1] == pytest.approx(0.08, abs=0.01)
    assert metrics.per_frame["1"][2] == pytest.approx(0.07, abs=0.005)
    assert metrics.share_5cm_5deg == pytest.approx(19 / 20)
    assert metrics.share_5deg_5pct == pytest.approx(18 / 20)
    # On the AUC scale (the larger of the rotation in degrees and 100 x the relative centre error)
    # frame 0 scores about 8 and frame 1 about 14, the rest near 0 (the alignment frame 0 pulls
    # leaves them a few tenths): AUC@10 just under (18 + 0.2) / 20.
    combined = [max(r, 100 * rel) for r, rel, _ in metrics.per_frame.values()]
    assert metrics.auc_10 == pytest.approx(np.mean(np.clip(1 - np.array(combined) / 10, 0, 1)))
    assert 0.8 < metrics.auc_10 < 18.2 / 20


def test_a_metric_scene_of_a_few_centimetres_is_aligned_on_its_5cm_inliers():
    """A camera turning on the spot (centres within a few cm, like tum_fr1_rpy), estimated with a
    smooth bend of up to 2.5 cm and 3 deg: 5% of the scene is 1.5 mm, which few frames meet, and an
    alignment fit to those few tilts the rest; fit to the frames within 5 cm, every frame counts."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 300)
    turn = Rotation.from_rotvec(np.c_[0.6 * np.sin(6 * t), 0.8 * np.sin(4 * t), 0.3 * np.cos(5 * t)]).as_matrix()
    ref = make_pose(turn, 0.03 * np.c_[np.sin(7 * t), np.cos(5 * t), np.sin(3 * t)])
    bend = Rotation.from_rotvec(np.radians(3) * np.c_[np.sin(2 * t), np.cos(3 * t), t]).as_matrix()
    est = make_pose(ref[:, :3, :3] @ bend, camera_centers(ref) + 0.025 * np.c_[np.sin(3 * t + 1), t**2, np.cos(2 * t)])
    est = random_similarity(rng).apply_to_poses(perturb(rng, est, rot_deg=0.5, centre=0.005))
    names = [f"{i}" for i in range(len(t))]
    assert scene_size(ref) < 0.05
    metrics = evaluate_poses(dict(zip(names, est)), dict(zip(names, ref)), metric_reference=True)
    assert metrics.share_5cm_5deg > 0.97, metrics.summary()
    # Aligned on 5% of the scene instead (the relative criterion), a third of the frames fail.
    relative, inliers = align_similarity(est, ref)
    rot, centre = pose_errors(est, ref, relative)
    assert inliers.sum() < 0.15 * len(t) and np.mean((rot < 5) & (centre < 0.05)) < 0.8


def test_to_dict_is_json_and_summary_is_one_line():
    rng = np.random.default_rng(6)
    ref = random_poses(rng, 10)
    names = [str(i) for i in range(10)]
    metrics = evaluate_poses(dict(zip(names[:4], ref[:4])), dict(zip(names, ref)))

    data = json.loads(json.dumps(metrics.to_dict(), allow_nan=False))
    assert data["median_rotation_deg"] is None
    assert data["per_frame"]["9"] == [None, None, None]
    assert data["share_5cm_5deg"] is None
    assert data["registration_rate"] == pytest.approx(0.4)
    assert data["similarity"]["scale"] == pytest.approx(1.0)

    line = metrics.summary()
    assert "\n" not in line and "4/10" in line and "inf" not in line and "undefined" in line
