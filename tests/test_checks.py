"""A reconstruction that knows when it is wrong, and a camera that is right: the whole-reconstruction
checks, the reasons of failed images, the focal's start (EXIF, narrow views) and masks, on synthetic scenes."""

import dataclasses
import json
import re
from types import SimpleNamespace

import numpy as np
import pytest
from PIL import Image

from ace0_core.common.errors import Ace0Error
from ace0_core.common.evaluation import evaluate_poses
from ace0_core.common.geometry import default_focal
from ace0_core.config import ReconstructionConfig
from ace0_core.diagnosis import (
    CameraMotion,
    camera_motion,
    failure_reason,
    focal_rejected,
    still_cameras,
)
from ace0_core.io.images import exif_focal, load_image_collection
from ace0_core.reconstruct import _calibrate, _exif_start, require_reliable, run_reconstruction
from benchmark.synthetic import look_at

QUICK = ReconstructionConfig(short_side=240, buffer_passes=4, num_seeds=2, max_rounds=6)


# --- the checks, on their own --------------------------------------------------------------


def _ring(n: int, radius: float, jitter: float = 0.0, seed: int = 0) -> np.ndarray:
    angles = np.linspace(0, np.pi / 2, n)
    eyes = np.stack([radius * np.cos(angles), radius * np.sin(angles), np.zeros(n)], 1)
    eyes += np.random.default_rng(seed).normal(0, jitter, eyes.shape)
    return look_at(eyes, np.zeros((n, 3)))


def test_still_cameras_are_found_and_moving_ones_are_not():
    points = np.random.default_rng(1).uniform(-0.5, 0.5, (500, 3))
    # A still camera posed 10 times, 2 mm of noise at 3 m: a turntable's room.
    still = np.repeat(_ring(1, 3.0), 10, axis=0)
    still[:, :3, 3] += np.random.default_rng(2).normal(0, 0.002, (10, 3))
    motion = camera_motion(still, points)
    assert motion.baseline < 0.01 and motion.rotation_deg < 0.1
    unmasked, masked = still_cameras(motion, masked=False), still_cameras(motion, masked=True)
    assert "turntable" in unmasked and "--masks" in unmasked and "not reliable" in unmasked
    assert "--masks" not in masked and "masks leave out" in masked
    # A quarter orbit at 3 m moves and turns.
    orbit = camera_motion(_ring(10, 3.0), points)
    assert orbit.baseline > 1.0 and orbit.rotation_deg > 30
    assert still_cameras(orbit, masked=False) is None
    # Turning on the spot: no parallax, another sentence.
    spot = still_cameras(CameraMotion(baseline=0.002, rotation_deg=25.0), masked=False)
    assert "turned on the spot" in spot
    assert camera_motion(still[:2], points) is None and camera_motion(still, np.zeros((0, 3))) is None


def test_a_focal_the_tracks_would_move_far_is_rejected_either_way():
    assert focal_rejected(1.4) is None and focal_rejected(1 / 1.4) is None
    assert "x3.00" in focal_rejected(3.0) and "--focal" in focal_rejected(3.0)
    assert "x0.25" in focal_rejected(0.25)


def test_each_failure_gets_its_reason():
    args = dict(median_keypoints=2000.0, posed=False, part_size=0, overlaps=True, inliers=40.0, thresholds=(150, 1000))
    assert "below the 1000" in failure_reason(1900, **{**args, "posed": True, "inliers": 600.0})
    assert "separate part: 4 images" in failure_reason(1900, **{**args, "part_size": 4})
    assert "too little texture" in failure_reason(300, **args) and "300 keypoints" in failure_reason(300, **args)
    assert "no overlap" in failure_reason(1900, **{**args, "overlaps": False})
    assert "40 inliers, 150 needed" in failure_reason(1900, **args)


def test_fewer_than_half_reliable_fails_unless_partial_is_allowed(tmp_path):
    class Rec:
        reliable = np.array([True, False, False])

        def __len__(self):
            return 3

    with pytest.raises(Ace0Error, match="--allow-partial"):
        require_reliable(Rec(), allow_partial=False)
    require_reliable(Rec(), allow_partial=True)
    Rec.reliable = np.array([True, True, False])
    require_reliable(Rec(), allow_partial=False)


# --- a turntable ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def turntable(synthetic_scene):
    """16 views of an object turning by 120 deg in front of a still camera in a textured room."""
    return synthetic_scene(16, 320, 240, name="turntable", trajectory="turntable", seed=0, arc_deg=120)


@pytest.mark.slow
def test_a_turntable_without_masks_is_not_called_reliable(turntable, tmp_path):
    _, folder = turntable
    rec = run_reconstruction(folder / "images", tmp_path / "out", QUICK)
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert rec.registered.sum() >= 8  # the still room registers ...
    assert not rec.reliable.any()  # ... and is not called reliable
    assert any("--masks" in check for check in stats["checks"]), stats["checks"]
    assert set(stats["failures"]) == set(rec.names) and all(stats["failures"].values())
    frames = json.loads((tmp_path / "out" / "transforms.json").read_text())["frames"]
    assert not any(frame["reliable"] for frame in frames)
    with pytest.raises(Ace0Error, match="reliably posed"):
        require_reliable(rec, allow_partial=False)


@pytest.mark.slow
def test_a_turntable_with_masks_follows_the_object(turntable, tmp_path):
    scene, folder = turntable
    config = dataclasses.replace(QUICK, masks=folder / "masks")
    rec = run_reconstruction(folder / "images", tmp_path / "out", config)
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert rec.registered.all() and not stats["checks"], (stats["checks"], stats["failures"])
    assert rec.reliable.sum() >= 12, stats["failures"]
    metrics = evaluate_poses(dict(zip(rec.names, rec.poses)), dict(zip(scene.names, scene.c2w)))
    # Every view on the object's orbit, within 2 deg (the room, which turns in the object's frame, is masked).
    assert max(rotation for rotation, _, _ in metrics.per_frame.values()) < 2.0, metrics.summary()
    assert rec.intrinsics[0].fx == pytest.approx(scene.intrinsics.fx, rel=0.05), rec.focal_source


# --- a narrow field of view, and its EXIF --------------------------------------------------


@pytest.fixture(scope="module")
def narrow(synthetic_scene):
    """20 views over 90 deg of the orbit at 3x the default focal (22 deg across)."""
    focal = 3 * default_focal(320, 240)
    return synthetic_scene(20, 320, 240, name="narrow", trajectory="orbit", seed=0, arc_deg=90, focal=focal)


@pytest.mark.slow
def test_a_narrow_field_of_view_is_found_without_focal(narrow, tmp_path):
    scene, folder = narrow
    rec = run_reconstruction(folder / "images", tmp_path / "out", QUICK)
    assert rec.intrinsics[0].fx == pytest.approx(scene.intrinsics.fx, rel=0.05), rec.focal_source
    metrics = evaluate_poses(dict(zip(rec.names, rec.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.share_5deg_5pct >= 0.9, metrics.summary()


FULL_FRAME_DIAGONAL_MM = float(np.hypot(36, 24))


def _with_exif(folder, out, focal_px: float) -> float:
    """The images as JPEGs whose EXIF gives a 35 mm equivalent focal near `focal_px` -> the focal in
    pixels it says (COLMAP: over the image diagonal as the 35 mm value over the full frame's)."""
    out.mkdir()
    for path in sorted((folder / "images").iterdir()):
        image = Image.open(path)
        diagonal = float(np.hypot(*image.size))
        exif = Image.Exif()
        exif.get_ifd(0x8769)[0xA405] = f35 = int(round(focal_px / diagonal * FULL_FRAME_DIAGONAL_MM))
        image.save(out / f"{path.stem}.jpg", quality=95, exif=exif)
    return f35 / FULL_FRAME_DIAGONAL_MM * diagonal


def test_an_exif_focal_is_used_and_said(narrow, tmp_path, capsys):
    scene, folder = narrow
    images = tmp_path / "exif"
    expected = _with_exif(folder, images, scene.intrinsics.fx)
    assert expected == pytest.approx(scene.intrinsics.fx, rel=0.01)  # the 35 mm value is a whole number
    assert exif_focal(next(images.iterdir())) == pytest.approx(expected, rel=1e-3)
    collection = load_image_collection(images, short_side=240)
    # The loop's start: no matcher, so self-calibration (which needs one) would fail if it ran.
    run = SimpleNamespace(
        config=ReconstructionConfig(short_side=240),
        collection=collection,
        encoded=SimpleNamespace(intrinsics=collection.intrinsics),
        matcher=None,
        sift=None,
    )
    start = _calibrate(run)
    assert start.source == "EXIF (20 of 20 images)" and not start.uncertain
    assert start.per_diagonal * 400 == pytest.approx(expected, rel=1e-3)
    said = re.search(r"focal: ([0-9.]+) px .* from EXIF \(20 of 20 images\)", capsys.readouterr().err)
    assert said and float(said.group(1)) == pytest.approx(expected, rel=1e-3)
    # Where fewer than half carry it, self-calibration decides.
    (images / "frame_000.jpg").unlink()
    for path in sorted(images.iterdir())[:10]:
        Image.open(path).save(path, quality=95)  # saved without EXIF
    assert _exif_start(load_image_collection(images, short_side=240)) is None
