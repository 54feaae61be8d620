"""`python -m benchmark.polish_solvers`: the polish's two least-squares solvers against the number of cameras.

A synthetic bundle-adjustment problem the size of a video's: cameras along a forward path
through a cloud of points, each point seen by the cameras of a short window (tracks of a few
views, as the polish's matching gives), pixel noise of 0.5 px, and the poses bent smoothly (up
to 2 deg and 3% of the path) with the focal 3% off, as ACE0's errors are. Both solvers
(`PolishConfig.solver`: "own", our Levenberg-Marquardt on the dense reduced camera system, and
"colmap", COLMAP's Ceres bundle adjuster) adjust the same problem through
`polish.bundle_adjust`; the table gives wall time, peak memory growth and the pose error after.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
from scipy.spatial.transform import Rotation

from ace0_core.common.evaluation import evaluate_poses
from ace0_core.common.geometry import Intrinsics, make_pose, project
from ace0_core.sfm.polish import PolishConfig, bundle_adjust


def make_problem(num_cameras: int, points_per_camera: int = 60, seed: int = 0):
    """(true c2w, intrinsics (N, 4), track, image, uv, bent c2w) of a forward-moving camera."""
    rng = np.random.default_rng(seed)
    k = Intrinsics.centered(400.0, 640, 480)
    step = 0.1
    c2w = []
    for i in range(num_cameras):
        yaw = 0.3 * np.sin(i / 40.0)
        rotation = Rotation.from_euler("y", yaw).as_matrix()
        c2w.append(make_pose(rotation, np.array([np.sin(i / 60.0), 0.05 * np.sin(i / 7.0), step * i])))
    c2w = np.stack(c2w)
    points = []
    for i in range(num_cameras):  # points ahead of camera i, 2-8 m away
        x = rng.uniform(0, 640, points_per_camera)
        y = rng.uniform(0, 480, points_per_camera)
        depth = rng.uniform(2.0, 8.0, points_per_camera)
        rays = np.stack([(x - k.cx) / k.fx, (y - k.cy) / k.fy, np.ones_like(x)], 1) * depth[:, None]
        points.append(rays @ c2w[i, :3, :3].T + c2w[i, :3, 3])
    points = np.concatenate(points)
    owner = np.repeat(np.arange(num_cameras), points_per_camera)
    track, image, uv = [], [], []
    for j in range(num_cameras):
        near = np.flatnonzero(np.abs(owner - j) <= 6)  # a point is matched within a few frames
        pixels, depth = project(points[near], c2w[j], k)
        seen = (depth > 0) & (pixels >= 0).all(1) & (pixels < [640, 480]).all(1)
        track.append(near[seen])
        image.append(np.full(seen.sum(), j))
        uv.append(pixels[seen] + rng.normal(0, 0.5, (seen.sum(), 2)))
    track, image, uv = np.concatenate(track), np.concatenate(image), np.concatenate(uv)
    counts = np.bincount(track, minlength=len(points))
    keep = counts[track] >= 2
    _, track = np.unique(track[keep], return_inverse=True)
    bent = c2w.copy()
    length = step * num_cameras
    for i in range(num_cameras):
        s = i / max(1, num_cameras - 1)
        turn = Rotation.from_rotvec(np.radians(2.0) * np.array([np.sin(3 * s), np.cos(2 * s), s])).as_matrix()
        bent[i] = make_pose(turn @ c2w[i, :3, :3], c2w[i, :3, 3] + 0.03 * length * np.array([s**2, -s, np.sin(4 * s)]))
    return c2w, np.tile(k.vector, (num_cameras, 1)), track, image[keep], uv[keep], bent


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cameras", type=int, nargs="+", default=[100, 300, 700], help="problem sizes")
    parser.add_argument("--solvers", nargs="+", default=["colmap", "own"], choices=["own", "colmap"])
    args = parser.parse_args(argv)
    print("| cameras | observations | solver | seconds | peak RSS growth (GiB) | median rot (deg) | centre | focal x |")
    print("|---|---|---|---|---|---|---|---|")
    for n in args.cameras:
        truth, intrinsics, track, image, uv, bent = make_problem(n)
        for solver in args.solvers:
            before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
            start = time.perf_counter()
            result = bundle_adjust(
                bent, intrinsics, track, image, uv, 1.03, config=PolishConfig(solver=solver), quiet=True
            )
            seconds = time.perf_counter() - start
            grown = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 2**20
            names = [str(i) for i in range(n)]
            metrics = evaluate_poses(dict(zip(names, result.poses)), dict(zip(names, truth)))
            print(
                f"| {n} | {len(track)} | {solver} | {seconds:.1f} | {grown:.2f} | {metrics.median_rotation_deg:.3f} "
                f"| {100 * metrics.median_centre_error:.2f}% | {result.focal_scale:.4f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
