"""ACE0 from unposed images on a synthetic scene: accuracy, outputs, resume, bad input."""

import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import ace0_core.reconstruct as reconstruct_module
import ace0_core.scr.buffer as buffer_module
from ace0_core.checkpoint import LoopState
from ace0_core.common.errors import Ace0Error
from ace0_core.common.evaluation import evaluate_poses
from ace0_core.common.geometry import parse_pose_line
from ace0_core.config import ReconstructionConfig
from ace0_core.io.poses import read_transforms
from ace0_core.presets import PRESETS
from ace0_core.reconstruct import (
    first_round_needed,
    loop_ends,
    round_schedule_factor,
    run_reconstruction,
    seed_trials_end,
)

# Small and short: CI runs this on two CPU cores (short rounds: the default).
QUICK = ReconstructionConfig(short_side=240, buffer_passes=4, num_seeds=2, max_rounds=6)


@pytest.fixture(scope="module")
def scene(synthetic_scene):
    return synthetic_scene(24, 320, 240, trajectory="orbit", seed=1, arc_deg=120, shuffle=True)


@pytest.fixture(scope="module")
def mapping_calls():
    """What the reconstruction fixture's run asked of mapping and of the training buffer."""
    return {"batches": [], "sampled": []}


@pytest.fixture(scope="module")
def reconstruction(scene, tmp_path_factory, mapping_calls):
    _, folder = scene
    out = tmp_path_factory.mktemp("recon") / "out"
    real_train, real_sample = reconstruct_module.train_scene_model, buffer_module._sample_image

    def train(*args, description="", **kwargs):
        mapping_calls["batches"].append((description, args[3].batch_size))
        return real_train(*args, description=description, **kwargs)

    def sample(images, index, *args, **kwargs):
        mapping_calls["sampled"].append(index)
        return real_sample(images, index, *args, **kwargs)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(reconstruct_module, "train_scene_model", train)
        patch.setattr(buffer_module, "_sample_image", sample)
        return run_reconstruction(folder / "images", out, QUICK), out


@pytest.mark.xdist_group("reconstruction")
@pytest.mark.slow
def test_seed_trials_use_their_batch_and_share_the_buffer(reconstruction, mapping_calls):
    engine = QUICK.engine
    seeds = [b for d, b in mapping_calls["batches"] if d.startswith("seed")]
    rounds = [b for d, b in mapping_calls["batches"] if not d.startswith("seed")]
    assert 1 <= len(seeds) <= QUICK.num_seeds and rounds
    assert set(seeds) == {engine.seed_batch_size} and set(rounds) == {engine.mapping.batch_size}
    # One cache for the seed trials and the rounds: no image's entries are sampled twice.
    sampled = mapping_calls["sampled"]
    assert sampled and len(sampled) == len(set(sampled))


@pytest.mark.xdist_group("reconstruction")
@pytest.mark.slow
def test_most_frames_register_with_accurate_poses(scene, reconstruction):
    # The issue's bar, which needs the bundle-adjustment polish (ACE0's own poses fall short).
    truth, _ = scene
    rec, _ = reconstruction
    est = {n: rec.poses[i] for i, n in enumerate(rec.names) if rec.registered[i]}
    metrics = evaluate_poses(est, dict(zip(truth.names, truth.c2w)))
    print(metrics.summary())
    assert metrics.registration_rate >= 0.9
    assert metrics.median_rotation_deg < 2.0
    assert metrics.median_centre_error < 0.02


@pytest.mark.xdist_group("reconstruction")
@pytest.mark.slow
def test_outputs_are_written_and_consistent(reconstruction):
    rec, out = reconstruction
    for name in (
        "transforms.json",
        "poses.txt",
        "scene_model.pt",
        "point_cloud.ply",
        "cameras.ply",
        "reconstruction.png",
        "stats.json",
    ):
        assert (out / name).is_file(), name
    frames = {f.name: f for f in read_transforms(out / "transforms.json")}
    assert set(frames) == set(rec.names)  # every input image is listed
    for i, name in enumerate(rec.names):
        np.testing.assert_allclose(frames[name].c2w, rec.poses[i], atol=1e-9)
        assert frames[name].extra["round"] == rec.joined_round[i]
        assert frames[name].confidence == rec.confidence[i]
    lines = (out / "poses.txt").read_text().splitlines()
    name, pose, focal, conf = parse_pose_line(lines[0])
    np.testing.assert_allclose(pose, rec.poses[rec.names.index(name)], atol=1e-6)
    assert focal == pytest.approx(rec.intrinsics[0].fx, rel=1e-6)
    assert (out / "point_cloud.ply").read_bytes().startswith(b"ply") and len(rec.points) > 100
    stats = json.loads((out / "stats.json").read_text())
    assert stats["registered"] == int(rec.registered.sum()) and stats["rounds"][0]["round"] == 0
    # Where it ran: the machine, the precision and the kernels' instruction sets (bf16's speed hangs on them).
    run = stats["run"]
    assert run["precision"] in ("fp32", "bf16") and run["threads"] >= 1 and run["seconds"]["total"] > 0
    assert run["cpu_kernels"].split()[0] == torch.backends.cpu.get_cpu_capability()
    # The bundle-adjustment polish ran last, adjusted most images (those it posed by PnP included:
    # they are adjusted with the rest but counted apart) and lowered the reprojection error.
    polish = stats["rounds"][-1]
    assert polish["round"] == "polish" and polish["polished"] + polish["joined"] >= 0.8 * stats["registered"]
    assert polish["error_after_px"] < polish["error_before_px"]
    # ... and refined a radial distortion term with the focal, which the rendered pinhole images do
    # not have; transforms.json carries it as nerfstudio's OPENCV k1.
    assert stats["radial"] == polish["radial"] == rec.radial and abs(rec.radial) < 0.02
    assert {f.radial for f in frames.values()} == {rec.radial}
    assert json.loads((out / "transforms.json").read_text())["camera_model"] == ("OPENCV" if rec.radial else "PINHOLE")


def test_the_loop_ends_by_the_papers_rule_or_the_given_share():
    assert loop_ends(10, 24, 24) and loop_ends(100, 100, 200) and loop_ends(200, 201, 300)
    assert not loop_ends(100, 102, 300)
    assert loop_ends(100, 102, 300, min_new_share=0.05) and not loop_ends(100, 115, 300, min_new_share=0.05)


def test_the_cpu_preset_ends_the_loop_at_a_tenth_new_and_the_paper_preset_by_its_rule_alone():
    assert ReconstructionConfig(device="cpu").engine.min_new_share == 0.1
    assert ReconstructionConfig(device="cpu", preset="paper").engine.min_new_share == 0.0
    assert ReconstructionConfig(device="cpu", min_new_share=0.0).engine.min_new_share == 0.0  # the flag wins
    assert ReconstructionConfig(device="cpu", min_new_share=0.05).check().engine.min_new_share == 0.05
    # templering's second round under the cpu preset: 14 -> 17 of 47 ends the loop; the paper's rule goes on.
    assert loop_ends(14, 17, 47, PRESETS["cpu"].min_new_share) and not loop_ends(
        14, 17, 47, PRESETS["paper"].min_new_share
    )


def test_seed_trials_end_at_a_seed_that_registers_most_of_the_others():
    cpu, paper = PRESETS["cpu"].seed_enough, PRESETS["paper"].seed_enough
    assert seed_trials_end(0.89, 19, 20, cpu)  # kitti_seq00_f100's first trial: the later ones did worse
    assert not seed_trials_end(0.43, 130, 300, cpu)  # tum_fr1_rpy at 300 frames: the next trial may do better
    assert not seed_trials_end(0.89, 19, 20, paper) and seed_trials_end(1.0, 20, 20, paper)  # the paper tries all


def _loop_state(joined: list[int], round_: int) -> LoopState:
    """A loop state whose image i joined in round joined[i] (-1: not registered)."""
    joined_round = np.array(joined)
    return LoopState(
        round_, None, np.zeros((len(joined), 4, 4)), np.zeros(len(joined)), joined_round >= 0, joined_round
    )


def test_a_round_that_maps_few_new_images_runs_a_shorter_schedule():
    state = _loop_state
    seeded = state([0, 0, 1, 1, 1, -1, -1, -1], round_=1)  # round 1 registered 3 beside the 2 seed images
    assert round_schedule_factor(seeded, 1) == 1.0  # the round after the seed: always in full
    assert round_schedule_factor(seeded, 2) == 1.0  # 3 new of 5: in full
    tail = state([0] * 2 + [1] * 20 + [2] + [-1] * 5, round_=2)  # 1 new of 23
    assert round_schedule_factor(tail, 3) == 0.5  # the floor
    some = state([0] * 2 + [1] * 16 + [2] * 2 + [-1] * 5, round_=2)  # 2 new of 20: 4 x 10%
    assert round_schedule_factor(some, 3) == 0.5  # 4 x 10% is under the floor
    more = state([0] * 2 + [1] * 14 + [2] * 4 + [-1] * 5, round_=2)  # 4 new of 20: 4 x 20%
    assert round_schedule_factor(more, 3) == pytest.approx(0.8)


def test_no_first_round_when_the_seed_model_registered_nearly_every_image():
    seeded = _loop_state([0] * 6, round_=0)  # the seed model registered all six
    assert not first_round_needed(seeded, short_rounds=True, given_poses=False)
    assert not first_round_needed(_loop_state([0] * 9 + [-1], round_=0), short_rounds=True, given_poses=False)
    assert first_round_needed(seeded, short_rounds=False, given_poses=False)  # the paper's loop
    assert first_round_needed(seeded, short_rounds=True, given_poses=True)  # given poses
    assert first_round_needed(_loop_state([0] * 5 + [-1], round_=0), short_rounds=True, given_poses=False)
    assert first_round_needed(_loop_state([0] * 6, round_=1), short_rounds=True, given_poses=False)  # resumed


@pytest.mark.xdist_group("reconstruction")
@pytest.mark.slow
def test_the_rounds_end_by_the_loop_rule_and_an_idle_warm_refit_is_skipped(reconstruction):
    rec, _ = reconstruction
    rounds = [r for r in rec.rounds if isinstance(r["round"], int) and r["round"] > 0]
    n, share = len(rec.names), QUICK.engine.min_new_share
    assert all(0 < r["inlier_share"] <= 1 for r in rounds)  # how far the mapping got, for stats.json
    assert not QUICK.engine.refit_from_scratch
    for r in rounds[:-1]:  # every round but the last grew enough to go on
        assert not loop_ends(r["mapped"], r["registered"], n, share)
    last = rounds[-1]
    assert loop_ends(last["mapped"], last["registered"], n, share) or len(rounds) == QUICK.max_rounds
    refit = next(r for r in rec.rounds if r["round"] == "refit")
    # The warm refit maps only when the last round added images the head has not been trained on.
    assert (refit["iterations"] > 0) == (last["registered"] > last["mapped"])


@pytest.mark.slow
def test_resume_after_a_crash_gives_the_uninterrupted_result(scene, tmp_path, monkeypatch):
    _, folder = scene
    config = ReconstructionConfig(short_side=240, schedule_scale=0.4, buffer_passes=2, num_seeds=1, max_rounds=2)
    real_register = reconstruct_module._register

    def crash_in_round_two(*args, **kwargs):
        if args[5] == 2:  # the round being registered
            raise KeyboardInterrupt("simulated crash")
        return real_register(*args, **kwargs)

    monkeypatch.setattr(reconstruct_module, "_register", crash_in_round_two)
    with pytest.raises(KeyboardInterrupt):
        run_reconstruction(folder / "images", tmp_path / "crashed", config)
    monkeypatch.setattr(reconstruct_module, "_register", real_register)
    saved = LoopState.latest(tmp_path / "crashed")
    assert saved is not None and saved.round == 1

    def no_reseeding(*args, **kwargs):
        raise AssertionError("resume must not seed again")

    monkeypatch.setattr(reconstruct_module, "seed_reconstruction", no_reseeding)
    resumed = run_reconstruction(folder / "images", tmp_path / "crashed", config, resume=True)
    rounds = [r["round"] for r in resumed.rounds]
    assert rounds[-4:] == [1, 2, "refit", "polish"] and rounds.count(1) == 1
    # Images registered before the crash keep the round they joined.
    joined = saved.joined_round >= 0
    np.testing.assert_array_equal(resumed.joined_round[joined], saved.joined_round[joined])
    monkeypatch.undo()
    straight = run_reconstruction(folder / "images", tmp_path / "straight", config)
    np.testing.assert_array_equal(resumed.registered, straight.registered)
    np.testing.assert_allclose(resumed.poses, straight.poses, atol=1e-6)
    assert resumed.intrinsics[0].fx == pytest.approx(straight.intrinsics[0].fx, abs=1e-6)


@pytest.mark.parametrize(("from_sweep", "polish"), [(False, True), (False, False), (True, False)])
@pytest.mark.slow
def test_the_mapping_refines_the_focal_only_without_the_polish(scene, tmp_path, monkeypatch, from_sweep, polish):
    """With the polish the loop keeps its start and the polish refines it on tracks; without it the
    mapping refines the pairs' focal (the paper's loop) and keeps the sweep's (weakly observed)."""
    from ace0_core.sfm.calibration import FocalEstimate

    _, folder = scene
    ratio = 0.7
    estimate = (
        FocalEstimate(ratio, 2.0, 1.5, 9, (ratio, ratio, ratio)) if from_sweep else FocalEstimate(ratio, ratio, 0.1, 9)
    )
    monkeypatch.setattr(reconstruct_module, "self_calibrate", lambda *args, **kwargs: estimate)
    calls = []
    real_train, real_polish = reconstruct_module.train_scene_model, reconstruct_module.polish_poses

    def train(*args, description="", **kwargs):
        calls.append((description, args[3].refine_focal))
        return real_train(*args, description=description, **kwargs)

    def polish_poses(*args, **kwargs):
        calls.append(("polish", kwargs["refine_focal"]))
        return real_polish(*args, **kwargs)

    monkeypatch.setattr(reconstruct_module, "train_scene_model", train)
    monkeypatch.setattr(reconstruct_module, "polish_poses", polish_poses)
    # Two seeds and 0.4 of the schedule: one seed at 0.25 left no reliable pose in a full-suite run (bf16).
    config = ReconstructionConfig(
        short_side=240, schedule_scale=0.4, buffer_passes=2, num_seeds=2, max_rounds=1, polish=polish, extend=False
    )
    run_reconstruction(folder / "images", tmp_path / "out", config)

    def refined(step):
        return {r for d, r in calls if d.startswith(step)}

    in_mapping = not polish and not from_sweep
    assert refined("seed") == {False} and refined("polish") == ({True} if polish else set())
    assert refined("round 1") == {in_mapping} and refined("final refit") == {in_mapping}
    assert LoopState.latest(tmp_path / "out").focal_from_sweep is from_sweep


@pytest.mark.slow
def test_a_run_killed_in_the_final_refit_resumes_with_the_refit(scene, tmp_path, monkeypatch):
    _, folder = scene
    # fp32 on every CPU: at this quarter schedule a bf16 seed model (a Zen 5 host) did not re-register
    # its own pair, and this test is about resuming, not about the seed.
    config = ReconstructionConfig(
        short_side=240, schedule_scale=0.25, buffer_passes=2, num_seeds=1, max_rounds=8, precision="fp32"
    )

    def crash_in_refit(*args, **kwargs):
        raise KeyboardInterrupt("simulated crash")

    monkeypatch.setattr(reconstruct_module, "_refit", crash_in_refit)
    with pytest.raises(KeyboardInterrupt):
        run_reconstruction(folder / "images", tmp_path / "out", config)
    monkeypatch.undo()
    saved = LoopState.latest(tmp_path / "out")
    assert saved.loop_done
    resumed = run_reconstruction(folder / "images", tmp_path / "out", config, resume=True)
    # No mapping round is added after the loop ended: the stats are the saved ones plus the refit.
    assert [r["round"] for r in resumed.rounds] == [s.round for s in saved.stats] + ["refit", "polish"]


def test_bad_input_gives_one_line_errors(scene, tmp_path):
    _, folder = scene
    single = tmp_path / "single"
    single.mkdir()
    (single / "a.png").write_bytes(
        (folder / "images" / sorted(p.name for p in (folder / "images").iterdir())[0]).read_bytes()
    )
    with pytest.raises(Ace0Error, match="at least 2|only 1"):
        run_reconstruction(single, tmp_path / "o1", QUICK)
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("user data")
    with pytest.raises(Ace0Error, match="not empty"):
        run_reconstruction(folder / "images", full, QUICK)
    assert (full / "keep.txt").read_text() == "user data"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(Ace0Error, match="not a folder|cannot create"):
        run_reconstruction(folder / "images", blocker / "out", QUICK)


@pytest.mark.slow
def test_no_overlap_is_a_clear_error(tmp_path):
    rng = np.random.default_rng(0)
    from PIL import Image

    images = tmp_path / "noise"
    images.mkdir()
    for i in range(4):
        Image.fromarray(rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)).save(images / f"{i}.png")
    with pytest.raises(Ace0Error, match="overlap"):
        run_reconstruction(images, tmp_path / "out", QUICK)


@pytest.mark.parametrize(
    "option, value, words",
    [
        ("num_seeds", 0, "--num-seeds 0 is below 1"),
        ("buffer_passes", 0, "--buffer-passes 0 is below 1"),
        ("batch_size", 0, "--batch-size 0 is below 1"),
        ("max_rounds", 0, "--max-rounds 0 is below 1"),
        ("schedule_scale", -1.0, "--schedule-scale -1.0 is not positive"),
        ("refit_scale", 0.0, "--refit-scale 0.0 is not positive"),
        ("max_images", 1, "--max-images 1 leaves too few images"),
        ("focal", -5.0, "--focal -5.0 is not positive"),
        ("min_new_share", 1.0, r"--min-new-share 1.0 is outside \[0, 1\)"),
    ],
)
def test_an_option_out_of_range_stops_before_any_work(scene, tmp_path, option, value, words):
    # A zero once read as "the preset's" (--num-seeds 0 tried 3 seeds) or ran a seed that could not work.
    _, folder = scene
    with pytest.raises(Ace0Error, match=words):
        run_reconstruction(folder / "images", tmp_path / "out", dataclasses.replace(QUICK, **{option: value}))
    assert not (tmp_path / "out").exists()


@pytest.mark.slow
def test_the_paper_preset_a_gpu_user_gets_runs_end_to_end(synthetic_scene, tmp_path):
    """`--preset paper` (the default with CUDA) through the command line on the CPU: the paper's head,
    seeds at the rounds' batch, a refit from scratch; its schedule cut through the preset's own knobs,
    iterations x0.02 and a batch of 512 instead of 5120, so that it takes a minute or two."""
    truth, folder = synthetic_scene(10, 320, 240, trajectory="orbit", seed=1, arc_deg=60, shuffle=True)
    out = tmp_path / "out"
    quick = ("--schedule-scale", "0.02", "--batch-size", "512", "--num-seeds", "1", "--buffer-passes", "2")
    proc = subprocess.run(
        [sys.executable, "-m", "ace0_core.cli", "reconstruct", "--images", str(folder / "images")]
        + ["--output", str(out), "--device", "cpu", "--preset", "paper", "--short-side", "240", *quick],
        capture_output=True,
        text=True,
        timeout=900,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    stats = json.loads((out / "stats.json").read_text())
    engine = stats["run"]["engine"]
    assert engine["preset"] == "paper" and engine["head_width"] == PRESETS["paper"].head.width == 512
    assert engine["batch_size"] == engine["seed_batch_size"] == 512 and engine["refit_from_scratch"]
    assert engine["max_iterations"] == round(0.02 * PRESETS["paper"].mapping.max_iterations)
    refit = next(r for r in stats["rounds"] if r["round"] == "refit")
    assert refit["iterations"] > 0  # from scratch: the refit maps even after a round that added nothing
    assert stats["stage_posed"]["loop"] >= 8  # ACE0's own loop, not the additions, posed most images
    frames = {f.name: f.c2w for f in read_transforms(out / "transforms.json") if f.extra["registered"]}
    metrics = evaluate_poses(frames, dict(zip(truth.names, truth.c2w)))
    print(metrics.summary())
    assert metrics.registration_rate >= 0.9 and metrics.median_rotation_deg < 2.0


def test_cli_prints_one_line_without_traceback(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "ace0_core.cli",
            "reconstruct",
            "--images",
            str(tmp_path / "missing"),
            "--output",
            str(tmp_path / "out"),
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr and "does not exist" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_images_the_init_model_lacks_get_its_camera(scene):
    # Not the default 70%-of-diagonal guess: a new frame must be registered with the model's focal.
    from ace0_core.common.geometry import Intrinsics
    from ace0_core.io.poses import PosedFrame
    from ace0_core.reconstruct import _collection

    truth, folder = scene
    model_camera = Intrinsics.centered(1.3 * truth.intrinsics.fx, truth.intrinsics.width, truth.intrinsics.height)
    frames = [
        PosedFrame(n, f"images/{n}", truth.c2w[i], model_camera.resized(160, 120))  # at half resolution
        for i, n in enumerate(truth.names[:5])
    ]
    collection = _collection(folder / "images", ReconstructionConfig(), frames)
    for i in (0, 10, 20):
        k = collection.intrinsics(i)
        assert k.width == truth.intrinsics.width and k.fx == pytest.approx(model_camera.fx)
    k = _collection(folder / "images", ReconstructionConfig(focal=123.0), frames).intrinsics(10)
    assert k.fx == pytest.approx(123.0)  # --focal still wins for the new frames


@pytest.mark.slow
def test_init_from_a_colmap_model_of_half_the_frames_registers_the_rest(scene, tmp_path):
    # "Sparse COLMAP + ACE0": a model with the exact poses of every other frame along the path;
    # the frames it lacks are registered onto it and the loop continues.
    from ace0_core.io.poses import PosedFrame, write_colmap_model

    truth, folder = scene
    order = np.argsort(truth.trajectory_index)
    known = {truth.names[i] for i in order[0::2]}
    frames = [
        PosedFrame(n, f"images/{n}", truth.c2w[i], truth.intrinsics) for i, n in enumerate(truth.names) if n in known
    ]
    write_colmap_model(tmp_path / "sparse", frames)
    config = ReconstructionConfig(short_side=240, schedule_scale=0.75, buffer_passes=4, max_rounds=2)
    rec = run_reconstruction(folder / "images", tmp_path / "out", config, init_from=tmp_path / "sparse")
    new = [n for n in truth.names if n not in known]
    est = {n: rec.poses[rec.names.index(n)] for n in new if rec.registered[rec.names.index(n)]}
    metrics = evaluate_poses(est, {n: truth.c2w[truth.names.index(n)] for n in new})
    print(metrics.summary())
    # The given poses are the map's anchors; the new frames are registered against a head trained
    # on them. The bar is 5 deg / 5%, not 2/2: at this scale the short schedule's head, not the
    # loop, limits the centre errors.
    assert metrics.registration_rate >= 0.9
    assert metrics.median_rotation_deg < 1.5
    assert metrics.share_5deg_5pct >= 0.5
    # The given frames keep their poses exactly: the result is in the model's world frame.
    given = [rec.names.index(n) for n in known]
    exact = np.array([truth.c2w[truth.names.index(rec.names[i])] for i in given])
    assert np.abs(rec.poses[given] - exact).max() < 1e-6 and rec.reliable[given].all()


def _camera_refined_by_the_extension(monkeypatch) -> list[bool]:
    """Records, per growth of the extension (COLMAP's loop on its matches), whether it may refine the camera."""
    from ace0_core.sfm.colmap_extend import ExtensionMatches

    calls, grow = [], ExtensionMatches.grow

    def recording(self, c2w, refine_focal=True, keep_posed=False):
        calls.append(refine_focal)
        return grow(self, c2w, refine_focal, keep_posed)

    monkeypatch.setattr(ExtensionMatches, "grow", recording)
    return calls


@pytest.mark.slow
def test_a_collection_of_two_worlds_reports_two_parts_and_reconstructs_the_larger(
    synthetic_scene, tmp_path, monkeypatch
):
    """16 views of one world and 6 of another with no shared views: with connected seeds, the larger
    world is reconstructed and the other is reported as a separate part, not forced into the model."""
    import shutil

    folder = tmp_path / "two_worlds" / "images"
    folder.mkdir(parents=True)
    worlds = {"a": synthetic_scene(16, 320, 240, name="world_a", trajectory="orbit", seed=1, arc_deg=120)}
    worlds["b"] = synthetic_scene(6, 320, 240, name="world_b", trajectory="orbit", seed=7, arc_deg=60)
    for prefix, (_, source) in worlds.items():
        for path in sorted((source / "images").iterdir()):
            shutil.copy(path, folder / f"{prefix}_{path.name}")
    config = ReconstructionConfig(short_side=240, buffer_passes=4, num_seeds=2, max_rounds=6, seed_choice="connected")
    extension_refines = _camera_refined_by_the_extension(monkeypatch)
    rec = run_reconstruction(folder, tmp_path / "out", config)
    # The polish adjusted the poses with its camera: the extension (tried on the other world) keeps it,
    # and as images stay without a pose it asks COLMAP once what it would make of the camera (a probe
    # that refines it); the other world shares nothing, so no run poses more and the first one stands.
    assert extension_refines in ([False], [False, True])
    registered = {n for n, ok in zip(rec.names, rec.registered) if ok}
    assert {n[0] for n in registered} == {"a"} and len(registered) >= 15
    truth_a, _ = worlds["a"]
    metrics = evaluate_poses(
        {n[2:]: rec.poses[i] for i, n in enumerate(rec.names) if n in registered}, dict(zip(truth_a.names, truth_a.c2w))
    )
    assert metrics.median_rotation_deg < 2.0
    parts = json.loads((tmp_path / "out" / "stats.json").read_text())["separate_parts"]
    reported = [name for part in parts for name in part]
    # The other world is reported (as one part, or a few where its own views link weakly), never the model's.
    assert parts and all(name.startswith("b_") for name in reported) and len(reported) >= 4


@pytest.mark.slow
def test_a_wide_orbit_is_posed_completely_through_the_extension(synthetic_scene, tmp_path, monkeypatch):
    """12 views around the whole room, neighbours about 30 deg apart, names shuffled: no seed model
    registers another view, so the loop keeps a two-view seed and COLMAP's incremental registration
    (the extension) poses the rest."""
    scene, folder = synthetic_scene(
        12, 320, 240, name="wide_orbit", trajectory="orbit", seed=1, arc_deg=360, shuffle=True
    )
    axes = scene.c2w[np.argsort(scene.trajectory_index), :3, 2]
    apart = np.degrees(np.arccos(np.clip(np.sum(axes * np.roll(axes, -1, axis=0), axis=1), -1, 1)))
    assert apart.min() > 20  # wide baselines indeed: every view is over 20 deg from its neighbours
    extension_refines = _camera_refined_by_the_extension(monkeypatch)
    rec = run_reconstruction(folder / "images", tmp_path / "out", QUICK)
    assert rec.registered.all()
    assert extension_refines == [True]  # two posed views: no polish, so the extension refines the camera
    metrics = evaluate_poses(dict(zip(rec.names, rec.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.share_5deg_5pct >= 0.9 and metrics.median_rotation_deg < 1.0, metrics.summary()
    extension = [
        r for r in json.loads((tmp_path / "out" / "stats.json").read_text())["rounds"] if r["round"] == "extend"
    ]
    assert extension and extension[0]["joined"] >= 6
    # Where the extension's time went: COLMAP's SIFT, its matching, and the rest, adding up to its seconds.
    parts = extension[0]["parts"]
    assert set(parts) == {"SIFT", "matching", "COLMAP's loop and checks"} and min(parts.values()) > 0
    assert sum(parts.values()) == pytest.approx(extension[0]["seconds"])

    with pytest.raises(Ace0Error, match="no seed image could be initialised"):
        run_reconstruction(folder / "images", tmp_path / "without", dataclasses.replace(QUICK, extend=False))


@pytest.mark.slow
def test_where_the_loops_pair_grows_into_nothing_colmaps_mapper_poses_all_and_the_head_follows(
    synthetic_scene, tmp_path, monkeypatch
):
    """The wide orbit again, but COLMAP's loop joins nothing to the loop's two-view seed (every third view
    of britishmuseum_mold_cape: 2 of 40 posed): COLMAP's own mapper poses the collection, and the head is
    mapped anew at those poses, so that the scene model relocalizes the images where they were written."""
    from ace0_core.io.images import load_image_collection, with_cameras
    from ace0_core.scr.relocalizer import SceneModel, relocalize
    from ace0_core.sfm import colmap_extend

    scene, folder = synthetic_scene(
        12, 320, 240, name="wide_orbit", trajectory="orbit", seed=1, arc_deg=360, shuffle=True
    )
    monkeypatch.setattr(colmap_extend, "_continue", lambda *args, **kwargs: None)
    rec = run_reconstruction(folder / "images", tmp_path / "out", QUICK)
    assert rec.registered.all() and rec.reliable.all()
    metrics = evaluate_poses(dict(zip(rec.names, rec.poses)), dict(zip(scene.names, scene.c2w)))
    assert metrics.share_5deg_5pct >= 0.9 and metrics.median_rotation_deg < 1.0, metrics.summary()
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["stage_posed"]["extension"] == 10
    assert [r["model"] for r in stats["rounds"] if r["round"] == "extend"][0].startswith("from scratch")
    model = SceneModel.load(tmp_path / "out")
    collection = load_image_collection(folder / "images", short_side=model.short_side)
    found = relocalize(model, with_cameras(collection, dict(zip(rec.names, rec.intrinsics))))
    index = {name: i for i, name in enumerate(rec.names)}
    ours = np.flatnonzero(found.registered)
    # A head of the seed pair alone registers none of the other views (its seed trial: 0%); this one,
    # on this host, 9 of 12 at a median 2.2 deg from the written poses.
    assert len(ours) >= 7
    apart = evaluate_poses(
        {collection.names[i]: found.poses[i] for i in ours}, {n: rec.poses[index[n]] for n in collection.names}
    )
    assert apart.median_rotation_deg < 4.0, apart.summary()


@pytest.mark.xdist_group("reconstruction")
@pytest.mark.slow
def test_resume_with_other_images_is_refused_in_one_line(scene, reconstruction, tmp_path):
    """A saved run resumes only with the images it was started with; others get a message, not a
    traceback from deep inside the loop."""
    import shutil

    _, folder = scene
    _, out = reconstruction
    saved = LoopState.latest(out)
    assert saved.names == sorted(p.name for p in (folder / "images").iterdir())
    copy = tmp_path / "out"
    shutil.copytree(out / "state", copy / "state")
    fewer = tmp_path / "fewer"
    fewer.mkdir()
    for name in saved.names[:-3]:
        shutil.copy(folder / "images" / name, fewer / name)
    with pytest.raises(Ace0Error, match=r"started with 24 images, these are 21: 3 of its own missing, e\.g\. "):
        run_reconstruction(fewer, copy, QUICK, resume=True)
    # A state saved before the names were kept: the count decides.
    saved.names = None
    saved.save(copy)
    with pytest.raises(Ace0Error, match="started with 24 images, not these 21"):
        run_reconstruction(fewer, copy, QUICK, resume=True)


@pytest.mark.slow
def test_a_group_its_matches_contradict_is_posed_anew_by_the_extension(synthetic_scene, tmp_path):
    """Every image posed, three neighbouring views turned 40 deg as a group (a group posed from the wrong
    side of an object): the view graph's matches contradict them, and COLMAP's loop poses them anew from
    the others."""
    from scipy.spatial.transform import Rotation

    from ace0_core.common.geometry import Similarity, camera_centers, rotation_angle_deg
    from ace0_core.scr.head import seeded_head

    scene, folder = synthetic_scene(10, 320, 240, name="pose_check", trajectory="orbit", seed=1, arc_deg=120)
    config = dataclasses.replace(QUICK, focal=scene.intrinsics.fx, device="cpu")
    run = reconstruct_module._start(folder / "images", tmp_path / "out", config, None, False, False, False)
    order = [scene.names.index(name) for name in run.collection.names]
    truth = scene.c2w[order]
    wrong = np.isin(np.asarray(scene.trajectory_index)[order], [6, 7, 8])
    centre = camera_centers(truth[wrong]).mean(0)
    turn = Similarity(1.0, Rotation.from_euler("y", 40, degrees=True).as_matrix(), np.zeros(3))
    poses = truth.copy()
    poses[wrong] = turn.apply_to_poses(truth[wrong])
    poses[wrong, :3, 3] += centre - turn.apply_to_points(centre)
    n = len(poses)
    state = LoopState(
        3, seeded_head(config.engine.head, 0, np.zeros(3)), poses, np.full(n, 900), np.ones(n, bool), np.zeros(n, int)
    )
    focal_scale, reliable = reconstruct_module._extension(run, state, 1.0, False, np.ones(n, bool))
    assert reliable.all() and state.registered.all() and focal_scale == pytest.approx(1.0)
    assert (state.joined_round == np.where(wrong, state.round + 3, 0)).all()  # the turned ones: the extension's
    errors = np.array([rotation_angle_deg(a[:3, :3], b[:3, :3]) for a, b in zip(state.poses, truth)])
    assert errors.max() < 1.0, errors  # the turned ones were 40 deg off


def test_the_extension_runs_again_from_colmaps_camera_only_where_it_moves_the_focal_and_poses_more():
    from types import SimpleNamespace

    from ace0_core.common.geometry import Intrinsics
    from ace0_core.sfm.colmap_extend import ExtendResult

    n = 6
    given = np.array([1, 1, 1, 1, 0, 0], bool)

    def result(registered, focal_scale=1.0, reposed=(), joined=None):
        registered = np.asarray(registered, bool)
        flags = np.zeros(n, bool)
        flags[list(reposed)] = True
        joined = registered & ~given if joined is None else np.asarray(joined, bool)
        return ExtendResult(
            np.tile(np.eye(4), (n, 1, 1)),
            registered,
            joined,
            flags,
            focal_scale,
            0.01,
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            "grown",
            flags.copy(),
        )

    class FakeMatches:
        """The shipped extension's matches: grown refining the camera (the probe), then reverified for
        COLMAP's camera over more pairs, where every image joins."""

        def __init__(self, probe, again, camera=Intrinsics(1000.0, 1000.0, 320.0, 240.0, 640, 480)):
            self.probe, self.camera, self.calls = probe, camera, []
            self.again = list(again) if isinstance(again, list) else [again]  # one per run, the last repeated
            self.posed = given  # the images the extension was given posed

        def grow(self, c2w, refine_focal=True, keep_posed=False):
            self.calls.append(("grow", refine_focal))
            return self.probe

        def reverified(self, camera, radial, posed, pairs=None):
            self.calls.append(("reverified", camera.fx, radial, pairs, posed.copy()))
            outer = self

            class Again:
                def __enter__(self):
                    return self

                def __exit__(self, *exc):
                    pass

                def grow(self, c2w, refine_focal=True, keep_posed=False):
                    outer.calls.append(("again", refine_focal))
                    return outer.again.pop(0) if len(outer.again) > 1 else outer.again[0]

            return Again()

    run = SimpleNamespace(collection=[f"{i}.jpg" for i in range(n)])
    state = SimpleNamespace(poses=np.tile(np.eye(4), (n, 1, 1)), registered=given)
    shipped = result([1, 1, 1, 1, 0, 0])
    everyone = result([1, 1, 1, 1, 1, 1], focal_scale=1.01, joined=[0, 0, 1, 0, 1, 1])
    # The probe: image 2 refused, not posed anew.
    matches = FakeMatches(result([1, 1, 0, 1, 0, 0], focal_scale=1.05), everyone)  # COLMAP agrees: shipped stands
    assert reconstruct_module._extend_at_colmaps_camera(run, state, matches, shipped) is shipped
    assert matches.calls == [("grow", True)]  # the probe refines the camera

    matches = FakeMatches(result([1, 1, 0, 1, 0, 0], focal_scale=0.776), everyone)  # lund: COLMAP rejects it
    grown = reconstruct_module._extend_at_colmaps_camera(run, state, matches, shipped)
    assert [c[0] for c in matches.calls] == ["grow", "reverified", "again"] and matches.calls[2][1]
    _, fx, radial, pairs, posed = matches.calls[1]
    assert fx == pytest.approx(776.0) and radial == 0.01 and pairs is None  # every pair of a small collection
    assert posed.tolist() == [True, True, False, True, False, False]  # from the probe's model
    assert grown.joined.tolist() == [False] * 4 + [True, True]  # joined: relative to the images given posed
    assert grown.reposed.tolist() == [False, False, True, False, False, False]  # image 2: posed anew
    assert not (grown.unconfirmed & ~grown.reposed).any()
    assert grown.focal_scale == pytest.approx(0.776 * 1.01)

    fewer = result([1, 1, 1, 1, 1, 1])  # the shipped run already posed as many: it stands
    matches = FakeMatches(result([1, 1, 0, 1, 0, 0], focal_scale=0.776), everyone)
    assert reconstruct_module._extend_at_colmaps_camera(run, state, matches, fewer) is fewer

    # A start far from the focal is refined part of the way: the run from COLMAP's camera poses one more
    # image and moves the focal x0.86 further (lund at another rounding); the next run, from that camera,
    # poses them all and settles, and is the one kept.
    part_way = result([1, 1, 1, 1, 1, 0], focal_scale=0.86, reposed=[2])
    matches = FakeMatches(result([1, 1, 0, 1, 0, 0], focal_scale=0.776), [part_way, everyone])
    grown = reconstruct_module._extend_at_colmaps_camera(run, state, matches, shipped)
    assert [c[0] for c in matches.calls] == ["grow", "reverified", "again", "reverified", "again"]
    assert matches.calls[3][1] == pytest.approx(776.0 * 0.86)  # from the first run's camera
    assert matches.calls[3][4].tolist() == [True] * 5 + [False]  # and its model
    assert grown.joined.tolist() == [False] * 4 + [True, True]
    assert grown.reposed.tolist() == [False, False, True, False, False, False]  # posed anew in the first run
    assert grown.focal_scale == pytest.approx(0.776 * 0.86 * 1.01)
    assert "run 2" in grown.message

    # COLMAP's focal keeps moving: at most CAMERA_RETRY_RUNS runs, the one posing most kept.
    drifting = result([1, 1, 1, 1, 1, 0], focal_scale=0.8)
    matches = FakeMatches(result([1, 1, 0, 1, 0, 0], focal_scale=0.776), drifting)
    grown = reconstruct_module._extend_at_colmaps_camera(run, state, matches, shipped)
    assert [c[0] for c in matches.calls].count("again") == reconstruct_module.CAMERA_RETRY_RUNS
    assert grown.focal_scale == pytest.approx(0.776 * 0.8) and "run" not in grown.message.split("polish's")[1]


def test_a_second_pass_follows_colmaps_camera_where_the_extension_reposed_from_it(monkeypatch):
    from types import SimpleNamespace

    # opensfm_lund from --seed 1: the polish's tracks on the loop's 19 images would move the EXIF focal
    # x0.49 (a weakly observed focal: 0.181 against 0.200 px); the extension, from COLMAP's own camera
    # (x0.76, near the reference), posed 27 of 29. The second pass restarted from x0.49 and ended with four
    # wrong poses called reliable: the camera of the larger adjustment is the evidence.
    monkeypatch.setattr(reconstruct_module, "_cloud", lambda run, done: (None, None))
    monkeypatch.setattr(reconstruct_module, "_loop_motion", lambda done, points: None)
    monkeypatch.setattr(reconstruct_module, "still_cameras", lambda motion, masked: None)
    k = SimpleNamespace(fx=640.0, width=640, height=480)
    run = SimpleNamespace(
        init_frames=[],
        config=SimpleNamespace(fixed_focal=False, focal=None),
        encoded=SimpleNamespace(intrinsics=lambda i: k),
    )

    def done(final_scale, from_colmap, uncertain=False):
        fields = dict(
            state=SimpleNamespace(focal_pass=1, focal_uncertain=uncertain),
            head_focal_scale=1.0,
            tracks_focal_scale=0.49,
            focal_scale=final_scale,
            camera_from_colmap=from_colmap,
        )
        return reconstruct_module._Pass(
            **{f.name: fields.get(f.name) for f in dataclasses.fields(reconstruct_module._Pass)}
        )

    lund = done(0.76, True)
    assert lund.focal_evidence() == pytest.approx(0.76) and not lund.tracks_reject()
    assert reconstruct_module._second_start(run, lund) is None  # x0.76 from EXIF: within FOCAL_REJECTED
    unsure = reconstruct_module._second_start(run, done(0.76, True, uncertain=True))
    assert unsure.per_diagonal * 800.0 == pytest.approx(0.76 * 640.0) and "extension" in unsure.source
    polish_only = reconstruct_module._second_start(run, done(1.0, False))  # the extension kept the camera
    assert polish_only.per_diagonal * 800.0 == pytest.approx(0.49 * 640.0) and "polish" in polish_only.source
