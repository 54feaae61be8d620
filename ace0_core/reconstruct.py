"""ACE0: pose an unordered image collection by incremental learning of a relocalizer.

The paper's Fig. 2, plus two stages of classical geometry (marked +), as `run_reconstruction` runs them:

    start       load the images; or resume a killed run; or start from given poses
    calibrate + the initial focal from image pairs, or a multi-view sweep     (sfm/calibration.py)
    seed        a few seed images with a two-view depth prior; keep the best (seed.py)
    grow        repeat until fewer than 1% more images join:
                  map       train the head on the registered images          (scr/buffer.py, scr/mapping.py)
                  register  relocalize every image with RANSAC-PnP           (scr/registration.py)
                  check   + turn a new registration to the two-view rotation (twoview.py)
    refit       map once more, then register all images
    polish    + bundle-adjust poses and focal on SIFT tracks, pose the rest  (sfm/polish.py)
    export      transforms.json, poses.txt, scene model, point cloud, plots  (io/outputs.py)
"""

from __future__ import annotations

import copy
import dataclasses
import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ace0_core.checkpoint import STATE_DIR, LoopState
from ace0_core.common.console import CONSOLE
from ace0_core.common.device import check_device, cpu_kernels, device_name
from ace0_core.common.encoder import make_encoder
from ace0_core.common.errors import Ace0Error
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import Intrinsics
from ace0_core.config import ReconstructionConfig
from ace0_core.io.files import prepare_output_folder
from ace0_core.io.images import ImageCollection, load_image_collection, with_cameras
from ace0_core.io.outputs import write_reconstruction
from ace0_core.io.poses import read_poses
from ace0_core.io.result import Reconstruction
from ace0_core.presets import EnginePreset
from ace0_core.scr.buffer import TrainingBufferCache
from ace0_core.scr.head import seeded_head
from ace0_core.scr.mapping import MappingConfig, MappingResult, scaled_schedule, train_scene_model
from ace0_core.scr.point_cloud import scene_point_cloud
from ace0_core.scr.refiners import FocalRefiner
from ace0_core.scr.registration import RegistrationResult, register_images
from ace0_core.scr.relocalizer import SceneModel, mapping_prior_depth
from ace0_core.seed import DEPTH_PRIORS, DepthPrior, TwoViewPrior
from ace0_core.sfm.calibration import self_calibrate
from ace0_core.sfm.colmap_extend import ExtendConfig, extend_reconstruction
from ace0_core.sfm.matching import KeypointMatcher, SiftMatcher
from ace0_core.sfm.polish import PolishConfig, polish_poses
from ace0_core.sfm.viewgraph import ViewGraph, build_view_graph
from ace0_core.stats import (
    ExtendStats,
    PolishStats,
    RefitStats,
    RoundStats,
    RunInfo,
    SeedTrialStats,
    finite_or_none,
    stats_to_dict,
)
from ace0_core.twoview import TwoViewChecker


@dataclass
class _Run:
    """What every stage of one run shares."""

    config: ReconstructionConfig
    output: Path
    collection: ImageCollection
    encoded: EncodedImages
    matcher: KeypointMatcher
    sift: SiftMatcher
    check: TwoViewChecker | None
    """The two-view check of new registrations (None: --no-two-view-check)."""
    match: TwoViewChecker | None
    """Registration from keypoint matches (None: without --match-register)."""
    init_frames: list
    refine_only: bool
    engine: EnginePreset
    """`config.engine`, derived once."""
    seconds: dict[str, float] = field(default_factory=dict)

    graph: ViewGraph | None = None
    extra_points: tuple[np.ndarray, np.ndarray] | None = None
    """Points (P, 3) and colours (P, 3) uint8 the extension triangulated, for the point cloud."""
    camera_adjusted: bool = False
    """The polish adjusted poses with the camera (focal, radial term): the extension keeps it, else
    the images it does not see would keep poses adjusted with another camera."""
    radial: float = 0.0
    """The shared camera's radial distortion term (`sfm.triangulation.radial_distort`), as the polish and
    the extension refined it; the poses are adjusted with it, the exported cameras are pinhole."""

    def timed(self, stage: str, start: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start

    def view_graph(self, involving: np.ndarray | None = None) -> ViewGraph:
        """The keypoint-match view graph of the collection, built once when first needed;
        `involving` (N,) bool: only the edges of those images (see `build_view_graph`), not kept."""
        if self.graph is not None:
            return self.graph
        start = time.perf_counter()
        graph = build_view_graph(self.encoded, self.matcher, involving=involving)
        self.timed("view graph", start)
        if involving is None:
            self.graph = graph
        return graph


def run_reconstruction(
    images: Path | Sequence[Path],
    output: Path,
    config: ReconstructionConfig = ReconstructionConfig(),
    *,
    init_from: Path | None = None,
    refine_only: bool = False,
    resume: bool = False,
    overwrite: bool = False,
    depth_prior: DepthPrior | None = None,
) -> Reconstruction:
    """Pose the images with ACE0 and write the results into `output` (see `io.outputs.write_reconstruction`)."""
    start = time.perf_counter()
    run = _start(images, output, config, init_from, refine_only, overwrite, resume)
    state, buffers = _start_or_resume(run, resume, depth_prior)
    focal = FocalRefiner(state.focal_alpha)
    mapping, refine_focal, refine_in_mapping = _mapping_settings(run, state)
    _grow(run, state, buffers, focal, mapping, refine_in_mapping)
    head, reliable = _refit(run, state, buffers, focal, mapping, refine_in_mapping)
    # The head agrees with ACE0's own poses and focal: its point cloud and relocalizer use them.
    head_poses, head_focal_scale = state.poses.copy(), focal().item()
    cloud_images = np.flatnonzero(reliable)
    focal_scale = head_focal_scale
    if run.config.polish:
        focal_scale, reliable = _polish(run, state, head_focal_scale, refine_focal, reliable)
    if run.config.extend and not run.refine_only and not state.registered.all():
        focal_scale, reliable = _extend(run, state, focal_scale, refine_focal, reliable)
    return _export(run, state, head, head_poses, head_focal_scale, focal_scale, reliable, cloud_images, start)


def _start(images, output, config: ReconstructionConfig, init_from, refine_only, overwrite, resume) -> _Run:
    """Check the inputs, choose the precision, load the collection and prepare the output folder."""
    check_device(config.device)
    init_frames = read_poses(init_from) if init_from is not None else []
    collection = _collection(images, config, init_frames)
    output = prepare_output_folder(output, overwrite, resume)
    config = replace(config, precision=config.resolve())
    encoded = EncodedImages(collection, make_encoder("xfeat", config.device), config.device)
    matcher, sift = KeypointMatcher(), SiftMatcher()  # each detects an image's keypoints once
    engine = config.engine
    check = TwoViewChecker(matcher, engine.two_view) if config.two_view_check else None
    match = (check or TwoViewChecker(matcher, engine.two_view)) if config.match_register else None
    CONSOLE.print(
        f"ACE0: {len(collection)} images, preset {config.preset_name}, {config.device} "
        f"({device_name(config.device)}, {torch.get_num_threads()} threads), {config.precision}"
    )
    run = _Run(config, output, collection, encoded, matcher, sift, check, match, init_frames, refine_only, engine)
    if init_frames:  # the given cameras' radial distortion, where they have one: the polish starts from it
        run.radial = float(np.median([frame.radial for frame in init_frames]))
    return run


def _start_or_resume(run: _Run, resume: bool, depth_prior: DepthPrior | None) -> tuple[LoopState, TrainingBufferCache]:
    """Resume the last saved round, start from given poses, or calibrate and seed a new reconstruction."""
    config, n = run.config, len(run.collection)
    state = LoopState.latest(run.output) if resume else None
    if state is not None:
        _check_same_images(state, run.collection.names, run.output)
        state.names = list(run.collection.names)  # a state saved before the names were kept gains them
        CONSOLE.print(f"resuming after round {state.round} ({int(state.registered.sum())}/{n} registered)")
        run.collection, run.encoded = _calibrated(run.collection, run.encoded, state.focal_per_diagonal)
        return state, TrainingBufferCache(run.encoded, run.engine.buffer, config.seed)
    if run.init_frames:
        state = _state_from_poses(run.collection, run.init_frames, config, run.refine_only)
        state.names = list(run.collection.names)
        return state, TrainingBufferCache(run.encoded, run.engine.buffer, config.seed)
    if (run.output / STATE_DIR).exists():
        shutil.rmtree(run.output / STATE_DIR)
    ratio, from_sweep = _calibrate(run)
    run.collection, run.encoded = _calibrated(run.collection, run.encoded, ratio)
    prior = depth_prior or (
        TwoViewPrior(matcher=run.matcher) if config.depth_prior == "two-view" else DEPTH_PRIORS[config.depth_prior]()
    )
    # One buffer cache for the seed trials and the rounds: a seed's entries are not sampled twice.
    buffers = TrainingBufferCache(run.encoded, run.engine.buffer, config.seed)
    start = time.perf_counter()
    candidates = None
    if config.seed_choice == "connected":
        candidates = run.view_graph().best_connected(config.num_seeds or run.engine.num_seeds)
        CONSOLE.print(
            f"view graph: {len(run.view_graph().edges)} verified pairs; seeds from the best-connected "
            f"of its largest part ({len(run.view_graph().components()[0])} images)"
        )
    state = seed_reconstruction(run.encoded, config, prior, buffers, run.check, candidates)
    run.timed("seed", start)
    state.focal_per_diagonal, state.focal_from_sweep = ratio, from_sweep
    state.names = list(run.collection.names)
    state.save(run.output)
    return state, buffers


def _check_same_images(state: LoopState, names: Sequence[str], output: Path) -> None:
    """A saved run resumes only with the images it was started with (a state saved before the names
    were kept: the same number of images)."""
    names = list(names)
    if state.names is None:
        if len(state.registered) == len(names):
            return
        differs = f"it was started with {len(state.registered)} images, not these {len(names)}"
    elif state.names == names:
        return
    else:
        new, gone = sorted(set(names) - set(state.names)), sorted(set(state.names) - set(names))
        parts = [f"{len(new)} not in it, e.g. {new[0]}"] if new else []
        parts += [f"{len(gone)} of its own missing, e.g. {gone[0]}"] if gone else []
        differs = f"it was started with {len(state.names)} images, these are {len(names)}: " + (
            "; ".join(parts) or "in another order"
        )
    raise Ace0Error(
        f"--resume: the run saved in {output} is of other images ({differs}): pass the images it was "
        "started with, or --overwrite without --resume to start again"
    )


def _calibrate(run: _Run) -> tuple[float | None, bool]:
    """The initial focal over the image diagonal (None: --focal or the default guess), and whether
    it came from the multi-view sweep."""
    if not run.config.self_calibrate or run.config.focal is not None:
        return None, False
    start = time.perf_counter()
    estimate = self_calibrate(run.encoded, run.matcher, track_matcher=run.sift)
    k = run.encoded.intrinsics(0)
    CONSOLE.print(estimate.describe(float(np.hypot(k.width, k.height)), k.fx))
    run.timed("calibrate", start)
    ratio = estimate.focal_per_diagonal
    return ratio, ratio is not None and estimate.multiview is not None


def _mapping_settings(run: _Run, state: LoopState) -> tuple[MappingConfig, bool, bool]:
    """The rounds' mapping config, whether the focal is refined at all, and whether during mapping."""
    # Anchored (given) poses come with their intrinsics: both stay as given.
    refine_focal = not run.config.fixed_focal and not state.anchored.any()
    # A focal only the multi-view sweep could fix is weakly observed and the mapping refiner drifts
    # with it, so only the polish refines it.
    refine_in_mapping = refine_focal and not state.focal_from_sweep
    if refine_focal and state.focal_from_sweep:
        CONSOLE.print("focal: kept during mapping (image pairs could not fix it); the polish refines it on SIFT tracks")
    refine_poses = run.refine_only if run.config.refine_poses is None else run.config.refine_poses
    mapping = replace(run.engine.mapping, refine_poses=refine_poses and run.engine.mapping.refine_poses)
    return mapping, refine_focal, refine_in_mapping


def _grow(
    run: _Run, state: LoopState, buffers, focal: FocalRefiner, mapping: MappingConfig, refine_in_mapping: bool
) -> None:
    """Neural mapping and relocalization, round after round, until no more images join."""
    config, n = run.config, len(run.collection)
    given = (
        replace(mapping, pose_frozen_iterations=run.engine.mapping.max_iterations // 5) if run.init_frames else mapping
    )
    start = time.perf_counter()
    while not state.loop_done and state.round < config.max_rounds and not (run.refine_only and state.round >= 1):
        round_ = state.round + 1
        before = int(state.registered.sum())
        cfg = replace(given if round_ == 1 else mapping, refine_focal=refine_in_mapping, seed=config.seed + round_)
        result = _map(
            state, run.encoded, buffers, config, cfg, state.head, focal, f"round {round_}: mapping {before} images"
        )
        state.head = result.head
        reg_start = time.perf_counter()
        mapped = np.flatnonzero(state.registered)
        _, corrected = _register(
            result.head,
            run.encoded,
            state,
            config,
            focal().item(),
            round_,
            np.flatnonzero(state.registered) if run.refine_only else None,
            run.check,
        )
        matched = _match_register(run, state, result.head, mapped, focal().item()) if run.match else 0
        after = int(state.registered.sum())
        state.round = round_
        state.stats.append(
            RoundStats(
                round_,
                before,
                after,
                result.iterations,
                result.seconds,
                focal().item(),
                corrected,
                time.perf_counter() - reg_start,
                matched,
                result.inlier_share,
            )
        )
        # Marked before saving, so a run killed in the refit resumes with the refit, not another round.
        state.loop_done = run.refine_only or loop_ends(before, after, n, config.min_new_share)
        state.save(run.output)
        CONSOLE.print(
            f"round {round_}: mapped {before}, now {after}/{n} registered, focal x{focal().item():.3f}, "
            f"{result.seconds:.0f} s mapping + {time.perf_counter() - reg_start:.0f} s registering"
            + (f" ({matched} from keypoint matches)" if run.match else "")
        )
    run.timed("grow", start)


def loop_ends(before: int, after: int, n: int, min_new_share: float = 0.0) -> bool:
    """Whether the loop stops after a round that took the registered images of `n` from `before` to
    `after`: all registered, under 1% growth (the paper), or fewer new than `min_new_share` of `n`."""
    return after == n or after < before * 1.01 or after - before < min_new_share * n


def _match_register(run: _Run, state: LoopState, head, mapped: np.ndarray, focal_scale: float) -> int:
    """Pose the images the round left unregistered from keypoint matches to the images it mapped
    (--match-register); returns how many joined."""
    if run.refine_only:
        return 0
    candidates = np.flatnonzero(~state.registered)
    found = run.match.register(head, run.encoded, state.poses, candidates, mapped, focal_scale)
    joined = candidates[found.posed]
    state.poses[joined] = found.poses[found.posed]
    state.inliers[joined] = found.support[found.posed]
    state.registered[joined] = True
    state.joined_round[joined] = state.round + 1
    return len(joined)


def _refit(run: _Run, state: LoopState, buffers, focal: FocalRefiner, mapping: MappingConfig, refine_in_mapping: bool):
    """Map the registered images once more (pose refiner frozen at first), then register all -> (head, reliable)."""
    config, engine, n = run.config, run.engine, len(run.collection)
    start = time.perf_counter()
    refit_scale = engine.refit_scale if config.refit_scale is None else config.refit_scale
    refit_mapping = scaled_schedule(mapping, refit_scale)
    refit_cfg = replace(
        refit_mapping,
        pose_frozen_iterations=refit_mapping.max_iterations // 5,
        refine_focal=refine_in_mapping,
        seed=config.seed + 1000,
    )
    scratch = engine.refit_from_scratch if config.refit_from_scratch is None else config.refit_from_scratch
    last = state.stats[-1] if state.stats else None
    if not scratch and isinstance(last, RoundStats) and last.registered == last.mapped and not run.init_frames:
        # A warm refit would train the last round's head on the very images that round trained it on.
        CONSOLE.print("final refit skipped: the last round added no image, its head was trained on all of them")
        head, iterations, seconds = state.head.round_to_fp16(), 0, 0.0
    else:
        head = (
            seeded_head(engine.head, config.seed + 1000, state.poses[state.registered, :3, 3].mean(0))
            if scratch
            else copy.deepcopy(state.head)
        )
        result = _map(
            state, run.encoded, buffers, config, refit_cfg, head, focal, "final refit" + ("" if scratch else " (warm)")
        )
        head, iterations, seconds = result.head.round_to_fp16(), result.iterations, result.seconds
    reg_start = time.perf_counter()
    final, _ = _register(
        head,
        run.encoded,
        state,
        config,
        focal().item(),
        state.round + 1,
        np.flatnonzero(state.registered) if run.refine_only else None,
        run.check,
    )
    reliable = state.anchored.copy()
    reliable[final.indices] |= final.reliable
    if reliable.sum() < 2:
        raise Ace0Error(
            f"no reliable poses ({int(state.registered.sum())} of {n} images registered, none with "
            f"enough inliers): the images share too little overlap; check they show one scene, "
            f"or try another --seed or --depth-prior"
        )
    state.stats.append(
        RefitStats(
            int(state.registered.sum()),
            int(reliable.sum()),
            iterations,
            seconds,
            focal().item(),
            time.perf_counter() - reg_start,
        )
    )
    run.timed("refit", start)
    return head, reliable


def _polish(run: _Run, state: LoopState, focal_scale: float, refine_focal: bool, reliable: np.ndarray):
    """Bundle-adjust the poses on SIFT tracks and pose the images ACE0 left out -> (focal scale, reliable)."""
    start = time.perf_counter()
    posed = np.flatnonzero(state.registered)
    unposed = np.flatnonzero(~state.registered) if run.config.polish_register and not run.refine_only else []
    polished = polish_poses(
        run.encoded,
        run.sift,
        state.poses,
        posed,
        focal_scale,
        refine_focal=refine_focal,
        fixed=state.anchored,
        unposed=unposed,
        config=PolishConfig(solver=run.config.polish_solver),
        radial=run.radial,
    )
    CONSOLE.print(polished.message)
    state.poses = polished.poses
    # Images the polish posed: registered, and reliable (their poses are held by the tracks).
    joined = polished.resected
    state.registered |= joined
    state.joined_round[joined] = state.round + 2
    state.stats.append(
        PolishStats(
            int(polished.polished.sum()),
            int(joined.sum()),
            int(polished.reposed.sum()),
            polished.points,
            polished.observations,
            finite_or_none(polished.error_before_px),
            finite_or_none(polished.error_after_px),
            time.perf_counter() - start,
            polished.focal_scale,
            polished.radial,
        )
    )
    run.radial = polished.radial
    run.camera_adjusted = bool(polished.polished.any())
    run.timed("polish", start)
    return polished.focal_scale, reliable | joined


def _extend(run: _Run, state: LoopState, focal_scale: float, refine_focal: bool, reliable: np.ndarray):
    """Continue the model with COLMAP's incremental registration for the images still without a pose
    -> (focal scale, reliable)."""
    start = time.perf_counter()
    collection, n = run.collection, len(run.collection)
    cameras = {(tuple(collection.intrinsics(i).vector), collection.sizes[i]) for i in range(n)}
    if len(cameras) > 1:
        CONSOLE.print("extension skipped: the images have different cameras (COLMAP's loop here shares one)")
        return focal_scale, reliable
    camera = collection.intrinsics(0).with_focal_scale(focal_scale)
    config = ExtendConfig()
    pairs = _extension_pairs(run.encoded, state.registered)
    anchored = state.anchored is not None and bool(np.asarray(state.anchored).any())
    CONSOLE.print(f"extension: {int((~state.registered).sum())} images without a pose; COLMAP's SIFT and matching")
    extended = extend_reconstruction(
        collection.paths,
        state.poses,
        state.registered,
        camera,
        pairs,
        refine_focal and not run.camera_adjusted,
        keep_posed=anchored,
        config=config,
        radial=run.radial,
    )
    CONSOLE.print(extended.message)
    joined = extended.joined
    state.poses = extended.poses
    state.registered |= joined
    state.joined_round[joined] = state.round + 3
    kept = int((extended.registered & ~joined & ~extended.reposed).sum())
    state.stats.append(
        ExtendStats(
            int(joined.sum()),
            kept,
            int(extended.reposed.sum()),
            len(extended.points),
            time.perf_counter() - start,
            focal_scale * extended.focal_scale,
            extended.radial,
        )
    )
    run.radial = extended.radial
    run.timed("extend", start)
    if joined.any():
        run.extra_points = (extended.points, extended.colors)
    return focal_scale * extended.focal_scale, reliable | joined


def _extension_pairs(images: EncodedImages, registered: np.ndarray, count: int = 20, posed_count: int = 5):
    """Image pairs for the extension: each image without a pose with its `count` most similar images,
    and each posed one of those with its `posed_count` most similar posed ones among them (which
    triangulate the points the unposed images are posed on). A few images left out of a large
    collection cost a few hundred pairs, not every pair."""
    sims = images.similarity()
    pairs, touched = set(), set()
    for u in np.flatnonzero(~registered):
        order = np.argsort(-sims[u], kind="stable")
        for v in order[order != u][:count]:
            pairs.add((int(min(u, v)), int(max(u, v))))
            if registered[v]:
                touched.add(int(v))
    touched = np.array(sorted(touched), dtype=np.int64)
    for v in touched:
        others = touched[touched != v]
        for w in others[np.argsort(-sims[v, others], kind="stable")[:posed_count]]:
            pairs.add((int(min(v, w)), int(max(v, w))))
    return sorted(pairs)


def _export(
    run: _Run,
    state: LoopState,
    head,
    head_poses,
    head_focal_scale: float,
    focal_scale: float,
    reliable: np.ndarray,
    cloud_images: np.ndarray,
    start: float,
) -> Reconstruction:
    """Write the reconstruction's folder; the point cloud comes from the head at ACE0's own poses."""
    config, engine, collection, n = run.config, run.engine, run.collection, len(run.collection)
    parts = _report_parts(run, state) if (~state.registered).sum() >= 2 and not run.init_frames else []
    export_start = time.perf_counter()
    points, colors = scene_point_cloud(
        head, run.encoded, cloud_images, head_poses, head_focal_scale, min_texture=engine.registration.min_cell_texture
    )
    if run.extra_points is not None:  # the part of the scene only the extension's images see
        points, colors = np.concatenate([points, run.extra_points[0]]), np.concatenate([colors, run.extra_points[1]])
    rec = Reconstruction(
        names=collection.names,
        paths=list(collection.paths),
        poses=state.poses,
        intrinsics=[collection.intrinsics(i).with_focal_scale(focal_scale) for i in range(n)],
        confidence=state.inliers.astype(float),
        registered=state.registered.copy(),
        reliable=reliable,
        joined_round=state.joined_round.copy(),
        points=points,
        colors=colors,
        rounds=[stats_to_dict(s) for s in state.stats],
        radial=run.radial,
    )
    k = run.encoded.intrinsics(0).with_focal_scale(head_focal_scale)
    SceneModel(head, run.encoded.encoder.name, config.short_side, k.fy / k.height, engine.registration).save(run.output)
    run.timed("export", export_start)
    run.seconds["total"] = time.perf_counter() - start
    # After the timings, so that stats.json has the export and the total too.
    info = RunInfo(
        config.device,
        device_name(config.device),
        torch.get_num_threads(),
        str(config.precision),
        run.seconds,
        cpu_kernels(),
    )
    rec.run = dataclasses.asdict(info)
    rec.parts = [[collection.names[i] for i in part] for part in parts]
    write_reconstruction(rec, run.output)
    run.encoded.cache.close()
    stages = ", ".join(f"{name} {s:.0f} s" for name, s in run.seconds.items() if name != "total")
    CONSOLE.print(
        f"ACE0: {int(rec.registered.sum())}/{n} registered, {int(reliable.sum())} reliable, "
        f"focal {rec.intrinsics[0].fx:.1f} px"
        + (f", radial distortion k1 {rec.radial:+.4f}" if rec.radial else "")
        + f", {run.seconds['total']:.0f} s ({stages}); results in {run.output}"
    )
    return rec


def _report_parts(run: _Run, state: LoopState) -> list[np.ndarray]:
    """Say which unregistered images form parts of their own (no shared views with the reconstruction)."""
    parts = run.view_graph(involving=~state.registered).separate_parts(state.registered)
    if parts:
        names = run.collection.names
        listed = "; ".join(
            f"{len(p)} images ({', '.join(names[i] for i in p[:3])}{', ...' if len(p) > 3 else ''})" for p in parts
        )
        CONSOLE.print(
            f"[yellow]the collection falls apart[/yellow]: the reconstruction holds {int(state.registered.sum())} "
            f"images, and {len(parts)} other part{'s' if len(parts) > 1 else ''} share no verified matches with it: "
            f"{listed}. They are left out (stats.json: separate_parts); reconstruct each part's images on their own."
        )
    return parts


def _collection(images, config: ReconstructionConfig, init_frames) -> ImageCollection:
    collection = load_image_collection(
        images, short_side=config.short_side, focal=config.focal, skip_corrupt=config.skip_corrupt
    )
    if config.max_images is not None and len(collection) > config.max_images:
        keep = np.linspace(0, len(collection) - 1, config.max_images).round().astype(int)
        # A subset of the scanned collection: no second decode of every image.
        collection = dataclasses.replace(
            collection, paths=tuple(collection.paths[i] for i in keep), sizes=tuple(collection.sizes[i] for i in keep)
        )
    if init_frames:
        collection = with_cameras(collection, _init_cameras(collection, init_frames, config.focal))
    return collection


def _calibrated(
    collection: ImageCollection, encoded: EncodedImages, focal_per_diagonal: float | None
) -> tuple[ImageCollection, EncodedImages]:
    """The collection (and its encoded view, sharing the feature cache) with each image's initial
    focal set to `focal_per_diagonal` times its diagonal; unchanged if None."""
    if focal_per_diagonal is None:
        return collection, encoded
    collection = with_cameras(
        collection,
        {
            name: Intrinsics.centered(focal_per_diagonal * float(np.hypot(w, h)), w, h)
            for name, (w, h) in zip(collection.names, collection.sizes)
        },
    )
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
    """Train `head` on the registered images (map step)."""
    mapping = np.flatnonzero(state.registered)
    buffer = buffers.build(list(mapping))
    intrinsics = np.stack([images.intrinsics(int(i)).vector for i in mapping])
    result = train_scene_model(
        buffer,
        state.poses[mapping],
        intrinsics,
        mapping_cfg,
        head=head,
        focal_refiner=focal,
        prior_depth=state.prior_depth,
        device=config.device,
        description=description,
        fixed_poses=state.anchored[mapping],
    )
    state.focal_alpha = focal.alpha.item()
    return result


def _register(
    head,
    images,
    state: LoopState,
    config,
    focal_scale: float,
    round_: int,
    indices=None,
    check: TwoViewChecker | None = None,
) -> tuple[RegistrationResult, int]:
    """Register `indices` (default: all images) and update the state (register step); returns the
    registration and how many new registrations the two-view check corrected."""
    indices = np.arange(len(images)) if indices is None else np.asarray(indices)
    mapped = state.registered.copy()
    reg = register_images(
        head, images, indices, focal_scale, config.engine.registration, description=f"round {round_}: registering"
    )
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


def seed_reconstruction(
    images: EncodedImages,
    config: ReconstructionConfig,
    prior: DepthPrior,
    buffers: TrainingBufferCache,
    check: TwoViewChecker | None = None,
    candidates: np.ndarray | None = None,
) -> LoopState:
    """Try a few seed images (`candidates`, default: random ones); keep the one whose seed model
    registers the most other images (their registrations checked against the seed round's images by `check`)."""
    n = len(images)
    num_seeds = config.num_seeds or config.engine.num_seeds
    rng = np.random.default_rng(config.seed)
    random_seeds = rng.permutation(n)[: min(num_seeds, n)]  # drawn either way: the rng stays in step
    candidates = random_seeds if candidates is None else np.asarray(candidates)
    engine = config.engine
    mapping_cfg = replace(
        engine.mapping,
        refine_poses=False,
        refine_focal=False,
        seed=config.seed,
        batch_size=engine.seed_batch_size or engine.mapping.batch_size,
    )
    best: LoopState | None = None
    for trial, seed in enumerate(candidates):
        seeded = prior(images, int(seed))
        if seeded is None:
            continue
        state = LoopState(
            0,
            seeded_head(config.engine.head, config.seed + trial),
            np.tile(np.eye(4), (n, 1, 1)),
            np.zeros(n, np.int64),
            np.zeros(n, bool),
            np.full(n, -1),
        )
        buffer = buffers.build(seeded.indices, seeded.depth_maps)
        intrinsics = np.stack([images.intrinsics(i).vector for i in seeded.indices])
        result = train_scene_model(
            buffer,
            seeded.poses,
            intrinsics,
            mapping_cfg,
            head=state.head,
            prior_depth=state.prior_depth,
            device=config.device,
            description=f"seed {trial + 1}/{len(candidates)}: mapping",
        )
        state.head = result.head
        others = rng.permutation([i for i in range(n) if i not in seeded.indices])[:1000]
        state.registered[seeded.indices] = True  # the seed round's mapping set
        _register(result.head, images, state, config, 1.0, 0, np.r_[seeded.indices, others].astype(int), check)
        rate = state.registered[others].mean() if len(others) else 1.0
        # A seed model that registers no other image is no seed, unless the extension can grow its two views.
        state.registered &= rate > 0 or config.extend
        CONSOLE.print(
            f"seed {trial + 1}: {images.names[seed]} {seeded.info} -> registers {rate:.0%} of the others "
            f"({result.seconds:.0f} s)"
        )
        state.stats.append(SeedTrialStats(images.names[seed], float(rate), result.iterations, result.seconds))
        if best is None or state.registered.sum() > best.registered.sum():
            best = state
        if best.registered.sum() == n:
            break  # every image registers: no other seed can do better (ties keep the first)
    if best is None or best.registered.sum() < 2:
        raise Ace0Error(
            "no seed image could be initialised: the images share too little overlap "
            "(check they show one scene), or try --depth-prior constant or another --seed"
        )
    return best


def _state_from_poses(
    collection: ImageCollection, frames, config: ReconstructionConfig, refine_only: bool
) -> LoopState:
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
    return LoopState(
        0,
        head,
        poses,
        np.zeros(n, np.int64),
        registered,
        np.where(registered, 0, -1),
        prior_depth=mapping_prior_depth(poses[registered]),
        anchored=anchored,
    )
