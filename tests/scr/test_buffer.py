"""The training buffer's per-image cache: adaptive shares, bounded memory, independence of build order."""

from dataclasses import replace

import torch

from ace0_core.scr.buffer import BufferConfig, TrainingBufferCache


def _same(a, b) -> bool:
    return torch.equal(a.features, b.features) and torch.equal(a.pixels, b.pixels)


def test_cache_keeps_only_the_share_of_the_largest_set_and_resamples_when_it_shrinks(synthetic_scene, encode):
    scene, folder = synthetic_scene(6, 160, 120, trajectory="orbit", seed=6, arc_deg=60)
    images = encode(folder, short_side=120)
    config = BufferConfig(samples_per_image=64, max_passes=2, max_entries=300)  # 128 per image, share 300 // n
    cache = TrainingBufferCache(images, config, seed=1)
    small = cache.build([0, 1])  # share 150: all 128 of each image
    assert len(small.pixels) == 256
    large = cache.build(list(range(6)))  # share 50
    assert len(large.pixels) == 300 and all(len(cache._entries[i][1]) == 50 for i in range(6))
    # The stored entries are cut (not views of the full tensors) ...
    assert all(cache._entries[i][0].untyped_storage().nbytes() == cache._entries[i][0].nbytes for i in range(6))
    # ... and a smaller set later gets the same buffer as from a fresh cache (as after a resume).
    again = cache.build([0, 1])
    assert _same(again, small) and _same(again, TrainingBufferCache(images, config, seed=1).build([0, 1]))
    assert _same(cache.build(list(range(6))), TrainingBufferCache(images, config, seed=1).build(list(range(6))))


def test_the_encoder_passes_run_in_the_buffers_precision_and_bf16_keeps_the_features(synthetic_scene, encode):
    scene, folder = synthetic_scene(6, 160, 120, trajectory="orbit", seed=6, arc_deg=60)
    images = encode(folder, short_side=120)
    fp32 = BufferConfig(samples_per_image=64, max_passes=2)
    first, again = (TrainingBufferCache(images, fp32, seed=1).build([0, 1, 2]) for _ in range(2))
    bf16 = TrainingBufferCache(images, replace(fp32, precision="bf16"), seed=1).build([0, 1, 2])
    assert _same(first, again)  # fp32 repeats bitwise
    # The same augmentations and pixels; the features rounded by bf16 (so the autocast is on), their
    # directions within a fraction of a degree.
    assert torch.equal(bf16.pixels, first.pixels) and not torch.equal(bf16.features, first.features)
    cosine = torch.nn.functional.cosine_similarity(bf16.features.float(), first.features.float(), dim=1)
    assert cosine.mean() > 0.999 and cosine.min() > 0.97, (cosine.mean(), cosine.min())
