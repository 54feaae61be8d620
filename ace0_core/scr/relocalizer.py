"""A trained scene model as a relocalizer: map from known poses, save, load, relocalize queries."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np
import torch

from ace0_core.common.encoder import make_encoder
from ace0_core.common.errors import Ace0Error
from ace0_core.common.features import EncodedImages
from ace0_core.io.images import ImageCollection
from ace0_core.io.result import MODEL_FILE
from ace0_core.scr.buffer import build_training_buffer
from ace0_core.scr.config import ScrConfig
from ace0_core.scr.head import SceneCoordinateHead, seeded_head
from ace0_core.scr.mapping import MappingResult, train_scene_model
from ace0_core.scr.registration import RegistrationConfig, RegistrationResult, register_images


@dataclass
class SceneModel:
    """The head plus what a query needs to use it: encoder, resolution, calibration."""

    head: SceneCoordinateHead
    encoder: str
    short_side: int
    focal_per_height: float
    """Refined focal length divided by the image height, the default for query images."""
    registration: RegistrationConfig = RegistrationConfig()

    def save(self, folder: Path) -> Path:
        """Write `folder/scene_model.pt` atomically."""
        path = Path(folder) / MODEL_FILE
        self.head.save(
            path,
            extra={
                "encoder": self.encoder,
                "short_side": self.short_side,
                "focal_per_height": self.focal_per_height,
                "register_inliers": self.registration.register_inliers,
                "reliable_inliers": self.registration.reliable_inliers,
            },
        )
        return path

    @classmethod
    def load(cls, folder: Path, device: str | torch.device = "cpu") -> "SceneModel":
        """Read a model folder (or the .pt file itself) written by `save`."""
        path = Path(folder)
        if path.is_dir():
            path = path / MODEL_FILE
        head, extra = SceneCoordinateHead.load(path, device)
        try:
            registration = replace(
                RegistrationConfig(),
                register_inliers=extra["register_inliers"],
                reliable_inliers=extra["reliable_inliers"],
            )
            return cls(head, extra["encoder"], int(extra["short_side"]), float(extra["focal_per_height"]), registration)
        except KeyError as err:
            raise Ace0Error(f"{path} lacks {err} in its metadata: re-create the model with `ace0 map`") from None


def mapping_prior_depth(poses: np.ndarray) -> float:
    """A depth for pulling invalid predictions forward: twice the spread of the cameras."""
    centres = poses[:, :3, 3]
    spread = float(np.median(np.linalg.norm(centres - centres.mean(0), axis=1)))
    return 2.0 * spread if spread > 0 else 1.0


def map_at_poses(
    buffer, c2w: np.ndarray, intrinsics: np.ndarray, preset: ScrConfig, seed: int, device="cpu", description="mapping"
) -> MappingResult:
    """A new head trained on `buffer` at the given poses (M, 4, 4) and intrinsics (M, 4), neither refined; its
    weights rounded to fp16 (`round_to_fp16`), so that its predictions are those of the saved scene model."""
    head = seeded_head(preset.head, seed, c2w[:, :3, 3].mean(0))
    config = replace(preset.mapping, refine_poses=False, refine_focal=False, seed=seed)
    result = train_scene_model(
        buffer,
        c2w,
        intrinsics,
        config,
        head=head,
        prior_depth=mapping_prior_depth(c2w),
        device=device,
        description=description,
    )
    result.head.round_to_fp16()
    return result


def map_scene(
    collection: ImageCollection,
    poses: Mapping[str, np.ndarray],
    preset: ScrConfig,
    device: str = "cpu",
    seed: int = 0,
) -> tuple[SceneModel, MappingResult]:
    """Supervised ACE: train a scene model on images with known camera-to-world poses.

    `poses` maps image names to engine poses; every image of `collection` must have one.
    The poses are taken as exact (no pose or focal refinement).
    """
    missing = [n for n in collection.names if n not in poses]
    if missing:
        raise Ace0Error(
            f"{len(missing)} images have no pose (e.g. {missing[0]}): add them to the pose file or remove them"
        )
    images = EncodedImages(collection, make_encoder("xfeat", device), device)
    indices = list(range(len(collection)))
    buffer = build_training_buffer(images, indices, preset.buffer, seed)
    c2w = np.stack([poses[n] for n in collection.names])
    intrinsics = np.stack([images.intrinsics(i).vector for i in indices])
    result = map_at_poses(buffer, c2w, intrinsics, preset, seed, device)
    k = images.intrinsics(0)
    model = SceneModel(result.head, images.encoder.name, collection.short_side, k.fy / k.height, preset.registration)
    images.cache.close()
    return model, result


def relocalize(
    model: SceneModel, collection: ImageCollection, device: str = "cpu", indices: Sequence[int] | None = None
) -> RegistrationResult:
    """Register query images against a scene model; the collection's focal lengths are used."""
    images = EncodedImages(collection, make_encoder(model.encoder, device), device)
    try:
        return register_images(
            model.head.to(device),
            images,
            range(len(collection)) if indices is None else indices,
            config=model.registration,
            description="relocalizing",
        )
    finally:
        images.cache.close()
