"""Tests of cubeseg.segmentation.dataset: photo-set validation and the sixfold augmentation."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from matplotlib.colors import hsv_to_rgb, rgb_to_hsv
from PIL import Image
from segmentation_helpers import write_photo_set

from cubeseg.segmentation.dataset import (
    GAMMA_RANGE,
    MANIFEST_COLUMNS,
    adjust_brightness,
    adjust_saturation,
    build_dataset,
)


def _read(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im).copy()


def _manifest(out: Path) -> list[dict[str, str]]:
    with open(out / "manifest.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def test_plain_dataset_copies_photos(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=4)
    out = tmp_path / "ds"
    info = build_dataset(photos, out)
    assert info["n_photos"] == 4 and info["n_images"] == 4
    rows = _manifest(out)
    assert tuple(rows[0]) == MANIFEST_COLUMNS
    assert [r["stem"] for r in rows] == ["0000", "0001", "0002", "0003"]
    for r in rows:
        src = r["source_image"]
        assert np.array_equal(
            _read(out / "images" / f"{r['stem']}.png"), _read(photos / "images" / src)
        )
        mask = _read(out / "masks" / f"{r['stem']}.png")
        assert set(np.unique(mask)) <= {0, 255}
        assert np.array_equal(mask == 255, _read(photos / "masks" / src) != 0)
        assert r["flip"] == "0" and float(r["brightness_gamma"]) == 1.0


def test_augmented_dataset_has_the_six_variants(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=3)
    out = tmp_path / "ds"
    info = build_dataset(photos, out, augment=True, seed=7)
    assert info["n_images"] == 18
    rows = _manifest(out)
    assert len(list((out / "images").iterdir())) == 18 == len(list((out / "masks").iterdir()))
    for p in range(3):
        six = rows[6 * p : 6 * p + 6]
        assert len({r["source_image"] for r in six}) == 1
        assert [int(r["flip"]) for r in six] == [0, 0, 0, 1, 1, 1]
        bg = [float(r["brightness_gamma"]) for r in six]
        sg = [float(r["saturation_gamma"]) for r in six]
        assert bg[0] == bg[2] == bg[3] == bg[5] == 1.0 and sg[0] == sg[1] == sg[3] == sg[4] == 1.0
        for g in (bg[1], sg[2], bg[4], sg[5]):
            assert GAMMA_RANGE[0] <= g <= GAMMA_RANGE[1]
        img = [_read(out / "images" / f"{r['stem']}.png") for r in six]
        msk = [_read(out / "masks" / f"{r['stem']}.png") for r in six]
        assert np.array_equal(img[3], img[0][:, ::-1])
        assert np.array_equal(msk[3], msk[0][:, ::-1])
        for k in (1, 2):
            assert np.array_equal(msk[k], msk[0])
        for k in (4, 5):
            assert np.array_equal(msk[k], msk[3])
        assert np.array_equal(img[1], adjust_brightness(img[0], bg[1]))
        assert np.array_equal(img[4], adjust_brightness(img[3], bg[4]))
        assert np.abs(img[2].astype(int) - adjust_saturation(img[0], sg[2])).max() <= 1
        assert np.abs(img[5].astype(int) - adjust_saturation(img[3], sg[5])).max() <= 1


def test_augmentation_is_deterministic_per_seed(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=2)
    build_dataset(photos, tmp_path / "a", augment=True, seed=3)
    build_dataset(photos, tmp_path / "b", augment=True, seed=3)
    build_dataset(photos, tmp_path / "c", augment=True, seed=4)
    assert _manifest(tmp_path / "a") == _manifest(tmp_path / "b")
    assert _manifest(tmp_path / "a") != _manifest(tmp_path / "c")
    for name in sorted(p.name for p in (tmp_path / "a" / "images").iterdir()):
        assert np.array_equal(
            _read(tmp_path / "a" / "images" / name), _read(tmp_path / "b" / "images" / name)
        )


def test_gamma_extremes_darken_and_brighten() -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(20, 236, (16, 16, 3), dtype=np.uint8)
    assert adjust_brightness(img, 0.6).mean() < img.mean() < adjust_brightness(img, 3.0).mean()
    s0 = rgb_to_hsv(img / 255.0)[..., 1].mean()
    assert rgb_to_hsv(adjust_saturation(img, 0.6) / 255.0)[..., 1].mean() < s0
    assert rgb_to_hsv(adjust_saturation(img, 3.0) / 255.0)[..., 1].mean() > s0


images = arrays(np.uint8, st.tuples(st.integers(1, 6), st.integers(1, 6), st.just(3)))
gammas = st.floats(0.6, 3.0)


@settings(max_examples=40, deadline=None)
@given(images, gammas, gammas)
def test_brightness_gamma_is_monotone(img: np.ndarray, g1: float, g2: float) -> None:
    lo, hi = sorted((g1, g2))
    assert np.all(adjust_brightness(img, lo) <= adjust_brightness(img, hi))
    assert np.array_equal(adjust_brightness(img, 1.0), img)


@settings(max_examples=40, deadline=None)
@given(images, gammas)
def test_saturation_gamma_keeps_value(img: np.ndarray, g: float) -> None:
    out = adjust_saturation(img, g)
    assert np.abs(out.max(axis=2).astype(int) - img.max(axis=2)).max() <= 1  # V = max(R, G, B)
    assert np.abs(adjust_saturation(img, 1.0).astype(int) - img).max() <= 1


@settings(max_examples=40, deadline=None)
@given(images, gammas)
def test_saturation_gamma_equals_hsv_round_trip(img: np.ndarray, g: float) -> None:
    hsv = rgb_to_hsv(img / 255.0)
    hsv[..., 1] **= 1.0 / g
    reference = np.rint(hsv_to_rgb(hsv) * 255.0)
    assert np.abs(adjust_saturation(img, g).astype(int) - reference).max() <= 1


def test_jpeg_photos_are_read(tmp_path: Path) -> None:
    photos = write_photo_set(tmp_path / "photos", n=2)
    src = photos / "images" / "001.png"
    Image.open(src).save(photos / "images" / "001.jpg", quality=95)
    src.unlink()
    info = build_dataset(photos, tmp_path / "ds")
    assert info["n_images"] == 2
    assert [r["source_image"] for r in _manifest(tmp_path / "ds")] == ["000.png", "001.jpg"]
