"""Benchmark scenes: a folder of images, optional reference poses, and the train/test split.

A scene folder holds `images/` and optionally:
- `reference.json`: reference poses (nerfstudio style, OpenGL camera-to-world). The reference
  counts as metric (metres, so 5 cm / 5 deg is reported) when its top level says
  `"metric": true`, or, without that key, when its `reference_source` names KITTI or TUM.
- `split.json`: the scene's own split, `{"test": [names]}` with an optional `"train"` list
  (default: every image not in "test"). Without it every 8th image by sorted name is a test
  image (the first, the ninth, ...), as in the LLFF / Mip-NeRF 360 protocol.
Test sets larger than `max_test_views` are sub-sampled evenly and deterministically.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ace0_core.common.errors import Ace0Error
from ace0_core.io.images import list_images
from ace0_core.io.poses import PosedFrame, read_transforms

REFERENCE_FILE = "reference.json"
SPLIT_FILE = "split.json"
METRIC_SOURCES = ("kitti", "tum")
"""Words in a reference's `reference_source` that mark it as metric (case-insensitive)."""


@dataclass
class Scene:
    """One benchmark scene, loaded and split."""

    name: str
    """The folder's name, the scene's key in every report."""
    folder: Path
    """The scene folder."""
    images: list[Path]
    """Image files, sorted by name."""
    reference: list[PosedFrame] | None
    """Reference poses of the images that have one, or None without reference.json."""
    reference_source: str | None
    """Where the reference comes from (the file's `reference_source`)."""
    metric: bool
    """Whether the reference is in metres."""
    train: list[str]
    """Names of the training images."""
    test: list[str]
    """Names of the test images (after sub-sampling)."""
    split_source: str
    """How the split was made: "split.json" or "every 8th"."""
    subset_of: str | None = None
    """For a subset of a scene's images (`subset_scene`), that scene's name."""

    @property
    def names(self) -> list[str]:
        return [path.name for path in self.images]

    @property
    def reference_poses(self) -> dict[str, np.ndarray]:
        """Image name -> reference camera-to-world pose (4, 4), OpenCV axes; empty without a reference."""
        return {frame.name: frame.c2w for frame in self.reference or []}


def scene_masks(scene: Scene, method: str) -> Path:
    """The scene's masks/ folder, for a method that uses it; a one-line error where the scene has none."""
    folder = scene.folder / "masks"
    if not folder.is_dir():
        raise Ace0Error(f"{method}: scene {scene.name} has no masks/ folder: leave the method out for it")
    return folder


def load_scene(folder: Path | str, test_interval: int = 8, max_test_views: int = 2000) -> Scene:
    """Read a scene folder (see the module docstring) and make its split."""
    folder = Path(folder)
    if not folder.is_dir():
        raise Ace0Error(
            f"scene {folder} is not a folder: pass scene folders that hold images/ (and optionally reference.json)"
        )
    if not (folder / "images").is_dir():
        raise Ace0Error(
            f"scene {folder} has no images/ folder: a scene is images/ plus optional reference.json and split.json"
        )
    images = list_images(folder / "images")
    names = [path.name for path in images]

    reference, source, metric = None, None, False
    if (folder / REFERENCE_FILE).is_file():
        top = json.loads((folder / REFERENCE_FILE).read_text(encoding="utf-8"))
        known = set(names)
        reference = [frame for frame in read_transforms(folder / REFERENCE_FILE) if frame.name in known] or None
        source = top.get("reference_source")
        metric = bool(top["metric"]) if "metric" in top else is_metric_source(source)

    if (folder / SPLIT_FILE).is_file():
        train, test = read_split(folder / SPLIT_FILE, names)
        split_source = SPLIT_FILE
    else:
        train, test = interval_split(names, test_interval)
        split_source = f"every {_ordinal(test_interval)}"
    return Scene(
        folder.name,
        folder,
        images,
        reference,
        source,
        metric,
        train,
        subsample_evenly(test, max_test_views),
        split_source,
    )


def subset_scene(scene: Scene, size: int, test_interval: int = 8, max_test_views: int = 2000) -> Scene:
    """`size` of the scene's images, evenly spaced over the names (sorted, first and last kept), as
    a scene of its own named `<scene>@<size>`: its reference and split cover only those images."""
    if not 2 <= size <= len(scene.images):
        raise Ace0Error(
            f"size {size} for scene {scene.name}, which has {len(scene.images)} images: "
            f"pass sizes from 2 to {len(scene.images)}"
        )
    picks = np.round(np.linspace(0, len(scene.images) - 1, size)).astype(int)
    images = [scene.images[i] for i in picks]
    kept = {path.name for path in images}
    reference = None
    if scene.reference:
        reference = [frame for frame in scene.reference if frame.name in kept] or None
    train, test = interval_split(sorted(kept), test_interval)
    return Scene(
        f"{scene.name}@{size}",
        scene.folder,
        images,
        reference,
        scene.reference_source,
        scene.metric,
        train,
        subsample_evenly(test, max_test_views),
        f"every {_ordinal(test_interval)} of the subset",
        subset_of=scene.name,
    )


def is_metric_source(source: str | None) -> bool:
    """Whether a `reference_source` names a metric ground truth (KITTI, TUM)."""
    return source is not None and any(word in source.lower() for word in METRIC_SOURCES)


def interval_split(names: list[str], interval: int = 8) -> tuple[list[str], list[str]]:
    """(train, test): every `interval`-th name of the sorted names is a test name, starting with the first."""
    if interval < 2:
        raise Ace0Error(f"the test interval {interval} leaves no training images: pass an interval of at least 2")
    ordered = sorted(names)
    return [n for i, n in enumerate(ordered) if i % interval], ordered[::interval]


def read_split(path: Path, names: list[str]) -> tuple[list[str], list[str]]:
    """(train, test) from a split.json: "test" names, "train" names (default: all others)."""
    data = json.loads(path.read_text(encoding="utf-8"))
    if not isinstance(data, dict) or not isinstance(data.get("test"), list):
        raise Ace0Error(f'{path} has no "test" list: write {{"test": [image names], "train": [optional]}}')
    test = sorted(data["test"])
    train = sorted(data["train"]) if "train" in data else [n for n in sorted(names) if n not in set(test)]
    unknown = sorted(set(train + test) - set(names))
    if unknown:
        raise Ace0Error(f"{path} names images that are not in images/: {', '.join(unknown[:5])}; fix the split file")
    if set(train) & set(test):
        raise Ace0Error(f"{path} has images in both train and test: {', '.join(sorted(set(train) & set(test))[:5])}")
    return train, test


def _ordinal(n: int) -> str:
    """8 -> "8th", 2 -> "2nd", 11 -> "11th"."""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def subsample_evenly(names: list[str], max_count: int) -> list[str]:
    """At most `max_count` of `names`, spread evenly over the list (first and last kept)."""
    if len(names) <= max_count:
        return list(names)
    picks = np.round(np.linspace(0, len(names) - 1, max_count)).astype(int)
    return [names[i] for i in picks]
