"""Round trips of every pose conversion, on random poses."""

import numpy as np
import pytest

from ace0_core.common import geometry as g


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=(n, 4))
    return g.make_pose(g.quaternion_to_rotation(q), rng.normal(size=(n, 3)) * 5)


def test_invert_pose_is_the_matrix_inverse():
    p = random_poses(50)
    np.testing.assert_allclose(g.invert_pose(p), np.linalg.inv(p), atol=1e-12)


def test_quaternion_round_trip_including_180_degrees():
    rng = np.random.default_rng(1)
    q = rng.normal(size=(500, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q *= np.sign(q[:, :1])
    np.testing.assert_allclose(g.rotation_to_quaternion(g.quaternion_to_rotation(q)), q, atol=1e-10)
    for rot in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        np.testing.assert_allclose(g.quaternion_to_rotation(g.rotation_to_quaternion(rot)), rot, atol=1e-12)


def test_nerfstudio_round_trip_and_axes():
    p = random_poses(20)
    tm = g.c2w_to_nerfstudio(p)
    np.testing.assert_allclose(np.stack([g.nerfstudio_to_c2w(t) for t in tm]), p, atol=1e-12)
    np.testing.assert_allclose(g.nerfstudio_to_c2w(tm[0][:3]), p[0], atol=1e-12)  # 3x4 accepted
    # OpenGL looks down -z: the OpenCV forward axis is the negated third column.
    np.testing.assert_allclose(tm[:, :3, 2], -p[:, :3, 2])
    np.testing.assert_allclose(tm[:, :3, 3], p[:, :3, 3])


def test_colmap_round_trip_is_world_to_camera():
    p = random_poses(20)
    q, t = g.c2w_to_colmap(p)
    np.testing.assert_allclose(g.colmap_to_c2w(q, t), p, atol=1e-10)
    w2c = np.linalg.inv(p)
    np.testing.assert_allclose(g.quaternion_to_rotation(q), w2c[:, :3, :3], atol=1e-10)
    np.testing.assert_allclose(t, w2c[:, :3, 3], atol=1e-10)
    np.testing.assert_allclose(g.w2c_matrix_to_c2w(w2c[0][:3]), p[0], atol=1e-10)


def test_pose_line_round_trip():
    p = random_poses(5)
    for i, pose in enumerate(p):
        line = g.format_pose_line(f"img_{i}.png", pose, 525.5 + i, 1234.0)
        name, back, focal, conf = g.parse_pose_line(line)
        assert name == f"img_{i}.png" and focal == pytest.approx(525.5 + i) and conf == 1234.0
        np.testing.assert_allclose(back, pose, atol=1e-8)
    with pytest.raises(ValueError):
        g.format_pose_line("a b.png", p[0], 1.0, 1.0)


def test_intrinsics_resize_and_projection():
    k = g.Intrinsics.centered(500.0, 640, 480)
    half = k.resized(320, 240)
    assert (half.fx, half.cx, half.cy) == (250.0, 160.0, 120.0)
    assert k.resized(320, 240).resized(640, 480) == k
    assert g.default_focal(640, 480) == pytest.approx(560.0)
    # A point on the optical axis projects to the principal point, in every resized copy.
    pose = random_poses(1)[0]
    point = pose[:3, :3] @ np.array([0.0, 0.0, 3.0]) + pose[:3, 3]
    for cam in (k, half):
        px, z = g.project(point[None], pose, cam)
        np.testing.assert_allclose(px[0], [cam.cx, cam.cy], atol=1e-9)
        assert z[0] == pytest.approx(3.0)
    assert k.with_focal_scale(1.1).fx == pytest.approx(550.0)
