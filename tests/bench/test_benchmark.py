"""The benchmark on a tiny synthetic scene with exactly known poses.

Checks the split, the identity pose of unposed test views, the pose normalisation against
nerfstudio's own dataparser, pose metrics of the reference method (exact) and of a method
with a known perturbation, COLMAP on the scene, the report and the cache, the one-line
errors, and a Nerfacto smoke run of a few iterations at 48 px on the CPU.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from ace0_core.common.errors import Ace0Error
from ace0_core.common.evaluation import Similarity
from ace0_core.common.geometry import c2w_to_nerfstudio, make_pose, quaternion_to_rotation
from ace0_core.io.poses import PosedFrame, write_transforms
from benchmark import cli, registry, report
from benchmark.accuracy import pose_accuracy
from benchmark.colmap import ColmapMethod
from benchmark.methods import MethodResult, ReferenceMethod, extension_parts, run_method, sparse_depth
from benchmark.nerf import (
    FAR_MARGIN,
    PRESETS,
    far_plane,
    nerf_frames,
    normalisation,
    resized_images,
    run_view_synthesis,
    trainer_config,
)
from benchmark.scenes import is_metric_source, load_scene, subsample_evenly

NUM_IMAGES = 17  # test images at sorted indices 0, 8, 16


@pytest.fixture(scope="module")
def scene_folder(synthetic_scene) -> Path:
    """17 views of 160 x 120 on a 120 degree arc, exact poses in reference.json."""
    return synthetic_scene(NUM_IMAGES, 160, 120, name="synthetic", trajectory="orbit", seed=3, arc_deg=120.0)[1]


@pytest.fixture(scope="module")
def scene(scene_folder):
    return load_scene(scene_folder)


def names(indices) -> list[str]:
    return [f"frame_{i:03d}.png" for i in indices]


def rotation_z(degrees: float) -> np.ndarray:
    half = math.radians(degrees) / 2
    return quaternion_to_rotation(np.array([math.cos(half), 0.0, 0.0, math.sin(half)]))


@dataclass
class PerturbedMethod:
    """The reference seen through a known similarity, 2 frames turned by 10 degrees, 1 frame unposed."""

    name: str = "perturbed"
    calls = []  # one entry per run, shared by every instance (the CLI builds a new one per run)

    SIMILARITY = Similarity(2.5, rotation_z(40.0), np.array([1.0, -2.0, 0.5]))
    TURNED = names([5, 10])
    UNPOSED = names([3])

    def settings(self) -> dict:
        return {"version": 1}

    def run(self, scene, workdir: Path) -> MethodResult:
        self.calls.append(scene.name)
        reference = ReferenceMethod().run(scene, workdir)
        poses = {}
        for name, c2w in reference.poses.items():
            if name in self.UNPOSED:
                continue
            if name in self.TURNED:
                c2w = make_pose(c2w[:3, :3] @ rotation_z(10.0), c2w[:3, 3])
            poses[name] = self.SIMILARITY.apply_to_poses(c2w)
        return MethodResult(
            self.name,
            scene.names,
            poses,
            {n: reference.intrinsics[n] for n in poses},
            {n: True for n in poses},
            {n: 100.0 for n in poses},
        )


# --- scenes and split -----------------------------------------------------------------------------


def test_split_is_every_8th_image_by_name(scene):
    assert scene.test == names([0, 8, 16])
    assert scene.train == names([i for i in range(NUM_IMAGES) if i % 8])
    assert scene.split_source == "every 8th"
    assert len(scene.reference) == NUM_IMAGES and not scene.metric


def test_split_file_and_metric_flag(scene_folder, tmp_path):
    folder = tmp_path / "own_split"
    (folder / "images").mkdir(parents=True)
    for path in sorted((scene_folder / "images").iterdir())[:6]:
        (folder / "images" / path.name).write_bytes(path.read_bytes())
    reference = json.loads((scene_folder / "reference.json").read_text())
    reference["metric"] = True
    (folder / "reference.json").write_text(json.dumps(reference))
    (folder / "split.json").write_text(json.dumps({"test": names([1, 4])}))
    own = load_scene(folder)
    assert own.test == names([1, 4]) and own.train == names([0, 2, 3, 5]) and own.split_source == "split.json"
    assert own.metric and len(own.reference) == 6  # frames without an image are dropped

    (folder / "split.json").write_text(json.dumps({"test": ["missing.png"]}))
    with pytest.raises(Ace0Error, match="not in images/"):
        load_scene(folder)


def test_metric_sources():
    assert is_metric_source("KITTI odometry ground truth") and is_metric_source("TUM RGB-D motion capture")
    assert not is_metric_source("pycolmap 4.2.1 exhaustive SIMPLE_PINHOLE") and not is_metric_source(None)


def test_large_test_sets_are_subsampled_evenly():
    many = [f"{i:05d}" for i in range(5000)]
    picked = subsample_evenly(many, 2000)
    assert len(picked) == 2000 == len(set(picked)) and picked[0] == many[0] and picked[-1] == many[-1]
    gaps = np.diff([int(n) for n in picked])
    assert set(gaps) <= {2, 3}
    assert picked == subsample_evenly(many, 2000)
    assert subsample_evenly(many[:10], 2000) == many[:10]


# --- NeRF data --------------------------------------------------------------------------------


def test_unposed_test_views_get_the_identity_pose(scene, tmp_path):
    reference = ReferenceMethod().run(scene, tmp_path)
    dropped = set(names([8, 3]))  # a test and a training image the method did not pose
    result = MethodResult(
        "partial",
        scene.names,
        {n: p for n, p in reference.poses.items() if n not in dropped},
        {n: k for n, k in reference.intrinsics.items() if n not in dropped},
        {n: n != "frame_004.png" for n in reference.poses if n not in dropped},
    )
    images = resized_images(scene, 48, tmp_path / "images-48")
    frames, train, test, _ = nerf_frames(scene, result, images, tmp_path / "nerf")

    assert test == scene.test
    assert train == [n for n in scene.train if n not in {"frame_003.png", "frame_004.png"}]  # unposed, unreliable
    assert [f.name for f in frames] == train + test
    by_name = {f.name: f for f in frames}
    posed = [n for n in train + test if n in result.poses]
    transform, scale = normalisation(np.stack([result.poses[n] for n in posed]))

    def normalised(c2w: np.ndarray) -> np.ndarray:
        out = transform @ c2w
        out[:3, 3] *= scale
        return out

    np.testing.assert_allclose(by_name["frame_008.png"].c2w, normalised(np.eye(4)), atol=1e-6)
    assert by_name["frame_008.png"].extra == {"posed": False}
    for name in posed:
        np.testing.assert_allclose(by_name[name].c2w, normalised(result.poses[name]), atol=1e-6)
    k = by_name["frame_000.png"].intrinsics
    assert (k.width, k.height) == (48, 36) and k.fx == pytest.approx(reference.intrinsics["frame_000.png"].fx * 0.3)
    assert by_name["frame_008.png"].intrinsics.fx == pytest.approx(k.fx)
    with Image.open(images["frame_000.png"]) as image:
        assert image.size == (48, 36)


def test_normalisation_is_nerfstudios(scene, tmp_path):
    """With every frame posed, our normalisation equals what NerfstudioDataParser does itself."""
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    reference = ReferenceMethod().run(scene, tmp_path)
    frames, _, _, _ = nerf_frames(scene, reference, resized_images(scene, 48, tmp_path / "images"), tmp_path)
    raw = [PosedFrame(f.name, f.file_path, reference.poses[f.name], f.intrinsics) for f in frames]
    write_transforms(tmp_path / "transforms.json", raw)
    parser = NerfstudioDataParserConfig(data=tmp_path / "transforms.json", downscale_factor=1, eval_mode="all").setup()
    outputs = parser.get_dataparser_outputs("train")
    ours = {f.name: c2w_to_nerfstudio(f.c2w)[:3] for f in frames}
    for path, c2w in zip(outputs.image_filenames, outputs.cameras.camera_to_worlds.numpy()):
        np.testing.assert_allclose(c2w, ours[Path(path).name], atol=1e-5)


def test_a_methods_radial_distortion_reaches_nerfstudios_cameras(scene, tmp_path):
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig

    reference = replace(ReferenceMethod().run(scene, tmp_path), radial=0.05)
    frames, _, _, _ = nerf_frames(scene, reference, resized_images(scene, 48, tmp_path / "images"), tmp_path)
    write_transforms(tmp_path / "transforms.json", frames)
    parser = NerfstudioDataParserConfig(data=tmp_path / "transforms.json", downscale_factor=1, eval_mode="all").setup()
    distortion = parser.get_dataparser_outputs("train").cameras.distortion_params.numpy()
    np.testing.assert_allclose(distortion[:, 0], 0.05)
    assert not distortion[:, 1:].any()


def test_the_far_plane_comes_from_the_depth_of_the_methods_own_points(tmp_path):
    """sparse_depth: the 99th percentile of the depths that reliable cameras see in front of them
    and inside their image; points behind, outside the image or seen only by an unreliable
    camera do not count. The NeRF's far plane is FAR_MARGIN times it, in normalised units."""
    from ace0_core.common.geometry import Intrinsics

    k = Intrinsics.centered(100.0, 200, 100)
    near = np.stack(np.meshgrid(np.linspace(-0.5, 0.5, 20), np.linspace(-0.2, 0.2, 10), [2.0]), -1).reshape(-1, 3)
    ignored = np.array([[0.0, 0.0, -50.0], [40.0, 0.0, 40.0]] * 50)  # behind the camera; far off to the side
    points = np.concatenate([near, ignored])
    seen = {"a": np.eye(4)}
    assert sparse_depth(points, seen, {"a": k}, {"a": True}) == pytest.approx(2.0)
    turned = make_pose(np.diag([1.0, -1.0, -1.0]), np.zeros(3))  # looking backwards: sees z = -50 at depth 50
    both = {"a": np.eye(4), "b": turned}
    assert sparse_depth(points, both, {"a": k, "b": k}, {"a": True, "b": False}) == pytest.approx(2.0)
    assert sparse_depth(points, both, {"a": k, "b": k}, {"a": True, "b": True}) == pytest.approx(50.0)
    assert sparse_depth(near[:50], seen, {"a": k}, {"a": True}) is None  # too few observations

    result = MethodResult("m", ["a"], seen, {"a": k}, {"a": True}, details={"sparse_depth": 2.0})
    assert far_plane(result, 0.25) == pytest.approx(FAR_MARGIN * 0.5)
    assert far_plane(replace(result, details={"sparse_depth": None}), 0.25) is None
    config = trainer_config(PRESETS["cpu-quick"], tmp_path / "transforms.json", tmp_path, far=1.5)
    assert config.pipeline.model.far_plane == 1.5
    assert trainer_config(PRESETS["cpu-quick"], tmp_path / "t.json", tmp_path).pipeline.model.far_plane == 1000.0


# --- pose accuracy ----------------------------------------------------------------------------


def test_reference_method_is_exact(scene, tmp_path):
    result, cached = run_method(ReferenceMethod(), scene, tmp_path / "reference")
    assert not cached and len(result.poses) == NUM_IMAGES
    metrics, failure = pose_accuracy(result.poses, scene.reference_poses, metric=True)
    assert failure is None
    assert metrics.registration_rate == 1.0
    assert metrics.share_5deg_5pct == metrics.share_2deg_2pct == metrics.share_5cm_5deg == 1.0
    assert metrics.median_rotation_deg < 1e-4 and metrics.median_centre_error < 1e-9


def test_perturbed_method_shows_its_perturbation(scene, tmp_path):
    result, _ = run_method(PerturbedMethod(), scene, tmp_path / "perturbed")
    metrics, failure = pose_accuracy(result.poses, scene.reference_poses, metric=False)
    assert failure is None
    assert metrics.num_registered == NUM_IMAGES - 1
    assert metrics.share_5deg_5pct == metrics.share_2deg_2pct == pytest.approx((NUM_IMAGES - 3) / NUM_IMAGES)
    assert metrics.share_5cm_5deg is None
    for name in PerturbedMethod.TURNED:
        rotation, centre, _ = metrics.per_frame[name]
        assert rotation == pytest.approx(10.0, abs=1e-4) and centre < 1e-9
    assert metrics.per_frame["frame_003.png"][0] == math.inf
    assert metrics.median_rotation_deg < 1e-4
    assert metrics.similarity.scale == pytest.approx(1 / PerturbedMethod.SIMILARITY.scale)


def test_too_few_posed_frames_count_as_all_failed(scene):
    one = {"frame_000.png": scene.reference_poses["frame_000.png"]}
    metrics, failure = pose_accuracy(one, scene.reference_poses, metric=True)
    assert "alignment needs 2" in failure
    assert metrics.num_registered == 1 and metrics.registration_rate == pytest.approx(1 / NUM_IMAGES)
    assert metrics.share_5deg_5pct == metrics.share_5cm_5deg == 0.0 and metrics.median_rotation_deg == math.inf
    assert metrics.to_dict()["median_rotation_deg"] is None


def test_ace0_method_keeps_registered_frames_and_their_reliability(scene, tmp_path, monkeypatch):
    """The ace0 plug-in against a stand-in engine: only registered images are posed."""
    import ace0_core.reconstruct as reconstruct
    from ace0_core.io.result import Reconstruction

    calls = []
    truth = scene.reference_poses

    def run_reconstruction(images, output, config, *, resume=False, **kwargs):
        calls.append((list(images), output, config, resume))
        n = len(images)
        registered = np.array([i != 2 for i in range(n)])
        return Reconstruction(
            names=[p.name for p in images],
            paths=list(images),
            poses=np.stack([truth[p.name] if registered[i] else np.eye(4) for i, p in enumerate(images)]),
            intrinsics=[f.intrinsics for f in scene.reference],
            confidence=np.arange(n, dtype=float) * 100,
            registered=registered,
            reliable=registered & (np.arange(n) > 4),
            joined_round=np.zeros(n, int),
        )

    monkeypatch.setattr(reconstruct, "run_reconstruction", run_reconstruction)
    result, _ = run_method(registry.METHODS["ace0"]("cpu"), scene, tmp_path / "ace0")
    ((images, output, config, resume),) = calls
    assert images == scene.images and output == tmp_path / "ace0" / "reconstruction" and resume
    assert config == reconstruct.ReconstructionConfig(device="cpu")
    assert sorted(result.poses) == [n for n in scene.names if n != "frame_002.png"]
    assert [n for n, ok in result.reliable.items() if ok] == names(range(5, NUM_IMAGES))
    assert result.confidence["frame_003.png"] == 300.0 and result.details["reliable"] == NUM_IMAGES - 5

    constant, _ = run_method(registry.METHODS["ace0-constant-depth"]("cpu"), scene, tmp_path / "constant")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", depth_prior="constant")
    assert constant.method == "ace0-constant-depth" and sorted(constant.poses) == sorted(result.poses)
    unpolished, _ = run_method(registry.METHODS["ace0-no-polish"]("cpu"), scene, tmp_path / "unpolished")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", polish=False)
    assert unpolished.method == "ace0-no-polish"
    matched, _ = run_method(registry.METHODS["ace0-match-register"]("cpu"), scene, tmp_path / "matched")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", match_register=True)
    assert matched.method == "ace0-match-register"
    small = registry.METHODS["ace0-short-side-240"]("cpu")
    run_method(small, scene, tmp_path / "small")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", short_side=240)
    # Its cache is its own; the default's settings (and so its earlier caches) are unchanged.
    assert small.settings()["short_side"] == 240 and "short_side" not in registry.METHODS["ace0"]("cpu").settings()
    loop, _ = run_method(registry.METHODS["ace0-loop"]("cpu"), scene, tmp_path / "loop")
    # The paper's loop alone: no polish, no extension, every round in full.
    assert calls[-1][2] == reconstruct.ReconstructionConfig(
        device="cpu", polish=False, extend=False, short_rounds=False
    )
    assert loop.method == "ace0-loop"
    run_method(registry.METHODS["ace0-full-rounds"]("cpu"), scene, tmp_path / "full")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", short_rounds=False)
    # Short rounds (the default) are in the default's fingerprint: caches of the full-round default rerun.
    assert registry.METHODS["ace0"]("cpu").settings()["short_rounds"] is True
    assert "short_rounds" not in registry.METHODS["ace0-full-rounds"]("cpu").settings()
    paper_rule = registry.METHODS["ace0-min-new-share-0"]("cpu")
    run_method(paper_rule, scene, tmp_path / "share")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", min_new_share=0.0)
    # The preset's share (the cpu preset's 0.1) is in the default's fingerprint: caches of the paper's rule rerun.
    assert registry.METHODS["ace0"]("cpu").settings()["min_new_share"] == 0.1
    assert "min_new_share" not in paper_rule.settings()
    (scene.folder / "masks").mkdir(exist_ok=True)
    run_method(registry.METHODS["ace0-masks"]("cpu"), scene, tmp_path / "masks")
    assert calls[-1][2] == reconstruct.ReconstructionConfig(device="cpu", masks=scene.folder / "masks")
    assert set(registry.METHODS["ace0"]("cpu").settings()).isdisjoint({"masks", "extend"})
    # What each stage posed, where the focal came from and the seconds per stage reach the report.
    assert result.details["stage_posed"] == {} and result.details["focal_source"] == ""
    entry = {
        "status": "ok",
        "num_reliable": 3,
        "details": {
            **result.details,
            "stage_posed": {"loop": 5, "polish": 2, "extension": 1},
            "focal_source": "EXIF (8 of 8 images)",
            "stage_seconds": {"seed": 12.0, "grow": 30.4},
            "checks": ["the cameras barely move"],
        },
    }
    lines = report.stages_markdown({"scenes": {"s": {"methods": {"ace0": entry}}}})
    assert "| s | ace0 | 5 | 2 | 1 | 3 | EXIF (8 of 8 images) | seed 12, grow 30 |" in lines
    assert "- s / ace0: the cameras barely move" in lines
    # The extension's seconds are split into COLMAP's SIFT, matching and loop, summed over its growths.
    rounds = [
        {"round": "polish", "seconds": 3.0},
        {"round": "extend", "seconds": 60.0, "parts": {"SIFT": 20.0, "matching": 30.0, "loop": 10.0}},
        {"round": "extend", "seconds": 14.0, "parts": {"SIFT": 0.0, "matching": 4.0, "loop": 10.0}},
    ]
    entry["details"]["stage_seconds"] = {"grow": 30.4, "extend": 74.0}
    entry["details"]["extend_seconds"] = extension_parts(rounds)
    lines = report.stages_markdown({"scenes": {"s": {"methods": {"ace0": entry}}}})
    assert any("| grow 30, extend 74 (SIFT 20, matching 34, loop 20) |" in line for line in lines), lines


def test_sparse_colmap_ace0_starts_ace0_from_colmap_on_every_third_image(scene, tmp_path, monkeypatch):
    """COLMAP runs on the subset only; ACE0 (a stand-in here) gets all images and that model."""
    import ace0_core.reconstruct as reconstruct
    from ace0_core.io.poses import read_poses
    from ace0_core.io.result import Reconstruction

    calls = []
    truth = scene.reference_poses

    def run_reconstruction(images, output, config, *, init_from=None, resume=False, **kwargs):
        calls.append((list(images), init_from, read_poses(init_from)))
        n = len(images)
        return Reconstruction(
            names=[p.name for p in images],
            paths=list(images),
            poses=np.stack([truth[p.name] for p in images]),
            intrinsics=[f.intrinsics for f in scene.reference],
            confidence=np.full(n, 2000.0),
            registered=np.ones(n, bool),
            reliable=np.ones(n, bool),
            joined_round=np.zeros(n, int),
        )

    monkeypatch.setattr(reconstruct, "run_reconstruction", run_reconstruction)
    result, _ = run_method(registry.METHODS["sparse-colmap-ace0"]("cpu"), scene, tmp_path / "sparse")
    ((images, init_from, given),) = calls
    assert images == scene.images
    assert {f.name for f in given} <= set(scene.names[::3]) and len(given) >= 2
    metrics, _ = pose_accuracy({f.name: f.c2w for f in given}, {f.name: truth[f.name] for f in given}, metric=False)
    assert metrics.median_rotation_deg < 1.0  # COLMAP's own poses go in, unchanged
    assert sorted(result.poses) == scene.names
    assert result.details["colmap_images"] == len(scene.names[::3]) == 6
    assert result.details["colmap_posed"] == len(given)


def test_colmap_poses_the_scene(scene, tmp_path):
    result, _ = run_method(registry.METHODS["colmap-fast"]("cpu"), scene, tmp_path / "colmap-fast")
    assert len(result.poses) >= NUM_IMAGES - 2 and all(result.reliable.values())
    assert result.details["models"] >= 1 and result.details["model_sizes"][0] == len(result.poses)
    assert min(result.confidence.values()) > 0  # observed 3D points per image
    assert {k.fx for k in result.intrinsics.values()} == {next(iter(result.intrinsics.values())).fx}  # one camera
    metrics, _ = pose_accuracy(result.poses, scene.reference_poses, metric=False)
    assert metrics.share_5deg_5pct >= (NUM_IMAGES - 2) / NUM_IMAGES


def test_colmap_with_masks_follows_the_turning_object(synthetic_scene, tmp_path):
    # An object turning before a still camera in a textured room: on the whole images COLMAP sees a
    # camera that does not move and builds no model; on the object's pixels it follows the orbit.
    subject, folder = synthetic_scene(16, 320, 240, name="turntable", trajectory="turntable", seed=0, arc_deg=120)
    turning = load_scene(folder)
    plain, _ = run_method(ColmapMethod("colmap-fast", fast=True), turning, tmp_path / "plain")
    masked, _ = run_method(ColmapMethod("colmap-fast-masks", fast=True, masks=True), turning, tmp_path / "masked")
    assert len(plain.poses) < len(subject.names) // 2
    assert len(masked.poses) == len(subject.names)
    metrics, _ = pose_accuracy(masked.poses, turning.reference_poses, metric=False)
    assert metrics.share_5deg_5pct == 1.0, metrics
    unmasked = tmp_path / "unmasked"  # the same images, no masks/ folder
    unmasked.mkdir()
    (unmasked / "images").symlink_to(folder / "images")
    with pytest.raises(Ace0Error, match="no masks/ folder"):
        ColmapMethod("colmap-masks", masks=True).run(load_scene(unmasked), tmp_path / "none")


# --- the command ------------------------------------------------------------------------------


def test_benchmark_writes_the_report_and_skips_finished_work(scene_folder, tmp_path, monkeypatch):
    monkeypatch.setitem(registry.METHODS, "perturbed", lambda device: PerturbedMethod())
    PerturbedMethod.calls.clear()
    config = cli.BenchmarkConfig(scenes=(scene_folder,), output=tmp_path / "out", methods=("reference", "perturbed"))
    results = cli.run_benchmark(config)
    entries = results["scenes"]["synthetic"]["methods"]
    assert set(entries) == {"reference", "perturbed"} and PerturbedMethod.calls == ["synthetic"]
    assert entries["reference"]["poses"]["share_5deg_5pct"] == 1.0
    assert entries["perturbed"]["poses"]["num_registered"] == NUM_IMAGES - 1
    assert entries["perturbed"]["nerf"] is None and not entries["perturbed"]["cached"]

    out = tmp_path / "out"
    assert json.loads((out / "results.json").read_text()) == results
    markdown = (out / "results.md").read_text()
    assert "| synthetic | perturbed | 16/17 (94%) |" in markdown and "## Summary" in markdown
    assert " at commit " in markdown and " threads, torch " in markdown  # the machine it ran on
    # The two methods against each other: the 16 frames both posed, the 2 turned ones apart by 10 degrees.
    agreement = results["scenes"]["synthetic"]["agreement"]["reference / perturbed"]
    assert agreement["num_common"] == NUM_IMAGES - 1 and agreement["median_rotation_deg"] < 1e-4
    assert agreement["share_5deg_5pct"] == pytest.approx((NUM_IMAGES - 3) / (NUM_IMAGES - 1))
    assert "## Agreement between methods" in markdown
    assert "| synthetic | reference / perturbed | 16 | 0.00 | 0.00% | 87.5% | 87.5% | 0.00 / 0.00 |" in markdown
    for plot in (
        "trajectory_synthetic_reference",
        "trajectory_synthetic_perturbed",
        "share_5deg_5pct",
        "registration_rate",
    ):
        with Image.open(out / "plots" / f"{plot}.png") as image:
            assert image.size[0] > 100
    assert not (out / "plots" / "psnr.png").exists()  # no view synthesis, no PSNR chart

    rerun = cli.run_benchmark(config)
    assert PerturbedMethod.calls == ["synthetic"]  # not run again
    again = rerun["scenes"]["synthetic"]["methods"]["perturbed"]
    assert again["cached"] and again["poses"] == entries["perturbed"]["poses"]

    # Each run records its commit; a report that reads poses of other code says at which commit they were made.
    commit = results["benchmark"]["machine"]["commit"]
    assert again["details"]["commit"] == commit and "were computed at" not in markdown
    cache = out / "synthetic" / "perturbed" / "result.json"
    older = json.loads(cache.read_text())
    older["details"]["commit"] = "0123abc"
    cache.write_text(json.dumps(older))
    cli.run_benchmark(config)
    line = next(x for x in (out / "results.md").read_text().splitlines() if x.startswith("The poses were computed"))
    assert "0123abc (1 run)" in line and f"{commit} (1 run)" in line and line.endswith(f"written at {commit}.")
    assert "(resumed)" not in (out / "results.md").read_text()

    # A run that continued an interrupted one says so: its time leaves out the part before.
    older["details"]["resumed"] = True
    cache.write_text(json.dumps(older))
    cli.run_benchmark(config)
    markdown = (out / "results.md").read_text()
    assert "reg. · " in markdown and " (resumed) |" in markdown and "leaves out the time spent before" in markdown


def test_scene_without_reference_is_posed_but_not_scored(scene_folder, tmp_path):
    folder = tmp_path / "unposed_scene"
    (folder / "images").mkdir(parents=True)
    for path in sorted((scene_folder / "images").iterdir())[:8]:
        (folder / "images" / path.name).write_bytes(path.read_bytes())
    results = cli.run_benchmark(
        cli.BenchmarkConfig(scenes=(folder,), output=tmp_path / "out", methods=("colmap-fast", "reference"))
    )
    scene_entry = results["scenes"]["unposed_scene"]
    assert not scene_entry["reference"]
    colmap, reference = scene_entry["methods"]["colmap-fast"], scene_entry["methods"]["reference"]
    assert colmap["status"] == "ok" and colmap["poses"] is None and colmap["num_posed"] >= 6
    assert reference["status"] == "failed" and "no reference.json" in reference["error"]
    markdown = (tmp_path / "out" / "results.md").read_text()
    assert "## Pose accuracy" not in markdown and "- unposed_scene / reference: Ace0Error" in markdown
    with Image.open(tmp_path / "out" / "plots" / "trajectory_unposed_scene_colmap-fast.png") as image:
        assert image.size[0] > 100


def test_bad_input_is_a_one_line_error(scene_folder, tmp_path, monkeypatch, capsys):
    (tmp_path / "no_images").mkdir()
    cases = {
        ("--scenes", str(tmp_path / "no_images")): "has no images/ folder",
        ("--scenes", str(tmp_path / "missing")): "is not a folder",
        ("--scenes", str(scene_folder), "--methods", "ace0", "nope"): "unknown method 'nope'",
        ("--scenes", str(scene_folder), "--nerf-preset", "cpu-quick", "--nerf-iterations", "0"): "not positive",
        (
            "--scenes",
            str(scene_folder),
            "--nerf-preset",
            "cpu-quick",
            "--nerf-scenes",
            "elsewhere",
        ): "not among --scenes",
    }
    if not torch.cuda.is_available():
        cases[("--scenes", str(scene_folder), "--nerf-preset", "paper")] = "none is available"
    for args, message in cases.items():
        monkeypatch.setattr(sys, "argv", ["ace0-benchmark", *args, "--output", str(tmp_path / "out")])
        with pytest.raises(SystemExit) as exit_info:
            cli.entrypoint()
        assert exit_info.value.code == 2
        error = capsys.readouterr().err.strip()
        assert error.startswith("error: ") and message in error and "\n" not in error


# --- Nerfacto ---------------------------------------------------------------------------------

SMOKE = replace(PRESETS["cpu-quick"], name="smoke", iterations=8, rays_per_batch=256, max_side=48)


@dataclass
class Partial:
    """The reference poses of every image but frame_016 (a test view)."""

    name: str = "partial"

    def settings(self) -> dict:
        return {}

    def run(self, scene, workdir):
        full = ReferenceMethod().run(scene, workdir)
        kept = [n for n in full.poses if n != "frame_016.png"]
        return MethodResult(
            self.name,
            scene.names,
            {n: full.poses[n] for n in kept},
            {n: full.intrinsics[n] for n in kept},
            {n: True for n in kept},
        )


@pytest.mark.slow
def test_nerfacto_smoke_run(scene, tmp_path):
    """Nerfacto trains for a few iterations, renders every test view (one unposed) and scores
    them: finite PSNR and SSIM, LPIPS a number or unavailable with the reason; a rerun is cached."""
    import torchmetrics.image.lpip as lpip

    original = lpip.LearnedPerceptualImagePatchSimilarity
    result_folder = tmp_path / "partial"
    run_method(Partial(), scene, result_folder)
    calls = []
    metrics, cached = run_view_synthesis(
        scene,
        result_folder,
        SMOKE,
        result_folder / "nerf",
        tmp_path / "images",
        lambda phase, done, total: calls.append((phase, done, total)),
    )
    assert not cached
    assert math.isfinite(metrics["psnr"]) and math.isfinite(metrics["ssim"])
    if metrics["lpips"] is None:
        assert "AlexNet" in metrics["lpips_unavailable"]
    else:
        assert 0.0 <= metrics["lpips"] <= 1.0 and "lpips_unavailable" not in metrics
    assert metrics["num_train"] == NUM_IMAGES - 3 and metrics["num_test"] == 3 and metrics["num_test_unposed"] == 1
    assert set(metrics["per_view"]) == set(scene.test) and not metrics["per_view"]["frame_016.png"]["posed"]
    for name in scene.test:
        with Image.open(result_folder / "nerf" / "renders" / name) as image:
            assert image.size == (96, 36)  # ground truth | rendering
    assert ("train", SMOKE.iterations, SMOKE.iterations) in calls and ("render", 3, 3) in calls
    assert lpip.LearnedPerceptualImagePatchSimilarity is original  # the LPIPS patch is undone

    again, cached = run_view_synthesis(scene, result_folder, SMOKE, result_folder / "nerf", tmp_path / "images")
    assert cached and again == metrics


class Interrupt(Exception):
    pass


@pytest.mark.slow
def test_an_interrupted_nerf_resumes_its_training_and_its_scoring(scene, tmp_path):
    """A run stopped while training resumes from its last checkpoint, not from the start; one
    stopped while rendering keeps the views it scored; at the end one checkpoint is left."""
    preset = replace(SMOKE, iterations=20)  # a checkpoint every 2 iterations
    result_folder, nerf = tmp_path / "partial", tmp_path / "partial" / "nerf"
    run_method(Partial(), scene, result_folder)

    def stop_at(phase: str, step: int, calls: list):
        def progress(this_phase, done, total):
            calls.append((this_phase, done))
            if (this_phase, done) == (phase, step):
                raise Interrupt

        return progress

    first: list = []
    with pytest.raises(Interrupt):
        run_view_synthesis(scene, result_folder, preset, nerf, tmp_path / "images", stop_at("train", 11, first))
    state = json.loads((nerf / "training.json").read_text())
    assert state["step"] == 8 and state["train_seconds"] > 0  # the checkpoint of step 10 was never saved
    checkpoints = sorted(p.name for p in (nerf / "nerfstudio").rglob("*.ckpt"))
    assert checkpoints == ["step-000000008.ckpt"]

    second: list = []
    with pytest.raises(Interrupt):
        run_view_synthesis(scene, result_folder, preset, nerf, tmp_path / "images", stop_at("render", 1, second))
    trained = [done for phase, done in second if phase == "train"]
    assert trained[0] > 9 and trained[-1] == 20  # resumed after step 8
    views = json.loads((nerf / "views.json").read_text())
    (scored,) = views["per_view"].values()  # the view scored before the second stop
    scored["psnr"] = 123.0  # marks it: a resumed run must keep it, not render it again
    (nerf / "views.json").write_text(json.dumps(views))

    third: list = []
    metrics, cached = run_view_synthesis(
        scene, result_folder, preset, nerf, tmp_path / "images", lambda p, d, t: third.append((p, d))
    )
    assert not cached and metrics["train_resumed_at"] == [9]
    assert not any(phase == "train" for phase, _ in third)  # training was complete: loaded, not run
    assert sorted(view["psnr"] for view in metrics["per_view"].values())[-1] == 123.0
    assert math.isfinite(metrics["psnr"]) and set(metrics["per_view"]) == set(scene.test)
    assert sorted(p.name for p in (nerf / "nerfstudio").rglob("*.ckpt")) == ["step-000000019.ckpt"]


def test_a_nerf_of_other_inputs_is_not_resumed(scene, tmp_path):
    """Checkpoints left by a training of another fingerprint are deleted, not loaded."""
    from benchmark.nerf import _resume_training

    config = trainer_config(SMOKE, tmp_path / "transforms.json", tmp_path)
    checkpoints = config.get_checkpoint_dir()
    checkpoints.mkdir(parents=True)
    (checkpoints / "step-000000004.ckpt").write_bytes(b"x")
    state = tmp_path / "training.json"
    old = {"fingerprint": "old", "step": 4, "train_seconds": 3.0, "resumed_at": []}
    state.write_text(json.dumps(old))
    assert _resume_training(config, state, "old", SMOKE.iterations) == old
    assert config.load_step == 4 and config.max_num_iterations == SMOKE.iterations - 5

    config = trainer_config(SMOKE, tmp_path / "transforms.json", tmp_path)
    assert _resume_training(config, state, "new", SMOKE.iterations)["step"] == -1
    assert config.load_dir is None and not list(checkpoints.iterdir())
