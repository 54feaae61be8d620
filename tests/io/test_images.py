"""Image listing, decoding and the initial cameras, on files generated in tmp_path."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from ace0_core.common.errors import Ace0Error
from ace0_core.common.geometry import default_focal
from ace0_core.io.images import list_images, load_image_collection, read_image

EXIF_ORIENTATION = 0x0112


def save_rgb(path: Path, width: int = 8, height: int = 6, value: int = 100) -> Path:
    Image.fromarray(np.full((height, width, 3), value, np.uint8)).save(path)
    return path


def random_rgb(height: int, width: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)


# --- decoding -------------------------------------------------------------------------------


def test_exif_orientation_6_is_rotated_clockwise(tmp_path):
    stored = random_rgb(4, 6)  # (H, W) = (4, 6) as stored in the file
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = 6  # "rotate 90 degrees clockwise to display"
    path = tmp_path / "rotated.png"
    Image.fromarray(stored).save(path, exif=exif)

    shown = read_image(path)
    assert shown.shape == (6, 4, 3)
    np.testing.assert_array_equal(shown, np.rot90(stored, k=-1))

    collection = load_image_collection([path, save_rgb(tmp_path / "other.png")])
    assert collection.sizes[0] == (4, 6)  # (width, height) after orientation


def test_exif_orientation_in_jpeg(tmp_path):
    stored = np.zeros((32, 64, 3), np.uint8)
    stored[:, :32] = 255  # left half white
    exif = Image.Exif()
    exif[EXIF_ORIENTATION] = 6
    path = tmp_path / "rotated.jpg"
    Image.fromarray(stored).save(path, exif=exif, quality=95)

    shown = read_image(path).astype(int)
    assert shown.shape == (64, 32, 3)
    # Rotated clockwise, the stored left half becomes the top half.
    assert shown[:24].mean() > 240 and shown[40:].mean() < 15


def test_grayscale_becomes_equal_channels(tmp_path):
    grey = np.arange(48, dtype=np.uint8).reshape(6, 8) * 5
    path = tmp_path / "grey.png"
    Image.fromarray(grey, mode="L").save(path)
    rgb = read_image(path)
    assert rgb.shape == (6, 8, 3) and rgb.dtype == np.uint8
    for channel in range(3):
        np.testing.assert_array_equal(rgb[..., channel], grey)


@pytest.mark.parametrize("suffix", [".png", ".tif"])
def test_16_bit_grey_is_scaled_not_clipped(tmp_path, suffix):
    values = np.array([[0, 1000, 32768, 65535]], np.uint16)
    path = tmp_path / f"deep{suffix}"
    cv2.imwrite(str(path), values)
    with Image.open(path) as img:
        assert img.mode.startswith("I")  # the 16-bit path is the one exercised
    rgb = read_image(path)
    assert rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, :, 0], [0, 4, 128, 255])
    np.testing.assert_array_equal(rgb[..., 0], rgb[..., 2])


def test_16_bit_rgb_keeps_its_range(tmp_path):
    rgb16 = np.zeros((1, 3, 3), np.uint16)
    rgb16[0, :, 0] = [0, 32768, 65535]
    path = tmp_path / "deep_rgb.png"
    cv2.imwrite(str(path), rgb16[..., ::-1])  # cv2 writes BGR
    rgb = read_image(path).astype(int)
    np.testing.assert_allclose(rgb[0, :, 0], [0, 128, 255], atol=1)
    np.testing.assert_array_equal(rgb[0, :, 1:], 0)


def test_alpha_and_palette_become_rgb(tmp_path):
    rgba = np.zeros((2, 2, 4), np.uint8)
    rgba[..., :3] = (10, 20, 30)
    rgba[..., 3] = [[0, 255], [128, 7]]  # colour kept whatever the opacity
    Image.fromarray(rgba, mode="RGBA").save(tmp_path / "alpha.png")
    np.testing.assert_array_equal(read_image(tmp_path / "alpha.png"), np.full((2, 2, 3), (10, 20, 30)))

    indices = np.array([[0, 1], [1, 0]], np.uint8)
    palette = Image.fromarray(indices, mode="P")
    palette.putpalette([200, 0, 0, 0, 50, 100])
    palette.save(tmp_path / "palette.png", transparency=0)  # index 0 transparent
    colours = np.array([(200, 0, 0), (0, 50, 100)])
    np.testing.assert_array_equal(read_image(tmp_path / "palette.png"), colours[indices])


def test_corrupt_and_truncated_files_name_the_file(tmp_path):
    (tmp_path / "garbage.jpg").write_bytes(b"this is not an image")
    full = tmp_path / "full.jpg"
    Image.fromarray(random_rgb(64, 64)).save(full)
    truncated = tmp_path / "truncated.jpg"
    truncated.write_bytes(full.read_bytes()[: full.stat().st_size // 2])

    for name in ("garbage.jpg", "truncated.jpg"):
        with pytest.raises(Ace0Error, match="--skip-corrupt") as info:
            read_image(tmp_path / name)
        assert name in str(info.value) and "\n" not in str(info.value)


# --- listing --------------------------------------------------------------------------------


def test_listing_is_sorted_and_case_insensitive(tmp_path):
    for name in ("b.JPG", "a.png", "c.Jpeg", "d.TIFF", "e.bmp", "f.tif"):
        save_rgb(tmp_path / name)
    (tmp_path / "notes.txt").write_text("not an image")
    (tmp_path / "._a.png").write_bytes(b"macOS resource fork")
    (tmp_path / "sub").mkdir()
    save_rgb(tmp_path / "sub" / "nested.png")

    names = [p.name for p in list_images(tmp_path)]
    assert names == ["a.png", "b.JPG", "c.Jpeg", "d.TIFF", "e.bmp", "f.tif"]


def test_explicit_list_keeps_its_order(tmp_path):
    paths = [save_rgb(tmp_path / "z.png"), save_rgb(tmp_path / "a.png")]
    assert list_images(paths) == paths
    assert load_image_collection(paths).names == ["z.png", "a.png"]


def test_listing_errors(tmp_path):
    with pytest.raises(Ace0Error, match="does not exist: pass --images/--data"):
        list_images(tmp_path / "missing")
    single = save_rgb(tmp_path / "only.png")
    with pytest.raises(Ace0Error, match="is not a folder"):
        list_images(single)
    with pytest.raises(Ace0Error, match="at least 2"):
        list_images(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "readme.txt").write_text("no images here")
    with pytest.raises(Ace0Error, match=r"no images in .*\.jpg, \.jpeg, \.png"):
        list_images(empty)
    other = tmp_path / "elsewhere"
    other.mkdir()
    with pytest.raises(Ace0Error, match="names must be unique"):
        list_images([single, save_rgb(other / "only.png")])
    with pytest.raises(Ace0Error, match="is not an image"):
        list_images([single, empty / "readme.txt"])


# --- the collection -------------------------------------------------------------------------


def test_corrupt_file_stops_the_scan_or_is_skipped(tmp_path, caplog):
    for name in ("a.png", "b.png", "d.png"):
        save_rgb(tmp_path / name)
    (tmp_path / "c.png").write_bytes(b"\x89PNG broken")

    with pytest.raises(Ace0Error, match="c.png"):
        load_image_collection(tmp_path)

    with caplog.at_level(logging.WARNING, logger="ace0_core.io.images"):
        collection = load_image_collection(tmp_path, skip_corrupt=True)
    assert collection.names == ["a.png", "b.png", "d.png"]
    assert [p.name for p in collection.skipped] == ["c.png"]
    assert "c.png" in caplog.text

    (tmp_path / "b.png").write_bytes(b"broken too")
    (tmp_path / "d.png").write_bytes(b"broken too")
    with pytest.raises(Ace0Error, match="only 1 readable"):
        load_image_collection(tmp_path, skip_corrupt=True)


def test_resize_and_intrinsics(tmp_path):
    Image.fromarray(random_rgb(960, 1280)).save(tmp_path / "big.png")
    Image.fromarray(random_rgb(300, 500)).save(tmp_path / "small.png")
    collection = load_image_collection(tmp_path, short_side=480)
    assert collection.names == ["big.png", "small.png"]
    assert collection.sizes == ((1280, 960), (500, 300))
    assert len(collection) == 2

    original = collection.intrinsics(0)
    assert (original.width, original.height) == (1280, 960)
    assert original.fx == original.fy == pytest.approx(default_focal(1280, 960))
    assert (original.cx, original.cy) == (640.0, 480.0)

    image, intrinsics = collection.load(0)
    assert image.shape == (480, 640, 3) and image.dtype == np.uint8
    assert (intrinsics.width, intrinsics.height) == (640, 480)
    assert intrinsics.fx == pytest.approx(original.fx / 2)
    assert (intrinsics.cx, intrinsics.cy) == (320.0, 240.0)
    assert intrinsics == collection.resized_intrinsics(0)

    # Enlarged, width rounded: 500 * 480 / 300 = 800.
    image, intrinsics = collection.load(1)
    assert image.shape == (480, 800, 3)
    assert intrinsics.fx == pytest.approx(default_focal(500, 300) * 480 / 300)


def test_resize_rounds_the_width(tmp_path):
    for name in ("a.png", "b.png"):
        Image.fromarray(random_rgb(100, 333)).save(tmp_path / name)
    image, intrinsics = load_image_collection(tmp_path, short_side=48).load(0)
    assert image.shape == (48, 160, 3)  # 333 * 0.48 = 159.84
    assert intrinsics.width == 160


def test_resize_averages_when_shrinking(tmp_path):
    checker = np.indices((64, 64)).sum(axis=0) % 2 * 255
    for name in ("a.png", "b.png"):
        Image.fromarray(np.repeat(checker[..., None], 3, 2).astype(np.uint8)).save(tmp_path / name)
    image, _ = load_image_collection(tmp_path, short_side=16).load(0)
    np.testing.assert_allclose(image, 127.5, atol=1)  # area averaging, no aliasing


def test_mixed_sizes_get_their_own_intrinsics(tmp_path):
    save_rgb(tmp_path / "landscape.png", width=400, height=300)
    save_rgb(tmp_path / "portrait.png", width=300, height=400)
    save_rgb(tmp_path / "wide.png", width=800, height=200)
    collection = load_image_collection(tmp_path, short_side=100)
    for i, (width, height) in enumerate(collection.sizes):
        assert collection.intrinsics(i).fx == pytest.approx(default_focal(width, height))
        image, intrinsics = collection.load(i)
        scale = 100 / min(width, height)  # the shorter side becomes 100 px
        new_width, new_height = round(width * scale), round(height * scale)
        assert image.shape[:2] == (new_height, new_width)
        # x and y scale separately, as the rounded side changes the aspect slightly.
        assert intrinsics.fx == pytest.approx(default_focal(width, height) * new_width / width)
        assert intrinsics.fy == pytest.approx(default_focal(width, height) * new_height / height)
        assert intrinsics.cx == pytest.approx(image.shape[1] / 2)


def test_given_focal_is_in_original_pixels(tmp_path):
    save_rgb(tmp_path / "a.png", width=400, height=300)
    save_rgb(tmp_path / "b.png", width=800, height=600)
    collection = load_image_collection(tmp_path, short_side=150, focal=500.0)
    assert collection.intrinsics(0).fx == collection.intrinsics(1).fx == 500.0
    assert collection.load(0)[1].fx == pytest.approx(250.0)
    assert collection.load(1)[1].fx == pytest.approx(125.0)
    with pytest.raises(Ace0Error, match="not positive"):
        load_image_collection(tmp_path, focal=-1.0)
