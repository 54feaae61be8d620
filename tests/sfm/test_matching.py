"""Keypoint matchers' caches stay bounded in memory (ace0_core.sfm.matching, ace0_core.common.features)."""

import numpy as np
import torch

from ace0_core.common.features import FeatureCache
from ace0_core.sfm.matching import KeypointMatcher, SiftMatcher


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
