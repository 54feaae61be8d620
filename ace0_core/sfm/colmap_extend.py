"""Extension of ACE0's reconstruction by COLMAP's incremental registration (an addition, not in the paper).

ACE0's loop registers an image only where its scene coordinate head already predicts it well; on
a collection of wide baselines (photos walked around a room) the head does not extrapolate to the
far side and the loop stalls with part of the images posed. Classic incremental structure from
motion grows across such gaps: an image that shares keypoints with the posed ones is posed by
PnP, the points it newly sees are triangulated, and the next image can join through those.

This module hands that job to COLMAP through pycolmap, in a temporary folder:

1. COLMAP's SIFT features of the images, and its matching with geometric verification, over the
   pairs given (retrieval neighbours of the images without a pose), into a COLMAP database with
   ACE0's camera,
2. a reconstruction of ACE0's posed images at their poses, whose points COLMAP's triangulator
   builds from the matches,
3. COLMAP's incremental loop continuing it (as its mapper does): register the next best image
   by PnP on the points, triangulate what it sees, refine locally (Ceres), until none joins; a
   global refinement at the end,
4. the result back into ACE0's world frame by the similarity of the images posed before.

Images it cannot reach stay unposed (the view graph reports them as separate parts).
The polish's own SIFT (`matching.SiftMatcher`, at the network's resolution) is too sparse for
this: on mipnerf360_kitchen it verified 33 of 135 pairs, and COLMAP's loop on those matches
registered none of the 17 images the loop left out; on COLMAP's own matches it registered all.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, TypeVar

import numpy as np
import pycolmap

from ace0_core.common.console import CONSOLE
from ace0_core.common.device import cpu_threads
from ace0_core.common.geometry import Intrinsics, Similarity, fit_similarity, invert_pose, rotation_angle_deg
from ace0_core.sfm.viewgraph import groups_taken

SEED = 0
"""COLMAP's random seed (its RANSACs); on more than one thread (`threaded`) a rerun can still differ slightly."""

Options = TypeVar("Options")


def threaded(options: Options) -> Options:
    """`options` (pycolmap's extraction, matching or pipeline options) set to run on `cpu_threads()`
    (its pipeline's mapper and adjustments follow), not COLMAP's default of every core of the machine."""
    options.num_threads = cpu_threads()
    return options


FROM_SCRATCH_BELOW = 0.25
"""Where fewer than this share of the images are posed and COLMAP's loop joins none to them, COLMAP's own
mapper runs from the initial pair it chooses (`_map_from_scratch`); its largest usable model is taken where
it poses more images, in the posed images' frame where it agrees with them, else in its own. Above it, the
posed images are taken to be right and the others out of reach: no shared scene's extension meets the
rule (docs/method.md, the extension)."""


EVERY_PAIR_UP_TO = 2000
"""COLMAP's mapper from scratch, and the extension's run from COLMAP's camera, match every image pair up to this
many pairs (64 images): the pairs the first growth leaves out are the ones that link the images it could not
reach. Above it, the mapper keeps the pairs it is given and that run takes each image's 40 most similar
(docs/method.md, the extension)."""


@dataclass(frozen=True)
class ExtendConfig:
    """COLMAP's features, matching and incremental loop, continuing ACE0's reconstruction."""

    max_image_size: int = 1600
    """SIFT runs on the images shrunk to this longer side (COLMAP's default is the full size)."""
    max_num_features: int = 8192
    """SIFT features per image (COLMAP's default)."""
    min_num_matches: int = 15
    """Image pairs with fewer verified matches do not link their images (COLMAP's default)."""
    min_resection_inliers: int = 30
    """An image joins by PnP with at least this many inliers (COLMAP's `abs_pose_min_num_inliers`)."""
    resection_px: float = 12.0
    """PnP RANSAC threshold in pixels of the original images (COLMAP's `abs_pose_max_error`)."""
    check_min_inliers: int = 50
    """A pair of posed images with this many verified matches checks their relative rotation."""
    check_max_deg: float = 5.0
    """Posed images whose relative rotation is further than this from their pair's two-view geometry
    disagree. Posed images that agree with each other form groups; every group that no checked pair
    contradicts with a larger anchoring group anchors COLMAP's loop."""
    check_max_translation_deg: float = 30.0
    """... or whose direction from one camera to the other is further than this from it (where the pair
    has a baseline: COLMAP's geometry is an essential or fundamental matrix, not a homography)."""
    check_min_refuting_matches: int = 200
    """A group is refused only on at least this many verified matches of its disagreeing pairs with the
    groups taken before: two weak pairs are not evidence against a group of images. On the three shared
    scenes where this check refuses a group, the refusals it must keep rest on 394 (opensfm_lund) and
    1319 matches (britishmuseum_mold_cape with masks); the false ones on 109 and 173 (tum_fr1_rpy)."""


@dataclass
class ExtendResult:
    poses: np.ndarray
    """(N, 4, 4) camera-to-world in ACE0's frame; images that did not join keep their given pose."""
    registered: np.ndarray
    """(N,) bool, images posed after the growth (the given ones it kept, and those that joined)."""
    joined: np.ndarray
    """(N,) bool, images that were not posed before and joined."""
    reposed: np.ndarray
    """(N,) bool, posed images outside the agreeing groups that COLMAP's loop posed anew."""
    focal_scale: float
    """Factor on the given focal length, as COLMAP's adjustment refined it."""
    radial: float
    """The camera's radial distortion term (SIMPLE_RADIAL's k), as COLMAP's adjustment refined it."""
    points: np.ndarray
    """(P, 3) COLMAP's triangulated points, in ACE0's frame."""
    colors: np.ndarray
    """(P, 3) uint8, their colours."""
    message: str
    unconfirmed: np.ndarray | None = None
    """(N,) bool, posed images whose pairs' two-view geometry disagreed with their pose (or none could
    be checked): outside the agreeing groups; None: all confirmed."""
    from_scratch: bool = False
    """COLMAP's mapper posed the images from its own initial pair (`FROM_SCRATCH_BELOW`), the posed ones anew."""
    own_frame: bool = False
    """... in its own frame, where its model contradicted the posed images' poses: the posed images outside
    its model (not in `registered`) have no pose in that frame."""

    def __post_init__(self):
        if self.unconfirmed is None:
            self.unconfirmed = np.zeros(len(self.poses), bool)


def extend_reconstruction(
    paths,
    c2w: np.ndarray,
    posed: np.ndarray,
    camera: Intrinsics,
    pairs=None,
    refine_focal: bool = True,
    keep_posed: bool = False,
    config: ExtendConfig = ExtendConfig(),
    radial: float = 0.0,
    masks=None,
) -> ExtendResult:
    """Register the images that are not `posed` by continuing the reconstruction with COLMAP.

    paths: (N,) image files; c2w: (N, 4, 4) camera-to-world; posed: (N,) bool; camera: the shared
    pinhole camera at the images' original resolution, with the radial distortion term `radial`
    (COLMAP's SIMPLE_RADIAL camera; refined with the focal); pairs: the image index pairs to match (None:
    every pair); keep_posed: the posed
    images stay where they are (anchors of `--init-from`), else COLMAP's adjustment refines them too.
    masks: (N,) mask files (white = keep) that COLMAP's feature extraction applies, or None.
    """
    with ExtensionMatches(paths, posed, camera, pairs, config, radial, masks) as matches:
        return matches.grow(c2w, refine_focal, keep_posed)


class ExtensionMatches:
    """COLMAP's SIFT and verified matches for an extension (`extend_reconstruction`'s arguments but the
    poses and what COLMAP's adjustment refines), in a temporary folder while open: one extraction and
    matching that several growths (`grow`) share. They are made at the first growth that needs them."""

    def __init__(
        self,
        paths,
        posed: np.ndarray,
        camera: Intrinsics,
        pairs=None,
        config: ExtendConfig = ExtendConfig(),
        radial: float = 0.0,
        masks=None,
    ) -> None:
        self.paths, self.posed, self.camera, self.pairs = paths, np.asarray(posed, bool), camera, pairs
        self.config, self.radial, self.masks = config, radial, masks
        self.used = ~self.posed  # the images COLMAP sees: every one, or those of the pairs and the unposed
        self.used[np.ravel(pairs).astype(np.int64) if pairs is not None else slice(None)] = True
        self._tmp: tempfile.TemporaryDirectory | None = None
        self.database: Path | None = None
        self.names: list[str] = []
        self._features_from: Path | None = None  # a database with every used image's SIFT (`reverified`)
        self.seconds: dict[str, float] = {"SIFT": 0.0, "matching": 0.0}
        """Seconds spent on COLMAP's SIFT and on its matching and verification (shared with `reverified`'s
        matches): the rest of an extension's time is COLMAP's loop, its adjustment and the checks."""

    def __enter__(self) -> ExtensionMatches:
        self._tmp = tempfile.TemporaryDirectory(prefix="ace0-extend-")
        return self

    def __exit__(self, *exc) -> None:
        self._tmp.cleanup()

    def reverified(self, camera: Intrinsics, radial: float, posed: np.ndarray, pairs=None) -> ExtensionMatches:
        """The matches for another camera, posed images and pairs (to open while this one is): where this
        one's images hold every image they need, its SIFT and raw matches are kept and only matched
        further and verified anew (the two-view geometry depends on the camera), else extracted anew."""
        again = ExtensionMatches(self.paths, posed, camera, pairs, self.config, radial, self.masks)
        if self.database is not None and not (again.used & ~self.used).any():
            again._features_from = self.database
        again.seconds = self.seconds
        return again

    @contextmanager
    def _timed(self, part: str) -> Iterator[None]:
        """Adds the seconds of its block to `seconds[part]`."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[part] += time.perf_counter() - start

    def _matched(self) -> tuple[Path, Path, list[str]]:
        """(database, image folder, the images' names), extracted and matched at the first call."""
        tmp = Path(self._tmp.name)
        folder = tmp / "images"
        if self.database is None:
            folder, self.names = _linked_images(folder, self.paths, self.used)
            database = tmp / "database.db"
            with quiet_colmap():
                if self._features_from is not None:
                    with self._timed("matching"):  # the kept SIFT and raw matches, verified anew
                        shutil.copyfile(self._features_from, database)
                        _set_camera(database, self.camera, self.radial)
                else:
                    masks = (
                        None if self.masks is None else linked_masks(tmp / "masks", self.masks, self.names, self.used)
                    )
                    with self._timed("SIFT"):
                        _extract(database, folder, self.names, self.used, self.camera, self.radial, self.config, masks)
                with self._timed("matching"):
                    _match(database, self.names, self.pairs)
            self.database = database
        return self.database, folder, self.names

    def _match_every_pair(self, database: Path, names: list[str]) -> None:
        """Match the pairs of the used images that `pairs` left out, up to `EVERY_PAIR_UP_TO` pairs in all: COLMAP's
        own mapper chooses its initial pair and grows over every pair it has."""
        used = np.flatnonzero(self.used)
        if self.pairs is None or len(used) * (len(used) - 1) // 2 > EVERY_PAIR_UP_TO:
            return
        given = {(int(a), int(b)) for a, b in self.pairs}
        missing = [(int(a), int(b)) for i, a in enumerate(used) for b in used[i + 1 :] if (a, b) not in given]
        if missing:
            with self._timed("matching"):
                _match(database, names, missing)
            self.pairs = sorted(given | set(missing))

    def grow(self, c2w: np.ndarray, refine_focal: bool = True, keep_posed: bool = False) -> ExtendResult:
        """COLMAP's loop from the posed images at `c2w` (N, 4, 4): `extend_reconstruction`'s result."""
        c2w, posed, config, n = np.asarray(c2w, dtype=np.float64), self.posed, self.config, len(self.posed)
        unchanged = lambda why: ExtendResult(
            c2w.copy(),
            posed.copy(),
            np.zeros(n, bool),
            np.zeros(n, bool),
            1.0,
            self.radial,
            np.zeros((0, 3)),
            np.zeros((0, 3), np.uint8),
            why,
        )
        if posed.sum() < 2:
            return unchanged(f"extension skipped: {int(posed.sum())} posed images, it needs 2")
        if posed.all():
            return unchanged("extension: every image is posed")
        database, folder, names = self._matched()
        with quiet_colmap():
            matched = posed & self.used  # the posed images COLMAP sees
            anchors = matched if keep_posed else _agreeing_groups(database, names, c2w, matched, config)
            grown = _continue(database, names, c2w, anchors, config, refine_focal, keep_posed)
            recheck = 0
            if grown is not None and not keep_posed:
                # The images the loop posed can link groups that no checked pair linked before (a group
                # posed from the wrong side of an object has only images without a pose between it and
                # the rest): checked again on the grown model, the anchors it contradicts are posed anew.
                new, registered = _model_poses(grown, names)
                dropped = anchors & registered & ~_agreeing_groups(database, names, new, registered, config)
                if dropped.any():
                    recheck, anchors = int(dropped.sum()), anchors & ~dropped
                    grown = _continue(database, names, c2w, anchors, config, refine_focal, keep_posed)
            scratch, unusable = None, "" if grown is None else _why_unusable(grown)
            grew = grown is not None and not unusable and (_model_poses(grown, names)[1] & ~posed).any()
            if not keep_posed and not grew and posed.sum() < FROM_SCRATCH_BELOW * n:
                # Nothing joined the few posed images (views far apart): COLMAP's own mapper, from the
                # initial pair it chooses, may still pose the collection (a usable model, or None).
                self._match_every_pair(database, names)
                scratch = _map_from_scratch(database, folder, names, config, refine_focal, matched, int(posed.sum()))
                if scratch is not None:
                    grown, anchors, unusable = scratch, matched, ""
        if grown is None:
            return unchanged("extension skipped: the posed images triangulate no point from COLMAP's matches")
        if unusable:
            return unchanged(f"extension: COLMAP's model is not used, its adjustment {unusable}; ACE0's poses stay")
        with quiet_colmap():
            grown.extract_colors_for_all_images(str(folder))  # read every image: only for a model that is used
        new, registered = _model_poses(grown, names)
        kept = np.flatnonzero(anchors & registered)
        sim = fit_similarity(new[kept], c2w[kept]) if len(kept) >= 2 else None
        own_frame = scratch is not None and not _frame_holds(sim, new[kept], c2w[kept], config)
        if own_frame:
            # The posed images contradict COLMAP's model, or it holds too few of them: its own frame.
            sim = Similarity(1.0, np.eye(3), np.zeros(3))
        elif len(kept) < 2:
            return unchanged(f"extension: COLMAP's model kept {len(kept)} of the posed images, too few to map it back")
        elif sim is None:
            return unchanged("extension: the grown model's cameras collapsed")
        poses = c2w.copy()
        poses[registered] = sim.apply_to_poses(new[registered])
        joined = registered & ~posed
        # From scratch, every posed image COLMAP's model holds is posed anew, the others are not confirmed.
        unconfirmed = matched if scratch is not None else matched & ~anchors
        reposed = registered & unconfirmed  # a posed image COLMAP did not match is not in its model
        grown_camera = next(iter(grown.cameras.values()))
        factor = float(grown_camera.params[0] / self.camera.fx)
        radial = float(grown_camera.params[grown_camera.extra_params_idxs()[0]])  # k (SIMPLE_RADIAL) or k1 (OPENCV)
        loop = "incremental loop" if scratch is None else "incremental mapper from its own initial pair"
        if scratch is None:
            held = f"{len(kept)} of the {int(matched.sum())} posed images it matched kept"
        elif own_frame:
            held = (
                f"{len(kept)} of the {int(matched.sum())} posed images in its model, which contradicts their poses: "
                "its own frame, the posed images outside it without a pose"
            )
        else:
            held = f"{len(kept)} of the {int(matched.sum())} posed images posed anew, mapping it into their frame"
        message = (
            f"extension (COLMAP's features, matching and {loop}): {int(joined.sum())} of "
            f"{int((~posed).sum())} images without a pose joined; {held}, "
            f"{grown.num_points3D()} points, focal x{factor:.4f}, radial distortion k {radial:+.4f}"
            + (
                f"; {int(unconfirmed.sum())} of them not confirmed by the two-view geometry of their pairs "
                "(a pair disagreed, or none could be checked), "
                f"{int(reposed.sum())} of those posed anew"
                if unconfirmed.any() and scratch is None
                else ""
            )
            + (
                f"; {recheck} of them contradicted only by the images that joined (checked again on the grown model)"
                if recheck
                else ""
            )
        )
        points = grown.points3D.values()
        xyz = sim.apply_to_points(np.array([p.xyz for p in points]).reshape(-1, 3))
        rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
        return ExtendResult(
            poses,
            registered,
            joined,
            reposed,
            factor,
            radial,
            xyz,
            rgb,
            message,
            unconfirmed,
            scratch is not None,
            own_frame,
        )


def _frame_holds(sim: Similarity | None, colmaps: np.ndarray, given: np.ndarray, config: ExtendConfig) -> bool:
    """Whether the similarity `sim` maps COLMAP's poses (K, 4, 4) of posed images onto their `given` poses: every
    camera within `check_max_deg` of its given rotation (K >= 2)."""
    if sim is None or len(given) < 2:
        return False
    mapped = sim.apply_to_poses(colmaps)
    return bool((rotation_angle_deg(mapped[:, :3, :3], given[:, :3, :3]) <= config.check_max_deg).all())


def _model_poses(rec, names) -> tuple[np.ndarray, np.ndarray]:
    """The camera-to-world poses (N, 4, 4) of COLMAP's model `rec`, in its frame, and which images
    it posed (N,) bool; `names`: the images' names in it, by index."""
    index = {name: i for i, name in enumerate(names)}
    c2w, registered = np.tile(np.eye(4), (len(names), 1, 1)), np.zeros(len(names), bool)
    for image in rec.images.values():
        if image.has_pose:
            i = index[image.name]
            c2w[i] = invert_pose(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
            registered[i] = True
    return c2w, registered


def _linked_images(folder: Path, paths, used: np.ndarray) -> tuple[Path, list[str]]:
    """One folder of links to the `used` images (they may live in several folders), named by index:
    (folder, the name of every image)."""
    folder.mkdir()
    names = []
    for i, path in enumerate(paths):
        path = Path(path).resolve()
        names.append(f"{i:06d}{path.suffix.lower()}")
        if used[i]:
            os.symlink(path, folder / names[-1])
    return folder, names


def linked_masks(folder: Path, masks, names: list[str], used: np.ndarray | None = None) -> Path:
    """A new folder of links to the (`used`) images' masks under COLMAP's names (`<image name>.png`), for its
    image reader's `mask_path`."""
    folder.mkdir()
    for i in np.flatnonzero(np.ones(len(names), bool) if used is None else used):
        os.symlink(Path(masks[i]).resolve(), folder / f"{names[i]}.png")
    return folder


def _camera_model(camera: Intrinsics, radial: float) -> tuple[str, list[float]]:
    """COLMAP's camera for ACE0's pinhole `camera` with the radial term: SIMPLE_RADIAL (f, cx, cy, k) or
    OPENCV (fx, fy, cx, cy, k1, k2, p1, p2), one radial term either way."""
    if abs(camera.fx - camera.fy) <= 1e-9 * camera.fx:
        return "SIMPLE_RADIAL", [camera.fx, camera.cx, camera.cy, radial]
    return "OPENCV", [camera.fx, camera.fy, camera.cx, camera.cy, radial, 0, 0, 0]


def _extract(
    database: Path,
    folder: Path,
    names,
    used: np.ndarray,
    camera: Intrinsics,
    radial: float,
    config: ExtendConfig,
    mask_folder: Path | None = None,
) -> None:
    """COLMAP's SIFT of the `used` images into `database` with ACE0's camera (no features where
    `mask_folder`'s masks are black)."""
    reader = pycolmap.ImageReaderOptions()
    if mask_folder is not None:
        reader.mask_path = str(mask_folder)
    reader.camera_model, params = _camera_model(camera, radial)
    reader.camera_params = ",".join(f"{v:.10g}" for v in params)
    extraction = threaded(pycolmap.FeatureExtractionOptions())
    extraction.max_image_size = config.max_image_size
    extraction.sift.max_num_features = config.max_num_features
    pycolmap.extract_features(
        database,
        folder,
        image_names=[names[i] for i in np.flatnonzero(used)],
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
    )


def _set_camera(database: Path, camera: Intrinsics, radial: float) -> None:
    """The database's one camera set to `camera` and `radial`, its two-view geometries (which rest on the
    camera) removed: matching verifies its pairs anew from their raw matches, which it keeps."""
    db = pycolmap.Database.open(database)
    try:
        stored = db.read_all_cameras()[0]
        model, params = _camera_model(camera, radial)
        assert stored.model_name == model, (stored.model_name, model)
        stored.params = np.array(params, dtype=np.float64)
        db.update_camera(stored)
        db.clear_two_view_geometries()
    finally:
        db.close()


def _match(database: Path, names, pairs) -> None:
    """COLMAP's matching and verification of every pair of `database`'s images or of `pairs` (indices
    into `names`); pairs with raw matches already are only verified."""
    verification = pycolmap.TwoViewGeometryOptions()
    verification.compute_relative_pose = True  # the rotations `_agreeing_groups` checks ACE0's poses against
    verification.ransac.random_seed = SEED
    matching = threaded(pycolmap.FeatureMatchingOptions())
    if pairs is None:
        pycolmap.match_exhaustive(database, matching_options=matching, verification_options=verification)
        return
    listing = database.parent / "pairs.txt"
    listing.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = listing
    pycolmap.match_image_pairs(
        database, matching_options=matching, pairing_options=pairing, verification_options=verification
    )


def _agreeing_groups(database: Path, names, c2w: np.ndarray, posed: np.ndarray, config: ExtendConfig) -> np.ndarray:
    """(N,) bool: the posed images whose relative poses agree with COLMAP's two-view geometry of their
    matches (rotation and direction of motion): the anchors of COLMAP's loop.

    Posed images linked by agreeing pairs form groups; the groups are taken largest first, each unless
    a checked pair contradicts it with a group taken before (the matches are only around the images
    without a pose, so groups in different parts of the scene may share no checked pair: ACE0's poses
    place them, and they all anchor; `extend_reconstruction` checks them again on the grown model). A posed image outside every group taken (it disagrees, or no pair
    of it can be checked) is posed again by the loop where its matches allow, else keeps its pose.
    No pair to check: all anchor."""
    index = {name: i for i, name in enumerate(names)}
    db = pycolmap.Database.open(database)
    try:
        ids = {image.image_id: index[image.name] for image in db.read_all_images()}
        pair_ids, geometries = db.read_two_view_geometries()
    finally:
        db.close()
    w2c = invert_pose(c2w)
    agree, disagree, matches = [], [], []
    for pair_id, geometry in zip(pair_ids, geometries):
        first, second = (ids[int(i)] for i in pycolmap.pair_id_to_image_pair(pair_id))
        if not (posed[first] and posed[second]) or len(geometry.inlier_matches) < config.check_min_inliers:
            continue
        if int(geometry.config) not in _WITH_ROTATION or geometry.cam2_from_cam1 is None:
            continue
        ours = w2c[second, :3, :3] @ w2c[first, :3, :3].T
        theirs = geometry.cam2_from_cam1.rotation.matrix()
        angle = np.degrees(np.arccos(np.clip((np.trace(ours.T @ theirs) - 1) / 2, -1.0, 1.0)))
        rel = (
            w2c[second, :3, 3] - ours @ w2c[first, :3, 3]
        )  # our second camera's centre direction, in the first's frame
        direction = np.asarray(geometry.cam2_from_cam1.translation)
        cosine = rel @ direction / (np.linalg.norm(rel) * np.linalg.norm(direction) + 1e-12)
        moved = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
        moved_too_far = int(geometry.config) in _WITH_TRANSLATION and moved > config.check_max_translation_deg
        if angle <= config.check_max_deg and not moved_too_far:
            agree.append((first, second))
        else:
            disagree.append((first, second))
            matches.append(len(geometry.inlier_matches))
    if not agree:
        return posed.copy()  # nothing to check against: the poses stand as given
    return posed & groups_taken(
        len(c2w), agree, disagree, weights=matches, min_weight=config.check_min_refuting_matches
    )


_WITH_ROTATION = {
    int(getattr(pycolmap.TwoViewGeometryConfiguration, kind))
    for kind in ("CALIBRATED", "UNCALIBRATED", "PLANAR_OR_PANORAMIC", "PLANAR", "PANORAMIC")
}
"""Two-view geometries whose relative pose COLMAP estimates (the database stores their kind as an int)."""
_WITH_TRANSLATION = {
    int(pycolmap.TwoViewGeometryConfiguration.CALIBRATED),
    int(pycolmap.TwoViewGeometryConfiguration.UNCALIBRATED),
}
"""... and those whose translation direction is fixed by a baseline."""


def _continue(
    database: Path,
    names,
    c2w: np.ndarray,
    posed: np.ndarray,
    config: ExtendConfig,
    refine_focal: bool,
    keep_posed: bool,
):
    """COLMAP's incremental loop (as its mapper's `ReconstructSubModel`), started from the posed images:
    triangulate them, then register the next best image, triangulate its points and refine locally, until
    none joins; a global refinement at the end. -> the reconstruction, or None without points."""
    db = pycolmap.Database.open(database)
    try:
        cache_options = pycolmap.DatabaseCacheOptions()
        cache_options.min_num_matches = config.min_num_matches
        cache = pycolmap.DatabaseCache.create(db, cache_options)
        stored = {image.name: image for image in db.read_all_images()}
        camera = db.read_all_cameras()[0]
    finally:
        db.close()
    # The radial term is refined with the focal where it is the camera's only extra parameter.
    options = _options(config, refine_focal, refine_focal and camera.model_name == "SIMPLE_RADIAL", keep_posed)
    mapper_options, triangulation = options.get_mapper(), options.get_triangulation()
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(camera)
    for i in np.flatnonzero(posed):
        image = pycolmap.Image(name=names[i], camera_id=camera.camera_id, image_id=stored[names[i]].image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(invert_pose(c2w[i])[:3, :4]))
    mapper = pycolmap.IncrementalMapper(cache)
    mapper.begin_reconstruction(rec)
    for image_id in list(rec.reg_image_ids()):
        mapper.triangulate_image(triangulation, image_id)
    if rec.num_points3D() == 0:
        mapper.end_reconstruction(True)
        return None
    local_ba, global_ba = options.get_local_bundle_adjustment(), options.get_global_bundle_adjustment()
    with CONSOLE.status("extension: COLMAP's incremental loop") as status:
        while True:
            joined = next(
                (
                    i
                    for i in mapper.find_next_images(mapper_options, False)
                    if mapper.register_next_image(mapper_options, i)
                ),
                None,
            )
            if joined is None:
                break
            mapper.triangulate_image(triangulation, joined)
            mapper.iterative_local_refinement(
                options.ba_local_max_refinements,
                options.ba_local_max_refinement_change,
                mapper_options,
                local_ba,
                triangulation,
                joined,
            )
            status.update(f"extension: COLMAP's incremental loop, {rec.num_reg_images()} images posed")
        mapper.iterative_global_refinement(
            options.ba_global_max_refinements,
            options.ba_global_max_refinement_change,
            mapper_options,
            global_ba,
            triangulation,
            normalize_reconstruction=False,
        )
    mapper.end_reconstruction(False)
    return rec


def _map_from_scratch(
    database: Path, folder: Path, names, config: ExtendConfig, refine_focal: bool, matched: np.ndarray, posed: int
) -> pycolmap.Reconstruction | None:
    """COLMAP's own incremental mapper on the database's matches, from the initial pair it chooses: its model
    that poses the most images, where that poses more than the `posed` count and is usable (`_why_unusable`),
    else None. Among models of one size, the one holding the most `matched` posed images (which can map it into
    ACE0's frame)."""
    index = {name: i for i, name in enumerate(names)}
    db = pycolmap.Database.open(database)
    try:
        radial = db.read_all_cameras()[0].model_name == "SIMPLE_RADIAL"
    finally:
        db.close()
    options = _options(config, refine_focal, refine_focal and radial, False)
    output = database.parent / "scratch"
    output.mkdir(exist_ok=True)
    with CONSOLE.status("extension: COLMAP's incremental mapper from its own initial pair"):
        models = pycolmap.incremental_mapping(database, folder, output, options)

    def size(model) -> tuple[int, int]:
        held = sum(bool(matched[index[image.name]]) for image in model.images.values() if image.has_pose)
        return model.num_reg_images(), held

    usable = [model for model in models.values() if model.num_reg_images() > posed and not _why_unusable(model)]
    return max(usable, key=size, default=None)


def _why_unusable(grown: pycolmap.Reconstruction) -> str:
    """Why COLMAP's grown model cannot be used, or "": its adjustment kept no point, or its camera is one COLMAP's
    own mapper calls bogus (focal beyond 0.1-10x the longer side, a distortion term above 1). Both can happen
    where the loop's few posed images are all the model holds: a global refinement of two views with the focal
    and the radial term free can run off and then drop every point."""
    if grown.num_points3D() == 0:
        return "kept no 3D point"
    camera = next(iter(grown.cameras.values()))
    defaults = pycolmap.IncrementalPipelineOptions()
    if camera.has_bogus_params(
        defaults.min_focal_length_ratio, defaults.max_focal_length_ratio, defaults.max_extra_param
    ):
        return f"gave a bogus camera (params {', '.join(f'{v:.4g}' for v in camera.params)})"
    return ""


def _options(
    config: ExtendConfig, refine_focal: bool, refine_radial: bool, keep_posed: bool
) -> pycolmap.IncrementalPipelineOptions:
    options = threaded(pycolmap.IncrementalPipelineOptions())
    options.random_seed = SEED
    options.fix_existing_frames = keep_posed
    options.min_num_matches = config.min_num_matches
    options.ba_refine_focal_length = refine_focal
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = refine_radial
    options.mapper.abs_pose_min_num_inliers = config.min_resection_inliers
    options.mapper.abs_pose_max_error = config.resection_px
    return options


@contextmanager
def quiet_colmap() -> Iterator[None]:
    """Only COLMAP's errors reach the terminal, which the progress display shares."""
    before = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(pycolmap.logging.ERROR)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = before
