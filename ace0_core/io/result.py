"""What a reconstruction produces, in memory, and how it is read back from its folder."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ace0_core.common.geometry import Intrinsics

TRANSFORMS_FILE = "transforms.json"
POSES_FILE = "poses.txt"
MODEL_FILE = "scene_model.pt"
POINT_CLOUD_FILE = "point_cloud.ply"
CAMERAS_FILE = "cameras.ply"
PLOT_FILE = "reconstruction.png"
STATS_FILE = "stats.json"


@dataclass
class Reconstruction:
    """Poses of an image collection (engine convention) and what comes with them.

    Every input image is listed; one that never registered keeps the identity pose with
    `registered` False and its confidence (inlier count) as found.
    """

    names: list[str]
    """Original image file names (the keys everywhere)."""
    paths: list[Path]
    """Image files."""
    poses: np.ndarray
    """(N, 4, 4) camera-to-world, OpenCV axes."""
    intrinsics: list[Intrinsics]
    """Per image, at its original resolution, with the refined focal length."""
    radial: float = field(default=0.0, kw_only=True)
    """The shared camera's radial distortion k1 (SIMPLE_RADIAL; `sfm.triangulation.radial_distort`), as
    the polish refined it with the focal; the poses are adjusted with it. 0: pinhole."""
    confidence: np.ndarray
    """(N,) RANSAC inlier count of the final registration."""
    registered: np.ndarray
    """(N,) bool: confidence above the registration threshold, or posed by the polish's tracks."""
    reliable: np.ndarray
    """(N,) bool: confidence above the reliable threshold, or posed or confirmed by the polish's tracks, and
    not flagged by the whole-reconstruction checks (use for NeRF training)."""
    joined_round: np.ndarray
    """(N,) int: the round an image first registered in (0 = seed), -1 if never."""
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(P, 3) point cloud from the predicted scene coordinates of reliable images."""
    colors: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.uint8))
    """(P, 3) uint8 RGB of the points."""
    rounds: list[dict] = field(default_factory=list)
    """Per-stage statistics: seed trials (round 0), rounds, the refit and the polish."""
    run: dict = field(default_factory=dict)
    """Where it ran (device, CPU or GPU, threads, precision) and seconds per stage."""
    parts: list[list[str]] = field(default_factory=list)
    """Groups of unregistered images with verified matches among themselves and none to the
    reconstruction (parts of the collection with no shared views), largest first."""
    focal_source: str = ""
    """Where the initial focal came from: "--focal", "EXIF ...", "image pairs", "multi-view sweep",
    "image pairs, disagreeing", "default guess", or a second pass's "the first pass's polish"."""
    checks: list[str] = field(default_factory=list)
    """What the whole-reconstruction checks found wrong, one plain sentence each with what to do
    (e.g. cameras that barely move while the images change); empty when nothing was found."""
    failures: dict[str, str] = field(default_factory=dict)
    """For every image not reliably posed, by name: why, in one line (e.g. "no overlap with any posed
    image (best 12 matches)", "too little texture (85 keypoints)", "registration below the threshold
    (310 inliers)")."""
    stage_posed: dict[str, int] = field(default_factory=dict)
    """How many images each stage posed: "loop" (ACE0's rounds), "polish", "extension"."""

    def __len__(self) -> int:
        return len(self.names)
