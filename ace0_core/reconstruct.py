"""ACE0: pose an unordered image collection by incremental learning of a relocalizer.

The loop of the paper's Fig. 2, stage by stage:

    seed        one image at the identity pose + a depth prior        (seed.py)
    repeat:
      map       train the head on the registered images, refining    (buffer.py, mapping.py)
                their poses and the shared focal length
      register  relocalize every image with RANSAC-PnP               (registration.py)
      check     turn a new registration to the two-view rotation to   (twoview.py; not in the paper)
                its most similar mapped image where they disagree
    until all images register or fewer than 1% more join
    refit       map once more from scratch, then register all         (mapping.py, registration.py)
    polish      bundle-adjust the poses and focal on keypoint tracks  (polish.py; not in the paper)
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal, Optional, Sequence

import numpy as np

from ace0_core.buffer import TrainingBufferCache
from ace0_core.calibration import self_calibrate
from ace0_core.checkpoint import STATE_DIR, LoopState
from ace0_core.console import CONSOLE
from ace0_core.encoder import make_encoder
from ace0_core.errors import Ace0Error
from ace0_core.features import EncodedImages
from ace0_core.geometry import Intrinsics
from ace0_core.head import seeded_head
from ace0_core.images import ImageCollection, load_image_collection, with_cameras
from ace0_core.io import read_poses
from ace0_core.mapping import MappingResult, scaled_schedule, train_scene_model
from ace0_core.outputs import scene_point_cloud, write_reconstruction
from ace0_core.polish import finite_or_none, polish_poses
from ace0_core.presets import PRESETS, EnginePreset
from ace0_core.refiners import FocalRefiner
from ace0_core.registration import RegistrationResult, register_images
from ace0_core.relocalizer import SceneModel, mapping_prior_depth
from ace0_core.result import Reconstruction
from ace0_core.matching import KeypointMatcher, SiftMatcher
from ace0_core.seed import DEPTH_PRIORS, DepthPrior, TwoViewPrior
from ace0_core.twoview import TwoViewChecker


@dataclass(frozen=True)
class ReconstructionConfig:
    """Settings of an ACE0 reconstruction."""

    preset: Literal["cpu", "paper"] = "cpu"
    """cpu: 256-wide head, 10x shorter schedules, 3 seeds; paper: the published settings."""
    focal: Optional[float] = None
    """Initial focal length in pixels of the original images (default: self-calibrated, else 70% of the diagonal)."""
    self_calibrate: bool = True
    """Without --focal: estimate the initial focal from image pairs (shared-focal relative poses) before the seed."""
    fixed_focal: bool = False
    """Keep the focal length fixed instead of refining it."""
    max_images: Optional[int] = None
    """Use at most this many images, spread evenly over the sorted names."""
    device: str = "cpu"
    """Torch device."""
    seed: int = 0
    """Random seed (seed images, buffer sampling, initialisation); the same seed on the same machine gives the same result."""
    depth_prior: Literal["two-view", "constant"] = "two-view"
    """Seed depth: two-view triangulation with the best-matching partner, or a constant depth."""
    num_seeds: Optional[int] = None
    """Seed images to try (default: the preset's, 3 for cpu, 5 for paper)."""
    short_side: int = 480
    """Images are resized so their shorter side has this many pixels for the network."""
    max_rounds: int = 50
    """Safety cap on mapping/registration rounds."""
    skip_corrupt: bool = False
    """Leave out unreadable images instead of stopping."""
    schedule_scale: float = 1.0
    """Multiply every mapping iteration count (below 1: a quicker, rougher preview)."""
    refit_scale: Optional[float] = None
    """The final refit's iterations relative to a mapping round's (on top of schedule_scale; default:
    the preset's, 0.5 for cpu, 1 for paper): above 1, a longer joint refinement of all poses and the map."""
    refine_poses: Optional[bool] = None
    """Train ACE0's pose refiner jointly with the head in the rounds and the refit (default: only with
    --refine-only, where it is what refines the given poses). Off by default because, once the
    two-view check has set the new registrations, it bends them: on templering one round from the
    seed model moved a view 6 frames from the seed from 2 to 6 deg off (4 deg after re-registration;
    2 deg without the refiner)."""
    two_view_check: bool = True
    """Compare each new registration with a two-view relative pose (keypoint matches) to its most similar
    mapped image and take the two-view rotation where they disagree (not in the paper; see twoview.py)."""
    polish: bool = True
    """After ACE0: bundle-adjust the final poses and focal on SIFT keypoint tracks (not in the paper;
    --no-polish gives ACE0's own poses)."""
    polish_register: bool = True
    """The polish also poses the images ACE0 left unregistered, by PnP on its tracks' points, and
    adjusts them with the rest (not in the paper; --no-polish-register leaves them out)."""
    refit_from_scratch: Optional[bool] = None
    """Final refit with a new head or with the last round's head trained further (default: the preset's)."""
    buffer_passes: Optional[int] = None
    """Augmented passes per image in the training buffer (default: the preset's)."""

    @property
    def engine(self) -> EnginePreset:
        preset = PRESETS[self.preset]
        mapping = scaled_schedule(preset.mapping, self.schedule_scale) if self.schedule_scale != 1.0 else preset.mapping
        buffer = replace(preset.buffer, max_passes=self.buffer_passes) if self.buffer_passes else preset.buffer
        return replace(preset, mapping=mapping, buffer=buffer)


def _collection(images, config: ReconstructionConfig, init_frames) -> ImageCollection:
    collection = load_image_collection(images, short_side=config.short_side, focal=config.focal,
                                       skip_corrupt=config.skip_corrupt)
    if config.max_images is not None and len(collection) > config.max_images:
        keep = np.linspace(0, len(collection) - 1, config.max_images).round().astype(int)
        # A subset of the scanned collection: no second decode of every image.
        collection = dataclasses.replace(collection, paths=tuple(collection.paths[i] for i in keep),
                                         sizes=tuple(collection.sizes[i] for i in keep))
    if init_frames:
        collection = with_cameras(collection, _init_cameras(collection, init_frames, config.focal))
    return collection


def _calibrated(collection: ImageCollection, encoded: EncodedImages,
                focal_per_diagonal: float | None) -> tuple[ImageCollection, EncodedImages]:
    """The collection (and its encoded view, sharing the feature cache) with each image's initial
    focal set to `focal_per_diagonal` times its diagonal; unchanged if None."""
    if focal_per_diagonal is None:
        return collection, encoded
    collection = with_cameras(collection, {
        name: Intrinsics.centered(focal_per_diagonal * float(np.hypot(w, h)), w, h)
        for name, (w, h) in zip(collection.names, collection.sizes)})
    return collection, encoded.with_source(collection)


def _init_cameras(collection: ImageCollection, frames, focal: float | None) -> dict:
    """Cameras from --init-from: each given image keeps its own; an image the model lacks gets the
    model's camera of the same aspect ratio, resized (else the median focal scaled to its longer
    side), unless --focal says otherwise."""
    cameras = {f.name: f.intrinsics for f in frames}
    given = list(cameras.values())
    for name, (width, height) in zip(collection.names, collection.sizes):
        if name in cameras or focal is not None:
            continue
        same_shape = [k for k in given if abs(k.width / k.height - width / height) < 0.01 * width / height]
        if same_shape:
            cameras[name] = same_shape[0].resized(width, height)
        else:
            per_side = float(np.median([k.fx / max(k.width, k.height) for k in given]))
            cameras[name] = Intrinsics.centered(per_side * max(width, height), width, height)
    return cameras


def _map(state: LoopState, images, buffers, config, mapping_cfg, head, focal, description) -> MappingResult:
    mapping = np.flatnonzero(state.registered)
    buffer = buffers.build(list(mapping))
    intrinsics = np.stack([images.intrinsics(int(i)).vector for i in mapping])
    result = train_scene_model(buffer, state.poses[mapping], intrinsics, mapping_cfg, head=head,
                               focal_refiner=focal, prior_depth=state.prior_depth, device=config.device,
                               description=description, fixed_poses=state.anchored[mapping])
    state.focal_alpha = focal.alpha.item()
    return result


def _register(head, images, state: LoopState, config, focal_scale: float, round_: int,
              indices=None, check: TwoViewChecker | None = None) -> tuple[RegistrationResult, int]:
    """Register `indices` (default: all images) and update the state; returns the registration and
    how many new registrations the two-view check corrected."""
    indices = np.arange(len(images)) if indices is None else np.asarray(indices)
    mapped = state.registered.copy()
    reg = register_images(head, images, indices, focal_scale, config.engine.registration,
                          description=f"round {round_}: registering")
    # Anchored images (given poses) keep them; their inlier count still says how well they fit.
    free = ~state.anchored[indices]
    state.poses[indices[free]] = reg.poses[free]
    state.inliers[indices] = reg.inliers
    state.registered[indices] = reg.registered | ~free
    new = indices[reg.registered & free & ~mapped[indices]]
    state.joined_round[new[state.joined_round[new] < 0]] = round_
    corrected = 0
    if check is not None and len(new) and mapped.any():
        result = check.check(head, images, state.poses, new, np.flatnonzero(mapped), focal_scale)
        state.poses[new] = result.poses
        corrected = int(result.corrected.sum())
        CONSOLE.print(result.describe())
    return reg, corrected


def seed_reconstruction(images: EncodedImages, config: ReconstructionConfig, prior: DepthPrior,
                        buffers: TrainingBufferCache, check: TwoViewChecker | None = None) -> LoopState:
    """Try a few seed images; keep the one whose seed model registers the most other images
    (their registrations checked against the seed round's images by `check`)."""
    n = len(images)
    num_seeds = config.num_seeds or config.engine.num_seeds
    rng = np.random.default_rng(config.seed)
    candidates = rng.permutation(n)[: min(num_seeds, n)]
    engine = config.engine
    mapping_cfg = replace(engine.mapping, refine_poses=False, refine_focal=False, seed=config.seed,
                          batch_size=engine.seed_batch_size or engine.mapping.batch_size)
    best: LoopState | None = None
    for trial, seed in enumerate(candidates):
        seeded = prior(images, int(seed))
        if seeded is None:
            continue
        state = LoopState(0, seeded_head(config.engine.head, config.seed + trial), np.tile(np.eye(4), (n, 1, 1)),
                          np.zeros(n, np.int64), np.zeros(n, bool), np.full(n, -1))
        buffer = buffers.build(seeded.indices, seeded.depth_maps)
        intrinsics = np.stack([images.intrinsics(i).vector for i in seeded.indices])
        result = train_scene_model(buffer, seeded.poses, intrinsics, mapping_cfg,
                                   head=state.head, prior_depth=state.prior_depth,
                                   device=config.device, description=f"seed {trial + 1}/{len(candidates)}: mapping")
        state.head = result.head
        others = rng.permutation([i for i in range(n) if i not in seeded.indices])[:1000]
        state.registered[seeded.indices] = True  # the seed round's mapping set
        _register(result.head, images, state, config, 1.0, 0, np.r_[seeded.indices, others].astype(int), check)
        rate = state.registered[others].mean() if len(others) else 1.0
        state.registered &= rate > 0  # a seed model that registers no other image is no seed
        CONSOLE.print(f"seed {trial + 1}: {images.names[seed]} {seeded.info} -> registers {rate:.0%} of the others")
        state.stats.append({"round": 0, "seed": images.names[seed], "registration_rate": float(rate),
                            "iterations": result.iterations, "seconds": result.seconds})
        if best is None or state.registered.sum() > best.registered.sum():
            best = state
        if best.registered.sum() == n:
            break  # every image registers: no other seed can do better (ties keep the first)
    if best is None or best.registered.sum() < 2:
        raise Ace0Error("no seed image could be initialised: the images share too little overlap "
                        "(check they show one scene), or try --depth-prior constant or another --seed")
    return best


def run_reconstruction(images: Path | Sequence[Path], output: Path, config: ReconstructionConfig = ReconstructionConfig(),
                       *, init_from: Path | None = None, refine_only: bool = False, resume: bool = False,
                       overwrite: bool = False, depth_prior: DepthPrior | None = None) -> Reconstruction:
    """Pose the images with ACE0 and write the results into `output` (see `outputs.write_reconstruction`)."""
    from ace0_core.cli import check_device, prepare_output_folder

    check_device(config.device)
    init_frames = read_poses(init_from) if init_from is not None else []
    collection = _collection(images, config, init_frames)
    output = prepare_output_folder(output, overwrite, resume)
    encoded = EncodedImages(collection, make_encoder("xfeat", config.device), config.device)
    matcher, sift = KeypointMatcher(), SiftMatcher()  # each detects an image's keypoints once
    n, engine = len(collection), config.engine
    check = TwoViewChecker(matcher, engine.two_view) if config.two_view_check else None
    start = time.perf_counter()

    state = LoopState.latest(output) if resume else None
    buffers: TrainingBufferCache | None = None
    if state is not None:
        CONSOLE.print(f"resuming after round {state.round} ({int(state.registered.sum())}/{n} registered)")
        collection, encoded = _calibrated(collection, encoded, state.focal_per_diagonal)
    elif init_frames:
        state = _state_from_poses(collection, init_frames, config, refine_only)
    else:
        if (output / STATE_DIR).exists():
            shutil.rmtree(output / STATE_DIR)
        ratio, from_sweep = None, False
        if config.self_calibrate and config.focal is None:
            estimate = self_calibrate(encoded, matcher, track_matcher=sift)
            k = encoded.intrinsics(0)
            CONSOLE.print(estimate.describe(float(np.hypot(k.width, k.height)), k.fx))
            ratio = estimate.focal_per_diagonal
            from_sweep = ratio is not None and estimate.multiview is not None
        collection, encoded = _calibrated(collection, encoded, ratio)
        prior = depth_prior or (TwoViewPrior(matcher=matcher) if config.depth_prior == "two-view"
                                else DEPTH_PRIORS[config.depth_prior]())
        # One buffer cache for the seed trials and the rounds: a seed's entries are not sampled twice.
        buffers = TrainingBufferCache(encoded, engine.buffer, config.seed)
        state = seed_reconstruction(encoded, config, prior, buffers, check)
        state.focal_per_diagonal, state.focal_from_sweep = ratio, from_sweep
        state.save(output)
    if buffers is None:
        buffers = TrainingBufferCache(encoded, engine.buffer, config.seed)
    focal = FocalRefiner(state.focal_alpha)
    # Anchored (given) poses come with their intrinsics: both stay as given.
    refine_focal = not config.fixed_focal and not state.anchored.any()
    # A focal only the multi-view sweep could fix is weakly observed: the mapping refiner drifts
    # with it (templering: x0.70 in three rounds from the true value), so only the polish refines it.
    refine_in_mapping = refine_focal and not state.focal_from_sweep
    if refine_focal and state.focal_from_sweep:
        CONSOLE.print("focal: kept during mapping (image pairs could not fix it); the polish refines it on SIFT tracks")
    frozen = engine.mapping.max_iterations // 5
    refine_poses = refine_only if config.refine_poses is None else config.refine_poses
    mapping = replace(engine.mapping, refine_poses=refine_poses and engine.mapping.refine_poses)
    given = replace(mapping, pose_frozen_iterations=frozen) if init_frames else mapping

    # Neural mapping and relocalization, until no more images join.
    while not state.loop_done and state.round < config.max_rounds and not (refine_only and state.round >= 1):
        round_ = state.round + 1
        before = int(state.registered.sum())
        cfg = replace(given if round_ == 1 else mapping, refine_focal=refine_in_mapping, seed=config.seed + round_)
        result = _map(state, encoded, buffers, config, cfg, state.head, focal, f"round {round_}: mapping {before} images")
        state.head = result.head
        _, corrected = _register(result.head, encoded, state, config, focal().item(), round_,
                                 np.flatnonzero(state.registered) if refine_only else None, check)
        after = int(state.registered.sum())
        state.round = round_
        state.stats.append({"round": round_, "mapped": before, "registered": after, "iterations": result.iterations,
                            "seconds": result.seconds, "focal_scale": focal().item(), "two_view_corrected": corrected})
        # Marked before saving, so a run killed in the refit resumes with the refit, not another round.
        state.loop_done = after == n or refine_only or after < before * 1.01
        state.save(output)
        CONSOLE.print(f"round {round_}: mapped {before}, now {after}/{n} registered, focal x{focal().item():.3f}")

    # Final refit with the standard schedule, pose refiner frozen at first.
    refit_scale = engine.refit_scale if config.refit_scale is None else config.refit_scale
    refit_mapping = scaled_schedule(mapping, refit_scale)
    refit_cfg = replace(refit_mapping, pose_frozen_iterations=refit_mapping.max_iterations // 5, refine_focal=refine_in_mapping, seed=config.seed + 1000)
    scratch = engine.refit_from_scratch if config.refit_from_scratch is None else config.refit_from_scratch
    head = (seeded_head(engine.head, config.seed + 1000, state.poses[state.registered, :3, 3].mean(0)) if scratch
            else copy.deepcopy(state.head))
    result = _map(state, encoded, buffers, config, refit_cfg, head, focal, "final refit" + ("" if scratch else " (warm)"))
    head = result.head.round_to_fp16()
    final, _ = _register(head, encoded, state, config, focal().item(), state.round + 1,
                         np.flatnonzero(state.registered) if refine_only else None, check)
    reliable = state.anchored.copy()
    reliable[final.indices] |= final.reliable
    if reliable.sum() < 2:
        raise Ace0Error(f"no reliable poses ({int(state.registered.sum())} of {n} images registered, none with "
                        f"enough inliers): the images share too little overlap; check they show one scene, "
                        f"or try another --seed or --depth-prior")
    state.stats.append({"round": "refit", "registered": int(state.registered.sum()), "reliable": int(reliable.sum()),
                        "iterations": result.iterations, "seconds": result.seconds, "focal_scale": focal().item()})
    # The head agrees with ACE0's own poses and focal: its point cloud and relocalizer use them.
    focal_scale = head_focal_scale = focal().item()
    head_poses = state.poses.copy()
    if config.polish:
        polish_start = time.perf_counter()
        posed = np.flatnonzero(state.registered)
        unposed = np.flatnonzero(~state.registered) if config.polish_register and not refine_only else []
        polished = polish_poses(encoded, sift, state.poses, posed, focal_scale, refine_focal=refine_focal,
                                fixed=state.anchored, unposed=unposed)
        CONSOLE.print(polished.message)
        state.poses, focal_scale = polished.poses, polished.focal_scale
        # Images the polish posed: registered, and reliable (their poses are held by the tracks).
        joined = polished.resected
        state.registered |= joined
        state.joined_round[joined] = state.round + 2
        cloud_images = np.flatnonzero(reliable)
        reliable = reliable | joined
        state.stats.append({"round": "polish", "polished": int(polished.polished.sum()), "joined": int(joined.sum()),
                            "points": polished.points,
                            "observations": polished.observations,
                            "error_before_px": finite_or_none(polished.error_before_px),
                            "error_after_px": finite_or_none(polished.error_after_px), "seconds": time.perf_counter() - polish_start,
                            "focal_scale": focal_scale})
    else:
        cloud_images = np.flatnonzero(reliable)
    # The point cloud comes from the head, at ACE0's own poses: only images ACE0 posed reliably.
    points, colors = scene_point_cloud(head, encoded, cloud_images, head_poses, head_focal_scale,
                                       min_texture=engine.registration.min_cell_texture)
    rec = Reconstruction(
        names=collection.names, paths=list(collection.paths), poses=state.poses,
        intrinsics=[collection.intrinsics(i).with_focal_scale(focal_scale) for i in range(n)],
        confidence=state.inliers.astype(float), registered=state.registered.copy(), reliable=reliable,
        joined_round=state.joined_round.copy(), points=points, colors=colors, rounds=state.stats,
    )
    k = encoded.intrinsics(0).with_focal_scale(head_focal_scale)
    SceneModel(head, encoded.encoder.name, config.short_side, k.fy / k.height, engine.registration).save(output)
    write_reconstruction(rec, output)
    encoded.cache.close()
    CONSOLE.print(f"ACE0: {int(rec.registered.sum())}/{n} registered, {int(reliable.sum())} reliable, "
                  f"focal {rec.intrinsics[0].fx:.1f} px, {time.perf_counter() - start:.0f} s; results in {output}")
    return rec


def _state_from_poses(collection: ImageCollection, frames, config: ReconstructionConfig,
                      refine_only: bool) -> LoopState:
    """Round 0 from given poses (a COLMAP model or transforms.json): those images are registered."""
    by_name = {f.name: f for f in frames}
    n = len(collection)
    poses = np.tile(np.eye(4), (n, 1, 1))
    registered = np.array([name in by_name for name in collection.names])
    if registered.sum() < 2:
        raise Ace0Error("--init-from poses fewer than 2 of the images: image file names must match the model's")
    for i in np.flatnonzero(registered):
        poses[i] = by_name[collection.names[i]].c2w
    head = seeded_head(config.engine.head, config.seed, poses[registered, :3, 3].mean(0))
    # With --refine-only every pose is refined and re-registered; otherwise the given ones are anchors.
    anchored = registered.copy() if not refine_only else np.zeros(n, bool)
    return LoopState(0, head, poses, np.zeros(n, np.int64), registered, np.where(registered, 0, -1),
                     prior_depth=mapping_prior_depth(poses[registered]), anchored=anchored)
