"""Bundle-adjustment polish of ACE0's final poses on keypoint tracks (an addition, not in the paper).

ACE0's poses come from PnP on one network's predictions, so what the map learned early stays in
it: a smooth distortion of the camera path of a few percent (fox: 6-11% centre error on the
frames the seed model registered). Classic feature tracks do not share that error. This step:

1. pairs each posed image with its nearest posed images (viewing direction and position),
2. matches XFeat keypoints (mutual nearest neighbours) and keeps the matches of a calibrated
   relative pose (poselib RANSAC), independently of ACE0's poses,
3. joins the matches into tracks (connected components; a track that sees one image twice is
   dropped) and triangulates each track with ACE0's poses,
4. refines all poses, the points and the shared focal length by robust least squares
   (scipy's trust-region solver with the problem's sparsity), twice, dropping the observations
   that do not fit after the first pass,
5. maps the result back into ACE0's world frame by the similarity of the camera centres, so
   the scene model (relocalizer, point cloud) stays consistent with the poses.

Images with too few track observations keep their ACE0 pose (moved by the same similarity).
If the tracks are too few to trust, ACE0's poses are kept and the reason is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import poselib
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial.transform import Rotation

from ace0_core.console import CONSOLE, progress_bar
from ace0_core.evaluation import _fit_similarity
from ace0_core.features import EncodedImages
from ace0_core.geometry import camera_centers, invert_pose
from ace0_core.matching import KeypointMatcher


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


@dataclass
class PolishResult:
    poses: np.ndarray
    """(N, 4, 4) camera-to-world, every image (untouched where not polished)."""
    focal_scale: float
    """Factor on the focal length given to `polish_poses`."""
    polished: np.ndarray
    """(N,) bool, images whose pose the bundle adjustment refined."""
    points: int
    observations: int
    error_before_px: float
    """Median reprojection error of the kept observations at ACE0's poses."""
    error_after_px: float
    message: str


def finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a missing statistic is null."""
    return float(value) if np.isfinite(value) else None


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


def _tracks(images: EncodedImages, matcher: KeypointMatcher, pairs, focal_scale: float, config: PolishConfig):
    """Observations (image, keypoint pixel) grouped into tracks: arrays track_id, image, uv."""
    offsets, counts = {}, 0
    edges = []
    with progress_bar() as bar:
        task = bar.add_task("polish: matching", total=len(pairs), info="")
        for first, second in pairs:
            bar.advance(task)
            i1, i2 = matcher.match_indices(images, first, second)
            if len(i1) < config.min_pair_inliers:
                continue
            x1, x2 = matcher.pixels(images, first, i1), matcher.pixels(images, second, i2)
            k1 = images.intrinsics(first).with_focal_scale(focal_scale)
            k2 = images.intrinsics(second).with_focal_scale(focal_scale)
            _, info = poselib.estimate_relative_pose(x1, x2, k1.poselib_camera, k2.poselib_camera,
                                                     {"max_epipolar_error": config.verify_px}, {})
            inl = np.asarray(info["inliers"], dtype=bool)
            if inl.sum() < config.min_pair_inliers:
                continue
            for index in (first, second):
                if index not in offsets:
                    offsets[index] = counts
                    counts += len(matcher.keypoints(images, index)[0])
            edges.append(np.stack([offsets[first] + i1[inl], offsets[second] + i2[inl]], axis=1))
    if not edges:
        return None
    edges = np.concatenate(edges)
    graph = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(counts, counts))
    _, label = connected_components(graph, directed=False)
    nodes = np.unique(edges)
    owner = np.empty(counts, np.int64)
    for index, start in offsets.items():
        owner[start:start + len(matcher.keypoints(images, index)[0])] = index
    track, image = label[nodes], owner[nodes]
    # A track that sees one image twice joined two different points: drop it.
    order = np.lexsort((image, track))
    track, image, nodes = track[order], image[order], nodes[order]
    twice = np.zeros(len(track), bool)
    twice[1:] = (track[1:] == track[:-1]) & (image[1:] == image[:-1])
    bad = np.unique(track[twice])
    keep = ~np.isin(track, bad)
    track, image, nodes = track[keep], image[keep], nodes[keep]
    uv = np.empty((len(nodes), 2))
    for index, start in offsets.items():
        sel = image == index
        uv[sel] = matcher.pixels(images, index, nodes[sel] - start)
    _, track = np.unique(track, return_inverse=True)
    return track, image, uv


def _rays(image, uv, c2w, focal):
    """World ray directions (M, 3) of pixels uv in cameras c2w (M, 4, 4) with focal (M, 2) and principal (M, 2)."""
    f, c = focal
    d = np.concatenate([(uv - c) / f, np.ones((len(uv), 1))], axis=1)
    d = np.einsum("mij,mj->mi", c2w[image, :3, :3], d)
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _triangulate(track, rays, centres, num_tracks):
    """Least-squares point closest to each track's rays: sum_i (I - d d^T) X = sum_i (I - d d^T) C."""
    a = np.eye(3)[None] - rays[:, :, None] * rays[:, None, :]
    lhs = np.zeros((num_tracks, 3, 3))
    rhs = np.zeros((num_tracks, 3))
    np.add.at(lhs, track, a)
    np.add.at(rhs, track, np.einsum("mij,mj->mi", a, centres))
    ok = np.linalg.det(lhs) > 1e-9
    points = np.full((num_tracks, 3), np.nan)
    points[ok] = np.linalg.solve(lhs[ok], rhs[ok][..., None])[..., 0]
    return points


def _project(points, w2c, focal, principal):
    cam = np.einsum("mij,mj->mi", w2c[:, :3, :3], points) + w2c[:, :3, 3]
    z = cam[:, 2:]
    return cam[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z) * focal + principal, cam[:, 2]


def polish_poses(images: EncodedImages, matcher: KeypointMatcher, c2w: np.ndarray, indices, focal_scale: float,
                 refine_focal: bool = True, fixed=None, config: PolishConfig = PolishConfig()) -> PolishResult:
    """Bundle-adjust the poses of `indices` (posed images) on keypoint tracks; see the module docstring.

    c2w: (N, 4, 4) poses of all images; focal_scale: factor on `images`' focal lengths.
    fixed: (N,) bool, images whose poses stay as given (anchors: they also fix the frame, so no
    similarity is applied afterwards).
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    indices = np.asarray(indices, dtype=np.int64)
    intrinsics = np.stack([images.intrinsics(i).vector for i in range(len(c2w))])
    if len(indices) < config.min_images:
        return _unchanged(c2w, focal_scale, f"polish skipped: {len(indices)} posed images, it needs {config.min_images}")
    got = _tracks(images, matcher, _pairs(c2w, indices, config), focal_scale, config)
    if got is None:
        return _unchanged(c2w, focal_scale, "polish skipped: no image pair has enough verified keypoint matches")
    return bundle_adjust(c2w, intrinsics, *got, focal_scale=focal_scale, refine_focal=refine_focal, fixed=fixed,
                         config=config)


def _unchanged(c2w: np.ndarray, focal_scale: float, why: str) -> PolishResult:
    return PolishResult(c2w.copy(), focal_scale, np.zeros(len(c2w), bool), 0, 0, float("nan"), float("nan"), why)


def bundle_adjust(c2w: np.ndarray, intrinsics: np.ndarray, track: np.ndarray, image: np.ndarray, uv: np.ndarray,
                  focal_scale: float = 1.0, refine_focal: bool = True, fixed=None,
                  config: PolishConfig = PolishConfig()) -> PolishResult:
    """Triangulate tracks with the given poses, then refine poses, points and the shared focal.

    c2w: (N, 4, 4); intrinsics: (N, 4) fx, fy, cx, cy before `focal_scale`; observations: track
    id (M,), image index (M,) and pixel (M, 2). fixed: (N,) bool, poses that stay as given.
    """
    c2w = np.asarray(c2w, dtype=np.float64).copy()
    n = len(c2w)
    fixed = np.zeros(n, bool) if fixed is None else np.asarray(fixed, bool)
    unchanged = lambda why: _unchanged(c2w, focal_scale, why)
    k = np.asarray(intrinsics, dtype=np.float64)
    f0, principal = k[image, :2] * focal_scale, k[image, 2:]

    def triangulate_and_filter(track, image, uv, f0, principal):
        num = int(track.max()) + 1 if len(track) else 0
        rays = _rays(image, uv, c2w, (f0, principal))
        points = _triangulate(track, rays, camera_centers(c2w)[image], num)
        proj, z = _project(points[track], invert_pose(c2w)[image], f0, principal)
        err = np.linalg.norm(proj - uv, axis=1)
        keep = np.isfinite(err) & (err < config.triangulation_px) & (z > 0)
        return keep, points, err

    # Triangulate, drop what does not fit, triangulate again from the rest.
    for _ in range(2):
        keep, points, err = triangulate_and_filter(track, image, uv, f0, principal)
        count = np.bincount(track[keep], minlength=int(track.max()) + 1)
        keep &= count[track] >= 2
        track, image, uv, f0, principal = track[keep], image[keep], uv[keep], f0[keep], principal[keep]
        _, track = np.unique(track, return_inverse=True)
    if len(track) == 0:
        return unchanged("polish skipped: no keypoint track fits ACE0's poses")
    _, points, err = triangulate_and_filter(track, image, uv, f0, principal)
    # Wide enough rays only: a track seen along nearly one ray fixes no depth.
    rays = _rays(image, uv, c2w, (f0, principal))
    mean_ray = np.zeros((len(points), 3))
    np.add.at(mean_ray, track, rays)
    mean_ray /= np.linalg.norm(mean_ray, axis=1, keepdims=True)
    spread = np.zeros(len(points))
    np.maximum.at(spread, track, np.degrees(np.arccos(np.clip((rays * mean_ray[track]).sum(1), -1, 1))))
    wide = spread[track] >= 0.5 * config.min_triangulation_deg
    track, image, uv, f0, principal = track[wide], image[wide], uv[wide], f0[wide], principal[wide]
    used_tracks, track = np.unique(track, return_inverse=True)
    points = points[used_tracks]
    per_image = np.bincount(image, minlength=n)
    free = np.flatnonzero((per_image >= config.min_observations) & ~fixed)
    anchored = (per_image[fixed] >= config.min_observations).sum() >= 2
    if len(free) == 0 or (not anchored and len(free) < config.min_images):
        return unchanged(f"polish skipped: only {len(free)} images have {config.min_observations} or more track "
                         f"observations")
    before = float(np.median(np.linalg.norm(_project(points[track], invert_pose(c2w)[image], f0, principal)[0] - uv, axis=1)))

    # Parameters: per free image a rotation vector (delta on its world-to-camera rotation) and
    # its translation, the points, and log of the focal factor.
    slot = np.full(n, -1)
    slot[free] = np.arange(len(free))
    w2c0 = invert_pose(c2w)
    m, p = len(free), len(points)

    def unpack(x):
        rot = Rotation.from_rotvec(x[: 3 * m].reshape(m, 3)).as_matrix() @ w2c0[free, :3, :3]
        w2c = w2c0.copy()
        w2c[free, :3, :3] = rot
        w2c[free, :3, 3] = x[3 * m: 6 * m].reshape(m, 3)
        pts = x[6 * m: 6 * m + 3 * p].reshape(p, 3)
        log_f = x[-1] if refine_focal else 0.0
        return w2c, pts, log_f

    def residuals(x, track, image, uv, f0, principal):
        w2c, pts, log_f = unpack(x)
        proj, _ = _project(pts[track], w2c[image], f0 * np.exp(log_f), principal)
        return (proj - uv).ravel()

    def sparsity(track, image):
        rows = np.arange(2 * len(track))
        obs = rows // 2
        cols = [np.full(len(rows), 6 * m + 3 * p)]  # the focal
        data_rows = [rows]
        s = slot[image[obs]]
        fixed = s < 0
        for d in range(3):
            for base in (0, 3 * m):
                cols.append(np.where(fixed, 6 * m + 3 * p, base + 3 * s + d))
                data_rows.append(rows)
            cols.append(6 * m + 3 * track[obs] + d)
            data_rows.append(rows)
        rows_all, cols_all = np.concatenate(data_rows), np.concatenate(cols)
        return coo_matrix((np.ones(len(rows_all)), (rows_all, cols_all)), shape=(len(rows), 6 * m + 3 * p + 1)).tocsr()

    CONSOLE.print(f"polish: adjusting {m} poses and {p} points on {len(track)} observations")
    x = np.concatenate([np.zeros(3 * m), w2c0[free, :3, 3].ravel(), points.ravel(), [0.0]])
    for pass_ in range(2):
        args = (track, image, uv, f0, principal)
        fit = least_squares(residuals, x, jac_sparsity=sparsity(track, image), loss="soft_l1",
                            f_scale=config.robust_px, x_scale="jac", max_nfev=config.max_evaluations,
                            method="trf", tr_solver="lsmr", args=args)
        x = fit.x
        if pass_ == 0:
            err = np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)
            keep = err < config.reprojection_px
            track, image, uv, f0, principal = track[keep], image[keep], uv[keep], f0[keep], principal[keep]
    w2c, _, log_f = unpack(x)
    after = float(np.median(np.linalg.norm(fit.fun.reshape(-1, 2), axis=1)))
    if not after < before:
        return unchanged(f"polish skipped: the adjustment did not lower the reprojection error ({before:.2f} px)")
    # An image left with few observations after the filter was not held by the tracks: it keeps its pose.
    free = free[np.bincount(image, minlength=n)[free] >= config.min_observations]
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
        sim = _fit_similarity(new[free], c2w[free])
        if sim is None:
            return unchanged("polish skipped: the refined cameras collapsed")
        out[free] = sim.apply_to_poses(new[free])
    points = len(np.unique(track))
    message = (f"polish: {len(free)} images, {points} points, {len(track)} observations; median reprojection "
               f"error {before:.2f} -> {after:.2f} px, focal x{np.exp(log_f):.4f}")
    return PolishResult(out, focal_scale * float(np.exp(log_f)), polished, points, len(track), before, after, message)
