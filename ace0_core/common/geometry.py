"""The engine's one pose convention and every conversion to and from it.

Inside `ace0_core` a pose is always a **camera-to-world 4x4 matrix with OpenCV camera axes**
(x right, y down, z forward), float64 numpy, shape (4, 4) or batched (N, 4, 4).
Other conventions exist only at the edges, and each is converted here and nowhere else:

- nerfstudio / instant-ngp `transform_matrix`: camera-to-world, OpenGL camera axes
  (x right, y up, z backward).
- COLMAP: world-to-camera, rotation as a unit quaternion (w, x, y, z) plus translation.
- The ACE0 paper's pose file: one line per image, `file qw qx qy qz x y z f conf`, the
  quaternion and translation of the world-to-camera pose (OpenCV axes).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

# Flips the camera's y and z axes; its own inverse, so it converts both ways.
_CV_GL_FLIP = np.diag([1.0, -1.0, -1.0, 1.0])


def invert_pose(pose: np.ndarray) -> np.ndarray:
    """Invert rigid 4x4 transforms, (..., 4, 4) -> (..., 4, 4), exactly (no general inverse)."""
    pose = np.asarray(pose, dtype=np.float64)
    rot_t = np.swapaxes(pose[..., :3, :3], -1, -2)
    out = np.zeros_like(pose)
    out[..., :3, :3] = rot_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", rot_t, pose[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def make_pose(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """Stack rotations (..., 3, 3) and translations (..., 3) into 4x4 matrices (..., 4, 4)."""
    rotation = np.asarray(rotation, dtype=np.float64)
    translation = np.asarray(translation, dtype=np.float64)
    out = np.zeros(rotation.shape[:-2] + (4, 4))
    out[..., :3, :3] = rotation
    out[..., :3, 3] = translation
    out[..., 3, 3] = 1.0
    return out


def camera_centers(c2w: np.ndarray) -> np.ndarray:
    """Camera centres (N, 3) of camera-to-world poses (N, 4, 4)."""
    return np.asarray(c2w)[..., :3, 3]


# --- nerfstudio (OpenGL axes, camera-to-world) ---------------------------------------------


def c2w_to_nerfstudio(c2w: np.ndarray) -> np.ndarray:
    """Engine pose (..., 4, 4) -> nerfstudio `transform_matrix` (OpenGL camera axes)."""
    return np.asarray(c2w, dtype=np.float64) @ _CV_GL_FLIP


def nerfstudio_to_c2w(transform_matrix: np.ndarray) -> np.ndarray:
    """nerfstudio `transform_matrix` (3x4 or 4x4, OpenGL axes) -> engine pose (4, 4)."""
    tm = np.asarray(transform_matrix, dtype=np.float64)
    if tm.shape[-2:] == (3, 4):
        tm = make_pose(tm[..., :3, :3], tm[..., :3, 3])
    return tm @ _CV_GL_FLIP


# --- quaternions (w, x, y, z) --------------------------------------------------------------


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (..., 4) as (w, x, y, z) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def rotation_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z), w >= 0.

    Uses the eigenvector of the symmetric 4x4 form (Bar-Itzhack), which stays accurate for
    every rotation angle, unlike the trace-based formula near 180 degrees.
    """
    rot = np.asarray(rot, dtype=np.float64)
    m = rot
    k = (
        np.stack(
            [
                np.stack(
                    [
                        m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                        m[..., 1, 0] + m[..., 0, 1],
                        m[..., 2, 0] + m[..., 0, 2],
                        m[..., 2, 1] - m[..., 1, 2],
                    ],
                    -1,
                ),
                np.stack(
                    [
                        m[..., 1, 0] + m[..., 0, 1],
                        m[..., 1, 1] - m[..., 0, 0] - m[..., 2, 2],
                        m[..., 2, 1] + m[..., 1, 2],
                        m[..., 0, 2] - m[..., 2, 0],
                    ],
                    -1,
                ),
                np.stack(
                    [
                        m[..., 2, 0] + m[..., 0, 2],
                        m[..., 2, 1] + m[..., 1, 2],
                        m[..., 2, 2] - m[..., 0, 0] - m[..., 1, 1],
                        m[..., 1, 0] - m[..., 0, 1],
                    ],
                    -1,
                ),
                np.stack(
                    [
                        m[..., 2, 1] - m[..., 1, 2],
                        m[..., 0, 2] - m[..., 2, 0],
                        m[..., 1, 0] - m[..., 0, 1],
                        m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2],
                    ],
                    -1,
                ),
            ],
            -2,
        )
        / 3.0
    )
    _, vecs = np.linalg.eigh(k)
    xyzw = vecs[..., :, -1]
    q = np.concatenate([xyzw[..., 3:4], xyzw[..., :3]], axis=-1)
    return q * np.where(q[..., :1] < 0, -1.0, 1.0)


# --- COLMAP (world-to-camera, quaternion w first) ------------------------------------------


def c2w_to_colmap(c2w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Engine pose (..., 4, 4) -> COLMAP world-to-camera (qvec (..., 4) wxyz, tvec (..., 3))."""
    w2c = invert_pose(c2w)
    return rotation_to_quaternion(w2c[..., :3, :3]), w2c[..., :3, 3].copy()


def colmap_to_c2w(qvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    """COLMAP world-to-camera (qvec wxyz, tvec) -> engine pose (..., 4, 4)."""
    return invert_pose(make_pose(quaternion_to_rotation(qvec), tvec))


def w2c_matrix_to_c2w(w2c: np.ndarray) -> np.ndarray:
    """A world-to-camera matrix (3x4 or 4x4, OpenCV axes) -> engine pose (4, 4)."""
    w2c = np.asarray(w2c, dtype=np.float64)
    return invert_pose(make_pose(w2c[..., :3, :3], w2c[..., :3, 3]))


# --- the paper's pose file -----------------------------------------------------------------


def format_pose_line(file_name: str, c2w: np.ndarray, focal: float, confidence: float) -> str:
    """One line of the ACE0 pose file: `file qw qx qy qz x y z f conf` (world-to-camera)."""
    if any(c.isspace() for c in file_name):
        raise ValueError(f"pose file names cannot contain white space: {file_name!r}")
    q, t = c2w_to_colmap(c2w)
    numbers = " ".join(f"{v:.10g}" for v in (*q, *t, focal, confidence))
    return f"{file_name} {numbers}"


def parse_pose_line(line: str) -> tuple[str, np.ndarray, float, float]:
    """Inverse of `format_pose_line`: -> (file name, engine pose (4, 4), focal, confidence)."""
    parts = line.split()
    if len(parts) != 10:
        raise ValueError(f"a pose line needs 10 fields (file qw qx qy qz x y z f conf): {line!r}")
    values = np.array([float(v) for v in parts[1:]])
    return parts[0], colmap_to_c2w(values[:4], values[4:7]), float(values[7]), float(values[8])


# --- intrinsics ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels of an image of `width` x `height` (no distortion)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @classmethod
    def centered(cls, focal: float, width: int, height: int) -> Intrinsics:
        """Square pixels, principal point at the image centre (the ACE0 camera model)."""
        return cls(float(focal), float(focal), width / 2.0, height / 2.0, int(width), int(height))

    @property
    def matrix(self) -> np.ndarray:
        """The 3x3 calibration matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def resized(self, width: int, height: int) -> Intrinsics:
        """The same camera for the image resized to `width` x `height` (pixel corners aligned)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, int(width), int(height))

    def with_focal(self, focal: float) -> Intrinsics:
        """A copy with both focal lengths set to `focal`."""
        return replace(self, fx=float(focal), fy=float(focal))

    def with_focal_scale(self, factor: float) -> Intrinsics:
        """A copy with both focal lengths multiplied by `factor` (the focal refiner's 1 + alpha)."""
        return replace(self, fx=self.fx * float(factor), fy=self.fy * float(factor))

    @property
    def vector(self) -> np.ndarray:
        """(fx, fy, cx, cy)."""
        return np.array([self.fx, self.fy, self.cx, self.cy])

    @property
    def poselib_camera(self) -> dict:
        """The camera as poselib's solvers take it (a PINHOLE camera dict)."""
        return {
            "model": "PINHOLE",
            "width": self.width,
            "height": self.height,
            "params": [self.fx, self.fy, self.cx, self.cy],
        }


def default_focal(width: int, height: int) -> float:
    """The paper's initial focal length: 70% of the image diagonal, in pixels."""
    return 0.7 * float(np.hypot(width, height))


def project(points_world: np.ndarray, c2w: np.ndarray, intrinsics: Intrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points (N, 3) into a camera: -> (pixels (N, 2), depths (N,))."""
    w2c = invert_pose(c2w)
    cam = np.asarray(points_world, dtype=np.float64) @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    safe_z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    u = intrinsics.fx * cam[:, 0] / safe_z + intrinsics.cx
    v = intrinsics.fy * cam[:, 1] / safe_z + intrinsics.cy
    return np.stack([u, v], axis=1), z


def rotation_angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of the relative rotation between (..., 3, 3) rotation matrices."""
    rel = np.swapaxes(np.asarray(rot_a), -1, -2) @ np.asarray(rot_b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


@dataclass(frozen=True, eq=False)
class Similarity:
    """The map x -> s R x + t from the estimate's world to the reference world."""

    scale: float
    """s > 0."""
    rotation: np.ndarray
    """R, a rotation matrix (3, 3)."""
    translation: np.ndarray
    """t, (3,)."""

    def apply_to_points(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> s R x + t (..., 3)."""
        return self.scale * np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation

    def apply_to_poses(self, c2w: np.ndarray) -> np.ndarray:
        """Camera-to-world poses (..., 4, 4) -> the same cameras in the new world (..., 4, 4).

        The camera rotates with the world (R @ R_cam) and its centre moves as a point; the
        scale touches only the centre, so the result is still a rigid camera-to-world pose.
        """
        c2w = np.asarray(c2w, dtype=np.float64)
        return make_pose(self.rotation @ c2w[..., :3, :3], self.apply_to_points(camera_centers(c2w)))

    def inverse(self) -> "Similarity":
        """The map back: x = R^T (x' - t) / s."""
        rot_t = self.rotation.T
        return Similarity(1.0 / self.scale, rot_t, -rot_t @ self.translation / self.scale)

    def to_dict(self) -> dict:
        """JSON-serialisable form: scale, rotation as nested lists, translation as a list."""
        return {
            "scale": float(self.scale),
            "rotation": self.rotation.tolist(),
            "translation": self.translation.tolist(),
        }


def nearest_rotation(m: np.ndarray) -> np.ndarray:
    """Projection of a 3x3 matrix onto SO(3) (the rotation closest in Frobenius norm)."""
    u, _, vt = np.linalg.svd(m)
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def fit_similarity(est_c2w: np.ndarray, ref_c2w: np.ndarray) -> Similarity | None:
    """Least-squares similarity of poses (N, 4, 4), N >= 2; None if the centres cannot fix it.

    R maximises sum_i tr(R_ref_i^T R R_est_i), i.e. the projection onto SO(3) of
    sum_i R_ref_i R_est_i^T; given R, s and t minimise sum_i |s R c_est_i + t - c_ref_i|^2.
    """
    rotation = nearest_rotation(np.einsum("nij,nkj->ik", ref_c2w[:, :3, :3], est_c2w[:, :3, :3]))
    est_c, ref_c = camera_centers(est_c2w), camera_centers(ref_c2w)
    est_mean, ref_mean = est_c.mean(axis=0), ref_c.mean(axis=0)
    est_spread = (est_c - est_mean) @ rotation.T
    ref_spread = ref_c - ref_mean
    denominator = np.sum(est_spread**2)
    if denominator <= 1e-24 * max(1.0, float(np.sum(est_c**2))):
        return None
    scale = float(np.sum(est_spread * ref_spread) / denominator)
    # A non-positive scale mirrors the centres through their mean, which no camera motion
    # can do: the frames disagree, so this is no hypothesis at all.
    if scale <= 0.0:
        return None
    return Similarity(scale, rotation, ref_mean - scale * rotation @ est_mean)
