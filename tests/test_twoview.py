"""The two-view check of new registrations (a wrong rotation is turned to the two-view one, a right one is kept) and registration from keypoint matches."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from ace0_core.common.encoder import cell_centers
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics, camera_centers, invert_pose, rotation_angle_deg
from ace0_core.sfm.matching import KeypointMatcher
from ace0_core.twoview import TwoViewCheckConfig, TwoViewChecker, translation_for_rotation


def test_translation_for_a_known_rotation_is_exact_and_ignores_outliers():
    rng = np.random.default_rng(0)
    k = Intrinsics.centered(300.0, 320, 240)
    rotation = Rotation.from_rotvec([0.1, -0.3, 0.05]).as_matrix()
    t = np.array([0.3, -0.2, 1.5])
    points = rng.uniform([-1, -1, 2], [1, 1, 4], size=(200, 3))
    cam = points @ rotation.T + t
    pixels = cam[:, :2] / cam[:, 2:] * 300.0 + np.array([160.0, 120.0])
    pixels[:40] += rng.uniform(30, 80, size=(40, 2))  # 20% gross outliers
    got = translation_for_rotation(rotation, pixels, points, k, max_error_px=5.0)
    assert got is not None
    solved, inliers = got
    assert inliers == 160
    assert np.allclose(solved, t, atol=1e-8)


class _TrueCoordinates(torch.nn.Module):
    """A head that predicts each cell centre's true scene coordinate (from the synthetic depth)."""

    def __init__(self, scene, images: EncodedImages):
        super().__init__()
        self.scene, self.images = scene, images

    def predict_map(self, feats: torch.Tensor) -> torch.Tensor:
        index = next(i for i in range(len(self.images)) if torch.equal(self.images.features(i), feats))
        centres = cell_centers(feats.shape[1], feats.shape[2], self.images.encoder.stride)
        x, y = np.floor(centres).astype(int).T
        return torch.from_numpy(self.scene.point_at(index, x, y)).float()


@pytest.fixture(scope="module")
def orbit(synthetic_scene, encode):
    """6 views along 40 deg of an orbit at their true focal (320x240, 400 px)."""
    scene, folder = synthetic_scene(6, 320, 240, trajectory="orbit", seed=3, arc_deg=40, focal=400.0)
    return scene, encode(folder, short_side=240, scene=scene)


def test_a_registration_off_in_rotation_is_corrected_a_right_one_kept(orbit):
    scene, images = orbit
    poses = scene.c2w.copy()
    # Image 3 as a bent registration: turned 12 deg about its vertical axis and pulled towards image 2.
    off = poses[3].copy()
    off[:3, :3] = off[:3, :3] @ Rotation.from_euler("y", 12, degrees=True).as_matrix()
    off[:3, 3] = 0.7 * off[:3, 3] + 0.3 * poses[2, :3, 3]
    poses[3] = off
    checker = TwoViewChecker(KeypointMatcher(), TwoViewCheckConfig(min_inliers=60))
    result = checker.check(_TrueCoordinates(scene, images), images, poses, np.array([3, 4]), np.array([0, 1, 2]), 1.0)
    print(result.describe(), result.disagreement_deg)

    assert result.corrected.tolist() == [True, False]
    assert result.disagreement_deg[0] == pytest.approx(12.0, abs=2.0)
    assert result.disagreement_deg[1] < 2.0
    rotation_error = rotation_angle_deg(invert_pose(result.poses[0])[:3, :3], invert_pose(scene.c2w[3])[:3, :3])
    assert rotation_error < 1.0
    baseline = np.linalg.norm(camera_centers(scene.c2w[[2]]) - camera_centers(scene.c2w[[3]]))
    assert np.linalg.norm(camera_centers(result.poses[[0]]) - camera_centers(scene.c2w[[3]])) < 0.1 * baseline
    assert np.array_equal(result.poses[1], scene.c2w[4])
    assert "1 of 2 new registrations" in result.describe()


def test_too_few_verified_matches_leave_the_registration_alone(orbit):
    scene, images = orbit
    poses = scene.c2w.copy()
    poses[3, :3, :3] = poses[3, :3, :3] @ Rotation.from_euler("y", 12, degrees=True).as_matrix()
    checker = TwoViewChecker(KeypointMatcher(), TwoViewCheckConfig(min_inliers=100000))
    result = checker.check(_TrueCoordinates(scene, images), images, poses, np.array([3]), np.array([0, 1, 2]), 1.0)
    assert not result.corrected.any() and np.isnan(result.disagreement_deg).all()
    assert np.array_equal(result.poses[0], poses[3])


def test_images_the_head_cannot_register_are_posed_from_matches_to_mapped_images(orbit):
    scene, images = orbit
    poses = scene.c2w.copy()
    poses[[4, 5]] = np.eye(4)  # unregistered: no pose yet
    checker = TwoViewChecker(KeypointMatcher(), TwoViewCheckConfig(min_inliers=60))
    found = checker.register(
        _TrueCoordinates(scene, images), images, poses, np.array([4, 5]), np.array([0, 1, 2, 3]), 1.0
    )
    assert found.posed.all() and (found.support >= 30).all()
    baseline = np.linalg.norm(camera_centers(scene.c2w[[3]]) - camera_centers(scene.c2w[[4]]))
    for q, index in enumerate([4, 5]):
        truth = invert_pose(scene.c2w[index])[:3, :3]
        assert rotation_angle_deg(invert_pose(found.poses[q])[:3, :3], truth) < 1.0
        assert np.linalg.norm(camera_centers(found.poses[[q]]) - camera_centers(scene.c2w[[index]])) < 0.1 * baseline

    strict = TwoViewChecker(KeypointMatcher(), TwoViewCheckConfig(min_inliers=100000))
    none = strict.register(
        _TrueCoordinates(scene, images), images, poses, np.array([4, 5]), np.array([0, 1, 2, 3]), 1.0
    )
    assert not none.posed.any() and (none.support == 0).all() and np.array_equal(none.poses, poses[[4, 5]])
