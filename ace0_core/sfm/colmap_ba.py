"""COLMAP's bundle adjuster (Ceres, through pycolmap) on the polish's tracks.

The problem is the one `polish.bundle_adjust` sets up: world-to-camera poses, triangulated
points, their observations, one camera whose focal length and radial distortion may be refined. It becomes a
`pycolmap.Reconstruction` (one camera on a trivial rig, every observing image on its own frame,
one 3D point per track) and `pycolmap.create_default_bundle_adjuster(...).solve()` refines it
with a soft-L1 loss on `cpu_threads()` threads; images that are not free keep their pose (constant
rig-from-world). Ceres solves the reduced camera system sparsely (iteratively above
`MAX_IMAGES_DIRECT` images), so the cost of a step grows with the number of observations, not with
the cube of the images.
"""

from __future__ import annotations

import numpy as np
import pycolmap

from ace0_core.common.device import cpu_threads

FUNCTION_TOLERANCE = 1e-6
"""Stop when an iteration lowers the cost by less than this share (Ceres' own default; COLMAP's
adjuster sets 0, which runs every iteration up to the cap)."""
MAX_IMAGES_DIRECT = 200
"""Above this many images Ceres solves the reduced camera system iteratively (Schur-Jacobi
preconditioned conjugate gradients) instead of by sparse Cholesky (COLMAP's switch is at 1000):
the polish's tracks of a video see many cameras each, which fills the reduced system in."""


def colmap_bundle_adjust(
    w2c: np.ndarray,
    points: np.ndarray,
    track: np.ndarray,
    image: np.ndarray,
    uv: np.ndarray,
    camera: tuple[float, float, float, float, int, int],
    free: np.ndarray,
    refine_focal: bool,
    robust_px: float,
    max_iterations: int,
    radial: float = 0.0,
    refine_radial: bool = False,
) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Refine `free` poses, all points and (optionally) the focal length and the radial term.

    w2c: (N, 4, 4) world-to-camera of every image; points: (P, 3); observations: track (M,),
    image (M,), pixel uv (M, 2) as seen (distorted); camera: (fx, fy, cx, cy, width, height) shared
    by every image; radial: its radial term k (`triangulation.radial_distort`); free: image indices
    whose pose is refined (every other observing image stays fixed).
    -> (w2c (N, 4, 4), points (P, 3), factor on both focal lengths, radial term).

    The camera is SIMPLE_RADIAL with focal fx, and each observation's v is rescaled about cy by
    fx / fy, which is exact (the distortion acts on normalized coordinates): COLMAP then refines one
    factor on fx and fy together, as the polish models it (a PINHOLE camera would have COLMAP refine
    fx and fy apart, though resizing leaves them apart only by rounding).
    """
    fx, fy, cx, cy, width, height = camera
    uv = np.asarray(uv, dtype=np.float64).copy()
    uv[:, 1] = cy + (uv[:, 1] - cy) * (fx / fy)
    rec = pycolmap.Reconstruction()
    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", fx, int(width), int(height))
    cam.params = np.asarray([fx, cx, cy, radial], dtype=np.float64)
    rec.add_camera_with_trivial_rig(cam)

    observing = np.unique(image)
    order = np.argsort(image, kind="stable")
    starts = np.searchsorted(image[order], observing)
    ends = np.r_[starts[1:], len(order)]
    point2d_index = np.empty(len(image), np.int64)  # observation -> its index among its image's points2D
    for k, (i, start, end) in enumerate(zip(observing, starts, ends)):
        rows = order[start:end]
        point2d_index[rows] = np.arange(len(rows))
        img = pycolmap.Image(name=str(i), keypoints=uv[rows], camera_id=1, image_id=int(i) + 1)
        rec.add_image_with_trivial_frame(img, pycolmap.Rigid3d(np.asarray(w2c[i, :3, :4], dtype=np.float64)))

    by_track = np.argsort(track, kind="stable")
    bounds = np.searchsorted(track[by_track], np.arange(len(points) + 1))
    point_ids = np.empty(len(points), np.int64)
    for p in range(len(points)):
        rows = by_track[bounds[p] : bounds[p + 1]]
        elements = [pycolmap.TrackElement(int(image[r]) + 1, int(point2d_index[r])) for r in rows]
        point_ids[p] = rec.add_point3D(points[p].astype(np.float64), pycolmap.Track(elements))

    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_principal_point = False
    options.refine_extra_params = refine_radial
    options.print_summary = False
    options.ceres.loss_function_type = pycolmap.LossFunctionType.SOFT_L1
    options.ceres.loss_function_scale = robust_px
    options.ceres.solver_options.max_num_iterations = max_iterations
    options.ceres.solver_options.function_tolerance = FUNCTION_TOLERANCE
    options.ceres.solver_options.num_threads = cpu_threads()
    options.ceres.max_num_images_direct_sparse_cpu_solver = MAX_IMAGES_DIRECT
    config = pycolmap.BundleAdjustmentConfig()
    free_set = set(int(i) for i in free)
    for i in observing:
        config.add_image(int(i) + 1)
        if int(i) not in free_set:
            config.set_constant_rig_from_world_pose(rec.image(int(i) + 1).frame_id)
    if not (refine_focal or refine_radial):
        config.set_constant_cam_intrinsics(1)
    if len(free_set) == len(observing):  # nothing holds the frame: COLMAP fixes the gauge by two cameras
        config.fix_gauge(pycolmap.BundleAdjustmentGauge.TWO_CAMS_FROM_WORLD)
    pycolmap.create_default_bundle_adjuster(options, config, rec).solve()

    out = np.asarray(w2c, dtype=np.float64).copy()
    for i in observing:
        out[i, :3, :4] = rec.image(int(i) + 1).cam_from_world().matrix()
    refined = np.stack([rec.point3D(int(pid)).xyz for pid in point_ids])
    params = rec.camera(1).params
    return out, refined, float(params[0] / fx), float(params[3])
