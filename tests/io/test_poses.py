"""Pose file readers and writers: round trips on random poses, and the files' own conventions."""

from __future__ import annotations

import json
import logging
import math
import os
import stat
from dataclasses import replace

import numpy as np
import pycolmap
import pytest

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import Intrinsics, c2w_to_nerfstudio, make_pose
from ace0_core.io.files import atomic_write_text
from ace0_core.io.poses import (
    PosedFrame,
    read_colmap_model,
    read_poses,
    read_transforms,
    write_colmap_model,
    write_transforms,
)


def random_c2w(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation = q * np.sign(np.diag(r))
    if np.linalg.det(rotation) < 0:
        rotation[:, 0] *= -1
    return make_pose(rotation, rng.normal(scale=3.0, size=3))


def random_frames(n: int, intrinsics: list[Intrinsics], seed: int = 0) -> list[PosedFrame]:
    rng = np.random.default_rng(seed)
    return [
        PosedFrame(
            name=f"{i:04d}.jpg",
            file_path=f"images/{i:04d}.jpg",
            c2w=random_c2w(rng),
            intrinsics=intrinsics[i % len(intrinsics)],
            confidence=float(rng.uniform(0, 2000)),
            extra={"mask_path": f"masks/{i:04d}.png"},
        )
        for i in range(n)
    ]


CAMERA = Intrinsics(512.25, 512.25, 320.0, 240.0, 640, 480)
OTHER_CAMERA = Intrinsics(700.5, 701.5, 400.25, 299.75, 800, 600)


def write_json(path, data) -> None:
    path.write_text(json.dumps(data))


# --- transforms.json ------------------------------------------------------------------------


def test_transforms_round_trip_with_shared_intrinsics(tmp_path):
    frames = random_frames(12, [CAMERA])
    path = tmp_path / "transforms.json"
    write_transforms(path, frames, extra_top_level={"ply_file_path": "points.ply"})

    data = json.loads(path.read_text())
    assert data["camera_model"] == "PINHOLE" and data["ply_file_path"] == "points.ply"
    assert (data["fl_x"], data["fl_y"], data["cx"], data["cy"], data["w"], data["h"]) == (
        512.25,
        512.25,
        320.0,
        240.0,
        640,
        480,
    )
    for frame, entry in zip(frames, data["frames"]):
        assert "fl_x" not in entry
        np.testing.assert_array_equal(entry["transform_matrix"], c2w_to_nerfstudio(frame.c2w))

    read = read_transforms(path)
    assert [f.name for f in read] == [f.name for f in frames]
    for original, back in zip(frames, read):
        assert back.file_path == original.file_path
        np.testing.assert_allclose(back.c2w, original.c2w, rtol=0, atol=1e-9)
        assert back.intrinsics == original.intrinsics
        assert back.confidence == original.confidence
        assert back.extra == original.extra
    assert sorted(os.listdir(tmp_path)) == ["transforms.json"]  # no temporary file left


def test_transforms_round_trip_with_per_frame_intrinsics(tmp_path):
    frames = random_frames(6, [CAMERA, OTHER_CAMERA])
    frames[0].confidence = None
    path = tmp_path / "transforms.json"
    write_transforms(path, frames)

    data = json.loads(path.read_text())
    assert "fl_x" not in data and data["frames"][1]["fl_y"] == 701.5
    assert "confidence" not in data["frames"][0]
    read = read_transforms(path)
    assert [f.intrinsics for f in read] == [f.intrinsics for f in frames]
    assert read[0].confidence is None


def test_writer_refuses_extra_keys_it_owns(tmp_path):
    frames = random_frames(2, [CAMERA])
    with pytest.raises(ValueError, match="fl_x"):
        write_transforms(tmp_path / "t.json", frames, extra_top_level={"fl_x": 1.0})
    frames[0].extra = {"transform_matrix": []}
    with pytest.raises(ValueError, match="transform_matrix"):
        write_transforms(tmp_path / "t.json", frames)
    assert not list(tmp_path.iterdir())


def test_failed_write_keeps_the_old_file(tmp_path):
    path = tmp_path / "transforms.json"
    write_transforms(path, random_frames(2, [CAMERA]))
    before = path.read_text()
    broken = random_frames(2, [CAMERA])
    broken[1].c2w[0, 3] = np.nan
    with pytest.raises(ValueError):
        write_transforms(path, broken)
    assert path.read_text() == before
    assert sorted(os.listdir(tmp_path)) == ["transforms.json"]


def test_instant_ngp_camera_angle(tmp_path):
    angle = 0.6911112070083618  # the NeRF synthetic scenes' field of view
    c2w_gl = np.array([[1.0, 0, 0, 0.5], [0, 0, -1, -4.0], [0, 1, 0, 1.0]])  # 3x4
    path = tmp_path / "transforms_train.json"
    write_json(
        path,
        {
            "camera_angle_x": angle,
            "w": 800,
            "h": 800,
            "frames": [{"file_path": "./train/r_0.png", "transform_matrix": c2w_gl.tolist(), "sharpness": 30.0}],
        },
    )
    (frame,) = read_transforms(path)
    focal = 0.5 * 800 / math.tan(0.5 * angle)
    assert frame.intrinsics == Intrinsics(focal, focal, 400.0, 400.0, 800, 800)
    assert frame.name == "r_0.png" and frame.file_path == "./train/r_0.png"
    assert frame.extra == {"sharpness": 30.0} and frame.confidence is None
    # OpenGL -> OpenCV axes: the camera's y and z columns flip, the centre stays.
    np.testing.assert_array_equal(frame.c2w[:3, 3], [0.5, -4.0, 1.0])
    np.testing.assert_array_equal(frame.c2w[:3, 1], -c2w_gl[:, 1])
    np.testing.assert_array_equal(frame.c2w[:3, 2], -c2w_gl[:, 2])


def test_per_frame_intrinsics_override_the_top_level(tmp_path, caplog):
    identity = np.eye(4).tolist()
    path = tmp_path / "transforms.json"
    write_json(
        path,
        {
            "fl_x": 500.0,
            "fl_y": 510.0,
            "cx": 320.0,
            "cy": 240.0,
            "w": 640,
            "h": 480,
            "k2": 0.1,
            "frames": [
                {"file_path": "images/a.jpg", "transform_matrix": identity},
                {
                    "file_path": "images/b.jpg",
                    "transform_matrix": identity,
                    "fl_x": 900.0,
                    "fl_y": 901.0,
                    "w": 1280,
                    "h": 960,
                    "cx": 641.0,
                    "cy": 479.0,
                },
                {"file_path": "images/c.jpg", "transform_matrix": identity, "camera_angle_x": math.pi / 2},
            ],
        },
    )
    with caplog.at_level(logging.WARNING, logger="ace0_core.io.poses"):
        a, b, c = read_transforms(path)
    assert a.intrinsics == Intrinsics(500.0, 510.0, 320.0, 240.0, 640, 480)
    assert b.intrinsics == Intrinsics(900.0, 901.0, 641.0, 479.0, 1280, 960)
    assert c.intrinsics.fx == pytest.approx(320.0) and c.intrinsics.fy == 510.0
    assert caplog.text.count("distortion") == 1
    assert a.radial == b.radial == c.radial == 0.0  # distortion beyond k1: read as pinhole


def test_a_radial_distortion_round_trips_through_transforms_and_colmap(tmp_path, caplog):
    """k1 alone (the polish's SIMPLE_RADIAL) is written as nerfstudio's OPENCV camera and COLMAP's
    SIMPLE_RADIAL (OPENCV where fx != fy), and read back without a warning."""
    frames = [replace(f, radial=0.04) for f in random_frames(4, [CAMERA, OTHER_CAMERA], seed=5)]
    path = tmp_path / "transforms.json"
    write_transforms(path, frames)
    data = json.loads(path.read_text())
    assert data["camera_model"] == "OPENCV"
    assert [(f["k1"], f["k2"], f["p1"], f["p2"]) for f in data["frames"]] == [(0.04, 0.0, 0.0, 0.0)] * 4
    model = tmp_path / "model"
    write_colmap_model(model, frames)
    cameras = pycolmap.Reconstruction(model).cameras.values()
    assert sorted((c.model.name, float(c.params[3 if c.model.name == "SIMPLE_RADIAL" else 4])) for c in cameras) == [
        ("OPENCV", 0.04),
        ("SIMPLE_RADIAL", 0.04),
    ]
    with caplog.at_level(logging.WARNING, logger="ace0_core.io.poses"):
        for back in (read_transforms(path), read_colmap_model(model)):
            assert [(f.name, f.intrinsics, f.radial) for f in back] == [(f.name, f.intrinsics, 0.04) for f in frames]
    assert "distortion" not in caplog.text
    write_transforms(path, random_frames(2, [CAMERA]))  # pinhole frames: no distortion keys
    assert "k1" not in path.read_text() and json.loads(path.read_text())["camera_model"] == "PINHOLE"


def test_transforms_errors_name_the_file(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(Ace0Error, match="missing.json does not exist"):
        read_transforms(missing)

    cases = {
        "invalid.json": "{ not json",
        "noframes.json": json.dumps({"fl_x": 1.0, "frames": []}),
        "nointrinsics.json": json.dumps({"frames": [{"file_path": "a.jpg", "transform_matrix": np.eye(4).tolist()}]}),
        "nomatrix.json": json.dumps(
            {"w": 4, "h": 4, "fl_x": 4, "frames": [{"file_path": "a.jpg", "transform_matrix": [[1, 0]]}]}
        ),
        "nopath.json": json.dumps({"w": 4, "h": 4, "fl_x": 4, "frames": [{"transform_matrix": np.eye(4).tolist()}]}),
        "twice.json": json.dumps(
            {
                "w": 4,
                "h": 4,
                "fl_x": 4,
                "frames": [
                    {"file_path": "x/a.jpg", "transform_matrix": np.eye(4).tolist()},
                    {"file_path": "y/a.jpg", "transform_matrix": np.eye(4).tolist()},
                ],
            }
        ),
    }
    messages = {
        "invalid.json": "not valid JSON",
        "noframes.json": "no frames",
        "nointrinsics.json": "no intrinsics",
        "nomatrix.json": "transform_matrix",
        "nopath.json": "file_path",
        "twice.json": "two images named a.jpg",
    }
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        with pytest.raises(Ace0Error, match=messages[name]) as info:
            read_transforms(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value)


def test_atomic_write_text(tmp_path):
    path = tmp_path / "new" / "folder" / "file.txt"
    atomic_write_text(path, "héllo\n")
    assert path.read_text(encoding="utf-8") == "héllo\n"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask  # like a plain open()
    atomic_write_text(path, "again")
    assert path.read_text() == "again"
    assert os.listdir(path.parent) == ["file.txt"]


# --- COLMAP ---------------------------------------------------------------------------------


def test_colmap_round_trip(tmp_path):
    frames = random_frames(10, [CAMERA, OTHER_CAMERA], seed=3)
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3))
    rgb = rng.integers(0, 256, size=(50, 3), dtype=np.uint8)
    model = tmp_path / "sparse" / "0"
    write_colmap_model(model, frames, xyz, rgb)

    assert {"cameras.bin", "images.bin", "points3D.bin"} <= set(os.listdir(model))
    assert [p for p in os.listdir(model.parent) if p != "0"] == []  # no temporary folder left
    reconstruction = pycolmap.Reconstruction(model)
    assert sorted(c.model.name for c in reconstruction.cameras.values()) == ["PINHOLE", "SIMPLE_PINHOLE"]
    points = sorted((tuple(p.xyz), tuple(p.color)) for p in reconstruction.points3D.values())
    assert points == sorted(zip(map(tuple, xyz), map(tuple, rgb)))

    read = read_colmap_model(model)
    assert [f.name for f in read] == [f.name for f in frames]  # sorted by name, as written
    for original, back in zip(frames, read):
        np.testing.assert_allclose(back.c2w, original.c2w, rtol=0, atol=1e-9)
        assert back.intrinsics == original.intrinsics
        assert back.file_path == original.name and back.confidence is None


def test_colmap_overwrite_keeps_other_files(tmp_path):
    model = tmp_path / "model"
    write_colmap_model(model, random_frames(3, [CAMERA], seed=1))
    (model / "project.ini").write_text("kept")
    frames = random_frames(4, [OTHER_CAMERA], seed=2)
    write_colmap_model(model, frames, np.zeros((2, 3)))
    assert (model / "project.ini").read_text() == "kept"
    read = read_colmap_model(model)
    assert len(read) == 4 and read[0].intrinsics == OTHER_CAMERA
    assert [p.color.tolist() for p in pycolmap.Reconstruction(model).points3D.values()] == [[128, 128, 128]] * 2
    assert sorted(os.listdir(tmp_path)) == ["model"]


def build_model(folder, camera: pycolmap.Camera, text: bool = False):
    """A model written by pycolmap itself, with one posed image."""
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(camera)
    w2c = np.hstack([np.eye(3), [[1.0], [2.0], [3.0]]])
    reconstruction.add_image_with_trivial_frame(
        pycolmap.Image(name="sub/posed.jpg", camera_id=1, image_id=1), pycolmap.Rigid3d(w2c)
    )
    folder.mkdir(parents=True)
    (reconstruction.write_text if text else reconstruction.write)(folder)


def test_colmap_text_model_with_distortion(tmp_path, caplog):
    camera = pycolmap.Camera(
        camera_id=1,
        model="OPENCV",
        width=640,
        height=480,
        params=[500.0, 505.0, 330.0, 250.0, 0.1, -0.01, 0.001, 0.002],
    )
    build_model(tmp_path / "text", camera, text=True)
    with caplog.at_level(logging.WARNING, logger="ace0_core.io.poses"):
        (frame,) = read_colmap_model(tmp_path / "text")
    assert caplog.text.count("distortion") == 1
    assert frame.intrinsics == Intrinsics(500.0, 505.0, 330.0, 250.0, 640, 480)
    assert frame.name == "posed.jpg" and frame.file_path == "sub/posed.jpg"
    np.testing.assert_allclose(frame.c2w[:3, 3], [-1.0, -2.0, -3.0])


def test_colmap_errors(tmp_path):
    with pytest.raises(Ace0Error, match="is not a COLMAP sparse model"):
        read_colmap_model(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(Ace0Error, match="empty is not a COLMAP sparse model"):
        read_colmap_model(tmp_path / "empty")
    fisheye = pycolmap.Camera(
        camera_id=1, model="OPENCV_FISHEYE", width=64, height=48, params=[50.0, 50.0, 32.0, 24.0, 0.1, 0.0, 0.0, 0.0]
    )
    build_model(tmp_path / "fisheye", fisheye)
    with pytest.raises(Ace0Error, match="OPENCV_FISHEYE model: undistort"):
        read_colmap_model(tmp_path / "fisheye")
    broken = tmp_path / "broken"
    broken.mkdir()
    for name in ("cameras.bin", "images.bin", "points3D.bin"):
        (broken / name).write_bytes(b"\x05" + b"\x00" * 7)
    with pytest.raises(Ace0Error, match="cannot read the COLMAP model in .*broken"):
        read_colmap_model(broken)


def test_read_poses_dispatches(tmp_path):
    frames = random_frames(3, [CAMERA])
    write_transforms(tmp_path / "transforms.json", frames)
    write_colmap_model(tmp_path / "scene" / "sparse" / "0", frames)
    for source in (tmp_path / "transforms.json", tmp_path / "scene", tmp_path / "scene" / "sparse" / "0"):
        read = read_poses(source)
        np.testing.assert_allclose(np.stack([f.c2w for f in read]), np.stack([f.c2w for f in frames]), atol=1e-9)

    (tmp_path / "poses.txt").write_text("a.jpg 1 0 0 0 0 0 0 500 1")
    with pytest.raises(Ace0Error, match="poses.txt is neither a .json file nor a COLMAP model"):
        read_poses(tmp_path / "poses.txt")
    with pytest.raises(Ace0Error, match="nowhere does not exist"):
        read_poses(tmp_path / "nowhere")


def test_colmap_model_from_before_rigs(tmp_path):
    """COLMAP < 3.12 (and most existing datasets) write no rigs and frames files."""
    frames = random_frames(3, [CAMERA], seed=4)
    write_colmap_model(tmp_path / "old", frames)
    for name in ("rigs.bin", "frames.bin"):
        (tmp_path / "old" / name).unlink()
    read = read_colmap_model(tmp_path / "old")
    np.testing.assert_allclose(np.stack([f.c2w for f in read]), np.stack([f.c2w for f in frames]), atol=1e-9)
