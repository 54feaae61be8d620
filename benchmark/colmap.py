"""COLMAP through pycolmap: SIFT, matching, a mapper, one SIMPLE_RADIAL camera (COLMAP's default
model: a focal and one radial distortion term, as ACE0's polish refines them).

`colmap` runs pycolmap's defaults: exhaustive matching and the incremental mapper.
`colmap-fast` stands for the paper's faster COLMAP variant and uses COLMAP's own "low quality"
settings (`OptionManager::ModifyForLowQuality`) for the steps we run: SIFT on images of at most
1000 px with at most 2048 features, and a mapper with half the bundle adjustment iterations
(local 12, global 25), global bundle adjustment 1.2x less often and at most 2 global
refinements; matching exhaustive.
The choices a user makes for large collections:
- `colmap-sequential`: sequential matching (each image with the next 10 by sorted name and
  with quadratically spaced ones beyond, `pycolmap.match_sequential`), for video and ordered
  captures, then the incremental mapper. Loop detection is off: it needs a vocabulary tree
  file, which COLMAP downloads, and this benchmark must run offline.
- `colmap-global`: exhaustive matching, then COLMAP's global mapper (formerly GLOMAP,
  `pycolmap.global_mapping`: rotation averaging and global positioning, then bundle adjustment).
- `colmap-sequential-global`: sequential matching, then the global mapper.
- `colmap-masks`: pycolmap's defaults with the scene's `masks/` (COLMAP's image reader extracts no
  features where a mask is black), the baseline of `ace0-masks`.

Only the largest model counts. A pose's confidence is the number of 3D points its image
observes; every registered image is reliable.
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ace0_core.common.errors import Ace0Error
from ace0_core.io.images import mask_files
from ace0_core.io.poses import read_colmap_model
from ace0_core.sfm.colmap_extend import linked_masks, quiet_colmap, threaded
from benchmark.methods import MethodResult, reconstruction_result, sparse_depth
from benchmark.scenes import Scene, scene_masks

SEED = 0
"""COLMAP's random seed, so that a rerun gives the same model."""
CAMERA_MODEL = "SIMPLE_RADIAL"
"""One shared camera of this model (COLMAP's default)."""
SEQUENTIAL_OVERLAP = 10
"""Sequential matching: each image with this many following images (and quadratically spaced ones)."""


@dataclass
class ColmapMethod:
    """pycolmap's SfM; `fast` selects the quicker settings of the module docstring."""

    name: str
    fast: bool = False
    matching: str = "exhaustive"
    """"exhaustive" (every pair) or "sequential" (neighbours by sorted name)."""
    mapper: str = "incremental"
    """"incremental" or "global"."""
    masks: bool = False
    """Extract no SIFT features where the scene's masks/ are black."""

    def settings(self) -> dict:
        extra = {}  # only what differs from the first variant, so earlier caches stay valid
        if self.matching != "exhaustive":
            extra["matching"] = self.matching
        if self.mapper != "incremental":
            extra["mapper"] = self.mapper
        if self.masks:
            extra["masks"] = True
        return {"fast": self.fast, "pycolmap": pycolmap.__version__, "camera": CAMERA_MODEL, **extra}

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        colmap_dir = workdir / "colmap"
        shutil.rmtree(colmap_dir, ignore_errors=True)  # an interrupted run cannot be continued
        sparse = colmap_dir / "sparse"
        sparse.mkdir(parents=True)
        database = colmap_dir / "database.db"
        image_dir = scene.folder / "images"

        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = CAMERA_MODEL
        if self.masks:
            masks = mask_files(scene_masks(scene, self.name), scene.images)
            reader.mask_path = str(linked_masks(colmap_dir / "masks", masks, scene.names))
        # Every stage on the threads ACE0 gets (`threaded`), not COLMAP's default of every core.
        extraction = threaded(pycolmap.FeatureExtractionOptions())
        matching = threaded(pycolmap.FeatureMatchingOptions())
        mapping = threaded(pycolmap.IncrementalPipelineOptions())
        mapping.random_seed = SEED
        if self.fast:
            extraction.max_image_size = 1000
            extraction.sift.max_num_features = 2048
            mapping.ba_local_max_num_iterations = 12
            mapping.ba_global_max_num_iterations = 25
            mapping.ba_global_frames_ratio *= 1.2
            mapping.ba_global_points_ratio *= 1.2
            mapping.ba_global_max_refinements = 2

        with quiet_colmap():
            pycolmap.extract_features(
                database,
                image_dir,
                image_names=scene.names,
                camera_mode=pycolmap.CameraMode.SINGLE,
                reader_options=reader,
                extraction_options=extraction,
            )
            if self.matching == "sequential":
                pairing = pycolmap.SequentialPairingOptions()
                pairing.overlap = SEQUENTIAL_OVERLAP
                pycolmap.match_sequential(database, matching_options=matching, pairing_options=pairing)
            else:
                pycolmap.match_exhaustive(database, matching_options=matching)
            if self.mapper == "global":
                options = threaded(pycolmap.GlobalPipelineOptions())
                options.random_seed = SEED
                models = pycolmap.global_mapping(database, image_dir, sparse, options=options)
            else:
                models = pycolmap.incremental_mapping(database, image_dir, sparse, options=mapping)

        details = {
            "models": len(models),
            "model_sizes": sorted((m.num_reg_images() for m in models.values()), reverse=True),
        }
        if not models:
            return MethodResult(self.name, scene.names, {}, {}, {}, details=details)
        index, model = max(models.items(), key=lambda item: item[1].num_reg_images())
        frames = read_colmap_model(sparse / str(index))
        observed = {model.image(i).name: model.image(i).num_points3D for i in model.reg_image_ids()}
        poses = {f.name: f.c2w for f in frames}
        intrinsics = {f.name: f.intrinsics for f in frames}
        reliable = {f.name: True for f in frames}
        points = np.array([point.xyz for point in model.points3D.values()]).reshape(-1, 3)
        return MethodResult(
            self.name,
            scene.names,
            poses=poses,
            intrinsics=intrinsics,
            reliable=reliable,
            confidence={f.name: float(observed[f.file_path]) for f in frames},
            details={
                **details,
                "model": str(sparse / str(index)),
                "points3D": model.num_points3D(),
                "sparse_depth": sparse_depth(points, poses, intrinsics, reliable),
            },
            radial=frames[0].radial,
        )


@dataclass
class SparseColmapAce0Method:
    """The paper's "Sparse COLMAP + ACE0": COLMAP on every `every`-th image (by sorted name), then
    ACE0 `--init-from` that model with all images (the model's poses and focal kept as anchors)."""

    device: str
    """Torch device of the engine."""
    every: int = 3
    """COLMAP sees every this-many-th image."""
    name: str = "sparse-colmap-ace0"

    def settings(self) -> dict:
        return {"device": self.device, "every": self.every}

    def run(self, scene: Scene, workdir: Path) -> MethodResult:
        from ace0_core.checkpoint import STATE_DIR
        from ace0_core.config import ReconstructionConfig
        from ace0_core.reconstruct import run_reconstruction

        subset = dataclasses.replace(scene, images=scene.images[:: self.every])
        start = time.perf_counter()
        sparse = ColmapMethod("colmap", fast=False).run(subset, workdir / "sparse_colmap")
        colmap_s = time.perf_counter() - start
        if len(sparse.poses) < 2:
            raise Ace0Error(
                f"scene {scene.name}: COLMAP posed {len(sparse.poses)} of its {len(subset.images)} "
                f"images (every {self.every}th), too few to start ACE0 from"
            )
        output = workdir / "reconstruction"
        resumed = (output / STATE_DIR).is_dir()
        rec = run_reconstruction(
            scene.images,
            output,
            ReconstructionConfig(device=self.device),
            init_from=Path(sparse.details["model"]),
            resume=True,
        )
        return reconstruction_result(
            self.name,
            rec,
            {
                "resumed": resumed,
                "colmap_images": len(subset.images),
                "colmap_posed": len(sparse.poses),
                "colmap_seconds": colmap_s,
            },
        )
