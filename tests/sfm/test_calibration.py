"""Focal self-calibration from image pairs (ace0_core.sfm.calibration)."""

import itertools

import numpy as np
import pytest

from ace0_core.common.encoder import make_encoder
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics, default_focal, project
from ace0_core.io.images import load_image_collection
from ace0_core.sfm.calibration import (
    CalibrationConfig,
    FocalEstimate,
    MultiViewConfig,
    choose_start,
    cluster_focal,
    pair_focal,
    self_calibrate,
)
from ace0_core.sfm.matching import KeypointMatcher, SiftMatcher
from benchmark.synthetic import look_at, make_scene, write_scene_folder


def _two_views(focal: float, rng: np.random.Generator, noise_px: float = 0.3, outliers: float = 0.3):
    """Matches of random points seen by two cameras sharing one focal, some of them outliers."""
    k = Intrinsics.centered(focal, 640, 480)
    points = rng.uniform([-2, 4, -2], [2, 8, 2], (600, 3))
    cams = look_at(np.array([[0.0, 0, 0], [1.2, 0.5, 0.3]]), np.array([[0, 6.0, 0], [-0.3, 6.0, 0.2]]))
    (x1, _), (x2, _) = (project(points, c, k) for c in cams)
    x1 = x1 + rng.normal(0, noise_px, x1.shape)
    x2 = x2 + rng.normal(0, noise_px, x2.shape)
    bad = rng.random(len(x2)) < outliers
    x2[bad] = rng.uniform([0, 0], [640, 480], (int(bad.sum()), 2))
    return x1, x2, k


@pytest.mark.parametrize("focal", [300.0, 520.0, 900.0])
def test_pair_focal_recovers_the_shared_focal_despite_outliers(focal):
    x1, x2, k = _two_views(focal, np.random.default_rng(int(focal)))
    estimate = pair_focal(x1, x2, np.array([k.cx, k.cy]), CalibrationConfig())
    assert estimate == pytest.approx(focal, rel=0.03)


def test_pair_focal_needs_enough_matches():
    x1, x2, k = _two_views(500.0, np.random.default_rng(0))
    assert pair_focal(x1[:50], x2[:50], np.array([k.cx, k.cy]), CalibrationConfig()) is None


def test_self_calibration_finds_a_focal_far_from_the_default_guess(tmp_path):
    # The default guess (70% of the diagonal, 280 px) is 27% longer than the true 220 px.
    true_focal = 220.0
    scene = make_scene(16, 320, 240, trajectory="orbit", seed=3, focal=true_focal, arc_deg=100, shuffle=True)
    folder = write_scene_folder(scene, tmp_path / "scene")
    collection = load_image_collection(folder / "images", short_side=240)
    images = EncodedImages(collection, make_encoder("xfeat", "cpu"), "cpu")
    estimate = self_calibrate(images, KeypointMatcher())
    print(estimate.describe(choose_start(estimate, 320, 240), 400.0))
    assert estimate.num_pairs >= 10
    assert estimate.focal_per_diagonal is not None
    assert estimate.focal_per_diagonal * 400.0 == pytest.approx(true_focal, rel=0.05)
    assert abs(estimate.focal_per_diagonal * 400.0 - true_focal) < 0.3 * abs(default_focal(320, 240) - true_focal)


@pytest.fixture(scope="module")
def orbit_images(synthetic_scene, encode):
    """8 views along 60 deg of an orbit, focal 560 px on 320x240 (1.4 x the diagonal; the default guess is 280)."""
    _, folder = synthetic_scene(8, 320, 240, trajectory="orbit", seed=3, arc_deg=60, focal=560.0)
    return encode(folder, short_side=240)


def _disagreeing_pairs(monkeypatch):
    import ace0_core.sfm.calibration as calibration

    focals = itertools.cycle([150.0, 400.0, 900.0, 250.0, 1500.0])
    monkeypatch.setattr(calibration, "pair_focal", lambda *args: next(focals))


def test_pairs_that_disagree_give_no_estimate_without_the_sweep(orbit_images, monkeypatch):
    _disagreeing_pairs(monkeypatch)
    estimate = self_calibrate(orbit_images, KeypointMatcher(), CalibrationConfig(multiview=False))
    assert estimate.focal_per_diagonal is None and estimate.spread > 0.25 and estimate.multiview is None
    assert "disagree" in estimate.describe(choose_start(estimate, 320, 240), 400.0)


def test_a_sweep_that_found_nothing_says_so():
    nothing = FocalEstimate(None, 2.0, 0.27, 52, (float("nan"),) * 3)
    line = nothing.describe(choose_start(nothing, 1000, 750), 1250.0)
    assert "none of the multi-view sweep's 3 clusters gave an estimate" in line and "none, none" not in line
    some = FocalEstimate(None, 2.0, 0.27, 52, (1.6, float("nan"), 0.9))
    assert "clusters disagree (2000, none, 1125 px)" in some.describe(choose_start(some, 1000, 750), 1250.0)


def test_multiview_sweep_finds_the_focal_where_the_pairs_disagree(orbit_images, monkeypatch):
    _disagreeing_pairs(monkeypatch)
    estimate = self_calibrate(orbit_images, KeypointMatcher())
    print(estimate.describe(choose_start(estimate, 320, 240), 400.0))
    assert estimate.multiview is not None and len(estimate.multiview) == 3
    assert estimate.focal_per_diagonal is not None
    assert estimate.focal_per_diagonal * 400.0 == pytest.approx(560.0, rel=0.1)
    assert "multi-view sweep" in estimate.describe(choose_start(estimate, 320, 240), 400.0)


def test_the_sweep_scores_the_true_focal_best(orbit_images):
    """The grid focal nearest the truth scores better than the far ends of the grid."""
    config = MultiViewConfig()
    estimate, scores = cluster_focal(orbit_images, SiftMatcher(), [0, 1, 2, 3, 4, 5], config)
    grid = np.geomspace(config.min_focal, config.max_focal, config.steps)
    nearest = int(np.argmin(np.abs(np.log(grid * 400.0 / 560.0))))
    assert scores[nearest] < scores[0] and scores[nearest] < scores[-1]
    assert estimate is not None and estimate * 400.0 == pytest.approx(560.0, rel=0.1)


@pytest.mark.parametrize("depth, expected", [(1.0, 600.0), (0.01, None)])
def test_the_sweep_interpolates_a_clear_minimum_and_rejects_a_flat_score(orbit_images, monkeypatch, depth, expected):
    import ace0_core.sfm.calibration as calibration

    # Score of each grid focal: a bowl in log focal around 600 px, deep or nearly flat.
    monkeypatch.setattr(calibration, "_reconstruct_at", lambda focal, *args: 1.0 + depth * np.log(focal / 600.0) ** 2)
    estimate, scores = cluster_focal(orbit_images, KeypointMatcher(), [0, 1, 2, 3], MultiViewConfig())
    assert np.isfinite(scores).all()
    if expected is None:
        assert estimate is None
    else:
        assert estimate * 400.0 == pytest.approx(expected, rel=0.02)


def _estimate(**fields) -> FocalEstimate:
    base = dict(focal_per_diagonal=None, median_per_diagonal=None, spread=float("inf"), num_pairs=0)
    return FocalEstimate(**{**base, **fields})


def test_the_start_takes_agreeing_pairs_then_the_sweep():
    pairs = choose_start(
        _estimate(focal_per_diagonal=0.9, median_per_diagonal=0.9, spread=0.05, num_pairs=12), 400, 300
    )
    assert (pairs.per_diagonal, pairs.source, pairs.from_sweep, pairs.uncertain) == (0.9, "image pairs", False, False)
    sweep = choose_start(
        _estimate(focal_per_diagonal=1.1, median_per_diagonal=2.0, spread=0.8, num_pairs=12, multiview=(1.1, 1.1, 1.2)),
        400,
        300,
    )
    assert (sweep.per_diagonal, sweep.source, sweep.from_sweep, sweep.uncertain) == (
        1.1,
        "multi-view sweep",
        True,
        False,
    )


def test_disagreeing_pairs_give_their_median_where_a_camera_could_have_it():
    """A narrow view (focal 2.1x the longer side, as a museum object's) is kept from the median, flagged uncertain."""
    narrow = choose_start(_estimate(median_per_diagonal=2.1 * 400 / 500, spread=0.27, num_pairs=15), 400, 300)
    assert narrow.per_diagonal == pytest.approx(2.1 * 400 / 500) and narrow.uncertain
    assert narrow.source == "image pairs, disagreeing"
    # A median no lens gives (0.3x the longer side, 112 deg across) is no evidence: COLMAP's guess, 1.2x.
    for median in (0.3 * 400 / 500, None):
        guess = choose_start(_estimate(median_per_diagonal=median, spread=0.6, num_pairs=15), 400, 300)
        assert guess.source == "default guess" and guess.uncertain
        assert guess.per_diagonal * 500 == pytest.approx(1.2 * 400)
