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
from ace0_core.diagnosis import (
    FOCAL_REJECTED,
    camera_motion,
    failure_lines,
    failure_reason,
    focal_rejected,
    still_cameras,
)
from ace0_core.io.files import prepare_output_folder
from ace0_core.io.images import ImageCollection, exif_focal, load_image_collection, with_cameras
from ace0_core.io.outputs import write_reconstruction
from ace0_core.io.poses import read_poses
from ace0_core.io.result import STATS_FILE, Reconstruction
from ace0_core.presets import EnginePreset
from ace0_core.scr.buffer import TrainingBufferCache
from ace0_core.scr.head import seeded_head
from ace0_core.scr.mapping import MappingConfig, MappingResult, scaled_schedule, train_scene_model
from ace0_core.scr.point_cloud import scene_point_cloud
from ace0_core.scr.refiners import FocalRefiner
from ace0_core.scr.registration import RegistrationResult, register_images
from ace0_core.scr.relocalizer import SceneModel, map_at_poses, mapping_prior_depth
from ace0_core.seed import DEPTH_PRIORS, DepthPrior, TwoViewPrior
from ace0_core.sfm.calibration import FocalStart, choose_start, self_calibrate
from ace0_core.sfm.colmap_extend import EVERY_PAIR_UP_TO, ExtendConfig, ExtensionMatches
from ace0_core.sfm.matching import KeypointMatcher, SiftMatcher
from ace0_core.sfm.polish import PolishConfig, polish_poses
from ace0_core.sfm.viewgraph import ViewGraph, build_view_graph, contradicted_poses, edge_shares, strained_joiners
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
    given_radial: float = 0.0
    """The radial term the given cameras (--init-from) came with: where every pass starts from."""
    tracks_focal_scale: float = 1.0
    """The factor the polish's tracks would move the loop's focal by, at a lower error (1: not refined)."""
    focal_kept: bool = True
    """The polish kept the loop's focal (it did not take the tracks' focal)."""
    camera_from_colmap: bool = False
    """The extension re-posed from COLMAP's own camera (`_extend_at_colmaps_camera`): its adjustment, the
    camera free, posed more images than from the polish's camera, so its camera is the pass's evidence."""
    unconfirmed: np.ndarray | None = None
    """(N,) bool: posed images the extension found contradicted by their pairs' two-view geometry and
    could not pose anew (None: the extension did not run)."""
    from_scratch: bool = False
    """The extension's COLMAP mapper posed the collection from its own initial pair (the loop posed too few
    images to grow from): the head is mapped anew at its poses (`_head_at_poses`)."""

    def timed(self, stage: str, start: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start

    def view_graph(self) -> ViewGraph:
        """The keypoint-match view graph of the collection, built once when first needed."""
        if self.graph is None:
            start = time.perf_counter()
            self.graph = build_view_graph(self.encoded, self.matcher)
            self.timed("view graph", start)
        return self.graph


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
    """Pose the images with ACE0 and write the results into `output` (see `io.outputs.write_reconstruction`).

    Where the polish's tracks reject the focal the loop ran with (`_second_start`), the loop runs once
    more from the tracks' focal, and the pass the checks trust more is written (`_better`)."""
    start = time.perf_counter()
    run = _start(images, output, config, init_from, refine_only, overwrite, resume)
    state, buffers = _start_or_resume(run, resume, depth_prior)
    final = _pass(run, state, buffers)
    corrected = _second_start(run, final)
    if corrected is not None:
        CONSOLE.print(
            f"[yellow]second pass[/yellow]: the SIFT tracks would move the focal x{final.focal_evidence():.2f}; "
            f"the loop starts again from {corrected.per_diagonal * _working_diagonal(run):.1f} px"
        )
        first = final
        run.collection, run.encoded = _calibrated(run.collection, run.encoded, corrected.per_diagonal)
        try:
            second = _pass(run, *_seed(run, corrected, depth_prior, focal_pass=2))
        except Ace0Error as err:
            CONSOLE.print(f"second pass: {err}; the first pass stands")
            second = None
        final = first if second is None else _better(first, second)
        final.first_pass = first.summary() if final is second else None
        if final is first:
            if second is not None:
                CONSOLE.print("second pass: its own tracks reject its focal too and it posed fewer; the first stands")
            run.collection, run.encoded = first.collection, first.encoded
        for name in (
            "extra_points",
            "camera_adjusted",
            "radial",
            "tracks_focal_scale",
            "focal_kept",
            "camera_from_colmap",
            "unconfirmed",
        ):
            setattr(run, name, getattr(final, name))
    return _export(run, final, start)


@dataclass
class _Pass:
    """One run of the loop, the polish and the extension, with what the export needs of it."""

    state: LoopState
    head: object
    head_poses: np.ndarray
    """ACE0's own poses, before the polish: the head's point cloud and relocalizer use them."""
    head_focal_scale: float
    focal_scale: float
    reliable: np.ndarray
    cloud_images: np.ndarray
    collection: ImageCollection
    encoded: EncodedImages
    extra_points: tuple[np.ndarray, np.ndarray] | None
    camera_adjusted: bool
    radial: float
    tracks_focal_scale: float
    focal_kept: bool
    camera_from_colmap: bool
    unconfirmed: np.ndarray | None
    first_pass: dict | None = None
    """The first pass, where this is the second (`summary`)."""
    cloud: tuple[np.ndarray, np.ndarray] | None = None
    """Its point cloud, once `_cloud` computed it."""

    def focal_evidence(self) -> float:
        """The factor the pass's SIFT tracks would move the loop's focal by: the final camera's where the
        extension re-posed from COLMAP's own camera (more images, the camera free), else the polish's."""
        return self.focal_scale / self.head_focal_scale if self.camera_from_colmap else self.tracks_focal_scale

    def tracks_reject(self) -> bool:
        return focal_rejected(self.focal_evidence()) is not None

    def summary(self) -> dict:
        k = self.collection.intrinsics(0).with_focal_scale(self.focal_scale)
        return {
            "focal_source": self.state.focal_source,
            "focal": k.fx,
            "registered": int(self.state.registered.sum()),
            "reliable": int(self.reliable.sum()),
            "tracks_focal_scale": self.tracks_focal_scale,
        }


def _pass(run: _Run, state: LoopState, buffers: TrainingBufferCache) -> _Pass:
    """Grow, refit, polish and extend from a seeded (or resumed) state."""
    run.extra_points, run.camera_adjusted, run.radial = None, False, run.given_radial
    run.tracks_focal_scale, run.focal_kept, run.camera_from_colmap, run.unconfirmed = 1.0, True, False, None
    run.from_scratch = False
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
    if run.config.extend and not run.refine_only:
        focal_scale, reliable = _extension(run, state, focal_scale, refine_focal, reliable)
    if run.from_scratch:
        head, head_poses, head_focal_scale = (
            _head_at_poses(run, state, buffers, focal_scale),
            state.poses.copy(),
            focal_scale,
        )
        cloud_images = np.flatnonzero(reliable)
    return _Pass(
        state,
        head,
        head_poses,
        head_focal_scale,
        focal_scale,
        reliable,
        cloud_images,
        run.collection,
        run.encoded,
        run.extra_points,
        run.camera_adjusted,
        run.radial,
        run.tracks_focal_scale,
        run.focal_kept,
        run.camera_from_colmap,
        run.unconfirmed,
    )


def _head_at_poses(run: _Run, state: LoopState, buffers: TrainingBufferCache, focal_scale: float):
    """A new head mapped at the registered images' poses and the focal scale `focal_scale`, where COLMAP's
    mapper posed the collection from scratch: the point cloud and the relocalizer then agree with the poses."""
    start, mapped = time.perf_counter(), np.flatnonzero(state.registered)
    result = map_at_poses(
        buffers.build(list(mapped)),
        state.poses[mapped],
        np.stack([run.encoded.intrinsics(int(i)).with_focal_scale(focal_scale).vector for i in mapped]),
        run.engine,
        run.config.seed + 2000,
        run.config.device,
        f"mapping {len(mapped)} images at COLMAP's poses",
    )
    run.timed("refit", start)
    return result.head


def _working_diagonal(run: _Run) -> float:
    k = run.encoded.intrinsics(0)
    return float(np.hypot(k.width, k.height))


def _second_start(run: _Run, done: _Pass) -> FocalStart | None:
    """The focal of a second pass where the first pass's tracks reject its focal: beyond
    `SECOND_PASS_CHANGE` (`SECOND_PASS_CHANGE_UNSURE` from an uncertain start); None where the focal
    was given (--focal, --init-from, --fixed-focal) or this already is the second pass."""
    state, config = done.state, run.config
    if state.focal_pass > 1 or run.init_frames or config.fixed_focal or config.focal is not None:
        return None
    limit = SECOND_PASS_CHANGE_UNSURE if state.focal_uncertain else SECOND_PASS_CHANGE
    move = done.focal_evidence()
    if max(move, 1 / move) <= limit:
        return None
    if still_cameras(_loop_motion(done, _cloud(run, done)[0]), False) is not None:
        return None  # cameras without a baseline observe no focal: the check says what is wrong
    k = run.encoded.intrinsics(0)
    focal = k.fx * done.head_focal_scale * move
    stage = "extension" if done.camera_from_colmap else "polish"
    return FocalStart(focal / _working_diagonal(run), f"the first pass's {stage} (x{move:.2f})")


SECOND_PASS_CHANGE = FOCAL_REJECTED
"""A second pass follows where the first pass's tracks would move its focal by more than this factor ..."""
SECOND_PASS_CHANGE_UNSURE = 1.2
"""... or by more than this where no two pieces of evidence agreed on the first pass's start."""


def _better(first: _Pass, second: _Pass) -> _Pass:
    """The second pass, unless its own tracks reject its focal too and it posed fewer images reliably."""
    if second.tracks_reject() and first.reliable.sum() > second.reliable.sum():
        return first
    return second


def _start(images, output, config: ReconstructionConfig, init_from, refine_only, overwrite, resume) -> _Run:
    """Check the inputs, choose the precision, load the collection and prepare the output folder."""
    check_device(config.device)
    config.check()
    init_frames = read_poses(init_from) if init_from is not None else []
    collection = _collection(images, config, init_frames)
    output = prepare_output_folder(output, overwrite, resume)
    encoder_precision = config.resolve_encoder()
    config = replace(config, precision=config.resolve())
    encoded = EncodedImages(collection, make_encoder("xfeat", config.device), config.device)
    matcher, sift = KeypointMatcher(), SiftMatcher()  # each detects an image's keypoints once
    engine = config.engine.with_precision(config.precision, encoder_precision)
    check = TwoViewChecker(matcher, engine.two_view) if config.two_view_check else None
    match = (check or TwoViewChecker(matcher, engine.two_view)) if config.match_register else None
    CONSOLE.print(
        f"ACE0: {len(collection)} images, preset {config.preset_name}, {config.device} "
        f"({device_name(config.device)}, {torch.get_num_threads()} threads), head {config.precision}, "
        f"buffer's encoder {engine.buffer.precision}"
    )
    run = _Run(config, output, collection, encoded, matcher, sift, check, match, init_frames, refine_only, engine)
    if init_frames:  # the given cameras' radial distortion, where they have one: the polish starts from it
        run.given_radial = float(np.median([frame.radial for frame in init_frames]))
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
    focal_start = _calibrate(run)
    run.collection, run.encoded = _calibrated(run.collection, run.encoded, focal_start.per_diagonal)
    return _seed(run, focal_start, depth_prior)


def _seed(
    run: _Run, focal_start: FocalStart, depth_prior: DepthPrior | None, focal_pass: int = 1
) -> tuple[LoopState, TrainingBufferCache]:
    """A new reconstruction from the best seed image, at the collection's focal (from `focal_start`);
    any saved state of an earlier start is removed."""
    config = run.config
    if (run.output / STATE_DIR).exists():
        shutil.rmtree(run.output / STATE_DIR)
    prior = depth_prior or (
        TwoViewPrior(matcher=run.matcher) if config.depth_prior == "two-view" else DEPTH_PRIORS[config.depth_prior]()
    )
    # One buffer cache for the seed trials and the rounds: a seed's entries are not sampled twice.
    buffers = TrainingBufferCache(run.encoded, run.engine.buffer, config.seed)
    start = time.perf_counter()
    candidates = None
    if config.seed_choice == "connected":
        candidates = run.view_graph().best_connected(run.engine.num_seeds)
        CONSOLE.print(
            f"view graph: {len(run.view_graph().edges)} verified pairs; seeds from the best-connected "
            f"of its largest part ({len(run.view_graph().components()[0])} images)"
        )
    state = seed_reconstruction(run.encoded, config, prior, buffers, run.check, candidates)
    run.timed("seed", start)
    state.focal_per_diagonal, state.focal_from_sweep = focal_start.per_diagonal, focal_start.from_sweep
    state.focal_source, state.focal_uncertain = focal_start.source, focal_start.uncertain
    state.focal_pass = focal_pass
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


def _calibrate(run: _Run) -> FocalStart:
    """The loop's initial focal: --focal, else the images' EXIF, else self-calibration (`choose_start`)."""
    config, collection = run.config, run.collection
    k = run.encoded.intrinsics(0)
    diagonal = float(np.hypot(k.width, k.height))
    if config.focal is not None:
        start = FocalStart(None, "--focal")
    elif (exif := _exif_start(collection)) is not None:
        start = exif
    elif not config.self_calibrate:
        start = FocalStart(None, "default guess (70% of the diagonal)", uncertain=True)
    else:
        begin = time.perf_counter()
        estimate = self_calibrate(run.encoded, run.matcher, track_matcher=run.sift)
        start = choose_start(estimate, k.width, k.height)
        CONSOLE.print(estimate.describe(start, diagonal))
        run.timed("calibrate", begin)
        return start
    focal = k.fx if start.per_diagonal is None else start.per_diagonal * diagonal
    CONSOLE.print(f"focal: {focal:.1f} px (at the working resolution) from {start.source}")
    return start


def _exif_start(collection: ImageCollection) -> FocalStart | None:
    """The EXIF focal, where at least half of the images carry one: their median over the diagonal."""
    found = [
        (focal / float(np.hypot(*size)))
        for path, size in zip(collection.paths, collection.sizes)
        if (focal := exif_focal(path)) is not None
    ]
    if len(found) < max(1, len(collection) / 2):
        return None
    return FocalStart(float(np.median(found)), f"EXIF ({len(found)} of {len(collection)} images)")


def _mapping_settings(run: _Run, state: LoopState) -> tuple[MappingConfig, bool, bool]:
    """The rounds' mapping config, whether the focal is refined at all, and whether during mapping."""
    # Anchored (given) poses come with their intrinsics: both stay as given.
    refine_focal = not run.config.fixed_focal and not state.anchored.any()
    # The mapping refiner fits the focal to the head's own predictions, and their errors bias it: a
    # least-squares slope fitted to noisy regressors shrinks (errors in the variables), so the focal
    # drifts shorter round after round wherever the head fits poorly or the view is narrow. The
    # polish refines it without that bias, on SIFT tracks, so where the polish runs the loop keeps its
    # start. Without the polish (the paper's loop alone) the mapping refines a focal that image pairs
    # or EXIF fixed, as in the paper, and keeps one only the sweep found or none agreed on.
    weak = state.focal_from_sweep or state.focal_uncertain or state.focal_pass > 1
    refine_in_mapping = refine_focal and not weak and not run.config.polish
    if refine_focal and not refine_in_mapping:
        if state.focal_pass > 1:
            why = "the first pass's tracks found it"
        elif weak:
            why = "image pairs could not fix it"
        else:
            why = "the mapping's refiner is biased shorter"
        after = "the polish refines it on SIFT tracks" if run.config.polish else "nothing refines it (--no-polish)"
        CONSOLE.print(f"focal: kept during mapping ({why}); {after}")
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
    if not first_round_needed(state, config.short_rounds, bool(run.init_frames)):
        CONSOLE.print(
            f"the seed model registered {int(state.registered.sum())} of {n} images: no round; "
            "the final refit maps them" + ("" if state.registered.all() else " and registers the others")
        )
        state.loop_done = True
    while not state.loop_done and state.round < config.max_rounds and not (run.refine_only and state.round >= 1):
        round_ = state.round + 1
        before = int(state.registered.sum())
        cfg = replace(given if round_ == 1 else mapping, refine_focal=refine_in_mapping, seed=config.seed + round_)
        factor = round_schedule_factor(state, round_) if config.short_rounds else 1.0
        if factor < 1.0:
            cfg = scaled_schedule(cfg, factor)
        result = _map(
            state,
            run.encoded,
            buffers,
            config,
            cfg,
            state.head,
            focal,
            f"round {round_}: mapping {before} images" + (f" ({factor:.0%} schedule)" if factor < 1.0 else ""),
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
        state.loop_done = run.refine_only or loop_ends(
            before, after, n, run.engine.min_new_share, int(state.anchored.sum())
        )
        state.save(run.output)
        CONSOLE.print(
            f"round {round_}: mapped {before}, now {after}/{n} registered, focal x{focal().item():.3f}, "
            f"{result.seconds:.0f} s mapping + {time.perf_counter() - reg_start:.0f} s registering"
            + (f" ({matched} from keypoint matches)" if run.match else "")
        )
    run.timed("grow", start)


SHORT_ROUND_GAIN = 4.0
"""A round's schedule is this many times its share of new images ..."""
SHORT_ROUND_FLOOR = 0.5
"""... and at least this share of the preset's (`round_schedule_factor`)."""


SEED_COVERS = 0.9
"""With short rounds, a seed model that registers this share of the images starts no round (`first_round_needed`)."""


def first_round_needed(state: LoopState, short_rounds: bool, given_poses: bool) -> bool:
    """Whether the loop maps a first round after the seed. Not with short rounds when the seed model
    registered `SEED_COVERS` of the images or more: that round would map nearly the very images the
    final refit maps, so the refit (warm and half a round with the cpu preset) is the only mapping, its
    registration and the polish's PnP on tracks pose the few left. Given poses always start a round."""
    covers = state.registered.mean() >= SEED_COVERS
    return not (short_rounds and state.round == 0 and bool(covers) and not given_poses)


def round_schedule_factor(state: LoopState, round_: int) -> float:
    """The share of the preset's schedule a round runs (short rounds, the default): the head comes warm from the
    last round, so a round whose mapping set is mostly what the last round mapped needs less of it.
    The round after the seed (its head fit two images) and rounds where a quarter or more are new run
    in full."""
    if round_ <= 1:
        return 1.0
    mapping = state.registered
    new = int((mapping & (state.joined_round == state.round)).sum())
    return float(min(1.0, max(SHORT_ROUND_FLOOR, SHORT_ROUND_GAIN * new / max(1, int(mapping.sum())))))


def loop_ends(before: int, after: int, n: int, min_new_share: float = 0.0, given: int = 0) -> bool:
    """Whether the loop stops after a round that took the registered images of `n` from `before` to
    `after`: all registered, under 1% growth (the paper), or fewer new than `min_new_share` of the
    images to pose (`n` less the `given` ones, whose poses came with --init-from)."""
    return after == n or after < before * 1.01 or after - before < min_new_share * (n - given)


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
    refit_mapping = scaled_schedule(mapping, engine.refit_scale)
    refit_cfg = replace(
        refit_mapping,
        pose_frozen_iterations=refit_mapping.max_iterations // 5,
        refine_focal=refine_in_mapping,
        seed=config.seed + 1000,
    )
    last = state.stats[-1] if state.stats else None
    scratch = engine.refit_from_scratch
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
    run.tracks_focal_scale = polished.tracks_focal_scale
    run.focal_kept = abs(np.log(polished.focal_scale / focal_scale)) < 0.01
    run.timed("polish", start)
    # Reliable too: the images the tracks hold as firmly as a joiner, whatever the head's inlier count.
    return polished.focal_scale, reliable | joined | polished.confirmed


def _extension(run: _Run, state: LoopState, focal_scale: float, refine_focal: bool, reliable: np.ndarray):
    """The extension for the images still without a pose; then, where the view graph's matches contradict
    reliably posed images (the export's check, `_contradicted`: a group posed from the wrong side of an
    object, linked to the rest only through images the extension posed; a chain of images the polish or
    the extension posed that bent), once more with those images taken as unposed.
    Those COLMAP cannot pose keep their poses (and the check takes their reliable mark) -> (focal scale, reliable)."""
    collection = run.collection
    if len({(tuple(collection.intrinsics(i).vector), collection.sizes[i]) for i in range(len(collection))}) > 1:
        if not state.registered.all():
            CONSOLE.print("extension skipped: the images have different cameras (COLMAP's loop here shares one)")
        return focal_scale, reliable
    if not state.registered.all():
        focal_scale, reliable = _extend(run, state, state.registered, focal_scale, refine_focal, reliable)
    suspect = _contradicted(run, state, reliable, focal_scale)
    if suspect.any():
        CONSOLE.print(
            f"extension: {int(suspect.sum())} posed images contradict their keypoint matches with the rest (a group "
            "posed from the wrong side, or a chain posed after the loop that bent): COLMAP's loop once more, "
            "with them taken as unposed"
        )
        focal_scale, reliable = _extend(run, state, state.registered & ~suspect, focal_scale, refine_focal, reliable)
    return focal_scale, reliable


def _contradicted(run: _Run, state: LoopState, reliable: np.ndarray, focal_scale: float) -> np.ndarray:
    """(N,) bool: the reliable images, not given posed, whose poses the view graph's matches contradict:
    a group posed from the wrong side (`contradicted_poses`), or a chain of images posed after the loop
    that bent (`strained_joiners`)."""
    if reliable.sum() < 3:
        return np.zeros(len(reliable), bool)
    graph = run.view_graph()  # built once: the export's checks use it too
    shares = edge_shares(graph, run.encoded, run.matcher, state.poses, reliable, focal_scale)
    against = contradicted_poses(shares, reliable)
    bent = strained_joiners(graph, shares, reliable & _posed_after_loop(state))
    return (against | bent) & ~state.anchored


def _extend(
    run: _Run, state: LoopState, posed: np.ndarray, focal_scale: float, refine_focal: bool, reliable: np.ndarray
):
    """Continue the model of the `posed` images with COLMAP's incremental registration for the others (the
    images share one camera) -> (focal scale, reliable)."""
    start = time.perf_counter()
    collection = run.collection
    camera = collection.intrinsics(0).with_focal_scale(focal_scale)  # one camera (`_extension`)
    config = ExtendConfig()
    pairs = _extension_pairs(run.encoded, posed)
    anchored = bool(state.anchored.any())
    CONSOLE.print(f"extension: {int((~posed).sum())} images without a pose; COLMAP's SIFT and matching")
    with ExtensionMatches(collection.paths, posed, camera, pairs, config, run.radial, collection.masks) as matches:
        extended = matches.grow(state.poses, refine_focal and not run.camera_adjusted, keep_posed=anchored)
        retry = not anchored and not extended.from_scratch and not (posed | extended.joined).all()
        if refine_focal and run.camera_adjusted and retry:
            retried = _extend_at_colmaps_camera(run, state, matches, extended)
            run.camera_from_colmap |= retried is not extended
            extended = retried
    CONSOLE.print(extended.message)
    seconds = time.perf_counter() - start
    parts = {name: matches.seconds[name] for name in ("SIFT", "matching")}
    parts["COLMAP's loop and checks"] = seconds - sum(parts.values())
    joined = extended.joined
    state.poses = extended.poses
    if extended.own_frame:  # the posed images outside COLMAP's model have no pose in its frame
        state.registered &= extended.registered
        reliable = reliable & extended.registered
    state.registered |= joined
    run.from_scratch |= extended.from_scratch
    state.joined_round[joined] = state.round + 3
    kept = int((extended.registered & ~joined & ~extended.reposed).sum())
    state.stats.append(
        ExtendStats(
            int(joined.sum()),
            kept,
            int(extended.reposed.sum()),
            len(extended.points),
            seconds,
            focal_scale * extended.focal_scale,
            extended.radial,
            "continued" if not extended.from_scratch else "from scratch" + (", its own frame" * extended.own_frame),
            parts,
        )
    )
    run.radial = extended.radial
    unconfirmed = extended.unconfirmed & ~extended.reposed
    if run.unconfirmed is not None:  # an earlier growth's, where this one did not pose them anew
        unconfirmed |= run.unconfirmed & ~extended.registered
    run.unconfirmed = unconfirmed
    run.timed("extend", start)
    if joined.any():
        points = (extended.points, extended.colors)
        if run.extra_points is not None:
            points = tuple(np.concatenate(both) for both in zip(run.extra_points, points))
        run.extra_points = points
    return focal_scale * extended.focal_scale, reliable | joined


CAMERA_RETRY_CHANGE = 1.1
"""Where the extension leaves images without a pose and COLMAP's adjustment, given the camera to refine,
would move the focal by more than this factor, the extension runs again from that camera
(`_extend_at_colmaps_camera`) ..."""
CAMERA_RETRY_RUNS = 3
"""... and again from the camera each such run refined, while that still moves the focal by more than
`CAMERA_RETRY_CHANGE` and leaves images without a pose, at most this many runs."""


def _extend_at_colmaps_camera(run: _Run, state: LoopState, matches: ExtensionMatches, shipped):
    """The extension again where the polish's camera may be what stops COLMAP's loop (its few tracks can
    hold a focal that COLMAP's many matches reject): COLMAP's loop on the shipped extension's `matches`
    refining the camera (a probe), and where that moves the focal beyond `CAMERA_RETRY_CHANGE`, from its
    poses and camera over more image pairs, then from each run's refined camera while it still moves
    (`CAMERA_RETRY_RUNS`): a start far from the focal is refined only part of the way, and COLMAP's loop
    crosses a weakly linked part of a collection only from near it. The run that poses the most images
    where it poses more than `shipped`, else `shipped`."""
    n, given = len(run.collection), matches.posed
    probe = matches.grow(state.poses, True)
    if abs(np.log(probe.focal_scale)) <= np.log(CAMERA_RETRY_CHANGE):
        return shipped
    CONSOLE.print(
        f"extension: {int((~(given | shipped.joined)).sum())} images left without a pose, and COLMAP's "
        f"adjustment would move the focal x{probe.focal_scale:.3f}: again from that camera"
    )
    pairs = None if n * (n - 1) // 2 <= EVERY_PAIR_UP_TO else _extension_pairs(run.encoded, np.zeros(n, bool), 40)
    best, start, scale, moved = shipped, probe, probe.focal_scale, probe.reposed.copy()
    most = int((shipped.registered | given).sum())
    for attempt in range(1, CAMERA_RETRY_RUNS + 1):
        camera = matches.camera.with_focal_scale(scale)
        with matches.reverified(camera, start.radial, start.registered, pairs) as more:
            again = more.grow(start.poses, True)
        moved |= again.reposed | again.joined
        posed = again.registered | given
        if int(posed.sum()) > most:
            most = int(posed.sum())
            reposed = given & again.registered & moved
            best = replace(
                again,
                joined=again.registered & ~given,
                reposed=reposed,
                unconfirmed=(given & ~again.registered) | reposed,
                focal_scale=scale * again.focal_scale,
                message=f"{again.message} (from COLMAP's camera, x{scale:.3f} on the polish's"
                + (f", run {attempt}" if attempt > 1 else "")
                + ")",
            )
        settled = abs(np.log(again.focal_scale)) <= np.log(CAMERA_RETRY_CHANGE)
        if settled or posed.all() or attempt == CAMERA_RETRY_RUNS:
            break
        CONSOLE.print(
            f"extension: {int((~posed).sum())} images left without a pose, and COLMAP's "
            f"adjustment moved the focal x{again.focal_scale:.3f} further: again from that camera"
        )
        start, scale = again, scale * again.focal_scale
    return best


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


def _export(run: _Run, final: _Pass, start: float) -> Reconstruction:
    """Check the reconstruction, write its folder; the point cloud comes from the head at ACE0's own poses."""
    config, engine, collection, n = run.config, run.engine, run.collection, len(run.collection)
    state, reliable = final.state, final.reliable.copy()
    # The whole view graph: the separate parts, the check of the poses and the failures' overlap.
    graph = run.view_graph()
    parts = _report_parts(run, state, graph) if (~state.registered).sum() >= 2 and not run.init_frames else []
    export_start = time.perf_counter()
    points, colors = _cloud(run, final)
    checks, flagged = _check(run, final, reliable, points, parts)
    rec = Reconstruction(
        names=collection.names,
        paths=list(collection.paths),
        poses=state.poses,
        intrinsics=[collection.intrinsics(i).with_focal_scale(final.focal_scale) for i in range(n)],
        confidence=state.inliers.astype(float),
        registered=state.registered.copy(),
        reliable=reliable,
        joined_round=state.joined_round.copy(),
        points=points,
        colors=colors,
        rounds=[stats_to_dict(s) for s in state.stats],
        radial=run.radial,
        focal_source=state.focal_source,
        checks=checks,
        failures=_failures(run, state, reliable, flagged, parts, graph),
        stage_posed=_stage_posed(state),
    )
    k = run.encoded.intrinsics(0).with_focal_scale(final.head_focal_scale)
    SceneModel(final.head, run.encoded.encoder.name, config.short_side, k.fy / k.height, engine.registration).save(
        run.output
    )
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
        {
            "preset": config.preset_name,
            "head_width": engine.head.width,
            "batch_size": engine.mapping.batch_size,
            "seed_batch_size": engine.trial_batch_size,
            "max_iterations": engine.mapping.max_iterations,
            "num_seeds": engine.num_seeds,
            "refit_from_scratch": engine.refit_from_scratch,
            "min_new_share": engine.min_new_share,
            "encoder_precision": engine.buffer.precision,
        },
    )
    rec.run = dataclasses.asdict(info)
    if final.first_pass is not None:
        rec.run["first_pass"] = final.first_pass
    rec.parts = [[collection.names[i] for i in part] for part in parts]
    write_reconstruction(rec, run.output)
    run.encoded.cache.close()
    _summarize(run, rec)
    return rec


def _cloud(run: _Run, done: _Pass) -> tuple[np.ndarray, np.ndarray]:
    """The point cloud (P, 3) and colours (P, 3) uint8 of a pass: its head's scene coordinates at ACE0's
    own poses, and the points only the extension's images see (computed once per pass)."""
    if done.cloud is not None:
        return done.cloud
    points, colors = scene_point_cloud(
        done.head,
        done.encoded,
        done.cloud_images,
        done.head_poses,
        done.head_focal_scale,
        min_texture=run.engine.registration.min_cell_texture,
    )
    if done.extra_points is not None:
        points, colors = np.concatenate([points, done.extra_points[0]]), np.concatenate([colors, done.extra_points[1]])
    done.cloud = (points, colors)
    return done.cloud


def _loop_motion(done: _Pass, points: np.ndarray):
    """How the cameras ACE0's loop posed reliably move (`diagnosis.camera_motion`), at the loop's own
    poses: an adjustment of cameras without a baseline has no well-defined focal to settle on."""
    return camera_motion(done.head_poses[done.cloud_images], points)


def _check(run: _Run, final: _Pass, reliable: np.ndarray, points: np.ndarray, parts) -> tuple[list[str], dict]:
    """The whole-reconstruction checks (`diagnosis`): what they found, and the reason of every image
    they take the reliable mark from (by index). `reliable` is updated in place."""
    state, checks, flagged = final.state, [], {}
    free = reliable & ~state.anchored
    motion = _loop_motion(final, points) if free.sum() >= 3 else None
    problem = still_cameras(motion, run.collection.masks is not None)
    if problem is None and not state.anchored.any() and final.focal_kept and not final.camera_from_colmap:
        problem = focal_rejected(final.tracks_focal_scale)  # the polish kept a focal its tracks reject
    if problem is not None:
        checks.append(problem)
        flagged.update({int(i): problem.split(";")[0] for i in np.flatnonzero(free)})
    if run.unconfirmed is not None and (contradicted := run.unconfirmed & free).any():
        checks.append(
            f"{int(contradicted.sum())} posed images are contradicted by their pairs' two-view geometry "
            "(the extension could not pose them anew): they are not marked reliable"
        )
        flagged.update(
            {int(i): "its pose contradicts its pairs' two-view geometry" for i in np.flatnonzero(contradicted)}
        )
    against = _contradicted(run, state, reliable, final.focal_scale)
    if against.any():
        checks.append(
            f"{int(against.sum())} posed images contradict the keypoint matches they share with the rest (a group "
            "posed from the wrong side of the object or turned, or a chain posed after the loop that bent): they "
            "are not marked reliable"
        )
        flagged.update(
            {int(i): "its pose contradicts its keypoint matches with the rest" for i in np.flatnonzero(against)}
        )
    if parts:
        checks.append(
            f"the collection falls apart: {sum(map(len, parts))} images in {len(parts)} other part(s) share no "
            "verified matches with the reconstruction; reconstruct each part's images on their own"
        )
    reliable[list(flagged)] = False
    for check in checks:
        if not check.startswith("the collection falls apart"):  # `_report_parts` said it, with the names
            CONSOLE.print(f"[yellow]check[/yellow]: {check}")
    return checks, flagged


def _failures(run: _Run, state: LoopState, reliable: np.ndarray, flagged: dict, parts, graph) -> dict[str, str]:
    """One line for every image not reliably posed: why (`diagnosis.failure_reason`)."""
    failed = np.flatnonzero(~reliable)
    if not len(failed):
        return {}
    part_size = {int(i): len(part) for part in parts for i in part}
    keypoints = np.array([len(run.matcher.points(run.encoded, i)) for i in range(len(run.collection))])
    overlaps = np.zeros(len(reliable), bool)
    for i, j in graph.edges:
        overlaps[i] |= bool(reliable[j])
        overlaps[j] |= bool(reliable[i])
    names, registration = run.collection.names, run.engine.registration
    return {
        names[i]: flagged.get(int(i))
        or failure_reason(
            int(keypoints[i]),
            float(np.median(keypoints)),
            bool(state.registered[i]),
            part_size.get(int(i), 0),
            bool(overlaps[i]),
            float(state.inliers[i]),
            registration.thresholds(int(run.encoded.cell_mask(i).sum())),
        )
        for i in failed
    }


def _posed_after_loop(state: LoopState) -> np.ndarray:
    """(N,) bool: the images the polish or the extension posed (`_stage_posed`: the refit's are the loop's)."""
    return state.registered & (state.joined_round > state.round + 1)


def _stage_posed(state: LoopState) -> dict[str, int]:
    """How many images ACE0's loop (the seed, the rounds and the refit), the polish and the extension posed."""
    joined = state.joined_round[state.registered]
    loop = int((state.registered & (state.joined_round >= 0) & ~_posed_after_loop(state)).sum())
    return {
        "loop": loop,
        "polish": int((joined == state.round + 2).sum()),
        "extension": int((joined == state.round + 3).sum()),
    }


def _summarize(run: _Run, rec: Reconstruction) -> None:
    """The run's last lines: what it posed, by which stage, and why the others failed."""
    n = len(rec)
    stages = ", ".join(f"{name} {s:.0f} s" for name, s in run.seconds.items() if name != "total")
    posed = rec.stage_posed
    CONSOLE.print(
        f"ACE0: {int(rec.registered.sum())}/{n} registered (the loop {posed['loop']}, the polish {posed['polish']}, "
        f"the extension {posed['extension']}), {int(rec.reliable.sum())} reliable, focal {rec.intrinsics[0].fx:.1f} px "
        f"(started from {rec.focal_source or 'the given cameras'})"
        + (f", radial distortion k1 {rec.radial:+.4f}" if rec.radial else "")
        + f", {run.seconds['total']:.0f} s ({stages}); results in {run.output}"
    )
    for line in failure_lines(rec.failures, str(run.output / STATS_FILE)):
        CONSOLE.print(line, markup=False, highlight=False)


def require_reliable(rec: Reconstruction, allow_partial: bool) -> None:
    """Stop with an error (non-zero exit status) where fewer than half of the images are reliably
    posed, unless `allow_partial`; the results are written either way."""
    if allow_partial or 2 * int(rec.reliable.sum()) >= len(rec):
        return
    raise Ace0Error(
        f"only {int(rec.reliable.sum())} of {len(rec)} images are reliably posed (stats.json: checks, failures; the "
        "results are written): see the checks above, or pass --allow-partial to keep a partial result with exit status 0"
    )


def _report_parts(run: _Run, state: LoopState, graph: ViewGraph) -> list[np.ndarray]:
    """Say which unregistered images form parts of their own (no shared views with the reconstruction);
    `graph` holds at least every pair of an unregistered image."""
    parts = graph.separate_parts(state.registered)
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
        images, short_side=config.short_side, focal=config.focal, skip_corrupt=config.skip_corrupt, masks=config.masks
    )
    if config.max_images is not None and len(collection) > config.max_images:
        collection = collection.subset(np.linspace(0, len(collection) - 1, config.max_images).round().astype(int))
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
    engine = config.engine
    num_seeds = engine.num_seeds
    rng = np.random.default_rng(config.seed)
    random_seeds = rng.permutation(n)[: min(num_seeds, n)]  # drawn either way: the rng stays in step
    candidates = random_seeds if candidates is None else np.asarray(candidates)
    mapping_cfg = replace(
        engine.mapping,
        refine_poses=False,
        refine_focal=False,
        seed=config.seed,
        batch_size=engine.trial_batch_size,
    )
    best: LoopState | None = None
    for trial, seed in enumerate(candidates):
        seeded = prior(images, int(seed))
        if seeded is None:
            continue
        state = LoopState(
            0,
            seeded_head(engine.head, config.seed + trial),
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
        state.joined_round[seeded.indices] = 0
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
        if seed_trials_end(float(rate), int(best.registered.sum()), n, engine.seed_enough):
            break
    if best is None or best.registered.sum() < 2:
        raise Ace0Error(
            "no seed image could be initialised: the images share too little overlap "
            "(check they show one scene), or try --depth-prior constant or another --seed"
        )
    return best


def seed_trials_end(rate: float, registered: int, n: int, enough: float) -> bool:
    """Whether the seed trials stop after one whose model registered `rate` of the other images (the
    best so far: `registered` of `n`): every image registers (no seed can do better), or at least
    `enough` of the others do (the rounds grow the rest; a later seed rarely registers more)."""
    return registered == n or rate >= enough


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
