"""Images of a collection as the engine sees them: resized, encoded once, features cached."""

from __future__ import annotations

import shutil
import tempfile
from collections import OrderedDict
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np
import torch

from ace0_core.common.encoder import Encoder, cell_texture, crop_to_stride, image_to_tensor
from ace0_core.common.geometry import Intrinsics


class ImageSource(Protocol):
    """What the engine needs of an image collection (see `ace0_core.images.ImageCollection`)."""

    names: list[str]

    def __len__(self) -> int: ...

    def load(self, index: int) -> tuple[np.ndarray, Intrinsics]:
        """(image (H, W, 3) uint8 RGB at the network's resolution, its intrinsics)."""

    def load_mask(self, index: int) -> np.ndarray | None:
        """(H, W) bool at the network's resolution, True = pixels to use; None: every pixel (optional)."""


class FeatureCache:
    """Per-image tensors (the encoder's features, keypoint descriptors), kept in `dtype` (fp16 for
    features) up to `max_bytes` in memory, then on disk.

    Least recently used tensors move to a temporary folder (deleted with the cache), so a
    collection of any size can be registered round after round without re-encoding.
    """

    def __init__(
        self, max_bytes: int = 2 << 30, spill_dir: Path | None = None, dtype: torch.dtype = torch.float16
    ) -> None:
        self.max_bytes = max_bytes
        self.dtype = dtype
        self._memory: OrderedDict[int, torch.Tensor] = OrderedDict()
        self._bytes = 0
        self._spill_root = Path(tempfile.mkdtemp(prefix="ace0_features_", dir=spill_dir))
        self._on_disk: set[int] = set()

    def __contains__(self, index: int) -> bool:
        return index in self._memory or index in self._on_disk

    def __len__(self) -> int:
        return len(self._memory) + len(self._on_disk)

    def get(self, index: int) -> torch.Tensor:
        """The tensor of image `index` (features: (C, h, w) fp16)."""
        if index in self._memory:
            self._memory.move_to_end(index)
            return self._memory[index]
        feats = torch.load(self._spill_root / f"{index}.pt", weights_only=True)
        self._on_disk.discard(index)
        self.put(index, feats)
        return feats

    def put(self, index: int, feats: torch.Tensor) -> None:
        """Store image `index`'s tensor (kept on the CPU in the cache's dtype)."""
        feats = feats.detach().to("cpu", self.dtype).contiguous()
        if index in self._memory:
            self._bytes -= self._memory.pop(index).nbytes
        self._memory[index] = feats
        self._bytes += feats.nbytes
        while self._bytes > self.max_bytes and len(self._memory) > 1:
            old_index, old = self._memory.popitem(last=False)
            self._bytes -= old.nbytes
            torch.save(old, self._spill_root / f"{old_index}.pt")
            self._on_disk.add(old_index)

    def close(self) -> None:
        """Delete the spilled features."""
        shutil.rmtree(self._spill_root, ignore_errors=True)

    def __del__(self) -> None:
        self.close()


class EncodedImages:
    """An image source with its frozen encoder: network-resolution images and cached features.

    Images are cropped at the bottom/right to multiples of the encoder's stride, which keeps
    the pixel coordinates (and so the intrinsics) of the resized image unchanged.
    """

    def __init__(
        self,
        source: ImageSource,
        encoder: Encoder,
        device: str | torch.device = "cpu",
        cache: FeatureCache | None = None,
        texture: dict[int, np.ndarray] | None = None,
        descriptors: dict[int, np.ndarray] | None = None,
        shared: dict | None = None,
    ) -> None:
        self.source = source
        self.encoder = encoder
        self.device = torch.device(device)
        self.cache = cache if cache is not None else FeatureCache()
        self._intrinsics: dict[int, Intrinsics] = {}
        self._texture = texture if texture is not None else {}
        self._descriptors = descriptors if descriptors is not None else {}
        self._shared = shared if shared is not None else {}  # the similarity matrix, shared by with_source copies
        self._cell_masks: dict[int, np.ndarray] = self._shared.setdefault("cell masks", {})

    def with_source(self, source: ImageSource) -> "EncodedImages":
        """The same images with other intrinsics (e.g. a calibrated focal): shares the encoder and the
        feature cache, which do not depend on the intrinsics. `source` must list the same images."""
        if list(source.names) != self.names:
            raise ValueError("with_source needs the same images in the same order")
        return EncodedImages(
            source, self.encoder, self.device, self.cache, self._texture, self._descriptors, self._shared
        )

    @property
    def names(self) -> list[str]:
        return list(self.source.names)

    def __len__(self) -> int:
        return len(self.source)

    def image(self, index: int) -> tuple[np.ndarray, Intrinsics]:
        """(image (H', W', 3) cropped to the stride, intrinsics at the network resolution)."""
        image, intrinsics = self.source.load(index)
        self._intrinsics[index] = intrinsics
        return crop_to_stride(image, self.encoder.stride), intrinsics

    def intrinsics(self, index: int) -> Intrinsics:
        """Initial intrinsics of image `index` at the network resolution."""
        if index not in self._intrinsics:
            self.image(index)
        return self._intrinsics[index]

    @torch.no_grad()
    def encode(self, image: np.ndarray) -> torch.Tensor:
        """Features (C, H/8, W/8) of an (H, W, 3) uint8 image (dims multiples of the stride)."""
        return self.encoder(image_to_tensor(image, self.device))[0]

    def features(self, index: int) -> torch.Tensor:
        """Cached fp16 features (C, h, w) of the un-augmented image `index`."""
        if index not in self.cache:
            image, _ = self.image(index)
            self.cache.put(index, self.encode(image))
            self._texture.setdefault(index, cell_texture(image, self.encoder.stride))
        return self.cache.get(index)

    def descriptor(self, index: int) -> np.ndarray:
        """Unit-norm global descriptor (C,) of image `index`: the mean of its features (of the cells
        inside its mask, where it has one), cached (retrieval asks for every image's several times;
        the features may have gone to disk)."""
        if index not in self._descriptors:
            feats = self.features(index).float().flatten(1)  # (C, h * w)
            inside = torch.from_numpy(self.cell_mask(index))
            d = (feats[:, inside] if inside.any() else feats).mean(dim=1)
            self._descriptors[index] = torch.nn.functional.normalize(d, dim=0).numpy()
        return self._descriptors[index]

    def similarity(self) -> np.ndarray:
        """(N, N) cosine similarity of the global descriptors, -inf on the diagonal: computed once per
        image set (calibration, seed, two-view check and polish all retrieve by it), read-only."""
        if "similarity" not in self._shared:
            desc = np.stack([self.descriptor(i) for i in range(len(self))])
            sims = desc @ desc.T
            np.fill_diagonal(sims, -np.inf)
            sims.setflags(write=False)
            self._shared["similarity"] = sims
        return self._shared["similarity"]

    @property
    def masked(self) -> bool:
        """Whether the images come with masks (pixels outside them take part in nothing)."""
        return getattr(self.source, "masks", None) is not None

    def mask(self, index: int) -> np.ndarray | None:
        """(H', W') bool mask of image `index` cropped like `image` (True = use), or None without masks."""
        load = getattr(self.source, "load_mask", None)
        mask = load(index) if load is not None else None
        return None if mask is None else crop_to_stride(mask, self.encoder.stride)

    def cell_mask(self, index: int) -> np.ndarray:
        """(h * w,) bool, row-major: the feature cells of image `index` at least half inside its mask
        (all True without masks), cached."""
        if index not in self._cell_masks:
            mask = self.mask(index)
            if mask is None:
                self._cell_masks[index] = np.ones(len(self.texture(index)), bool)
            else:
                h, w = (side // self.encoder.stride for side in mask.shape)
                share = cv2.resize(mask.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
                self._cell_masks[index] = share.ravel() >= 0.5
        return self._cell_masks[index]

    def texture(self, index: int) -> np.ndarray:
        """Mean intensity gradient of each feature cell of image `index` (h * w,), row-major, cached."""
        if index not in self._texture:
            image, _ = self.image(index)
            self._texture[index] = cell_texture(image, self.encoder.stride)
        return self._texture[index]
