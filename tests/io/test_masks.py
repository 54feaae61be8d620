"""Masks (--masks): finding each image's mask, reading it, and one-line errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from ace0_core.common.errors import Ace0Error
from ace0_core.io.images import load_image_collection, mask_files, read_mask

WIDTH, HEIGHT = 12, 8


def save_image(path: Path) -> Path:
    Image.fromarray(np.full((HEIGHT, WIDTH, 3), 100, np.uint8)).save(path)
    return path


def disc(width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    """(H, W) bool: a disc in the middle, True inside."""
    ys, xs = np.mgrid[0:height, 0:width]
    return (xs - width / 2) ** 2 + (ys - height / 2) ** 2 < (min(width, height) / 3) ** 2


def assert_one_line(info: pytest.ExceptionInfo, *names: str) -> None:
    message = str(info.value)
    assert "\n" not in message, message
    for name in names:
        assert name in message, message


@pytest.fixture
def folders(tmp_path) -> tuple[list[Path], Path]:
    images, masks = tmp_path / "images", tmp_path / "masks"
    images.mkdir()
    masks.mkdir()
    return [save_image(images / name) for name in ("a.jpg", "b.png")], masks


def test_masks_are_found_by_stem_or_by_name(folders):
    images, masks = folders
    for name in ("a.png", "b.png.png"):  # <stem>.png, and COLMAP's <name>.png
        Image.fromarray(disc().astype(np.uint8) * 255).save(masks / name)
    assert mask_files(masks, images) == (masks / "a.png", masks / "b.png.png")


@pytest.mark.parametrize("mode", ["L", "1", "I;16", "P"])
def test_read_mask_is_true_where_white(tmp_path, mode):
    want = disc()
    path = tmp_path / "mask.png"
    if mode == "I;16":
        Image.fromarray(want.astype(np.uint16) * 65535).save(path)
    else:
        Image.fromarray(want.astype(np.uint8) * 255).convert(mode).save(path)
    with Image.open(path) as saved:
        assert saved.mode == mode
    mask = read_mask(path, (WIDTH, HEIGHT))
    assert mask.shape == (HEIGHT, WIDTH) and mask.dtype == bool
    np.testing.assert_array_equal(mask, want)


def test_missing_mask_folder_or_file_names_it(folders, tmp_path):
    images, masks = folders
    with pytest.raises(Ace0Error) as info:
        mask_files(tmp_path / "nowhere", images)
    assert_one_line(info, "nowhere", "--masks")
    Image.fromarray(disc().astype(np.uint8) * 255).save(masks / "a.png")
    with pytest.raises(Ace0Error) as info:
        mask_files(masks, images)
    assert_one_line(info, "b.png", str(masks / "b.png"))


@pytest.mark.parametrize(
    ("case", "reason"),
    [("wrong size", f"{WIDTH + 1}x{HEIGHT}"), ("three channels", "3 channels"), ("undecodable", "decode")],
)
def test_bad_mask_is_one_line_error_naming_it(tmp_path, case, reason):
    path = tmp_path / "mask.png"
    if case == "wrong size":
        Image.fromarray(disc(WIDTH + 1, HEIGHT).astype(np.uint8) * 255).save(path)
    elif case == "three channels":
        Image.fromarray(np.repeat(disc()[..., None], 3, axis=2).astype(np.uint8) * 255).save(path)
    else:
        path.write_bytes(b"not a png")
    with pytest.raises(Ace0Error) as info:
        read_mask(path, (WIDTH, HEIGHT))
    assert_one_line(info, str(path), reason)


def test_collection_checks_every_mask_before_it_starts(folders):
    images, masks = folders
    Image.fromarray(disc().astype(np.uint8) * 255).save(masks / "a.png")
    Image.fromarray(disc().astype(np.uint8) * 255).convert("RGB").save(masks / "b.png")
    with pytest.raises(Ace0Error) as info:
        load_image_collection(images, masks=masks)
    assert_one_line(info, str(masks / "b.png"), "channels")

    Image.fromarray(disc().astype(np.uint8) * 255).save(masks / "b.png")
    collection = load_image_collection(images, masks=masks)
    assert collection.masks == (masks / "a.png", masks / "b.png")
