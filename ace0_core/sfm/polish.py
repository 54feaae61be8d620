"""Bundle-adjustment polish of ACE0's final poses on keypoint tracks (an addition, not in the paper).

ACE0's poses come from PnP on one network's predictions, so what the map learned early stays in
it: a smooth distortion of the camera path of a few percent. Classic feature tracks do not
share that error. This step:

1. pairs each posed image with its nearest posed images (viewing direction and position),
2. matches SIFT keypoints (`matching.SiftMatcher`: OpenCV, RootSIFT, mutual nearest neighbours
   and the ratio test) and keeps the matches of a calibrated relative pose (poselib RANSAC),
   independently of ACE0's poses. SIFT, not the XFeat keypoints the rest of the engine uses:
   XFeat's sit on whole pixels, which biases the refined focal; SIFT's are sub-pixel,
3. joins the matches into tracks (connected components; where a track sees one image twice, its
   observations in that image are dropped) and triangulates each track with ACE0's poses,
4. refines all poses, the points, the shared focal length and one radial distortion term
   (COLMAP's SIMPLE_RADIAL camera) by robust least squares (COLMAP's Ceres adjuster; or our own
   Levenberg-Marquardt on the reduced camera system, the points eliminated by their Schur
   complement, which keeps the radial term as given), twice, dropping the observations that do not fit after the first pass; where
   that moves the focal far, also at the given focal, which stays unless refining it lowered
   the error enough for the move (`PolishConfig.focal_min_stiffness`),
5. maps the result back into ACE0's world frame by the similarity of the camera centres, so
   the scene model (relocalizer, point cloud) stays consistent with the poses.

Images with too few track observations keep their ACE0 pose (moved by the same similarity).
A posed image that sees many tracks but is left with too few observations after the filters
(its pose contradicts the tracks) is posed anew like an image without a pose (below); if it
cannot join, it keeps its pose.
Images ACE0 left without a pose (`unposed`) can join: matched with their most similar images,
posed by PnP on the points the posed images triangulate, in passes while images join; each pass's
joiners are adjusted alone on the tracks they see (the rest held), and everything once at the end.
If the tracks are too few to trust, ACE0's poses are kept and the reason is reported.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import poselib

from ace0_core.common.console import CONSOLE
from ace0_core.common.features import EncodedImages
from ace0_core.common.geometry import camera_centers, fit_similarity, invert_pose, make_pose
from ace0_core.sfm.bundle_adjustment import own_bundle_adjust
from ace0_core.sfm.colmap_ba import colmap_bundle_adjust
from ace0_core.sfm.matching import KeypointMatcher, keypoint_tracks, ransac_options
from ace0_core.sfm.triangulation import (
    pixel_rays,
    project_points,
    radial_distort,
    radial_undistort,
    ray_spread,
    triangulate_rays,
)


@dataclass(frozen=True)
class PolishConfig:
    """Track building and bundle adjustment of the final poses."""

    neighbours: int = 8
    """Each image is matched with this many posed images, the nearest in viewing direction and position."""
    max_view_angle_deg: float = 60.0
    """Images whose optical axes differ by more are not matched."""
    verify_px: float = 2.0
    """Epipolar threshold of the pairwise relative pose that verifies the matches (network pixels)."""
    min_pair_inliers: int = 30
    """A pair with fewer verified matches adds none."""
    triangulation_px: float = 10.0
    """Before the adjustment, observations farther than this from their triangulated point are dropped."""
    reprojection_px: float = 3.0
    """After the first adjustment pass, observations with a larger error are dropped."""
    min_triangulation_deg: float = 1.0
    """A track's rays must span at least this angle."""
    robust_px: float = 1.0
    """Scale of the robust (soft L1) loss of the bundle adjustment."""
    max_evaluations: int = 100
    """Cap on residual evaluations per least-squares pass."""
    min_observations: int = 30
    """An image with fewer track observations keeps its ACE0 pose."""
    min_images: int = 3
    """Fewer images with enough observations: nothing is polished."""
    min_resection_inliers: int = 50
    """An image without a pose joins (PnP on the tracks' points) with at least this many inliers."""
    resection_px: float = 4.0
    """RANSAC threshold of that PnP (network pixels)."""
    max_resection_passes: int = 6
    """Passes of resection and adjustment: an image can join once its neighbours have."""
    local_resection_adjustment: bool = True
    """After a resection pass, adjust the joiners alone on the tracks they see, the rest held, and adjust
    everything once after the last pass (False: everything after every pass)."""
    focal_check_change: float = 0.1
    """Where the adjustment moves the focal by more than this share, it is also run at the given focal ..."""
    focal_min_stiffness: float = 0.25
    """... and the given focal stays unless refining it lowered the median reprojection error by at least
    this much relative to the focal's change (both as logarithms): a focal that moves far for little
    gain is not fixed by the tracks (a near-planar scene, little rotation between the views)."""
    refine_radial: bool = True
    """Refine one radial distortion term with the focal (COLMAP's SIMPLE_RADIAL camera), where the focal
    is refined and COLMAP's adjuster solves; the poses are adjusted with it."""
    solver: str = "colmap"
    """The least-squares solver: "own" (Levenberg-Marquardt on the dense reduced camera system, numpy) or
    "colmap" (COLMAP's Ceres bundle adjuster through pycolmap, sparse)."""


@dataclass
class PolishResult:
    poses: np.ndarray
    """(N, 4, 4) camera-to-world, every image (untouched where not polished)."""
    focal_scale: float
    """Factor on the focal length given to `polish_poses`."""
    polished: np.ndarray
    """(N,) bool, images whose pose the bundle adjustment refined."""
    resected: np.ndarray
    """(N,) bool, images without a pose that joined by PnP on the tracks and were adjusted with the rest."""
    reposed: np.ndarray
    """(N,) bool, posed images whose pose the tracks contradicted, posed anew by PnP on the tracks and
    adjusted with the rest (also in `polished`)."""
    confirmed: np.ndarray
    """(N,) bool, polished images that kept at least `PolishConfig.min_resection_inliers` observations
    through the filter after the adjustment: the tracks hold their pose as firmly as a joiner's."""
    points: int
    observations: int
    error_before_px: float
    """Median reprojection error of the kept observations at ACE0's poses."""
    error_after_px: float
    message: str
    radial: float = 0.0
    """Radial distortion term k of the shared camera (`triangulation.radial_distort`), as refined."""
    tracks_focal_scale: float = 1.0
    """The factor on the given focal that refining it on the tracks found at a lower error than the
    given focal's, also where the focal was kept (`PolishConfig.focal_min_stiffness`); 1 where it was
    not refined or did not lower the error."""


def _pairs(c2w: np.ndarray, indices: np.ndarray, config: PolishConfig) -> list[tuple[int, int]]:
    """Unordered pairs of `indices`: each image with its nearest others by position and view direction."""
    centres, axes = camera_centers(c2w[indices]), c2w[indices, :3, 2]
    dist = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    angle = np.degrees(np.arccos(np.clip(axes @ axes.T, -1.0, 1.0)))
    scale = np.median(np.sort(dist, axis=1)[:, 1]) + 1e-12  # typical distance to the nearest camera
    score = dist / scale + angle / 10.0
    score[angle > config.max_view_angle_deg] = np.inf
    np.fill_diagonal(score, np.inf)
    pairs = set()
    for a in range(len(indices)):
        for b in np.argsort(score[a], kind="stable")[: config.neighbours]:
            if np.isfinite(score[a, b]):
                pairs.add((int(indices[min(a, b)]), int(indices[max(a, b)])))
    return sorted(pairs)


def polish_poses(
    images: EncodedImages,
    matcher: KeypointMatcher,
    c2w: np.ndarray,
    indices,
    focal_scale: float,
    refine_focal: bool = True,
    fixed=None,
    config: PolishConfig = PolishConfig(),
    unposed=(),
    radial: float = 0.0,
) -> PolishResult:
    """Bundle-adjust the poses of `indices` (posed images) on keypoint tracks; see the module docstring.

    c2w: (N, 4, 4) poses of all images; focal_scale: factor on `images`' focal lengths; radial: the
    camera's radial term to start from (refined with the focal, `PolishConfig.refine_radial`).
    fixed: (N,) bool, images whose poses stay as given (anchors: they also fix the frame, so no
    similarity is applied afterwards).
    unposed: images without a pose that may join: each is matched with its most similar images,
    and once enough of its keypoints lie on tracks the posed images triangulate, PnP (poselib
    LO-RANSAC) poses it and an adjustment of the joiners alone refines it (the rest held); passes
    repeat while images join (`config.max_resection_passes`), then everything is adjusted once more.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    n = len(c2w)
    indices = np.asarray(indices, dtype=np.int64)
    unposed = np.setdiff1d(np.asarray(unposed, dtype=np.int64), indices)
    intrinsics = np.stack([images.intrinsics(i).vector for i in range(n)])
    if len(indices) < config.min_images:
        return _unchanged(
            c2w, focal_scale, f"polish skipped: {len(indices)} posed images, it needs {config.min_images}", radial
        )
    pairs = _pairs(c2w, indices, config)
    if len(unposed):
        pairs = sorted(set(pairs) | set(_unposed_pairs(images, unposed, indices, config.neighbours)))
    got = keypoint_tracks(
        images, matcher, pairs, config.min_pair_inliers, config.verify_px, focal_scale, label="polish: matching"
    )
    if got is None:
        return _unchanged(
            c2w, focal_scale, "polish skipped: no image pair has enough verified keypoint matches", radial
        )
    track, image, uv = got
    posed = np.zeros(n, bool)
    posed[indices] = True
    resected = np.zeros(n, bool)
    held = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    stray, stray_poses = np.zeros(0, np.int64), np.zeros((0, 4, 4))
    focal_note, tracks_scale = "", 1.0
    candidates = unposed
    result, poses, scale = None, c2w, focal_scale
    joiners = np.zeros(n, bool)  # set by each resection; read from the second pass on

    def adjust(poses, seen, scale, refine, quiet, hold=fixed):
        """One adjustment of the posed images' observations (`seen`) from `poses` at focal `scale` and
        the current radial term, the poses of `hold` staying as given."""
        return bundle_adjust(
            poses,
            intrinsics,
            track[seen],
            image[seen],
            uv[seen],
            focal_scale=scale,
            refine_focal=refine,
            fixed=hold,
            config=config,
            quiet=quiet,
            radial=radial,
            refine_radial=refine and config.refine_radial,
        )

    for pass_ in range(config.max_resection_passes + 1):
        if pass_ > 0 and config.local_resection_adjustment:
            # The joiners alone, on the tracks they see, the adjusted images held (COLMAP's local
            # refinement also frees the joiners' neighbours): a pass costs what the joiners see, not
            # the whole model; one adjustment of everything follows the last pass.
            seen = posed[image] & np.isin(track, track[joiners[image]])
            local = adjust(poses, seen, scale, refine=False, quiet=True, hold=posed & ~joiners)
            held_joiners, dropped = joiners & local.polished, joiners & ~local.polished
            poses[held_joiners] = local.poses[held_joiners]
            posed[dropped] = resected[dropped] = False
        else:
            attempt = adjust(poses, posed[image], scale, refine_focal, quiet=pass_ > 0)
            if not attempt.polished.any():
                if result is None:
                    return attempt
                break  # the last joiners spoilt the adjustment: the previous one stands (without them)
            if pass_ == 0 and refine_focal:
                given = lambda: adjust(poses, posed[image], scale, False, quiet=True)  # noqa: E731
                attempt, refine_focal, tracks_scale, focal_note = _focal_check(attempt, given, scale, config)
            result, scale, radial = attempt, attempt.focal_scale, attempt.radial
            poses = result.poses.copy()
        if pass_ == 0:
            # Posed images that see many tracks but that the adjustment did not hold: the filters
            # dropped their observations, which their pose contradicts. They are posed anew like
            # the images without a pose; one that does not join keeps the pose it had.
            seen_by = np.bincount(image, minlength=n)[indices]
            stray = indices[~result.polished[indices] & ~held[indices] & (seen_by >= config.min_resection_inliers)]
            stray_poses = poses[stray].copy()
            posed[stray] = False
            candidates = np.union1d(unposed, stray)
        if pass_ == config.max_resection_passes or not (left := candidates[~posed[candidates]]).size:
            break
        joined = _resect(poses, intrinsics, scale, radial, track, image, uv, posed, left, images, config)
        if not joined:
            break
        joiners = np.zeros(n, bool)  # this pass's, adjusted alone in the next
        for u, pose in joined.items():
            poses[u], posed[u], resected[u], joiners[u] = pose, True, True, True
    if config.local_resection_adjustment and pass_ > 0:  # joiners were adjusted alone since the first
        final = adjust(poses, posed[image], scale, refine_focal, quiet=True)
        if final.polished.any():
            result = final
        # else the joiners spoilt the adjustment of everything: the last one stands, without them
    # A joiner the last adjustment did not hold (too few observations left) is dropped again.
    result = dataclasses.replace(result, message=result.message + focal_note, tracks_focal_scale=tracks_scale)
    return _with_joiners(result, c2w, unposed, resected & result.polished, stray, stray_poses)


def _with_joiners(
    result: PolishResult, c2w: np.ndarray, unposed: np.ndarray, joined: np.ndarray, stray: np.ndarray, stray_poses
) -> PolishResult:
    """The last adjustment with what the resection passes did: `joined` (N,) are the images that
    joined by PnP and stayed in it, of the images without a pose (`unposed`) or of the posed ones
    the tracks contradicted (`stray`, posed before at `stray_poses`). An image without a pose that
    did not join keeps `c2w`'s; a contradicted one that did not, its pose from before."""
    reposed = np.zeros(len(c2w), bool)
    reposed[stray] = joined[stray]
    resected = joined & ~reposed
    out = result.poses.copy()
    out[unposed[~resected[unposed]]] = c2w[unposed[~resected[unposed]]]
    lost = ~reposed[stray]
    out[stray[lost]] = stray_poses[lost]
    message = result.message
    if len(unposed):
        message += f"; {int(resected.sum())} of {len(unposed)} images without a pose joined by PnP on the tracks"
    if len(stray):
        message += f"; {int(reposed.sum())} of {len(stray)} posed images the tracks contradicted posed anew on them"
    return dataclasses.replace(
        result, poses=out, polished=result.polished & ~resected, resected=resected, reposed=reposed, message=message
    )


def _focal_check(refined: PolishResult, at_given, scale: float, config: PolishConfig):
    """Whether the focal the adjustment `refined` moved from `scale` stands: where it moved by more
    than `focal_check_change`, the adjustment at the given focal (`at_given()`) is made too, and
    the given focal stays unless the move lowered the error enough (`focal_min_stiffness`).
    Returns (the adjustment that stands, whether the focal stays refined, the factor the tracks
    prefer (1 where they prefer none), a note for the message)."""
    tracks_scale = refined.focal_scale / scale
    moved = abs(np.log(tracks_scale))
    if not moved > np.log1p(config.focal_check_change):
        return refined, True, tracks_scale, ""
    given = at_given()
    if not given.polished.any():
        return refined, True, tracks_scale, ""
    gain = np.log(given.error_after_px / refined.error_after_px)
    if not gain > 0:
        tracks_scale = 1.0  # the tracks do not prefer the moved focal
    if gain >= config.focal_min_stiffness * moved:
        return refined, True, tracks_scale, ""
    note = (
        f"; the focal kept: refined, it moved x{refined.focal_scale / scale:.3f} for a median error of "
        f"{refined.error_after_px:.3f} px against {given.error_after_px:.3f} px at the given focal"
    )
    return given, False, tracks_scale, note


def _unposed_pairs(images: EncodedImages, unposed: np.ndarray, posed: np.ndarray, count: int) -> list[tuple[int, int]]:
    """Each image without a pose with its `count` most similar others (global descriptor), posed or not:
    an image far from every posed one can still join through a neighbour that joins first."""
    sims = images.similarity()
    candidates = np.union1d(unposed, posed)
    pairs = set()
    for u in unposed:
        others = candidates[candidates != u]
        for v in others[np.argsort(-sims[u, others], kind="stable")[:count]]:
            pairs.add((int(min(u, v)), int(max(u, v))))
    return sorted(pairs)


def _resect(
    c2w, intrinsics, focal_scale, radial, track, image, uv, posed, candidates, images, config: PolishConfig
) -> dict:
    """Poses (camera-to-world) of `candidates` from PnP on the tracks' points triangulated by the posed images."""
    uv = radial_undistort(uv, intrinsics[image, :2] * focal_scale, intrinsics[image, 2:], radial)  # pinhole pixels
    sel = posed[image]
    num = int(track.max()) + 1
    f, c = intrinsics[image[sel], :2] * focal_scale, intrinsics[image[sel], 2:]
    rays = pixel_rays(image[sel], uv[sel], c2w, (f, c))
    points = triangulate_rays(track[sel], rays, camera_centers(c2w)[image[sel]], num)
    proj, z = project_points(points[track[sel]], invert_pose(c2w)[image[sel]], f, c)
    fits = (np.linalg.norm(proj - uv[sel], axis=1) < config.reprojection_px) & (z > 0)
    # A point every posed view of which fits, seen by two or more, along rays that span an angle.
    spread = ray_spread(track[sel], rays, num)
    bad = np.zeros(num, bool)
    np.logical_or.at(bad, track[sel], ~fits)
    good = (np.bincount(track[sel], minlength=num) >= 2) & ~bad & (spread >= 0.5 * config.min_triangulation_deg)
    good &= np.isfinite(points).all(1)
    joined = {}
    for u in candidates:
        obs = (image == u) & good[track]
        if obs.sum() < config.min_resection_inliers:
            continue
        camera = images.intrinsics(int(u)).with_focal_scale(focal_scale).poselib_camera
        pose, info = poselib.estimate_absolute_pose(
            uv[obs], points[track[obs]], camera, ransac_options(max_reproj_error=config.resection_px), {}
        )
        if info["num_inliers"] >= config.min_resection_inliers:
            joined[int(u)] = invert_pose(make_pose(np.asarray(pose.R), np.asarray(pose.t)))
    return joined


def _unchanged(c2w: np.ndarray, focal_scale: float, why: str, radial: float = 0.0) -> PolishResult:
    n = len(c2w)
    none = np.zeros((4, n), bool)  # polished, resected, reposed, confirmed: four arrays
    return PolishResult(c2w.copy(), focal_scale, *none, 0, 0, float("nan"), float("nan"), why, radial)


def bundle_adjust(
    c2w: np.ndarray,
    intrinsics: np.ndarray,
    track: np.ndarray,
    image: np.ndarray,
    uv: np.ndarray,
    focal_scale: float = 1.0,
    refine_focal: bool = True,
    fixed=None,
    config: PolishConfig = PolishConfig(),
    quiet: bool = False,
    radial: float = 0.0,
    refine_radial: bool = False,
) -> PolishResult:
    """Triangulate tracks with the given poses, then refine poses, points, the shared focal and
    (with COLMAP's adjuster) the shared radial term.

    c2w: (N, 4, 4); intrinsics: (N, 4) fx, fy, cx, cy before `focal_scale`; observations: track
    id (M,), image index (M,) and pixel (M, 2) as seen; radial: the camera's radial term k
    (`triangulation.radial_distort`). fixed: (N,) bool, poses that stay as given.
    quiet: no console line (the result's message says what happened).
    """
    c2w = np.asarray(c2w, dtype=np.float64).copy()
    n = len(c2w)
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    unchanged = lambda why, given=radial: _unchanged(c2w, focal_scale, why, given)  # the camera as given
    k = np.asarray(intrinsics, dtype=np.float64)
    f0 = k[image, :2] * focal_scale
    # Triangulation, the filters and our own solver work on pinhole pixels (at the given radial term);
    # COLMAP's adjuster on the pixels as seen, its camera distorting them.
    obs = _Observations(track, image, radial_undistort(uv, f0, k[image, 2:], radial), uv, f0, k[image, 2:])
    obs, points = _fitting_tracks(obs, c2w, config)
    if obs is None:
        return unchanged("polish skipped: no keypoint track fits ACE0's poses")
    per_image = np.bincount(obs.image, minlength=n)
    free = np.flatnonzero((per_image >= config.min_observations) & ~fixed)
    anchored = (per_image[fixed] >= config.min_observations).sum() >= 2
    if len(free) == 0 or (not anchored and len(free) < config.min_images):
        return unchanged(
            f"polish skipped: only {len(free)} images have {config.min_observations} or more track observations"
        )
    w2c = invert_pose(c2w)
    before = float(np.median(np.linalg.norm(obs.residuals(w2c, points, 1.0, radial), axis=1)))
    solver = config.solver
    if solver == "colmap" and not (
        np.ptp(obs.focal, axis=0).max() <= 1e-9 * obs.focal.max() and np.ptp(obs.principal, axis=0).max() <= 1e-9
    ):
        solver = "own"  # COLMAP's adjuster here shares one camera; per-image cameras go to our own
    refine_radial = refine_radial and solver == "colmap"  # our own solver keeps the radial term as given
    if not quiet:
        CONSOLE.print(f"polish: adjusting {len(free)} poses and {len(points)} points on {len(obs.track)} observations")
    factor = 1.0  # on f0
    for pass_ in range(2):
        focal = obs.focal * factor
        if solver == "colmap":
            (fx, fy), (cx, cy) = focal[0], obs.principal[0]
            camera = (fx, fy, cx, cy, max(1, round(2 * cx)), max(1, round(2 * cy)))
            w2c, points, step, radial = colmap_bundle_adjust(
                w2c, points, obs.track, obs.image, obs.seen, camera, free, refine_focal,
                config.robust_px, config.max_evaluations, radial=radial, refine_radial=refine_radial,
            )  # fmt: skip
        else:
            w2c, points, step = own_bundle_adjust(
                w2c, points, obs.track, obs.image, obs.uv, focal, obs.principal, free, refine_focal,
                config.robust_px, config.max_evaluations,
            )  # fmt: skip
        factor *= step
        err = np.linalg.norm(obs.residuals(w2c, points, factor, radial), axis=1)
        if pass_ == 0:  # the observations that do not fit go, and a point left with one observation
            keep = err < config.reprojection_px
            keep &= np.bincount(obs.track[keep], minlength=len(points))[obs.track] >= 2
            obs, points = obs.select(keep, points)
    after = float(np.median(err))
    if not after < before:
        return unchanged(f"polish skipped: the adjustment did not lower the reprojection error ({before:.2f} px)")
    # An image left with few observations after the filter was not held by the tracks: it keeps its pose.
    kept = np.bincount(obs.image, minlength=n)  # each image's observations through the filter
    free = free[kept[free] >= config.min_observations]
    if len(free) == 0 or (not anchored and len(free) < config.min_images):
        return unchanged("polish skipped: too few images kept enough track observations")
    polished = np.zeros(n, bool)
    polished[free] = True
    new = invert_pose(w2c)
    out = c2w.copy()
    if anchored:
        out[free] = new[free]  # the anchors hold the frame
    else:
        # Back into ACE0's frame: the similarity that maps the polished centres onto the old ones.
        sim = fit_similarity(new[free], c2w[free])
        if sim is None:
            return unchanged("polish skipped: the refined cameras collapsed")
        out[free] = sim.apply_to_poses(new[free])
    message = (
        f"polish: {len(free)} images, {len(points)} points, {len(obs.track)} observations; median reprojection "
        f"error {before:.2f} -> {after:.2f} px, focal x{factor:.4f}"
        + (f", radial distortion k {radial:+.4f}" if refine_radial or radial != 0.0 else "")
    )
    none = np.zeros(n, bool)
    return PolishResult(
        out,
        focal_scale * factor,
        polished,
        none,
        none.copy(),
        polished & (kept >= config.min_resection_inliers),
        len(points),
        len(obs.track),
        before,
        after,
        message,
        radial,
    )


@dataclass(frozen=True)
class _Observations:
    """The polish's track observations: track id (M,), image (M,), pinhole pixel (M, 2) at the given
    radial term, the pixel as seen (M, 2), focal (M, 2) and principal point (M, 2)."""

    track: np.ndarray
    image: np.ndarray
    uv: np.ndarray
    seen: np.ndarray
    focal: np.ndarray
    principal: np.ndarray

    def select(self, keep: np.ndarray, points: np.ndarray) -> tuple["_Observations", np.ndarray]:
        """The observations at `keep`, their tracks numbered anew, and those tracks' points."""
        used, track = np.unique(self.track[keep], return_inverse=True)
        kept = _Observations(track, *(a[keep] for a in (self.image, self.uv, self.seen, self.focal, self.principal)))
        return kept, points[used]

    def triangulate(self, c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points (P, 3) by rays from the poses, each observation's reprojection error and depth, and the rays."""
        rays = pixel_rays(self.image, self.uv, c2w, (self.focal, self.principal))
        points = triangulate_rays(self.track, rays, camera_centers(c2w)[self.image], int(self.track.max()) + 1)
        proj, z = project_points(points[self.track], invert_pose(c2w)[self.image], self.focal, self.principal)
        return points, np.linalg.norm(proj - self.uv, axis=1), z, rays

    def residuals(self, w2c: np.ndarray, points: np.ndarray, factor: float, radial: float) -> np.ndarray:
        """Reprojection residuals (M, 2) against the pixels as seen, at `factor` times the focal."""
        focal = self.focal * factor
        pinhole = project_points(points[self.track], w2c[self.image], focal, self.principal)[0]
        return radial_distort(pinhole, focal, self.principal, radial) - self.seen


def _fitting_tracks(obs: _Observations, c2w: np.ndarray, config: PolishConfig):
    """The observations that fit the poses and their triangulated points -> (observations, points),
    (None, None) if none: twice, the observations that lie far from their point (or behind the
    camera) go and the points are triangulated again from the rest; then the tracks whose rays
    span too little angle to fix a depth go."""
    for _ in range(2):
        if len(obs.track) == 0:
            return None, None
        points, err, z, _ = obs.triangulate(c2w)
        keep = np.isfinite(err) & (err < config.triangulation_px) & (z > 0)
        keep &= np.bincount(obs.track[keep], minlength=len(points))[obs.track] >= 2
        obs, points = obs.select(keep, points)
    if len(obs.track) == 0:
        return None, None
    points, _, _, rays = obs.triangulate(c2w)
    wide = ray_spread(obs.track, rays, len(points))[obs.track] >= 0.5 * config.min_triangulation_deg
    obs, points = obs.select(wide, points)
    return (obs, points) if len(obs.track) else (None, None)
