"""The one photo-set reader: the U-Net's training sets and the colour baseline see the same set
(and refuse a broken one with the same error; build_dataset writes nothing then)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from segmentation_helpers import write_photo_set

from cubeseg.errors import PhotoSetError
from cubeseg.segmentation.baseline import train_color_baseline
from cubeseg.segmentation.dataset import build_dataset
from cubeseg.segmentation.photos import read_photo_pair, read_photo_set


def _both(photos: Path, tmp_path: Path) -> tuple[int, int]:
    """Photos the training set and the colour baseline take from one folder."""
    ds = build_dataset(photos, tmp_path / "ds")
    baseline = train_color_baseline(photos, tmp_path / "baseline.npz", bins=8)
    return ds["n_photos"], baseline["n_images"]


def test_dotfiles_and_other_files_are_skipped_by_both(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=4)
    (photos / "images" / "._000.png").write_bytes(b"\x00\x05\x16\x07 AppleDouble")
    (photos / "masks" / ".DS_Store").write_bytes(b"\x00\x00\x00\x01Bud1")
    (photos / "images" / "notes.txt").write_text("taken on 2025-05-01")
    (photos / "masks" / "sub").mkdir()
    assert [stem for stem, _, _ in read_photo_set(photos)] == ["000", "001", "002", "003"]
    assert _both(photos, tmp_path) == (4, 4)


@pytest.mark.parametrize(
    ("breakage", "match"),
    [
        ("mask_without_photo", r"mask '.*masks/009\.png' has no photo .*add images/<stem>\.png"),
        ("photo_without_mask", r"photo '.*images/002\.png' has no mask .*add masks/<stem>\.png"),
        ("same_stem", r"001\.jpg.* and .*001\.png.* have the same stem"),
        ("size", r"mask .*001\.png.* is 32x48 pixels but its photo .* is 64x48"),
        ("unreadable", r"cannot read image .*003\.png"),
        ("unreadable_mask", r"cannot read mask .*003\.png"),
        ("empty", r"holds no PNG/JPEG photo"),
        ("no_masks_dir", r"folder .*masks.* is missing"),
    ],
)
def test_both_refuse_a_broken_set_with_the_same_error(
    tmp_path: Path, breakage: str, match: str
) -> None:
    photos = write_photo_set(tmp_path / "photos", n=5)
    (photos / "images" / ".hidden.png").write_bytes(b"junk")  # never read by either
    if breakage == "mask_without_photo":
        Image.new("L", (64, 48)).save(photos / "masks" / "009.png")
    elif breakage == "photo_without_mask":
        (photos / "masks" / "002.png").unlink()
    elif breakage == "same_stem":
        Image.new("RGB", (64, 48)).save(photos / "images" / "001.jpg")
    elif breakage == "size":
        Image.new("L", (32, 48)).save(photos / "masks" / "001.png")
    elif breakage == "unreadable":
        (photos / "images" / "003.png").write_bytes(b"not a png at all")
    elif breakage == "unreadable_mask":
        (photos / "masks" / "003.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    elif breakage == "empty":
        for p in [*(photos / "images").glob("0*"), *(photos / "masks").iterdir()]:
            p.unlink()
    elif breakage == "no_masks_dir":
        for p in (photos / "masks").iterdir():
            p.unlink()
        (photos / "masks").rmdir()
    messages = []
    for build in (
        lambda: build_dataset(photos, tmp_path / "out" / "ds", augment=True),
        lambda: train_color_baseline(photos, tmp_path / "baseline.npz"),
    ):
        with pytest.raises(PhotoSetError, match=match) as info:
            build()
        messages.append(str(info.value))
    assert messages[0] == messages[1]
    # nothing is left behind (both write atomically)
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    assert not (tmp_path / "baseline.npz").exists()


def test_rgb_masks_count_any_non_zero_channel_as_stem(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=1, width=8, height=4)
    rgb_mask = np.zeros((4, 8, 3), np.uint8)
    rgb_mask[1, 2] = (0, 0, 1)  # grey level 0 after an L conversion; still stem
    rgb_mask[3, 5] = (200, 0, 0)
    Image.fromarray(rgb_mask).save(photos / "masks" / "000.png")
    ((stem, image, mask),) = read_photo_set(photos)
    rgb, stem_mask = read_photo_pair(image, mask)
    assert rgb.shape == (4, 8, 3) and rgb.dtype == np.uint8
    assert np.argwhere(stem_mask).tolist() == [[1, 2], [3, 5]]
