"""The nerfstudio adapter: datasets nerfstudio's own dataparser loads, the ns-process-data
union, the COLMAP export and the command's one-line errors.

The reconstruction is a synthetic scene's ground truth, so every pose and intrinsic is known;
the `ace0` command runs against a stand-in engine with `run_reconstruction`'s signature.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch
from PIL import Image

from ace0_core.common.geometry import c2w_to_nerfstudio
from ace0_core.config import ReconstructionConfig
from ace0_core.io.images import read_image
from ace0_core.io.poses import read_colmap_model
from ace0_core.io.result import POINT_CLOUD_FILE, Reconstruction
from ace0_nerfstudio import process_data
from ace0_nerfstudio.dataset import write_nerfstudio_dataset
from ace0_nerfstudio.process_data import ProcessAce0, extract_video_frames
from benchmark.synthetic import make_scene

REPO = Path(__file__).resolve().parents[2]
# Odd sizes: nerfstudio's downscaled cameras are floor(size / factor), and so must the images be.
WIDTH, HEIGHT = 81, 61
UNRELIABLE = (2, 5)


@pytest.fixture(scope="module")
def scene():
    return make_scene(num_images=8, width=WIDTH, height=HEIGHT, seed=0)


@pytest.fixture
def images_dir(scene, tmp_path) -> Path:
    folder = tmp_path / "photos"
    folder.mkdir()
    for name, image in zip(scene.names, scene.images):
        Image.fromarray(image).save(folder / name)
    return folder


def ground_truth(scene, images_dir: Path, names: list[str] | None = None) -> Reconstruction:
    """The scene's exact poses as a reconstruction, frames UNRELIABLE registered but unreliable.

    names: file names of the first len(names) images in `images_dir` (default: the scene's).
    """
    names = list(scene.names) if names is None else names
    n = len(names)
    confidence = np.full(n, 400.0)
    confidence[[i for i in UNRELIABLE if i < n]] = 60.0
    ys, xs = np.mgrid[0:HEIGHT:10, 0:WIDTH:10]
    points = scene.point_at(0, xs.ravel(), ys.ravel())
    return Reconstruction(
        names=names,
        paths=[images_dir / name for name in names],
        poses=scene.c2w[:n].copy(),
        intrinsics=[scene.intrinsics] * n,
        confidence=confidence,
        registered=np.ones(n, bool),
        reliable=confidence > 100,
        joined_round=np.zeros(n, int),
        points=points,
        colors=np.random.default_rng(0).integers(0, 256, points.shape, dtype=np.uint8),
    )


def write_ply(path: Path, points: np.ndarray, colors: np.ndarray) -> Path:
    header = [
        "ply",
        "format ascii 1.0",
        f"element vertex {len(points)}",
        "property float x",
        "property float y",
        "property float z",
        "property uchar red",
        "property uchar green",
        "property uchar blue",
        "end_header",
    ]
    rows = [f"{x:.7f} {y:.7f} {z:.7f} {r} {g} {b}" for (x, y, z), (r, g, b) in zip(points, colors)]
    path.write_text("\n".join(header + rows) + "\n")
    return path


def write_masks(scene, folder: Path) -> list[np.ndarray]:
    """A disc mask per image of `scene` in `folder`, as users write them -> the masks, (H, W) bool.

    Image 0's mask is named COLMAP's way (<name>.png), image 1's is a 1-bit PNG, the rest 8-bit.
    """
    folder.mkdir()
    rng = np.random.default_rng(1)
    ys, xs = np.mgrid[0:HEIGHT, 0:WIDTH]
    masks = []
    for i, name in enumerate(scene.names):
        x, y = rng.uniform(20, WIDTH - 20), rng.uniform(15, HEIGHT - 15)
        mask = (xs - x) ** 2 + (ys - y) ** 2 < 18**2
        image = Image.fromarray(mask.astype(np.uint8) * 255)
        (image.convert("1") if i == 1 else image).save(folder / (f"{name}.png" if i == 0 else f"{Path(name).stem}.png"))
        masks.append(mask)
    return masks


def assert_downscaled(small: np.ndarray, mask: np.ndarray) -> None:
    """`small` (h, w) bool is `mask` (H, W) bool downscaled: exact wherever all the pixels it
    covers agree, and mostly agreeing with the pixel under its centre elsewhere."""
    (h, w), (H, W) = small.shape, mask.shape
    rows, cols = np.arange(h), np.arange(w)
    centre = mask[((rows + 0.5) * H / h).astype(int)][:, ((cols + 0.5) * W / w).astype(int)]
    for y in rows:
        for x in cols:
            block = mask[int(y * H / h) : int(np.ceil((y + 1) * H / h)), int(x * W / w) : int(np.ceil((x + 1) * W / w))]
            if block.all() or not block.any():
                assert small[y, x] == block[0, 0], (y, x)
    assert np.mean(small != centre) < 0.1


def parse(data: Path, downscale_factor: int = 1):
    """nerfstudio's own reading of a dataset, with every normalisation off and every frame kept."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    config = NerfstudioDataParserConfig(
        data=data,
        orientation_method="none",
        center_method="none",
        auto_scale_poses=False,
        scale_factor=1.0,
        eval_mode="all",
        downscale_factor=downscale_factor,
        load_3D_points=True,
    )
    return config.setup().get_dataparser_outputs("train")


def assert_matches(outputs, reconstruction: Reconstruction, indices) -> None:
    """Cameras, image names and poses of dataparser outputs equal those of `indices`."""
    names = [Path(p).name for p in outputs.image_filenames]
    assert names == sorted(reconstruction.names[i] for i in indices)
    order = [reconstruction.names.index(name) for name in names]
    cameras = outputs.cameras
    k = reconstruction.intrinsics[0]
    for got, want in ((cameras.fx, k.fx), (cameras.fy, k.fy), (cameras.cx, k.cx), (cameras.cy, k.cy)):
        np.testing.assert_allclose(got.numpy().ravel(), want, rtol=1e-6)
    assert set(cameras.width.numpy().ravel()) == {k.width} and set(cameras.height.numpy().ravel()) == {k.height}
    expected = c2w_to_nerfstudio(reconstruction.poses[order])[:, :3, :4]
    np.testing.assert_allclose(cameras.camera_to_worlds.numpy(), expected, atol=1e-5)


def test_dataset_loads_in_nerfstudio_with_reliable_frames_only(scene, images_dir, tmp_path):
    reconstruction = ground_truth(scene, images_dir)
    ply = write_ply(tmp_path / "cloud.ply", reconstruction.points, reconstruction.colors)
    out = tmp_path / "dataset"
    transforms = write_nerfstudio_dataset(reconstruction, out, ply=ply)

    reliable = [i for i in range(len(scene)) if i not in UNRELIABLE]
    outputs = parse(out)
    assert_matches(outputs, reconstruction, reliable)
    meta = json.loads(transforms.read_text())
    assert all(key in meta for key in ("fl_x", "fl_y", "cx", "cy", "w", "h")), "shared intrinsics at the top level"
    assert [frame["confidence"] for frame in meta["frames"]] == [400.0] * len(reliable)
    assert meta["ply_file_path"] == "point_cloud.ply" and (out / "point_cloud.ply").is_file()
    np.testing.assert_allclose(outputs.metadata["points3D_xyz"].numpy(), reconstruction.points, atol=1e-5)
    np.testing.assert_array_equal(outputs.metadata["points3D_rgb"].numpy(), reconstruction.colors)

    # Original names, original bytes, and floor-halved copies nerfstudio's cameras agree with.
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(scene.names[i] for i in reliable)
    for i in reliable:
        assert (out / "images" / scene.names[i]).read_bytes() == (images_dir / scene.names[i]).read_bytes()
        for factor in (2, 4, 8):
            with Image.open(out / f"images_{factor}" / scene.names[i]) as small:
                assert small.size == (WIDTH // factor, HEIGHT // factor)
    halved = parse(out, downscale_factor=2)
    assert all(Path(p).parent.name == "images_2" for p in halved.image_filenames)
    assert int(halved.cameras.width[0]) == WIDTH // 2 and int(halved.cameras.height[0]) == HEIGHT // 2
    np.testing.assert_allclose(halved.cameras.fx.numpy().ravel(), scene.intrinsics.fx / 2, rtol=1e-6)


def test_keep_unreliable_keeps_every_registered_frame(scene, images_dir, tmp_path):
    reconstruction = ground_truth(scene, images_dir)
    reconstruction.registered[0] = reconstruction.reliable[0] = False  # never posed: never trained on
    out = tmp_path / "dataset"
    write_nerfstudio_dataset(reconstruction, out, num_downscales=1, keep_unreliable=True)
    outputs = parse(out)
    assert_matches(outputs, reconstruction, range(1, len(scene)))
    assert "ply_file_path" not in json.loads((out / "transforms.json").read_text())
    assert not (out / "images_4").exists()


def test_masks_are_written_beside_each_downscale_and_load_in_nerfstudio(scene, images_dir, tmp_path):
    from nerfstudio.data.utils.data_utils import get_image_mask_tensor_from_path

    masks = write_masks(scene, tmp_path / "user_masks")
    reconstruction = ground_truth(scene, images_dir)
    out = tmp_path / "dataset"
    transforms = write_nerfstudio_dataset(reconstruction, out, masks=tmp_path / "user_masks")

    reliable = [i for i in range(len(scene)) if i not in UNRELIABLE]
    stems = [Path(scene.names[i]).stem for i in reliable]
    meta = json.loads(transforms.read_text())
    assert [frame["mask_path"] for frame in meta["frames"]] == [f"masks/{stem}.png" for stem in stems]
    for folder in ("masks", "masks_2", "masks_4", "masks_8"):
        assert sorted(p.name for p in (out / folder).iterdir()) == sorted(f"{stem}.png" for stem in stems)
    for i, stem in zip(reliable, stems):
        for factor in (1, 2, 4, 8):
            with Image.open(out / ("masks" if factor == 1 else f"masks_{factor}") / f"{stem}.png") as written:
                assert written.mode == "L" and written.size == (WIDTH // factor, HEIGHT // factor)
                values = np.asarray(written)
            assert set(np.unique(values)) <= {0, 255}
            if factor == 1:
                np.testing.assert_array_equal(values == 255, masks[i])
            else:
                assert_downscaled(values == 255, masks[i])

    full, halved = parse(out), parse(out, downscale_factor=2)
    assert [Path(p).name for p in full.mask_filenames] == [Path(p).name for p in full.image_filenames]
    assert [Path(p).stem for p in halved.mask_filenames] == [Path(p).stem for p in halved.image_filenames]
    assert all(Path(p).parent.name == "masks_2" for p in halved.mask_filenames)
    loaded = get_image_mask_tensor_from_path(halved.mask_filenames[0])
    assert tuple(loaded.shape) == (HEIGHT // 2, WIDTH // 2, 1) and loaded.dtype == torch.bool


def test_masks_of_images_sharing_a_stem_keep_apart(scene, tmp_path):
    folder, masks = tmp_path / "photos", tmp_path / "user_masks"
    folder.mkdir()
    masks.mkdir()
    names = ["a.jpg", "a.png"]
    for name, image in zip(names, scene.images):
        Image.fromarray(image).save(folder / name)
        Image.fromarray(np.full((HEIGHT, WIDTH), 255, np.uint8)).save(masks / f"{name}.png")
    out = tmp_path / "dataset"
    write_nerfstudio_dataset(ground_truth(scene, folder, names=names), out, num_downscales=0, masks=masks)
    meta = json.loads((out / "transforms.json").read_text())
    assert [frame["mask_path"] for frame in meta["frames"]] == ["masks/a.jpg.png", "masks/a.png.png"]


def test_exif_rotated_image_is_written_as_displayed(scene, tmp_path):
    """nerfstudio ignores EXIF orientation, so the dataset must hold the pixels ACE0 saw."""
    folder = tmp_path / "photos"
    folder.mkdir()
    for name, image in zip(("a.jpg", "b.jpg"), scene.images[:2]):
        exif = Image.Exif()
        exif[0x0112] = 6  # displayed = stored turned 90 degrees clockwise
        Image.fromarray(np.ascontiguousarray(np.rot90(image))).save(folder / name, exif=exif, quality=98)
    reconstruction = ground_truth(scene, folder, names=["a.jpg", "b.jpg"])
    out = tmp_path / "dataset"
    write_nerfstudio_dataset(reconstruction, out, num_downscales=1)
    with Image.open(out / "images" / "a.jpg") as written:  # a plain open, as nerfstudio reads
        assert written.size == (WIDTH, HEIGHT)
        error = np.abs(np.asarray(written, np.float64) - read_image(folder / "a.jpg")).mean()
    assert error < 8, f"mean pixel error {error:.1f} to the image as displayed"


def test_ns_process_data_keeps_nerfstudio_subcommands():
    result = subprocess.run(
        [sys.executable, "-m", "ace0_nerfstudio.process_data", "--help"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    for subcommand in ("images", "video", "polycam", "odm", "ace0"):
        assert f"• {subcommand}" in result.stdout, f"{subcommand} missing from ns-process-data --help"


@pytest.fixture
def fake_engine(monkeypatch, scene):
    """A stand-in for the engine's `run_reconstruction` that returns the ground truth and records its call."""
    calls = []

    def run_reconstruction(images, output, config, *, init_from=None, refine_only=False, resume=False, overwrite=False):
        calls.append(dict(images=images, output=output, config=config, init_from=init_from, resume=resume))
        reconstruction = ground_truth(scene, Path(images))
        output.mkdir(parents=True)
        write_ply(output / POINT_CLOUD_FILE, reconstruction.points, reconstruction.colors)
        return reconstruction

    monkeypatch.setattr(process_data, "run_reconstruction", run_reconstruction)
    return calls


def test_ace0_command_writes_dataset_and_colmap_export(scene, images_dir, tmp_path, fake_engine):
    out = tmp_path / "out"
    engine = ReconstructionConfig(device="cpu", max_images=8, polish=False)
    ProcessAce0(data=images_dir, output_dir=out, engine=engine, colmap_export=True).main()

    (call,) = fake_engine
    assert call["output"] == out / "ace0" and call["config"].max_images == 8 and call["config"].preset_name == "cpu"
    assert call["config"].polish is False
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["ply_file_path"] == "ace0/point_cloud.ply", "the engine's point cloud is linked, not copied"

    reconstruction = ground_truth(scene, images_dir)
    reliable = [i for i in range(len(scene)) if i not in UNRELIABLE]
    frames = read_colmap_model(out / "colmap" / "sparse" / "0")
    assert [f.name for f in frames] == [scene.names[i] for i in reliable]
    for frame, i in zip(frames, reliable):
        np.testing.assert_allclose(frame.c2w, scene.c2w[i], atol=1e-9)
        assert frame.intrinsics == scene.intrinsics
    model = pycolmap.Reconstruction(out / "colmap" / "sparse" / "0")
    assert model.num_points3D() == len(reconstruction.points)

    # With colmap/sparse/0 beside it, nerfstudio would assume COLMAP's axes unless told otherwise.
    outputs = parse(out)
    assert_matches(outputs, reconstruction, reliable)
    np.testing.assert_allclose(outputs.dataparser_transform.numpy(), np.eye(4)[:3], atol=1e-7)


def test_summary_reports_reliability_checks_failures_and_stages(scene, images_dir, tmp_path, monkeypatch, capsys):
    failures = {f"missing_{k:02d}.png": f"no overlap with any posed image (best {k} matches)" for k in range(25)}

    def run_reconstruction(images, output, config, **_):
        reconstruction = ground_truth(scene, Path(images))
        reconstruction.checks = ["the cameras barely move while the images change [x]: pass --focal"]
        reconstruction.failures = failures
        reconstruction.stage_posed = {"loop": 5, "polish": 1, "extension": 0}
        output.mkdir(parents=True)
        return reconstruction

    monkeypatch.setattr(process_data, "run_reconstruction", run_reconstruction)
    masks = tmp_path / "user_masks"
    write_masks(scene, masks)
    out = tmp_path / "out"
    engine = ReconstructionConfig(device="cpu", masks=masks)
    ProcessAce0(data=images_dir, output_dir=out, engine=engine, num_downscales=1).main()

    assert all("mask_path" in frame for frame in json.loads((out / "transforms.json").read_text())["frames"])
    lines = capsys.readouterr().err.splitlines()
    reliable = len(scene) - len(UNRELIABLE)
    assert any(line.startswith(f"reliably posed {reliable} of {len(scene)} images") for line in lines), lines
    assert "ACE0's loop posed 5, the polish 1, COLMAP's extension 0" in lines
    assert "warning: the cameras barely move while the images change [x]: pass --focal" in lines
    listed = [line for line in lines if line.startswith("  missing_")]
    assert len(listed) == 20 and listed[0].split() == ["missing_00.png", *failures["missing_00.png"].split()]
    assert f"  ... and 5 more, see {out / 'ace0' / 'stats.json'} (failures)" in lines
    assert any(line.startswith("dataset:") and "masks/, masks_2" in line for line in lines), lines


def test_video_frames_are_extracted_at_fps(scene, tmp_path):
    video = tmp_path / "walk.mp4"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (80, 60))
    for i in range(30):  # 3 s at 10 fps
        writer.write(cv2.resize(scene.images[i % len(scene)], (80, 60))[:, :, ::-1])
    writer.release()
    folder = tmp_path / "frames"
    folder.mkdir()
    (folder / "frame_00099.jpg").write_bytes(b"an earlier extraction")

    frames = extract_video_frames(video, folder, fps=2.0)
    assert [p.name for p in frames] == [f"frame_{i:05d}.jpg" for i in range(1, len(frames) + 1)]
    assert 5 <= len(frames) <= 7
    with Image.open(frames[0]) as first:
        assert first.size == (80, 60)
    assert not list(tmp_path.glob(".frames*")), "the staging folder is removed"


def run_command(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ace0_nerfstudio.process_data", "ace0", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.parametrize(
    "case", ["missing data", "no images", "output not empty", "init-from junk", "no mask folder", "a mask missing"]
)
def test_bad_input_is_one_line_error(case, images_dir, tmp_path):
    out = tmp_path / "out"
    args = ["--data", str(images_dir), "--output-dir", str(out)]
    if case == "missing data":
        args[1] = str(tmp_path / "nowhere")
    elif case == "no images":
        args[1] = str(tmp_path)
        (tmp_path / "notes.txt").write_text("not an image")
    elif case == "output not empty":
        out.mkdir()
        (out / "mine.txt").write_text("a user's file")
    elif case == "no mask folder":
        args += ["--masks", str(tmp_path / "nowhere")]
    elif case == "a mask missing":
        masks = tmp_path / "user_masks"
        masks.mkdir()
        Image.fromarray(np.full((HEIGHT, WIDTH), 255, np.uint8)).save(masks / "frame_000.png")
        args += ["--masks", str(masks), "--device", "cpu"]
    else:
        junk = tmp_path / "model"
        junk.mkdir()
        (junk / "cameras.bin").write_bytes(os.urandom(64))
        args += ["--init-from", str(junk)]

    result = run_command(*args)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith("error: "), result.stderr
    expected = {
        "missing data": "does not exist",
        "no images": "no images",
        "output not empty": "not empty",
        "init-from junk": "COLMAP",
        "no mask folder": "nowhere",
        "a mask missing": "frame_001.png",
    }[case]
    assert expected in lines[0]
    if case == "output not empty":
        assert [p.name for p in out.iterdir()] == ["mine.txt"]
    else:
        assert not out.exists(), "nothing is written before the inputs are checked"


def test_unknown_flag_and_missing_required_flag_are_usage_errors(tmp_path):
    for args in (["--output-dir", str(tmp_path / "out")], ["--data", str(tmp_path), "--output-dir", "x", "--nope"]):
        result = run_command(*args)
        assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr


@pytest.mark.slow
def test_ns_train_nerfacto_trains_on_the_ace0_dataset(scene, images_dir, tmp_path, fake_engine):
    """`ns-train nerfacto --data <the ace0 command's output>` runs 10 iterations on the CPU and saves
    its model: nerfstudio's own command, from the LPIPS weights in the torch hub cache (./install.sh
    puts them there) and without the network."""
    from benchmark.lpips_weights import weights_path

    assert weights_path().is_file(), f"no AlexNet weights at {weights_path()}: run ./install.sh"
    out = tmp_path / "out"
    ProcessAce0(data=images_dir, output_dir=out, engine=ReconstructionConfig(device="cpu")).main()
    runs = tmp_path / "outputs"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    for variable in ("http_proxy", "https_proxy", "HTTP_PROXY", "HTTPS_PROXY"):
        env[variable] = "http://127.0.0.1:9"  # nothing listens: any download fails at once
    result = subprocess.run(
        [
            str(Path(sys.executable).parent / "ns-train"),
            "nerfacto",
            "--data",
            str(out),
            "--output-dir",
            str(runs),
            "--machine.device-type",
            "cpu",
            "--max-num-iterations",
            "10",
            "--vis",
            "tensorboard",
            "--pipeline.datamanager.train-num-rays-per-batch",
            "512",
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=env,
    )
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-3000:]
    checkpoints = list(runs.rglob("nerfstudio_models/step-*.ckpt"))
    assert [p.name for p in checkpoints] == ["step-000000009.ckpt"], result.stdout[-2000:]
