"""Pose files in and out: nerfstudio/instant-ngp transforms.json and COLMAP sparse models.

Every reader returns `PosedFrame`s in the engine's convention (camera-to-world, OpenCV axes,
see `ace0_core.common.geometry`) and every writer takes them; the conversions are geometry's.
All writes are atomic (a temporary file in the same folder, then a rename), so a run that is
interrupted never leaves a half-written pose file behind.
"""

from __future__ import annotations

import json
import logging
import math
import os
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import Intrinsics, c2w_to_nerfstudio, invert_pose, nerfstudio_to_c2w, w2c_matrix_to_c2w
from ace0_core.io.files import atomic_write_text, temporary_sibling

LOGGER = logging.getLogger(__name__)


@dataclass
class PosedFrame:
    """One image with its pose and camera, as a pose file describes it."""

    name: str
    """The image's file name (no folders), its key everywhere."""
    file_path: str
    """The image path as written in the file, e.g. "images/0001.jpg"."""
    c2w: np.ndarray
    """Camera-to-world pose (4, 4), OpenCV axes."""
    intrinsics: Intrinsics
    """Pinhole camera at the resolution the file gives."""
    radial: float = 0.0
    """The lens' radial distortion k1 (COLMAP's SIMPLE_RADIAL k, OpenCV's k1) on normalized image
    coordinates (`sfm.triangulation.radial_distort`); 0: a pinhole camera."""
    confidence: float | None = None
    """How sure the reconstruction is of this pose, where the file says."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Other per-frame keys of a transforms file (e.g. mask_path), written back unchanged."""

    def __post_init__(self) -> None:
        self.c2w = np.asarray(self.c2w, dtype=np.float64)
        if self.c2w.shape != (4, 4):
            raise ValueError(f"c2w of {self.name} must be (4, 4), got {self.c2w.shape}")


def image_name(file_path: str) -> str:
    """The file name of an image path written with / or \\ separators."""
    return PurePosixPath(file_path.replace("\\", "/")).name


# --- transforms.json (nerfstudio / instant-ngp) ---------------------------------------------

_INTRINSIC_KEYS = ("fl_x", "fl_y", "cx", "cy", "w", "h", "camera_angle_x", "camera_angle_y")
_DISTORTION_KEYS = ("k1", "k2", "k3", "k4", "p1", "p2")
# Keys the reader turns into PosedFrame fields; every other per-frame key goes to `extra`.
_FRAME_KEYS = frozenset(
    ("file_path", "transform_matrix", "confidence", "camera_model", *_INTRINSIC_KEYS, *_DISTORTION_KEYS)
)
# Keys only the writer sets, at either level, so that extra keys cannot contradict it.
_WRITER_KEYS = _FRAME_KEYS | {"frames"}


def read_transforms(path: Path | str) -> list[PosedFrame]:
    """Read a nerfstudio / instant-ngp transforms.json (or our reference.json).

    Intrinsics may be at the top level, per frame (overriding the top level), or given as
    instant-ngp's `camera_angle_x` / `camera_angle_y` with the image size; a missing principal
    point is the image centre. A radial k1 alone is read into `radial`; other distortion
    coefficients are ignored (k1 with them) with a warning.
    """
    path = Path(path)
    if not path.is_file():
        raise Ace0Error(f"pose file {path} does not exist: pass the path of a transforms.json")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise Ace0Error(f"{path} is not valid JSON ({err}): pass a transforms.json file") from err
    if not isinstance(data, dict) or not isinstance(data.get("frames"), list) or not data["frames"]:
        raise Ace0Error(f'{path} has no frames: a transforms file needs a non-empty "frames" list')

    frames = [_parse_frame(entry, data, path, index) for index, entry in enumerate(data["frames"])]
    beyond_k1 = [key for key in _DISTORTION_KEYS if key != "k1"]
    sources = (data, *data["frames"])
    fisheye = any("FISHEYE" in str(source.get("camera_model", "")).upper() for source in sources)
    if fisheye or any(source.get(key, 0) != 0 for source in sources for key in beyond_k1):
        LOGGER.warning("%s has lens distortion beyond k1, which is ignored: poses are read as pinhole cameras", path)
        frames = [replace(frame, radial=0.0) for frame in frames]
    _check_unique_names(frames, path)
    return frames


def _parse_frame(entry: Any, top: dict, path: Path, index: int) -> PosedFrame:
    """One element of "frames" -> PosedFrame, with the top level's intrinsics as defaults."""
    if not isinstance(entry, dict) or not isinstance(entry.get("file_path"), str):
        raise Ace0Error(f'{path}: frame {index} has no "file_path": give each frame its image path')
    file_path = entry["file_path"]
    try:
        matrix = np.asarray(entry["transform_matrix"], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        matrix = None
    if matrix is None or matrix.shape not in ((3, 4), (4, 4)) or not np.isfinite(matrix).all():
        raise Ace0Error(f'{path}: frame {file_path} needs a "transform_matrix" of 3x4 or 4x4 finite numbers')

    confidence = entry.get("confidence")
    if not (confidence is None or isinstance(confidence, (int, float))):
        raise Ace0Error(f'{path}: frame {file_path} has a "confidence" that is not a number: fix or remove it')
    radial = next((source["k1"] for source in (entry, top) if "k1" in source), 0.0)
    if not isinstance(radial, (int, float)):
        raise Ace0Error(f'{path}: frame {file_path} has a "k1" that is not a number: fix or remove it')
    return PosedFrame(
        name=image_name(file_path),
        file_path=file_path,
        c2w=nerfstudio_to_c2w(matrix),
        intrinsics=_transforms_intrinsics((entry, top), path, file_path),
        radial=float(radial),
        confidence=None if confidence is None else float(confidence),
        extra={key: value for key, value in entry.items() if key not in _FRAME_KEYS},
    )


def _transforms_intrinsics(sources: tuple[dict, dict], path: Path, file_path: str) -> Intrinsics:
    """Intrinsics from the first of (frame, top level) that gives each value."""

    def first(key: str) -> float | None:
        return next((float(source[key]) for source in sources if key in source), None)

    def focal(key: str, angle_key: str, size: float | None) -> float | None:
        for source in sources:
            if key in source:
                return float(source[key])
            if angle_key in source and size is not None:
                return 0.5 * size / math.tan(0.5 * float(source[angle_key]))
        return None

    try:
        width, height = first("w"), first("h")
        fx = focal("fl_x", "camera_angle_x", width)
        fy = focal("fl_y", "camera_angle_y", height)
        cx, cy = first("cx"), first("cy")
    except (TypeError, ValueError) as err:
        raise Ace0Error(
            f"{path}: frame {file_path} has an intrinsic that is not a number ({err}): fix the file"
        ) from err
    if width is None or height is None or fx is None:
        raise Ace0Error(
            f"{path}: frame {file_path} has no intrinsics: give fl_x (or camera_angle_x), w and h at the top level or in each frame"
        )
    return Intrinsics(
        fx,
        fx if fy is None else fy,
        width / 2.0 if cx is None else cx,
        height / 2.0 if cy is None else cy,
        int(width),
        int(height),
    )


def write_transforms(path: Path | str, frames: Sequence[PosedFrame], extra_top_level: dict | None = None) -> None:
    """Write a nerfstudio transforms.json (OpenGL `transform_matrix`), atomically: PINHOLE cameras,
    or OPENCV with k1 (k2, p1, p2 zero) where a frame has a radial distortion.

    Intrinsics go to the top level when every frame shares them, else into each frame.
    `extra_top_level` adds keys to the top level (e.g. "ply_file_path").
    """
    if not frames:
        raise ValueError("write_transforms needs at least one frame")
    distorted = any(frame.radial != 0.0 for frame in frames)
    camera = lambda frame: _intrinsics_json(frame.intrinsics) | (_distortion_json(frame.radial) if distorted else {})
    shared = camera(frames[0]) if all(camera(f) == camera(frames[0]) for f in frames) else None
    top: dict[str, Any] = {
        "camera_model": "OPENCV" if distorted else "PINHOLE",
        **(shared or {}),
        "frames": [],
    }
    _add_keys(top, extra_top_level or {}, "extra_top_level")
    for frame in frames:
        entry: dict[str, Any] = {
            "file_path": frame.file_path,
            "transform_matrix": c2w_to_nerfstudio(frame.c2w).tolist(),
            **(camera(frame) if shared is None else {}),
        }
        if frame.confidence is not None:
            entry["confidence"] = float(frame.confidence)
        _add_keys(entry, frame.extra, f"extra of {frame.name}")
        top["frames"].append(entry)
    atomic_write_text(path, json.dumps(top, indent=2, allow_nan=False, default=_json_value) + "\n")


def _intrinsics_json(intrinsics: Intrinsics) -> dict[str, float | int]:
    return {
        "fl_x": intrinsics.fx,
        "fl_y": intrinsics.fy,
        "cx": intrinsics.cx,
        "cy": intrinsics.cy,
        "w": intrinsics.width,
        "h": intrinsics.height,
    }


def _distortion_json(radial: float) -> dict[str, float]:
    """nerfstudio's OPENCV coefficients of a radial-only lens."""
    return {"k1": float(radial), "k2": 0.0, "p1": 0.0, "p2": 0.0}


def _add_keys(target: dict, extra: dict, what: str) -> None:
    """Add `extra` to `target`; a key the writer sets itself would be ambiguous, so it is refused."""
    clashes = set(extra) & (set(target) | _WRITER_KEYS)
    if clashes:
        raise ValueError(f"{what} cannot set {sorted(clashes)}: the writer sets them")
    target.update(extra)


def _json_value(value: Any) -> Any:
    """JSON for the numpy values and paths that extra keys may hold."""
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


# --- COLMAP sparse models -------------------------------------------------------------------

_COLMAP_FILES = ("cameras", "images", "points3D")
# Models whose pinhole part is (fx, fy, cx, cy); their distortion is dropped with a warning.
_COLMAP_PINHOLE_LIKE = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV")


def is_colmap_model(folder: Path) -> bool:
    """Whether `folder` holds cameras, images and points3D, all .bin or all .txt."""
    return any(all((folder / f"{name}{ext}").is_file() for name in _COLMAP_FILES) for ext in (".bin", ".txt"))


def read_colmap_model(path: Path | str) -> list[PosedFrame]:
    """The registered images of a COLMAP sparse model (binary or text), sorted by name.

    Cameras must be SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL or OPENCV; a radial k1 alone is
    read into `radial`, other distortion is ignored (k1 with it) with a warning. `file_path` is
    COLMAP's image name (relative to its image folder).
    """
    import pycolmap  # heavy; only the COLMAP functions need it

    path = Path(path)
    if not is_colmap_model(path):
        raise Ace0Error(
            f"{path} is not a COLMAP sparse model (cameras/images/points3D .bin or .txt): pass the folder that holds them, e.g. sparse/0"
        )
    try:
        reconstruction = pycolmap.Reconstruction(path)
    except (ValueError, RuntimeError, OSError) as err:
        raise Ace0Error(
            f"cannot read the COLMAP model in {path} ({' '.join(str(err).split())}): check that it was written completely"
        ) from err

    frames, distorted = [], False
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        camera = reconstruction.camera(image.camera_id)
        if camera.model.name not in _COLMAP_PINHOLE_LIKE:
            raise Ace0Error(
                f"{path}: camera {camera.camera_id} uses the {camera.model.name} model: undistort the images first (colmap image_undistorter), or use one of {', '.join(_COLMAP_PINHOLE_LIKE)}"
            )
        extra = np.asarray(camera.params)[camera.extra_params_idxs()]
        radial = float(extra[0]) if len(extra) else 0.0
        if np.any(extra[1:] != 0.0):
            distorted, radial = True, 0.0
        intrinsics = Intrinsics(
            camera.focal_length_x,
            camera.focal_length_y,
            camera.principal_point_x,
            camera.principal_point_y,
            camera.width,
            camera.height,
        )
        c2w = w2c_matrix_to_c2w(image.cam_from_world().matrix())
        frames.append(PosedFrame(image_name(image.name), image.name, c2w, intrinsics, radial))
    if not frames:
        raise Ace0Error(f"the COLMAP model in {path} has no registered images: pass a model with posed images")
    if distorted:
        LOGGER.warning("%s has lens distortion beyond k1, which is ignored: poses are read as pinhole cameras", path)
    frames.sort(key=lambda frame: frame.file_path)
    _check_unique_names(frames, path)
    return frames


def write_colmap_model(
    path: Path | str,
    frames: Sequence[PosedFrame],
    points_xyz: np.ndarray | None = None,
    points_rgb: np.ndarray | None = None,
) -> None:
    """Write a binary COLMAP sparse model into the folder `path`, atomically.

    One camera per distinct intrinsics (SIMPLE_PINHOLE when fx == fy, else PINHOLE; SIMPLE_RADIAL or
    OPENCV with k1 alone where the frame has a radial distortion); image
    names are the frames' `name`. Points (N, 3) get empty tracks and colours `points_rgb`
    (N, 3) uint8, grey if not given. A new folder appears complete at once; into an existing
    folder each model file is replaced atomically and other files there are left alone.
    """
    import pycolmap  # heavy; only the COLMAP functions need it

    path = Path(path)
    if path.exists() and not path.is_dir():
        raise Ace0Error(f"{path} exists and is not a folder: pass a folder for the COLMAP model")
    reconstruction = pycolmap.Reconstruction()
    camera_ids: dict[tuple[Intrinsics, float], int] = {}
    for image_id, frame in enumerate(frames, start=1):
        k, radial = frame.intrinsics, frame.radial
        if (k, radial) not in camera_ids:
            camera_ids[k, radial] = len(camera_ids) + 1
            if radial == 0.0:
                model, params = (
                    ("SIMPLE_PINHOLE", [k.fx, k.cx, k.cy]) if k.fx == k.fy else ("PINHOLE", [k.fx, k.fy, k.cx, k.cy])
                )
            elif k.fx == k.fy:
                model, params = "SIMPLE_RADIAL", [k.fx, k.cx, k.cy, radial]
            else:
                model, params = "OPENCV", [k.fx, k.fy, k.cx, k.cy, radial, 0.0, 0.0, 0.0]
            reconstruction.add_camera_with_trivial_rig(
                pycolmap.Camera(
                    camera_id=camera_ids[k, radial], model=model, width=k.width, height=k.height, params=params
                )
            )
        image = pycolmap.Image(name=frame.name, camera_id=camera_ids[k, radial], image_id=image_id)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(invert_pose(frame.c2w)[:3, :]))

    if points_xyz is not None:
        xyz = np.asarray(points_xyz, dtype=np.float64).reshape(-1, 3)
        rgb = (
            np.full(xyz.shape, 128, np.uint8)
            if points_rgb is None
            else np.asarray(points_rgb, dtype=np.uint8).reshape(-1, 3)
        )
        if len(rgb) != len(xyz):
            raise ValueError(f"points_rgb has {len(rgb)} colours for {len(xyz)} points")
        for point, colour in zip(xyz, rgb):
            reconstruction.add_point3D(point, pycolmap.Track(), colour)

    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = temporary_sibling(path)
    temporary.mkdir()
    try:
        reconstruction.write(temporary)
        if path.exists():
            for file in temporary.iterdir():
                os.replace(file, path / file.name)
        else:
            os.replace(temporary, path)
    finally:
        shutil.rmtree(temporary, ignore_errors=True)


# --- any pose source ------------------------------------------------------------------------


def read_poses(path: Path | str) -> list[PosedFrame]:
    """Poses from a transforms .json file or a COLMAP model folder (or one with sparse/0)."""
    path = Path(path)
    if path.is_file() and path.suffix.lower() == ".json":
        return read_transforms(path)
    if path.is_dir():
        for folder in (path, path / "sparse" / "0"):
            if is_colmap_model(folder):
                return read_colmap_model(folder)
    problem = "does not exist" if not path.exists() else "is neither a .json file nor a COLMAP model"
    raise Ace0Error(
        f"poses {path} {problem}: pass a transforms.json or a COLMAP sparse model folder (cameras/images/points3D .bin or .txt, or a folder with sparse/0)"
    )


def _check_unique_names(frames: Sequence[PosedFrame], source: Path) -> None:
    """File names are the images' keys, so two frames with one name cannot be told apart."""
    seen: set[str] = set()
    for frame in frames:
        if frame.name in seen:
            raise Ace0Error(f"{source} has two images named {frame.name}: image file names must be unique")
        seen.add(frame.name)
