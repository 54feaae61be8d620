"""The two-view seed prior's choice of partner image."""

import numpy as np

from ace0_core.seed import TwoViewPrior


class _Video:
    """A stand-in for EncodedImages: n frames whose similarity falls with their distance in time."""

    def __init__(self, n: int):
        self.n, self.names = n, [f"frame_{i:04d}.png" for i in range(n)]
        idx = np.arange(n)
        self._sims = -np.abs(idx[:, None] - idx[None, :]).astype(float)

    def similarity(self):
        return self._sims

    def image(self, i):
        return np.zeros((24, 32, 3), np.uint8), None


def _pair_if_far(min_gap: int):
    """A `_pair` that finds a usable relative pose only with frames at least `min_gap` apart."""

    def pair(images, seed, other):
        if abs(other - seed) < min_gap:
            return None
        pixels = np.array([[4.0, 4.0], [10.0, 12.0]])
        return dict(
            other=other, w2c2=np.eye(4), x1=pixels, x2=pixels, z1=np.ones(2), z2=np.ones(2), inliers=100, angle=3.0
        )

    return pair


def test_a_dense_video_seed_finds_a_partner_beyond_its_nearest_frames(monkeypatch):
    prior = TwoViewPrior()
    tried = []
    far = _pair_if_far(40)
    monkeypatch.setattr(prior, "_pair", lambda images, s, o: tried.append(o) or far(images, s, o))
    seeded = prior(_Video(1000), 500)
    assert seeded is not None
    partner = seeded.indices[1]
    assert abs(partner - 500) >= 40
    # The nearest frames are tried first, exactly as many as before; the farther ranks only after.
    assert tried[: prior.max_candidates] == sorted(tried[: prior.max_candidates], key=lambda i: abs(i - 500))


def test_a_small_collection_tries_only_its_most_similar_images(monkeypatch):
    prior = TwoViewPrior()
    tried = []
    monkeypatch.setattr(prior, "_pair", lambda images, s, o: tried.append(o))
    assert prior(_Video(12), 3) is None
    assert sorted(tried) == [i for i in range(12) if i != 3]  # every other image once, never the seed itself
