"""Pose estimation methods as small plug-ins, each run once per scene and cached on disk.

A method turns a scene's images into per-image poses (engine convention: camera-to-world,
OpenCV axes), intrinsics and confidences, for the images of its largest component. Its result
goes to `OUT/<scene>/<method>/result.json`, written atomically and last, so a rerun that finds
it (for the same images and method settings) skips the method; anything else the method
writes lives beside it in that folder.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import Intrinsics
from ace0_core.io.files import atomic_write_text
from benchmark.scenes import Scene

RESULT_FILE = "result.json"


@dataclass
class MethodResult:
    """What a method found for one scene: only the images it posed appear in `poses`."""

    method: str
    """The method's name."""
    names: list[str]
    """Every image of the scene, posed or not."""
    poses: dict[str, np.ndarray]
    """Image name -> camera-to-world pose (4, 4), OpenCV axes, for the posed images."""
    intrinsics: dict[str, Intrinsics]
    """Image name -> camera at the image's original resolution, for the posed images."""
    reliable: dict[str, bool]
    """Image name -> whether the pose is good enough to train a NeRF on, for the posed images."""
    confidence: dict[str, float] = field(default_factory=dict)
    """Image name -> the method's confidence (ACE0: inliers, COLMAP: observed 3D points), where it gives one."""
    seconds: float = 0.0
    """Wall time of the method's run."""
    details: dict = field(default_factory=dict)
    """Method-specific facts (e.g. COLMAP's number of models), JSON-serialisable."""

    def to_json(self) -> dict:
        frames = [
            {
                "name": name,
                "c2w": self.poses[name].tolist(),
                "intrinsics": self.intrinsics[name].vector.tolist()
                + [self.intrinsics[name].width, self.intrinsics[name].height],
                "reliable": bool(self.reliable[name]),
                **({"confidence": float(self.confidence[name])} if name in self.confidence else {}),
            }
            for name in self.names
            if name in self.poses
        ]
        return {
            "method": self.method,
            "names": self.names,
            "seconds": self.seconds,
            "details": self.details,
            "frames": frames,
        }

    @classmethod
    def from_json(cls, data: dict) -> "MethodResult":
        frames = data["frames"]
        return cls(
            method=data["method"],
            names=list(data["names"]),
            poses={f["name"]: np.asarray(f["c2w"], dtype=np.float64) for f in frames},
            intrinsics={
                f["name"]: Intrinsics(*f["intrinsics"][:4], int(f["intrinsics"][4]), int(f["intrinsics"][5]))
                for f in frames
            },
            reliable={f["name"]: bool(f["reliable"]) for f in frames},
            confidence={f["name"]: float(f["confidence"]) for f in frames if "confidence" in f},
            seconds=float(data["seconds"]),
            details=dict(data["details"]),
        )


class Method(Protocol):
    """A pose estimation method: `run` poses a scene's images, writing what it needs into `workdir`."""

    name: str

    def settings(self) -> dict:
        """The options that change its result; a cached result with other settings is redone."""

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        """Pose `scene.images`; `workdir` exists and may hold an interrupted earlier run."""


def run_method(method: Method, scene: Scene, folder: Path) -> tuple[MethodResult, bool]:
    """`method`'s result for `scene`, from `folder/result.json` if it is there for the same
    images and settings, else by running it (timed) and writing that file. -> (result, cached)."""
    fingerprint = {"method": method.name, "settings": method.settings(), "names": scene.names}
    marker = folder / RESULT_FILE
    if marker.is_file():
        data = json.loads(marker.read_text(encoding="utf-8"))
        if data.get("fingerprint") == fingerprint:
            return MethodResult.from_json(data), True
    folder.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    result = method.run(scene, folder)
    result.seconds = time.perf_counter() - start
    atomic_write_text(marker, json.dumps({"fingerprint": fingerprint, **result.to_json()}, indent=1) + "\n")
    return result, False


# --- the methods ------------------------------------------------------------------------------


@dataclass
class ReferenceMethod:
    """The scene's own reference poses: an upper bound for view synthesis and a check of the benchmark."""

    name: str = "reference"

    def settings(self) -> dict:
        return {}

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        if scene.reference is None:
            raise Ace0Error(f"scene {scene.name} has no reference.json, so the reference method has no poses")
        frames = scene.reference
        return MethodResult(
            self.name,
            scene.names,
            {f.name: f.c2w for f in frames},
            {f.name: f.intrinsics for f in frames},
            {f.name: True for f in frames},
        )


@dataclass
class Ace0Method:
    """ACE0 with the engine's default reconstruction config; an interrupted run resumes."""

    device: str
    """Torch device of the engine."""
    name: str = "ace0"
    depth_prior: str = "two-view"
    """The seed's depth prior (`ace0 reconstruct --depth-prior`)."""
    polish: bool = True
    """Bundle-adjust the final poses on keypoint tracks (`ace0 reconstruct --no-polish` when False)."""
    match_register: bool = False
    """Register images from keypoint matches to mapped images during the loop (`--match-register`)."""

    def settings(self) -> dict:
        extra = {"match_register": True} if self.match_register else {}  # earlier caches stay valid
        return {"device": self.device, "depth_prior": self.depth_prior, "polish": self.polish, **extra}

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        from ace0_core.checkpoint import STATE_DIR
        from ace0_core.config import ReconstructionConfig
        from ace0_core.reconstruct import run_reconstruction

        output = workdir / "reconstruction"
        resumed = (output / STATE_DIR).is_dir()
        config = ReconstructionConfig(
            device=self.device, depth_prior=self.depth_prior, polish=self.polish, match_register=self.match_register
        )
        rec = run_reconstruction(scene.images, output, config, resume=True)
        return reconstruction_result(self.name, rec, {"resumed": resumed})


def reconstruction_result(name: str, rec, details: dict) -> MethodResult:
    """An ACE0 `Reconstruction` as a method result."""
    posed = [i for i in range(len(rec)) if rec.registered[i]]
    return MethodResult(
        name,
        list(rec.names),
        poses={rec.names[i]: rec.poses[i] for i in posed},
        intrinsics={rec.names[i]: rec.intrinsics[i] for i in posed},
        reliable={rec.names[i]: bool(rec.reliable[i]) for i in posed},
        confidence={rec.names[i]: float(rec.confidence[i]) for i in posed},
        details={"reliable": int(rec.reliable.sum()), "rounds": len(rec.rounds), **details},
    )
