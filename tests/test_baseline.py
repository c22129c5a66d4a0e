"""Tests of the colour-only baseline on a separable toy colour set."""

from __future__ import annotations

import math

import numpy as np
import pytest
import zarr
from evaluate_helpers import standard_scene, write_faces
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from PIL import Image

from cubeseg.errors import ConfigError, FormatError, PhotoSetError
from cubeseg.evaluation.evaluate import evaluate_scan
from cubeseg.evaluation.metrics import image_iou
from cubeseg.segmentation.baseline import (
    BASELINE_DATASET,
    BASELINE_ENCODER,
    color_bin_index,
    load_color_baseline,
    predict_color_baseline,
    train_color_baseline,
)


def _toy_image(rng, h, w):
    """Green noisy background with red vertical stems; returns (rgb, mask)."""
    rgb = np.empty((h, w, 3), dtype=np.uint8)
    rgb[..., 0] = rng.integers(0, 70, (h, w))
    rgb[..., 1] = rng.integers(110, 220, (h, w))
    rgb[..., 2] = rng.integers(0, 70, (h, w))
    mask = np.zeros((h, w), dtype=bool)
    for _ in range(2):
        c = int(rng.integers(0, w - 6))
        mask[:, c : c + int(rng.integers(2, 6))] = True
    n = int(mask.sum())
    rgb[mask] = np.column_stack(
        [rng.integers(150, 240, n), rng.integers(10, 70, n), rng.integers(10, 70, n)]
    )
    return rgb, mask


@pytest.fixture
def photo_set(tmp_path):
    rng = np.random.default_rng(3)
    root = tmp_path / "photos"
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for i in range(4):
        rgb, mask = _toy_image(rng, 40, 60)
        Image.fromarray(rgb).save(root / "images" / f"{i:03d}.png")
        Image.fromarray((mask * 255).astype(np.uint8)).save(root / "masks" / f"{i:03d}.png")
    return root


def _faces(tmp_path, rng, v=1, f=2, s=16):
    rgb = np.empty((v, f, s, s, 3), dtype=np.uint8)
    gt = np.empty((v, f, s, s), dtype=np.uint8)
    for i in range(v):
        for j in range(f):
            img, mask = _toy_image(rng, s, s)
            rgb[i, j], gt[i, j] = img, mask
    point_index = np.arange(v * f * s * s, dtype=np.int64).reshape(v, f, s, s)
    point_index[:, :, :2, :] = -1  # top rows empty
    rgb[:, :, :2, :] = 0
    gt[:, :, :2, :] = 0
    path = write_faces(tmp_path / "faces.zarr", point_index, gt_mask=gt, rgb=rgb, scan="toy")
    return path, gt, point_index


def test_learns_separable_colours(tmp_path, photo_set):
    # 8 levels per channel: the 9,600 toy pixels fill the histogram's colour regions
    model = tmp_path / "models" / "color_baseline.npz"
    summary = train_color_baseline(photo_set, model, bins=8)
    assert summary["n_images"] == 4
    assert summary["n_pixels"] == 4 * 40 * 60
    assert 0 < summary["stem_fraction"] < 0.5
    assert summary["train_iou"] > 0.95
    prob, bins = load_color_baseline(model)
    assert bins == 8 and prob.shape == (8**3,) and prob.dtype == np.float32
    # unseen colours (pure blue) fall back to the stem prior, not to 0.5
    blue = color_bin_index(np.array([0, 0, 255], dtype=np.uint8), 8)
    assert prob[blue] == pytest.approx(summary["stem_fraction"], rel=1e-5)

    faces, gt, point_index = _faces(tmp_path, np.random.default_rng(11))
    out = tmp_path / "pred" / "toy.zarr"
    info = predict_color_baseline(model, faces, out)
    assert info["images"] == 2
    assert info["pixels"] == int((point_index >= 0).sum())
    root = zarr.open_group(str(out), mode="r")
    p = root["prob"][...]
    assert p.dtype == np.float32 and p.shape == gt.shape
    assert np.array_equal(np.isnan(p), point_index == -1)
    assert root.attrs["dataset"] == BASELINE_DATASET
    assert root.attrs["encoder"] == BASELINE_ENCODER
    assert root.attrs["faces"] == ["px", "py"]
    assert root.attrs["face_size"] == 16 and root.attrs["scan"] == "toy"
    for j in range(2):
        iou = image_iou(p[0, j], gt[0, j], point_index[0, j])[0]
        assert iou > 0.9


def test_predictions_store_is_evaluable(tmp_path, photo_set):
    model, out = tmp_path / "m.npz", tmp_path / "p.zarr"
    train_color_baseline(photo_set, model, bins=8)
    faces, _, _ = _faces(tmp_path, np.random.default_rng(5))
    predict_color_baseline(model, faces, out)
    laz = standard_scene().write(tmp_path / "s.laz")
    row, table = evaluate_scan(laz, faces, out, dataset=BASELINE_DATASET, scan="toy")
    assert len(table) == 2 and (table["iou"] > 0.9).all()
    assert row["image_iou_min"] > 0.9


def test_training_is_deterministic(tmp_path, photo_set):
    train_color_baseline(photo_set, tmp_path / "a.npz")
    train_color_baseline(photo_set, tmp_path / "b.npz")
    a, b = np.load(tmp_path / "a.npz"), np.load(tmp_path / "b.npz")
    for key in ("stem_counts", "other_counts", "prob"):
        assert np.array_equal(a[key], b[key])
    assert int(a["stem_counts"].sum() + a["other_counts"].sum()) == 4 * 40 * 60


@settings(max_examples=40, deadline=None)
@given(
    arrays(np.uint8, (5, 3), elements=st.integers(0, 255)),
    st.sampled_from([1, 2, 7, 32, 100, 256]),
)
def test_bin_index_in_range_and_monotone(rgb, bins):
    idx = color_bin_index(rgb, bins)
    assert ((idx >= 0) & (idx < bins**3)).all()
    brighter = rgb.copy()
    brighter[:, 0] = np.maximum(rgb[:, 0], 200)
    assert (color_bin_index(brighter, bins) >= idx).all()


def test_photo_set_errors(tmp_path, photo_set):
    (photo_set / "masks" / "002.png").unlink()
    with pytest.raises(PhotoSetError, match=r"002\.png' has no mask \(1 photo\(s\) without mask"):
        train_color_baseline(photo_set, tmp_path / "m.npz")
    Image.fromarray(np.zeros((10, 10), dtype=np.uint8)).save(photo_set / "masks" / "002.png")
    with pytest.raises(PhotoSetError, match="masks must have the size of their photo"):
        train_color_baseline(photo_set, tmp_path / "m.npz")
    with pytest.raises(PhotoSetError, match="a photo set needs images/ .* and masks/"):
        train_color_baseline(tmp_path / "nowhere", tmp_path / "m.npz")
    with pytest.raises(ConfigError, match="bins must be an integer in 1..256"):
        train_color_baseline(photo_set, tmp_path / "m.npz", bins=0)
    assert not (tmp_path / "m.npz").exists()


def test_bad_model_and_faces(tmp_path, photo_set):
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(FormatError, match="not a cubeseg colour baseline"):
        load_color_baseline(tmp_path / "other.npz")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(FormatError, match="cannot read the colour baseline"):
        load_color_baseline(tmp_path / "junk.npz")
    model = tmp_path / "m.npz"
    train_color_baseline(photo_set, model, bins=8)
    root = zarr.open_group(str(tmp_path / "f.zarr"), mode="w", zarr_format=3)
    root.create_array("point_index", data=np.zeros((1, 1, 4, 4), dtype=np.int64))
    with pytest.raises(FormatError, match=r"f\.zarr: array\(s\) 'rgb' missing"):
        predict_color_baseline(model, tmp_path / "f.zarr", tmp_path / "p.zarr")
    assert not (tmp_path / "p.zarr").exists()
    assert math.isfinite(np.load(model)["prior"])
