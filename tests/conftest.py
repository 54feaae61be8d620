"""Shared fixtures: synthetic scenes rendered once per session, written to a folder, and encoded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from ace0_core.common.encoder import make_encoder
from ace0_core.common.features import EncodedImages
from ace0_core.io.images import load_image_collection, with_cameras
from benchmark.synthetic import SyntheticScene, make_scene, write_scene_folder


def pytest_configure(config):
    """Under pytest-xdist, each worker's torch uses its share of the cores: two workers each with every
    core's thread would contend for them (torch's threads spin while they wait)."""
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if workers > 1:
        threads = max(1, len(os.sched_getaffinity(0)) // workers)
        torch.set_num_threads(threads)
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))  # the commands the tests start, too


def pytest_collection_modifyitems(config, items):
    """The slow end-to-end tests first: xdist hands tests out in this order, so the long ones start
    at once and the short ones fill the gaps, instead of one long test running alone at the end."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(scope="session", autouse=True)
def precision_cache(tmp_path_factory):
    """The precision measurement is cached in a temporary folder, not in the user's ~/.cache."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("ACE0_CACHE_DIR", str(tmp_path_factory.mktemp("ace0_cache")))
        yield


@pytest.fixture(scope="session")
def synthetic_scene(tmp_path_factory):
    """`make(num_images, width, height, name="scene", **make_scene_kwargs) -> (scene, folder)`: rendered and
    written once per session for each set of arguments (folder `name`: images/*.png, reference.json)."""
    made: dict[tuple, tuple[SyntheticScene, Path]] = {}

    def make(num_images: int, width: int, height: int, name: str = "scene", **kwargs) -> tuple[SyntheticScene, Path]:
        key = (num_images, width, height, name, tuple(sorted(kwargs.items())))
        if key not in made:
            scene = make_scene(num_images, width, height, **kwargs)
            made[key] = scene, write_scene_folder(scene, tmp_path_factory.mktemp("synthetic") / name)
        return made[key]

    return make


@pytest.fixture(scope="session")
def encode():
    """`encode(folder, short_side=None, focal=None, scene=None) -> EncodedImages` of folder/images on the CPU;
    with `scene`, every image gets the scene's true camera."""

    def encode(
        folder: Path, short_side: int | None = None, focal: float | None = None, scene: SyntheticScene | None = None
    ) -> EncodedImages:
        kwargs = {} if short_side is None else {"short_side": short_side}
        collection = load_image_collection(Path(folder) / "images", focal=focal, **kwargs)
        if scene is not None:
            collection = with_cameras(collection, {name: scene.intrinsics for name in collection.names})
        return EncodedImages(collection, make_encoder("xfeat", "cpu"), "cpu")

    return encode
