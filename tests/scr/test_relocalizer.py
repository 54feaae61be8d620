"""The scene coordinate engine (supervised ACE) on a synthetic scene with known poses."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from ace0_core.common.encoder import make_encoder
from ace0_core.common.errors import Ace0Error
from ace0_core.common.evaluation import evaluate_poses
from ace0_core.io.images import load_image_collection, with_cameras
from ace0_core.presets import PRESETS
from ace0_core.scr.relocalizer import SceneModel, map_scene, relocalize


@pytest.fixture(scope="module")
def scene_dir(synthetic_scene):
    # 640 x 480: the spec's network resolution (4800 feature cells per image); at a smaller size
    # the held-out views' centre errors miss the 2deg/2% bar below.
    return synthetic_scene(40, 640, 480, trajectory="orbit", seed=0, arc_deg=180)


@pytest.fixture(scope="module")
def trained(scene_dir):
    scene, folder = scene_dir
    paths = sorted((folder / "images").iterdir())
    cams = {n: scene.intrinsics for n in scene.names}
    train = with_cameras(load_image_collection(paths[0::2]), cams)
    query = with_cameras(load_image_collection(paths[1::2]), cams)
    # `ace0 map`'s cpu settings, 6 buffer passes instead of 10.
    preset = PRESETS["cpu"].for_map()
    preset = replace(preset, buffer=replace(preset.buffer, max_passes=6))
    poses = dict(zip(scene.names, scene.c2w))
    model, result = map_scene(train, poses, preset, seed=0)
    return scene, train, query, model, result, poses


@pytest.mark.xdist_group("relocalizer")
@pytest.mark.slow
def test_supervised_relocalization_of_held_out_frames(trained):
    scene, train, query, model, result, poses = trained
    reg = relocalize(model, query)
    metrics = evaluate_poses({n: reg.poses[i] for i, n in enumerate(query.names)}, {n: poses[n] for n in query.names})
    print(metrics.summary())
    # The bars leave a margin for other seeds, thread counts and processors (at one thread on a Zen 1
    # EPYC: all within 5 deg / 5%, 80% within 2 deg / 2%, median 0.31 deg).
    assert reg.registered.mean() >= 0.9
    assert metrics.share_5deg_5pct >= 0.95
    assert metrics.share_2deg_2pct >= 0.7
    assert metrics.median_rotation_deg < 1.0


@pytest.mark.xdist_group("relocalizer")
@pytest.mark.slow
def test_noise_image_gets_low_confidence(trained, tmp_path):
    from PIL import Image

    scene, train, query, model, *_ = trained
    rng = np.random.default_rng(0)
    for name in ("noise_a.png", "noise_b.png"):
        Image.fromarray(rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)).save(tmp_path / name)
    noise = with_cameras(load_image_collection(tmp_path), {n: scene.intrinsics for n in ("noise_a.png", "noise_b.png")})
    reg = relocalize(model, noise)
    good = relocalize(model, query, indices=[0])
    assert not reg.registered.any()
    assert reg.inliers.max() < 0.25 * good.inliers[0]


@pytest.mark.xdist_group("relocalizer")
@pytest.mark.slow
def test_save_load_gives_identical_predictions(trained, tmp_path):
    _, train, _, model, *_ = trained
    model.save(tmp_path)
    loaded = SceneModel.load(tmp_path)
    feats = torch.randn(500, 64)
    with torch.no_grad():
        np.testing.assert_array_equal(model.head(feats).numpy(), loaded.head(feats).numpy())
    assert loaded.focal_per_height == model.focal_per_height and loaded.encoder == "xfeat"


def test_unreadable_model_is_a_clear_error(tmp_path):
    with pytest.raises(Ace0Error, match="no scene model"):
        SceneModel.load(tmp_path)
    (tmp_path / "scene_model.pt").write_bytes(b"junk")
    with pytest.raises(Ace0Error, match="not a readable"):
        SceneModel.load(tmp_path)


def test_images_without_pose_are_refused(scene_dir):
    scene, folder = scene_dir
    collection = load_image_collection(folder / "images")
    with pytest.raises(Ace0Error, match="have no pose"):
        map_scene(collection, {scene.names[0]: scene.c2w[0]}, PRESETS["cpu"])


def test_encoder_is_frozen_and_gives_unit_features():
    enc = make_encoder()
    out = enc(torch.rand(1, 3, 64, 96))
    assert out.shape == (1, 64, 8, 12)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(1, 8, 12))
    assert not any(p.requires_grad for p in enc.parameters())
    enc.train()
    assert not enc.net.training


@pytest.mark.parametrize("max_points", [100_000, 1000])
def test_ransac_on_a_subset_counts_inliers_over_all_correspondences(max_points):
    from ace0_core.common.geometry import Intrinsics, make_pose, project, rotation_angle_deg
    from ace0_core.scr.registration import RegistrationConfig, solve_pose

    rng = np.random.default_rng(3)
    k = Intrinsics.centered(500.0, 640, 480)
    angle = np.radians(20.0)
    rot = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    c2w = make_pose(rot, np.array([0.3, -0.2, 0.5]))
    pixels = np.stack(np.meshgrid(np.arange(4, 640, 8), np.arange(4, 480, 8)), -1).reshape(-1, 2).astype(float)
    depth = rng.uniform(2.0, 6.0, len(pixels))
    rays = np.c_[(pixels - [k.cx, k.cy]) / k.fx, np.ones(len(pixels))] * depth[:, None]
    points = rays @ c2w[:3, :3].T + c2w[:3, 3]
    outliers = rng.random(len(points)) < 0.4
    points[outliers] += rng.normal(0.0, 1.0, (outliers.sum(), 3))
    projected, _ = project(points, c2w, k)
    true_inliers = int((np.linalg.norm(projected - pixels, axis=1) < 10.0).sum())

    pose, inliers = solve_pose(pixels, points, k, RegistrationConfig(ransac_max_points=max_points))

    assert rotation_angle_deg(pose[:3, :3], rot) < 0.05
    assert np.linalg.norm(pose[:3, 3] - c2w[:3, 3]) < 1e-2
    assert abs(inliers - true_inliers) <= 0.01 * true_inliers
    assert inliers > 0.55 * len(pixels)  # counted over all 4800 cells, not the 1000 RANSAC saw


def test_cell_texture_is_zero_on_flat_cells_and_large_on_edges():
    from ace0_core.common.encoder import cell_texture

    image = np.full((16, 24, 3), 20, np.uint8)
    image[:8, 12:, :] = 200  # cell (row 0, col 1) holds a vertical edge at x = 12
    texture = cell_texture(image, 8)
    assert texture.shape == (6,)
    assert texture[[0, 3]].max() == 0.0  # the left column is flat
    assert texture[1] > 10.0


@pytest.mark.xdist_group("relocalizer")
@pytest.mark.slow
def test_flat_cells_stay_out_of_ransac(trained, tmp_path, monkeypatch):
    """A view whose left half is flat black registers on its textured half; RANSAC never sees the rest."""
    from PIL import Image

    import ace0_core.scr.registration as registration
    from ace0_core.common.geometry import rotation_angle_deg

    scene, train, query, model, result, poses = trained
    name = query.names[3]
    image = np.array(Image.open(query.paths[3]).convert("RGB"))
    image[:, : image.shape[1] // 2] = 0
    Image.fromarray(image).save(tmp_path / name)
    other = query.names[4]  # an untouched view beside it: a collection needs two images
    Image.open(query.paths[4]).save(tmp_path / other)
    flat = with_cameras(load_image_collection(tmp_path), {n: scene.intrinsics for n in (name, other)})
    q = flat.names.index(name)
    seen = []
    real = registration.solve_pose

    def solve(pixels, points, *args, **kwargs):
        seen.append(len(pixels))
        return real(pixels, points, *args, **kwargs)

    monkeypatch.setattr(registration, "solve_pose", solve)
    reg = relocalize(model, flat)
    assert len(seen) == 2 and seen[q] <= 0.55 * reg.num_cells[q]  # the black half (and only it, roughly) is left out
    assert seen[q] >= 0.4 * reg.num_cells[q] and seen[1 - q] >= 0.95 * reg.num_cells[1 - q]
    assert reg.registered[q]
    assert rotation_angle_deg(reg.poses[q][:3, :3], poses[name][:3, :3]) < 2.0
