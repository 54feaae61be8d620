"""Keypoint matchers' caches stay bounded in memory, and the two-view RANSAC stops when it is sure
(ace0_core.sfm.matching, ace0_core.common.features)."""

import numpy as np
import poselib
import torch
from scipy.spatial.transform import Rotation

from ace0_core.common.features import FeatureCache
from ace0_core.common.geometry import rotation_angle_deg
from ace0_core.sfm.matching import (
    RANSAC_MIN_ITERATIONS,
    KeypointMatcher,
    SiftMatcher,
    ransac_options,
    tracks_from_matches,
)


def test_feature_cache_spills_to_disk_and_gives_back_the_same_tensors():
    cache = FeatureCache(max_bytes=3000, dtype=torch.float32)
    tensors = [torch.randn(10, 30) for _ in range(5)]  # 1200 bytes each: two fit in memory
    for i, tensor in enumerate(tensors):
        cache.put(i, tensor)
    assert len(cache) == 5 and len(cache._memory) == 2 and cache._bytes <= 3000
    assert all(torch.equal(cache.get(i), tensors[i]) for i in range(5))  # exact: float32 kept
    assert cache._bytes <= 3000
    cache.close()


def test_matchers_keep_descriptors_within_their_budget(synthetic_scene, encode):
    scene, folder = synthetic_scene(6, 320, 240, trajectory="orbit", seed=4, arc_deg=60)
    images = encode(folder, short_side=240)
    for make in (lambda b: SiftMatcher(), lambda b: KeypointMatcher(max_cache_bytes=b)):
        free = make(1 << 30)
        first = [free.keypoints(images, i) for i in range(6)]
        one_image = max(d.nbytes for _, d in first)
        bounded = make(1 << 30)
        bounded._descriptors.max_bytes = 2 * one_image  # room for two images' descriptors
        again = [bounded.keypoints(images, i) for i in range(6)]
        assert bounded._descriptors._bytes <= 2 * one_image and len(bounded._descriptors._memory) <= 2
        for (p1, d1), (p2, d2) in zip(first, again):
            assert torch.equal(p1, p2) and torch.equal(d1, d2)
        # Matching reads spilled descriptors back: the same matches as with everything in memory.
        assert all(
            np.array_equal(a, b) for a, b in zip(free.match_indices(images, 0, 5), bounded.match_indices(images, 0, 5))
        )

        # Pixel positions need no descriptors: looking them up reads nothing back from disk.
        spilled = set(bounded._descriptors._on_disk)
        for i in range(6):
            assert np.array_equal(bounded.pixels(images, i, np.arange(3)), free.pixels(images, i, np.arange(3)))
        assert bounded._descriptors._on_disk == spilled


def test_descriptor_similarity_is_computed_once_and_shared(synthetic_scene, encode):
    scene, folder = synthetic_scene(6, 320, 240, trajectory="orbit", seed=4, arc_deg=60)
    images = encode(folder, short_side=240)
    sims = images.similarity()
    desc = np.stack([images.descriptor(i) for i in range(6)])
    expected = desc @ desc.T
    off = ~np.eye(6, dtype=bool)
    assert np.allclose(sims[off], expected[off]) and np.all(np.isneginf(np.diag(sims)))
    # Neighbouring orbit views are the most alike; the matrix is read-only and shared by a copy with
    # other intrinsics (the calibrated focal), so it is computed once per image set.
    assert int(np.argmax(sims[0])) == 1
    assert not sims.flags.writeable
    assert images.with_source(images.source).similarity() is sims


def _two_views(inlier_share: float, count: int = 400, seed: int = 0):
    """Matches (pixels in two 640x480 views, 500 px focal, 15 deg and a sideways step apart) with the
    given share of true correspondences, the rest random pixels; and the second view's rotation."""
    rng = np.random.default_rng(seed)
    points = np.c_[rng.uniform(-2, 2, (count, 2)), rng.uniform(4, 8, count)]
    rotation = Rotation.from_euler("y", 15, degrees=True).as_matrix()
    translation = np.array([-1.0, 0.1, 0.2])
    project = lambda p: 500 * p[:, :2] / p[:, 2:] + [320, 240]
    x1, x2 = project(points), project(points @ rotation.T + translation)
    outliers = rng.random(count) > inlier_share
    x2[outliers] = rng.uniform([0, 0], [640, 480], (int(outliers.sum()), 2))
    return x1, x2, rotation, ~outliers


def test_ransac_stops_as_soon_as_a_clean_pair_is_certain_and_runs_on_where_it_is_not():
    camera = {"model": "SIMPLE_PINHOLE", "width": 640, "height": 480, "params": [500.0, 320.0, 240.0]}
    x1, x2, rotation, inliers = _two_views(0.9)
    pose, info = poselib.estimate_relative_pose(x1, x2, camera, camera, ransac_options(max_epipolar_error=1.0), {})
    # Above the floor the adaptive stop decides: far fewer samples than poselib's default floor of 1000,
    # and every true correspondence kept, the rotation exact.
    assert RANSAC_MIN_ITERATIONS <= info["iterations"] < 1000
    assert np.asarray(info["inliers"])[inliers].all()
    assert rotation_angle_deg(np.asarray(pose.R), rotation) < 0.1
    # A pair with a fifth of its matches right is not stopped by the floor: it runs to the cap's order.
    x1, x2, rotation, inliers = _two_views(0.2, seed=1)
    _, info = poselib.estimate_relative_pose(x1, x2, camera, camera, ransac_options(max_epipolar_error=1.0), {})
    assert info["iterations"] > 10 * RANSAC_MIN_ITERATIONS
    assert np.asarray(info["inliers"])[inliers].mean() > 0.95


class _FixedKeypoints(KeypointMatcher):
    """Keypoint k of image i at pixel (k, i): no images needed."""

    def __init__(self, counts: dict[int, int]) -> None:
        super().__init__()
        self.counts = counts

    def points(self, images, index):
        return torch.zeros(self.counts[index], 2)

    def pixels(self, images, index, keypoints):
        return np.stack([np.asarray(keypoints, float), np.full(len(keypoints), float(index))], axis=1)


def test_a_track_that_meets_an_image_twice_loses_that_image_not_the_track():
    # Images 0-3. Track one: keypoint 0 of every image, and a doubtful match that also joins
    # keypoint 1 of image 0 (the track sees image 0 twice). Track two: keypoint 2 of 0-3, clean.
    # Track three: 3 of image 1 matched to 3 and 4 of image 0: with image 0 gone one image is left.
    matcher = _FixedKeypoints({0: 5, 1: 5, 2: 5, 3: 5})
    m = lambda *rows: np.array(rows, dtype=np.int64)
    matches = {
        (0, 1): m([0, 0], [2, 2], [3, 3]),
        (1, 2): m([0, 0], [2, 2]),
        (2, 3): m([0, 0], [2, 2]),
        (3, 0): m([0, 1]),
        (1, 0): m([3, 4]),
    }
    track, image, uv = tracks_from_matches(None, matcher, matches)
    observed = {(int(t), int(i), int(u)) for t, i, u in zip(track, image, uv[:, 0])}
    tracks = {}
    for t, i, k in observed:
        tracks.setdefault(t, set()).add((i, k))
    assert sorted(map(sorted, tracks.values())) == [
        [(0, 2), (1, 2), (2, 2), (3, 2)],  # the clean track, whole
        [(1, 0), (2, 0), (3, 0)],  # the doubtful one without image 0 (the old rule dropped it whole)
    ]
    assert np.array_equal(uv[:, 1], image)  # each observation's pixel is its own image's
    assert set(np.unique(track)) == {0, 1}  # ids relabelled densely


def test_tracks_that_all_fall_apart_give_none():
    matcher = _FixedKeypoints({0: 2, 1: 1})
    assert tracks_from_matches(None, matcher, {(0, 1): np.array([[0, 0], [1, 0]])}) is None
