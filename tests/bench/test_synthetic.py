"""The synthetic scenes: exact geometry, consistent views, sane trajectories, fast enough."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
from PIL import Image

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import camera_centers, default_focal, invert_pose, nerfstudio_to_c2w, project
from benchmark.synthetic import (
    TURNTABLE_CAMERA,
    TURNTABLE_CENTRE,
    _boxes,
    main,
    make_scene,
    make_world,
    write_scene_folder,
)

SMALL = {
    "walk": dict(num_images=10, width=160, height=120, seed=1),
    "random": dict(num_images=12, width=160, height=120, seed=2),
}


@pytest.fixture(scope="module")
def timed_orbit():
    """The default scene, 30 orbit views of 320 x 240, built cold, with its build time in CPU seconds
    of this process (the tests run in parallel workers: wall time would count the others' work)."""
    make_world.cache_clear()
    start = time.process_time()
    scene = make_scene(30, 320, 240, trajectory="orbit", seed=0)
    return scene, time.process_time() - start


@pytest.fixture(scope="module")
def scenes(timed_orbit):
    return {"orbit": timed_orbit[0], **{kind: make_scene(trajectory=kind, **kw) for kind, kw in SMALL.items()}}


def _corners(image: np.ndarray, x: np.ndarray, y: np.ndarray):
    """The 4 pixels around continuous pixel coordinates (centres at +0.5) and the fractions."""
    h, w = image.shape[:2]
    x, y = np.clip(x - 0.5, 0, w - 1.0), np.clip(y - 0.5, 0, h - 1.0)
    x0, y0 = np.minimum(np.floor(x).astype(int), w - 2), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = x - x0, y - y0
    if image.ndim == 3:
        fx, fy = fx[:, None], fy[:, None]
    im = image.astype(np.float64)
    return (im[y0, x0], im[y0, x0 + 1], im[y0 + 1, x0], im[y0 + 1, x0 + 1]), fx, fy


def _bilinear(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Sample (H, W) or (H, W, C) bilinearly at continuous pixel coordinates."""
    (a, b, c, d), fx, fy = _corners(image, x, y)
    return (a * (1 - fx) + b * fx) * (1 - fy) + (c * (1 - fx) + d * fx) * fy


def _all_pixels(scene):
    ys, xs = np.mgrid[0 : scene.intrinsics.height, 0 : scene.intrinsics.width]
    return xs.ravel(), ys.ravel()


def _transfer(scene, a: int, b: int):
    """Every pixel of view a carried into view b by its depth.

    -> (xs, ys of a's pixels, their coordinates in b (P, 2), depth in b (P,), inside b (P,) bool).
    """
    xs, ys = _all_pixels(scene)
    uv, z = project(scene.point_at(a, xs, ys), scene.c2w[b], scene.intrinsics)
    w, h = scene.intrinsics.width, scene.intrinsics.height
    inside = (z > 0) & (uv[:, 0] >= 0.5) & (uv[:, 0] <= w - 0.5) & (uv[:, 1] >= 0.5) & (uv[:, 1] <= h - 0.5)
    return xs, ys, uv, z, inside


def _seen_again(scene, a: int, b: int) -> np.ndarray:
    """(H * W,) bool: view a's pixel shows a point that view b sees too (in its frame, not hidden)."""
    _, _, uv, z, inside = _transfer(scene, a, b)
    cols, rows = np.floor(uv[inside]).astype(int).T
    seen = np.zeros_like(inside)
    seen[inside] = np.abs(scene.depths[b][rows, cols] - z[inside]) < 0.01 * z[inside]
    return seen


def _gradient(image: np.ndarray) -> np.ndarray:
    """(H, W) magnitude of the grey level's gradient."""
    return np.hypot(*np.gradient(image.astype(np.float64).mean(axis=2)))


def _consecutive(scene):
    order = np.argsort(scene.trajectory_index)
    return list(zip(order[:-1], order[1:]))


def _on_surface(points: np.ndarray, boxes: np.ndarray, tol: float) -> np.ndarray:
    """(P,) bool: the point lies on a face of one of the boxes (K, 2, 3)."""
    within = np.all((points[:, None] >= boxes[None, :, 0] - tol) & (points[:, None] <= boxes[None, :, 1] + tol), -1)
    on_plane = np.any(
        (np.abs(points[:, None] - boxes[None, :, 0]) < tol) | (np.abs(points[:, None] - boxes[None, :, 1]) < tol), -1
    )
    return np.any(within & on_plane, axis=1)


def test_thirty_images_render_in_seconds(timed_orbit):
    scene, seconds = timed_orbit
    print(f"\n30 images of 320x240 (world included) in {seconds:.2f} CPU s")
    assert len(scene) == 30 and scene.images[0].shape == (240, 320, 3) and scene.depths[0].dtype == np.float32
    # A guard against a slow path (a per-pixel Python loop would take minutes), not the speed target:
    # processors differ several-fold, so render time is measured by the synthetic scene's command.
    assert seconds < 60.0


def test_back_projection_round_trips_to_the_pixel_centre(scenes):
    scene = scenes["orbit"]
    xs, ys = _all_pixels(scene)
    for i in (0, 11, 29):
        uv, z = project(scene.point_at(i, xs, ys), scene.c2w[i], scene.intrinsics)
        np.testing.assert_allclose(uv, np.stack([xs + 0.5, ys + 0.5], 1), atol=1e-6)
        np.testing.assert_allclose(z, scene.depths[i][ys, xs], rtol=1e-12)


def test_every_pixel_sees_a_face_of_the_geometry(scenes):
    """A ray through a pixel's centre at the rendered depth ends on a face; on the oblique floor
    and walls any other pixel-centre convention in the renderer would miss it by millimetres."""
    for kind, scene in scenes.items():
        objects = np.concatenate([scene.bounds[None], scene.world.boxes])
        xs, ys = _all_pixels(scene)
        for i in (0, len(scene) - 1):
            assert _on_surface(scene.point_at(i, xs, ys), objects, tol=2e-5).mean() > 0.999, kind


def test_projected_box_tops_land_on_the_box_tops(scenes):
    scene = scenes["orbit"]
    intr = scene.intrinsics
    top_centres = np.concatenate([scene.world.boxes.mean(axis=1)[:, :2], scene.world.boxes[:, 1, 2:]], axis=1)
    seen = 0
    for i in range(len(scene)):
        uv, z = project(top_centres, scene.c2w[i], intr)
        for point, (x, y), depth in zip(top_centres, uv, z):
            if depth <= 0 or not (0 <= x < intr.width and 0 <= y < intr.height):
                continue
            col, row = int(np.floor(x)), int(np.floor(y))
            hit = scene.point_at(i, col, row)
            if scene.depths[i][row, col] < depth - 0.05:
                continue  # hidden behind a taller box
            # One pixel spans depth / focal metres, stretched by the top's obliquity to the ray.
            ray = hit - camera_centers(scene.c2w[i])
            cos = abs(ray[2]) / np.linalg.norm(ray)
            assert abs(hit[2] - point[2]) < 1e-5
            assert np.linalg.norm(hit - point) < 1.5 * depth / intr.fx / cos
            seen += 1
    assert seen >= 20


def test_depths_agree_across_views(scenes):
    for kind, scene in scenes.items():
        for a, b in _consecutive(scene)[:4]:
            _, _, uv, z, inside = _transfer(scene, a, b)
            # On a plane inverse depth is affine in the pixel coordinates: bilinear is exact.
            inv_b = 1.0 / scene.depths[b]
            z_b = 1.0 / _bilinear(inv_b, uv[inside, 0], uv[inside, 1])
            rel = (z[inside] - z_b) / z_b
            assert np.mean(np.abs(rel) < 1e-3) > (0.6 if kind == "random" else 0.8), kind
            # Farther than b's surface is an occlusion; nearer (b would see through it) is
            # impossible where b's 4 pixels around the point see one plane (their inverse
            # depths are affine: the mixed difference vanishes), except for box tops seen so
            # edge-on by b that they fall between its pixel centres.
            (c00, c01, c10, c11), _, _ = _corners(inv_b, uv[inside, 0], uv[inside, 1])
            planar = np.abs(c00 - c01 - c10 + c11) < 1e-5 * c00
            assert planar.mean() > 0.8, kind
            assert np.mean(rel[planar] < -1e-3) < 0.01, kind


def test_colours_agree_across_views_and_not_elsewhere(scenes):
    scene = scenes["orbit"]
    for a, b in _consecutive(scene)[:3]:
        xs, ys, uv, z, inside = _transfer(scene, a, b)
        z_b = 1.0 / _bilinear(1.0 / scene.depths[b], uv[inside, 0], uv[inside, 1])
        visible = np.abs(z[inside] - z_b) < 1e-3 * z_b
        colour_a = scene.images[a][ys[inside][visible], xs[inside][visible]].astype(np.float64)
        u, v = uv[inside][visible].T
        same = np.median(np.abs(colour_a - _bilinear(scene.images[b], u, v)).mean(axis=1))
        shifted = np.median(np.abs(colour_a - _bilinear(scene.images[b], u + 4.0, v)).mean(axis=1))
        assert same < 5.0
        assert shifted > max(10.0, 4 * same)


@pytest.mark.parametrize("kind", ["orbit", "walk", "random"])
def test_trajectory_is_sane(scenes, kind):
    scene = scenes[kind]
    centres = camera_centers(scene.c2w)
    assert np.all(centres > scene.bounds[0] + 0.3) and np.all(centres < scene.bounds[1] - 0.3)
    boxes = scene.world.boxes
    in_box = np.all((centres[:, None] > boxes[None, :, 0] - 0.2) & (centres[:, None] < boxes[None, :, 1] + 0.2), -1)
    assert not in_box.any()
    gaps = np.linalg.norm(centres[:, None] - centres[None], axis=-1) + 1e9 * np.eye(len(centres))
    assert gaps.min() > 0.05
    np.testing.assert_allclose(
        scene.c2w[:, :3, :3] @ np.swapaxes(scene.c2w[:, :3, :3], 1, 2),
        np.broadcast_to(np.eye(3), (len(scene), 3, 3)),
        atol=1e-12,
    )
    assert np.allclose(np.linalg.det(scene.c2w[:, :3, :3]), 1.0)
    for image in scene.images:
        assert image.std() > 25.0
    xs, ys = _all_pixels(scene)
    for i in range(len(scene)):
        # The boxes never fill the view: much of it is the room's walls, floor or ceiling.
        on_room = _on_surface(scene.point_at(i, xs, ys), scene.bounds[None], tol=1e-4)
        assert on_room.mean() > 0.3
    for a, b in _consecutive(scene):
        assert _transfer(scene, a, b)[-1].mean() > (0.3 if kind == "random" else 0.5)


def test_orbit_goes_all_the_way_round(scenes):
    centres = camera_centers(scenes["orbit"].c2w)
    azimuth = np.sort(np.degrees(np.arctan2(centres[:, 1], centres[:, 0])))
    gaps = np.diff(np.concatenate([azimuth, azimuth[:1] + 360.0]))
    assert gaps.max() < 25.0


def test_textures_have_no_flat_or_repeated_patches(scenes):
    scene = scenes["orbit"]
    for image in scene.images[:5]:
        grey = image.astype(np.float64).mean(axis=2)
        h, w = (d // 16 * 16 for d in grey.shape)
        patches = grey[:h, :w].reshape(h // 16, 16, w // 16, 16).transpose(0, 2, 1, 3).reshape(-1, 256)
        assert np.percentile(patches.std(axis=1), 1) > 4.0  # photo tiles have some calm parts, as real images do
        patches = patches - patches.mean(axis=1, keepdims=True)
        patches /= np.linalg.norm(patches, axis=1, keepdims=True)
        correlation = patches @ patches.T - 2 * np.eye(len(patches))
        assert correlation.max() < 0.95


def test_shuffled_names_are_not_the_path_order(scenes):
    plain = make_scene(6, 48, 36, seed=0)
    shuffled = make_scene(6, 48, 36, seed=0, shuffle=True)
    assert shuffled.names == sorted(set(shuffled.names)) and len(shuffled.names) == 6
    assert not np.array_equal(shuffled.trajectory_index, np.arange(6))
    np.testing.assert_array_equal(shuffled.c2w, plain.c2w[shuffled.trajectory_index])
    for j, step in enumerate(shuffled.trajectory_index):
        np.testing.assert_array_equal(shuffled.images[j], plain.images[step])
    np.testing.assert_array_equal(plain.trajectory_index, np.arange(6))


def test_write_scene_folder_round_trips_poses_and_images(scenes, tmp_path):
    scene = scenes["walk"]
    out = write_scene_folder(scene, tmp_path / "scene")
    reference = json.loads((out / "reference.json").read_text())
    assert reference["camera_model"] == "PINHOLE" and reference["reference_source"] == "synthetic"
    assert len(reference["frames"]) == len(scene) == len(list((out / "images").iterdir()))
    intr = scene.intrinsics
    for i, frame in enumerate(reference["frames"]):
        assert frame["file_path"] == f"images/{scene.names[i]}"
        np.testing.assert_allclose(nerfstudio_to_c2w(frame["transform_matrix"]), scene.c2w[i], atol=1e-12)
        assert (frame["fl_x"], frame["fl_y"], frame["cx"], frame["cy"], frame["w"], frame["h"]) == (
            intr.fx,
            intr.fy,
            intr.cx,
            intr.cy,
            intr.width,
            intr.height,
        )
        np.testing.assert_array_equal(np.asarray(Image.open(out / frame["file_path"])), scene.images[i])

    with pytest.raises(Ace0Error):
        write_scene_folder(scene, out)
    part = write_scene_folder(scene, tmp_path / "part", subset=[2, 5])
    frames = json.loads((part / "reference.json").read_text())["frames"]
    assert [f["file_path"] for f in frames] == [f"images/{scene.names[2]}", f"images/{scene.names[5]}"]
    assert len(list((part / "images").iterdir())) == 2


def test_command_line_writes_a_scene(tmp_path, capsys):
    main([str(tmp_path / "cli"), "--num-images", "3", "--width", "40", "--height", "30", "--trajectory", "walk"])
    assert len(json.loads((tmp_path / "cli" / "reference.json").read_text())["frames"]) == 3
    with pytest.raises(SystemExit):
        main([str(tmp_path / "cli")])  # not empty any more: one line, exit status 2


def test_unknown_trajectory_is_a_user_error():
    with pytest.raises(Ace0Error):
        make_scene(2, 16, 12, trajectory="spiral")


# --- the turntable -------------------------------------------------------------------------

TURNTABLE_STEPS = 24  # a full turn: 15 degrees a frame


@pytest.fixture(scope="module")
def turntable():
    return make_scene(TURNTABLE_STEPS, 160, 120, trajectory="turntable", seed=0)


def _turn(c2w: np.ndarray) -> np.ndarray:
    """The object's pose in the room (4, 4) in the frame where the camera has pose `c2w` in the object's."""
    return TURNTABLE_CAMERA @ invert_pose(c2w)


def test_turntable_masks_are_the_objects_pixels(turntable):
    scene = turntable
    room = make_world(0)
    background, background_depth = room.render(TURNTABLE_CAMERA, scene.intrinsics)
    xs, ys = _all_pixels(scene)
    for i in range(0, len(scene), 5):
        mask = scene.masks[i]
        alone_image, alone_depth = scene.world.render(scene.c2w[i], scene.intrinsics)
        # Nothing of the room stands between the camera and the object.
        np.testing.assert_array_equal(mask, np.isfinite(alone_depth))
        np.testing.assert_array_equal(scene.depths[i][mask], alone_depth[mask])
        np.testing.assert_array_equal(scene.images[i][mask], alone_image[mask])
        np.testing.assert_array_equal(scene.depths[i][~mask], background_depth[~mask])
        np.testing.assert_array_equal(scene.images[i][~mask], background[~mask])
        # The object's pixels lie on its boxes in its frame; the others on the room's faces
        # once carried into the room by the object's pose of this frame.
        points = scene.point_at(i, xs, ys)
        on_object = mask.ravel()
        assert _on_surface(points[on_object], scene.world.boxes, tol=2e-5).mean() > 0.999
        assert np.all((points[on_object] > scene.bounds[0] - 1e-4) & (points[on_object] < scene.bounds[1] + 1e-4))
        turn = _turn(scene.c2w[i])
        in_room = points[~on_object] @ turn[:3, :3].T + turn[:3, 3]
        objects = np.concatenate([room.room[None], room.boxes])
        assert _on_surface(in_room, objects, tol=2e-5).mean() > 0.999


def test_turntable_object_fills_a_good_part_of_each_view_with_texture(turntable):
    scene = turntable
    for i, (image, mask) in enumerate(zip(scene.images, scene.masks)):
        assert 0.3 < mask.mean() < 0.5
        assert not (mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any())
        gradient = _gradient(image)
        assert gradient[mask].mean() > 0.7 * gradient[~mask].mean() > 5.0
    for a, b in _consecutive(scene):
        # Carried by the object's motion, its pixels land on the object in the next frame.
        seen = _seen_again(scene, a, b) & scene.masks[a].ravel()
        assert seen.sum() > 0.65 * scene.masks[a].sum()


def test_turntable_poses_orbit_the_object_by_the_given_angle(turntable):
    scene = turntable
    step = 360.0 / TURNTABLE_STEPS
    centres = camera_centers(scene.c2w)
    np.testing.assert_allclose(np.hypot(centres[:, 0], centres[:, 1]), np.hypot(*centres[0, :2]), rtol=1e-12)
    np.testing.assert_allclose(centres[:, 2], centres[0, 2], atol=1e-12)
    azimuth = np.degrees(np.arctan2(centres[:, 1], centres[:, 0]))
    # The object turns counter-clockwise seen from above, so in its frame the camera goes the other way.
    np.testing.assert_allclose((np.diff(azimuth) + 180.0) % 360.0 - 180.0, -step, atol=1e-9)
    angle = np.radians(step)
    about_z = np.array([[np.cos(angle), np.sin(angle), 0.0], [-np.sin(angle), np.cos(angle), 0.0], [0.0, 0.0, 1.0]])
    for a, b in _consecutive(scene):
        np.testing.assert_allclose(scene.c2w[b, :3, :3] @ scene.c2w[a, :3, :3].T, about_z, atol=1e-12)
        # In the room, the object's pose turns about the vertical axis through its centre.
        turn = _turn(scene.c2w[b])
        np.testing.assert_allclose(turn[:3, 3], TURNTABLE_CENTRE, atol=1e-12)
        np.testing.assert_allclose(turn[2, :3], [0.0, 0.0, 1.0], atol=1e-12)
    uv, z = project(np.zeros((1, 3)), scene.c2w[0], scene.intrinsics)
    assert z[0] > 0 and np.all(np.abs(uv[0] - [80.0, 60.0]) < [20.0, 30.0])


def test_turntable_room_stands_still_while_the_object_turns(turntable):
    scene = turntable
    for a, b in [(0, 1), (0, 7), (5, 17)]:
        background = ~scene.masks[a] & ~scene.masks[b]
        np.testing.assert_array_equal(scene.images[a][background], scene.images[b][background])
        either = scene.masks[a] | scene.masks[b]
        changed = np.any(scene.images[a] != scene.images[b], axis=2)
        assert changed[either].mean() > 0.5


def test_turntable_object_clears_the_room_boxes_and_the_camera(turntable):
    """The cylinder the object sweeps stays clear of every seed's boxes and of the camera."""
    radius = np.hypot(*np.abs(turntable.world.boxes[:, :, :2]).max(axis=(0, 1)))
    eye = TURNTABLE_CAMERA[:3, 3]
    assert np.linalg.norm(eye[:2] - TURNTABLE_CENTRE[:2]) > radius + 0.5
    for seed in range(100):
        boxes = _boxes(np.random.default_rng([seed, 0]))
        nearest = np.clip(TURNTABLE_CENTRE[:2], boxes[:, 0, :2], boxes[:, 1, :2])
        assert np.linalg.norm(nearest - TURNTABLE_CENTRE[:2], axis=1).min() > radius + 0.1, seed
        assert not np.any(np.all((eye > boxes[:, 0] - 0.2) & (eye < boxes[:, 1] + 0.2), axis=1)), seed


def test_turntable_masks_follow_shuffled_names():
    plain = make_scene(5, 48, 36, trajectory="turntable", seed=0, arc_deg=60)
    shuffled = make_scene(5, 48, 36, trajectory="turntable", seed=0, arc_deg=60, shuffle=True)
    for j, step in enumerate(shuffled.trajectory_index):
        np.testing.assert_array_equal(shuffled.masks[j], plain.masks[step])
        np.testing.assert_array_equal(shuffled.images[j], plain.images[step])
    centres = camera_centers(plain.c2w)
    azimuth = np.degrees(np.arctan2(centres[:, 1], centres[:, 0]))
    np.testing.assert_allclose((np.diff(azimuth) + 180.0) % 360.0 - 180.0, -15.0, atol=1e-9)  # 60 over 4 steps


def test_turntable_folder_has_one_channel_masks(turntable, tmp_path):
    scene = turntable
    out = write_scene_folder(scene, tmp_path / "turntable", subset=range(0, len(scene), 6))
    reference = json.loads((out / "reference.json").read_text())
    assert len(reference["frames"]) == 4 == len(list((out / "masks").iterdir()))
    for i, frame in zip(range(0, len(scene), 6), reference["frames"]):
        stem = scene.names[i].rsplit(".", 1)[0]
        assert frame["mask_path"] == f"masks/{stem}.png"
        mask = Image.open(out / frame["mask_path"])
        assert mask.mode == "L" and mask.size == Image.open(out / frame["file_path"]).size
        np.testing.assert_array_equal(np.asarray(mask), np.where(scene.masks[i], 255, 0))
        np.testing.assert_allclose(nerfstudio_to_c2w(frame["transform_matrix"]), scene.c2w[i], atol=1e-12)


def test_command_line_writes_a_turntable(tmp_path):
    main([str(tmp_path / "cli"), "--num-images", "3", "--width", "40", "--height", "30", "--trajectory", "turntable"])
    assert len(list((tmp_path / "cli" / "masks").glob("frame_*.png"))) == 3
    main([str(tmp_path / "plain"), "--num-images", "2", "--width", "40", "--height", "30"])
    assert not (tmp_path / "plain" / "masks").exists()


# --- a narrow field of view ----------------------------------------------------------------


def test_narrow_field_of_view_orbit_overlaps_and_is_textured():
    """The docstring's recommended narrow view: 3x the default focal on a quarter of the orbit."""
    focal = 3 * default_focal(160, 120)
    scene = make_scene(24, 160, 120, trajectory="orbit", seed=0, focal=focal, arc_deg=90)
    assert scene.intrinsics.fx == scene.intrinsics.fy == focal
    assert 21.0 < np.degrees(2 * np.arctan(80 / focal)) < 22.0
    xs, ys = _all_pixels(scene)
    objects = np.concatenate([scene.bounds[None], scene.world.boxes])
    for i in (0, 23):
        # Pixels back-projected with the asked focal land on faces: the render used that focal.
        assert _on_surface(scene.point_at(i, xs, ys), objects, tol=2e-5).mean() > 0.999
    for a, b in _consecutive(scene):
        assert _seen_again(scene, a, b).mean() > 0.8
    for image in scene.images:
        assert image.std() > 25.0 and _gradient(image).mean() > 8.0
