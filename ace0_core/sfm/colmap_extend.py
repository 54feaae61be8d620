"""Extension of ACE0's reconstruction by COLMAP's incremental registration (an addition, not in the paper).

ACE0's loop registers an image only where its scene coordinate head already predicts it well; on
a collection of wide baselines (photos walked around a room) the head does not extrapolate to the
far side and the loop stalls with part of the images posed. Classic incremental structure from
motion grows across such gaps: an image that shares keypoints with the posed ones is posed by
PnP, the points it newly sees are triangulated, and the next image can join through those.

This module hands that job to COLMAP through pycolmap, in a temporary folder:

1. COLMAP's SIFT features of the images, and its matching with geometric verification, over
   every pair of a small collection or over the pairs given (retrieval neighbours of the images
   without a pose), into a COLMAP database with ACE0's camera,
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
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap

from ace0_core.common.console import CONSOLE
from ace0_core.common.geometry import Intrinsics, fit_similarity, invert_pose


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
    exhaustive_up_to: int = 60
    """Collections of at most this many images match every pair; larger ones the pairs given."""


@dataclass
class ExtendResult:
    poses: np.ndarray
    """(N, 4, 4) camera-to-world in ACE0's frame; images that did not join keep their given pose."""
    registered: np.ndarray
    """(N,) bool, images posed after the growth (the given ones it kept, and those that joined)."""
    joined: np.ndarray
    """(N,) bool, images that were not posed before and joined."""
    focal_scale: float
    """Factor on the given focal length, as COLMAP's adjustment refined it."""
    points: np.ndarray
    """(P, 3) COLMAP's triangulated points, in ACE0's frame."""
    colors: np.ndarray
    """(P, 3) uint8, their colours."""
    message: str


def extend_reconstruction(
    paths,
    c2w: np.ndarray,
    posed: np.ndarray,
    camera: Intrinsics,
    pairs=None,
    refine_focal: bool = True,
    keep_posed: bool = False,
    config: ExtendConfig = ExtendConfig(),
) -> ExtendResult:
    """Register the images that are not `posed` by continuing the reconstruction with COLMAP.

    paths: (N,) image files; c2w: (N, 4, 4) camera-to-world; posed: (N,) bool; camera: the shared
    pinhole camera at the images' original resolution; pairs: image index pairs to match when the
    collection is larger than `config.exhaustive_up_to` (None: every pair); keep_posed: the posed
    images stay where they are (anchors of `--init-from`), else COLMAP's adjustment refines them too.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    posed = np.asarray(posed, bool)
    n = len(c2w)
    unchanged = lambda why: ExtendResult(
        c2w.copy(), posed.copy(), np.zeros(n, bool), 1.0, np.zeros((0, 3)), np.zeros((0, 3), np.uint8), why
    )
    if posed.sum() < 2:
        return unchanged(f"extension skipped: {int(posed.sum())} posed images, it needs 2")
    if posed.all():
        return unchanged("extension: every image is posed")
    if n > config.exhaustive_up_to and pairs is None:
        raise ValueError("a collection this large needs the pairs to match")
    with tempfile.TemporaryDirectory(prefix="ace0-extend-") as tmp, quiet_colmap():
        tmp = Path(tmp)
        folder, names = _linked_images(tmp / "images", paths)
        database = tmp / "database.db"
        _features_and_matches(database, folder, names, camera, None if n <= config.exhaustive_up_to else pairs, config)
        grown = _continue(database, names, c2w, posed, config, refine_focal, keep_posed)
        if grown is not None:
            grown.extract_colors_for_all_images(str(folder))
    if grown is None:
        return unchanged("extension skipped: the posed images triangulate no point from COLMAP's matches")
    index = {name: i for i, name in enumerate(names)}
    out_w2c = {}
    for image in grown.images.values():
        if image.has_pose:
            out_w2c[index[image.name]] = np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])
    kept = np.array([i for i in np.flatnonzero(posed) if i in out_w2c])
    if len(kept) < 2:
        return unchanged(f"extension: COLMAP's model kept {len(kept)} of the posed images, too few to map it back")
    new = np.tile(np.eye(4), (n, 1, 1))
    registered = np.zeros(n, bool)
    for i, w2c in out_w2c.items():
        new[i], registered[i] = invert_pose(w2c), True
    sim = fit_similarity(new[kept], c2w[kept])
    if sim is None:
        return unchanged("extension: the grown model's cameras collapsed")
    poses = c2w.copy()
    poses[registered] = sim.apply_to_poses(new[registered])
    joined = registered & ~posed
    factor = float(next(iter(grown.cameras.values())).params[0] / camera.fx)
    message = (
        f"extension (COLMAP's features, matching and incremental loop): {int(joined.sum())} of "
        f"{int((~posed).sum())} images without a pose joined; {len(kept)} of {int(posed.sum())} posed images "
        f"kept, {grown.num_points3D()} points, focal x{factor:.4f}"
    )
    points = grown.points3D.values()
    xyz = sim.apply_to_points(np.array([p.xyz for p in points]).reshape(-1, 3))
    rgb = np.array([p.color for p in points], dtype=np.uint8).reshape(-1, 3)
    return ExtendResult(poses, registered, joined, factor, xyz, rgb, message)


def _linked_images(folder: Path, paths) -> tuple[Path, list[str]]:
    """One folder of links to the images (they may live in several), named by index: (folder, names)."""
    folder.mkdir()
    names = []
    for i, path in enumerate(paths):
        path = Path(path).resolve()
        name = f"{i:06d}{path.suffix.lower()}"
        os.symlink(path, folder / name)
        names.append(name)
    return folder, names


def _features_and_matches(database: Path, folder: Path, names, camera: Intrinsics, pairs, config: ExtendConfig) -> None:
    """COLMAP's SIFT into `database` with ACE0's camera, then its matching and verification of every pair or of `pairs`."""
    reader = pycolmap.ImageReaderOptions()
    simple = abs(camera.fx - camera.fy) <= 1e-9 * camera.fx
    reader.camera_model = "SIMPLE_PINHOLE" if simple else "PINHOLE"
    params = [camera.fx, camera.cx, camera.cy] if simple else [camera.fx, camera.fy, camera.cx, camera.cy]
    reader.camera_params = ",".join(f"{v:.10g}" for v in params)
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = config.max_image_size
    extraction.sift.max_num_features = config.max_num_features
    pycolmap.extract_features(
        database,
        folder,
        image_names=names,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=extraction,
    )
    if pairs is None:
        pycolmap.match_exhaustive(database)
        return
    listing = database.parent / "pairs.txt"
    listing.write_text("".join(f"{names[a]} {names[b]}\n" for a, b in pairs))
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = listing
    pycolmap.match_image_pairs(database, pairing_options=pairing)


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
    options = _options(config, refine_focal, keep_posed)
    mapper_options, triangulation = options.get_mapper(), options.get_triangulation()
    db = pycolmap.Database.open(database)
    try:
        cache_options = pycolmap.DatabaseCacheOptions()
        cache_options.min_num_matches = config.min_num_matches
        cache = pycolmap.DatabaseCache.create(db, cache_options)
        stored = {image.name: image for image in db.read_all_images()}
        camera = db.read_all_cameras()[0]
    finally:
        db.close()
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


def _options(config: ExtendConfig, refine_focal: bool, keep_posed: bool) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.fix_existing_frames = keep_posed
    options.min_num_matches = config.min_num_matches
    options.ba_refine_focal_length = refine_focal
    options.ba_refine_principal_point = False
    options.ba_refine_extra_params = False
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
