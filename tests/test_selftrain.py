"""Tests of cubeseg.segmentation.selftrain: pseudo-labels from real labelled LAZ files and
real faces stores, and a real tiny U-Net fine-tuned on them."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import laspy
import numpy as np
import pytest
import torch
import zarr
from segmentation_helpers import train_tiny_model, write_faces_store

from cubeseg.errors import ConfigError, FormatError
from cubeseg.segmentation.infer import predict_faces, predict_inputs
from cubeseg.segmentation.inputs import face_inputs
from cubeseg.segmentation.selftrain import (
    IGNORE,
    SelfTrainSettings,
    _batch,
    _load_faces,
    _student,
    masked_dice_bce_loss,
    native_bfloat16,
    pseudo_masks,
    train_selftrain,
    training_dtype,
)
from cubeseg.segmentation.train import load_model


def write_labeled(path: Path, stem_label: np.ndarray, seed: int = 0) -> Path:
    """A real LAZ with ``stem_label`` and the truth dimensions ``gt_label``, ``tree_id``."""
    rng = np.random.default_rng(seed)
    n = len(stem_label)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.array([0.001, 0.001, 0.001])
    header.add_extra_dims(
        [
            laspy.ExtraBytesParams("gt_label", np.uint8),
            laspy.ExtraBytesParams("tree_id", np.uint32),
            laspy.ExtraBytesParams("stem_label", np.uint8),
        ]
    )
    las = laspy.LasData(header)
    las.x, las.y, las.z = (rng.uniform(-10, 10, n) for _ in range(3))
    las.gt_label = rng.integers(0, 2, n).astype(np.uint8)
    las.tree_id = rng.integers(0, 30, n).astype(np.uint32)
    las.stem_label = stem_label.astype(np.uint8)
    las.write(str(path))
    return path


def write_bar_faces(path: Path, size: int = 16) -> np.ndarray:
    """A one-face store whose pixel (r, c) shows point r * size + c; row 0 is empty."""
    index = np.arange(size * size, dtype=np.int64).reshape(1, 1, size, size)
    index[0, 0, 0] = -1
    g = zarr.open_group(str(path), mode="w", zarr_format=3)
    g.create_array("point_index", data=index, chunks=(1, 1, size, size))
    g.create_array("rgb", data=np.zeros((1, 1, size, size, 3), np.uint8))
    g.attrs.update({"faces": ["px"], "n_points": size * size})
    return index


@pytest.fixture(scope="module")
def teacher(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_tiny_model(tmp_path_factory.mktemp("teacher"), "teacher.pt", photo_seed=3)


def test_pseudo_masks_take_the_nearest_points_label(tmp_path: Path) -> None:
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=32)
    index = arrays["point_index"]
    labels = (np.random.default_rng(1).random(index.size) < 0.3).astype(np.uint8)
    write_labeled(tmp_path / "l.laz", labels)
    masks = pseudo_masks(tmp_path / "l.laz", tmp_path / "f.zarr", border_px=0)
    seen = index >= 0
    np.testing.assert_array_equal(masks[seen], labels[index[seen]])
    assert (masks[~seen] == IGNORE).all()


def test_far_pixels_are_ignored_with_max_range(tmp_path: Path) -> None:
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=32)
    index = arrays["point_index"]
    depth = np.asarray(zarr.open_group(str(tmp_path / "f.zarr"), mode="r")["depth"])
    labels = np.zeros(index.size, np.uint8)
    write_labeled(tmp_path / "l.laz", labels)
    cut = float(np.nanmedian(depth[index >= 0]))
    masks = pseudo_masks(tmp_path / "l.laz", tmp_path / "f.zarr", max_range_m=cut)
    far = (index >= 0) & (depth > cut)
    assert far.any() and (masks[far] == IGNORE).all()
    assert (masks[(index >= 0) & (depth <= cut)] == 0).all()
    with pytest.raises(ConfigError, match="max_range_m"):
        pseudo_masks(tmp_path / "l.laz", tmp_path / "f.zarr", max_range_m=0)


def test_stem_outlines_are_ignored_on_both_sides(tmp_path: Path) -> None:
    index = write_bar_faces(tmp_path / "f.zarr")
    labels = np.zeros(16 * 16, np.uint8)
    labels.reshape(16, 16)[:, 6:10] = 1  # a stem four pixels wide
    write_labeled(tmp_path / "l.laz", labels)
    masks = pseudo_masks(tmp_path / "l.laz", tmp_path / "f.zarr", border_px=1)[0, 0]
    assert (masks[0] == IGNORE).all()  # the empty row
    rows = masks[2:14]
    assert (rows[:, [5, 6, 9, 10]] == IGNORE).all()  # one pixel each side of each outline
    assert (rows[:, 7:9] == 1).all() and (rows[:, :5] == 0).all() and (rows[:, 11:] == 0).all()
    assert index[0, 0, 3, 7] == 3 * 16 + 7


def test_pseudo_labels_never_read_the_truth(tmp_path: Path) -> None:
    """The truth dimensions of the labelled scan and the faces store's gt_mask scrambled:
    the same pseudo-labels (the DAG-level version is in test_workflow.py)."""
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=32)
    labels = (np.random.default_rng(2).random(arrays["point_index"].size) < 0.3).astype(np.uint8)
    write_labeled(tmp_path / "a.laz", labels, seed=0)
    write_labeled(tmp_path / "b.laz", labels, seed=99)  # other gt_label and tree_id
    other = np.where(np.arange(labels.size) % 7 == 0, 1 - labels, labels).astype(np.uint8)
    write_labeled(tmp_path / "c.laz", other, seed=1)
    write_labeled(tmp_path / "d.laz", other, seed=98)
    first = pseudo_masks(tmp_path / "a.laz", tmp_path / "f.zarr")
    agreed = pseudo_masks([tmp_path / "a.laz", tmp_path / "c.laz"], tmp_path / "f.zarr")
    g = zarr.open_group(str(tmp_path / "f.zarr"), mode="a")
    g.create_array("gt_mask", data=np.random.default_rng(3).integers(0, 2, first.shape, np.uint8))
    np.testing.assert_array_equal(first, pseudo_masks(tmp_path / "b.laz", tmp_path / "f.zarr"))
    np.testing.assert_array_equal(
        agreed, pseudo_masks([tmp_path / "b.laz", tmp_path / "d.laz"], tmp_path / "f.zarr")
    )


def test_two_labellers_teach_only_where_they_agree(tmp_path: Path) -> None:
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=32)
    index = arrays["point_index"]
    rng = np.random.default_rng(4)
    a = (rng.random(index.size) < 0.3).astype(np.uint8)
    b = np.where(rng.random(index.size) < 0.2, 1 - a, a).astype(np.uint8)  # a fifth flipped
    write_labeled(tmp_path / "a.laz", a, seed=0)
    write_labeled(tmp_path / "b.laz", b, seed=5)
    masks = pseudo_masks([tmp_path / "a.laz", tmp_path / "b.laz"], tmp_path / "f.zarr")
    seen = index >= 0
    la, lb = a[index[seen]], b[index[seen]]
    got = masks[seen]
    assert ((la == lb) & (la == 1)).any() and (la != lb).any()
    np.testing.assert_array_equal(got[la != lb], IGNORE)
    np.testing.assert_array_equal(got[la == lb], la[la == lb])
    assert (masks[~seen] == IGNORE).all()
    # one labeller given as a list is the labeller alone
    np.testing.assert_array_equal(
        pseudo_masks([tmp_path / "a.laz"], tmp_path / "f.zarr"),
        pseudo_masks(tmp_path / "a.laz", tmp_path / "f.zarr"),
    )
    write_labeled(tmp_path / "short.laz", np.zeros(10, np.uint8))
    with pytest.raises(FormatError, match="short.laz"):
        pseudo_masks([tmp_path / "a.laz", tmp_path / "short.laz"], tmp_path / "f.zarr")


def test_a_labelled_scan_of_another_scan_is_refused(tmp_path: Path) -> None:
    write_bar_faces(tmp_path / "f.zarr")
    write_labeled(tmp_path / "l.laz", np.zeros(100, np.uint8))
    with pytest.raises(FormatError, match="different scans"):
        pseudo_masks(tmp_path / "l.laz", tmp_path / "f.zarr")


def test_the_loss_ignores_ignored_pixels() -> None:
    gen = torch.Generator().manual_seed(0)
    target = torch.randint(0, 2, (2, 1, 8, 8), generator=gen).to(torch.uint8)
    target[:, :, :, :3] = IGNORE
    logits = torch.randn(2, 1, 8, 8, generator=gen)
    other = logits.clone()
    other[:, :, :, :3] = 50.0
    assert torch.isclose(masked_dice_bce_loss(logits, target), masked_dice_bce_loss(other, target))
    moved = logits.clone()
    moved[:, :, :, 5] += 3.0
    assert not torch.isclose(
        masked_dice_bce_loss(moved, target), masked_dice_bce_loss(logits, target)
    )


def test_the_student_starts_as_the_teacher(teacher: Path, tmp_path: Path) -> None:
    """New channels' first-layer weights are zero: with depth added, the same prediction."""
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    depth = np.asarray(zarr.open_group(str(tmp_path / "f.zarr"))["depth"])
    tmodel, _ = load_model(teacher)
    student, _ = _student(teacher, ("rgb", "depth"))
    student.eval()
    rgb, idx = arrays["rgb"][0], arrays["point_index"][0]
    want = predict_inputs(tmodel, face_inputs(rgb, idx))
    got = predict_inputs(student, face_inputs(rgb, idx, ("rgb", "depth"), depth=depth[0]))
    np.testing.assert_allclose(got, want, atol=1e-6)
    with pytest.raises(ConfigError, match="begin with the teacher"):
        _student(teacher, ("depth", "rgb"))


def test_a_self_trained_model_is_a_model_like_the_others(teacher: Path, tmp_path: Path) -> None:
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    labels = (np.random.default_rng(4).random(arrays["point_index"].size) < 0.3).astype(np.uint8)
    write_labeled(tmp_path / "l.laz", labels)
    out = train_selftrain(
        teacher, [tmp_path / "f.zarr"], [tmp_path / "l.laz"], tmp_path / "self.pt",
        settings={"steps": 3, "batch_size": 2, "crop": 32, "channels": ["rgb", "depth"]},
        name="teacher_self", log_csv=tmp_path / "self.log.csv",
    )  # fmt: skip
    assert out["n_faces"] == 2 and out["steps"] == 3
    assert out["stem_pixels"] > 0 and out["ignored_pixels"] > 0
    model, settings = load_model(tmp_path / "self.pt")
    assert settings["channels"] == ["rgb", "depth"] and settings["in_channels"] == 4
    assert settings["dataset"] == "teacher_self"
    assert settings["selftrain"]["teacher"] == str(teacher)
    predict_faces(tmp_path / "self.pt", tmp_path / "f.zarr", tmp_path / "p.zarr")
    prob = np.asarray(zarr.open_group(str(tmp_path / "p.zarr"))["prob"])
    empty = arrays["point_index"] < 0
    assert np.isnan(prob[empty]).all() and np.isfinite(prob[~empty]).all()
    assert (tmp_path / "self.log.csv").read_text().startswith("epoch,train_loss")


def test_the_checkpoint_is_the_moving_average_of_the_weights(teacher: Path, tmp_path: Path) -> None:
    """With ``ema`` the checkpoint is the average of the weights over the steps: with a
    decay of 0.99 and 5 steps it stays within 5 % of the way the last weights went from
    the teacher; with ``ema: 0`` it is the last weights, as with ``ema: null``."""
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    labels = (np.random.default_rng(6).random(arrays["point_index"].size) < 0.3).astype(np.uint8)
    write_labeled(tmp_path / "l.laz", labels)
    base = {"steps": 5, "batch_size": 2, "crop": 32, "channels": ["rgb"], "learning_rate": 1e-2}
    weights = {}
    for name, ema in (("last", None), ("zero", 0.0), ("avg", 0.99)):
        train_selftrain(teacher, [tmp_path / "f.zarr"], [tmp_path / "l.laz"],
                        tmp_path / f"{name}.pt", settings={**base, "ema": ema})  # fmt: skip
        weights[name] = torch.load(tmp_path / f"{name}.pt", weights_only=False)["state_dict"]
    start = torch.load(teacher, weights_only=False)["state_dict"]
    key = next(k for k, v in start.items() if v.is_floating_point() and v.ndim == 4)
    moved = (weights["last"][key] - start[key]).norm()
    assert moved > 0
    assert (weights["avg"][key] - start[key]).norm() < 0.05 * moved
    torch.testing.assert_close(weights["zero"][key], weights["last"][key])


def _train_one_step(teacher: Path, tmp_path: Path) -> None:
    """One step on tmp_path/f.zarr with every seventh point stem, asking for all channels."""
    labels = np.zeros(2 * 64 * 64, np.uint8)
    labels[::7] = 1
    write_labeled(tmp_path / "l.laz", labels)
    train_selftrain(
        teacher, [tmp_path / "f.zarr"], [tmp_path / "l.laz"], tmp_path / "s.pt",
        settings={"steps": 1, "batch_size": 2, "crop": 32,
                  "channels": ["rgb", "depth", "intensity"]},
    )  # fmt: skip


def test_intensity_is_left_out_when_a_scan_has_none(
    teacher: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    _train_one_step(teacher, tmp_path)
    assert load_model(tmp_path / "s.pt")[1]["channels"] == ["rgb", "depth"]
    assert "has no intensity" in caplog.text


def test_a_model_needs_the_channels_it_was_trained_on(teacher: Path, tmp_path: Path) -> None:
    """A model that takes intensity refuses a scan without it, naming the file."""
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    g = zarr.open_group(str(tmp_path / "f.zarr"), mode="a")
    shape = arrays["point_index"].shape
    g.create_array("intensity", data=np.full(shape, 0.4, np.float32))
    _train_one_step(teacher, tmp_path)
    assert load_model(tmp_path / "s.pt")[1]["channels"] == ["rgb", "depth", "intensity"]
    write_faces_store(tmp_path / "other.zarr", n_views=1, n_faces=2, size=64)
    with pytest.raises(FormatError, match=r"other\.zarr.*intensity"):
        predict_faces(tmp_path / "s.pt", tmp_path / "other.zarr", tmp_path / "p.zarr")
    assert not (tmp_path / "p.zarr").exists()


@pytest.mark.parametrize(
    "settings",
    [
        {"steps": 0},
        {"crop": 16},
        {"channels": ["depth", "rgb"]},
        {"channels": ["rgb", "x"]},
        {"precision": "float16"},
        {"max_range_m": 0},
        {"ema": 1.0},
    ],
)
def test_bad_settings_name_the_key(settings: dict) -> None:
    with pytest.raises(ConfigError, match="selftrain"):
        SelfTrainSettings.from_config(settings)


def test_precision_auto_is_bfloat16_only_where_the_processor_has_it() -> None:
    cpu = torch.device("cpu")
    assert training_dtype("float32", cpu) == torch.float32
    assert training_dtype("bfloat16", cpu) == torch.bfloat16
    native = torch.bfloat16 if native_bfloat16(cpu) else torch.float32
    assert training_dtype("auto", cpu) == native


@pytest.mark.parametrize("precision", ["float32", "bfloat16"])
def test_either_precision_trains_and_says_which(
    precision: str, teacher: Path, tmp_path: Path
) -> None:
    arrays = write_faces_store(tmp_path / "f.zarr", n_views=1, n_faces=2, size=64)
    labels = (np.random.default_rng(5).random(arrays["point_index"].size) < 0.3).astype(np.uint8)
    write_labeled(tmp_path / "l.laz", labels)
    out = train_selftrain(
        teacher, [tmp_path / "f.zarr"], [tmp_path / "l.laz"], tmp_path / "s.pt",
        settings={"steps": 2, "batch_size": 2, "crop": 32, "channels": ["rgb", "depth"],
                  "precision": precision},
    )  # fmt: skip
    assert np.isfinite(out["final_loss"])
    model, settings = load_model(tmp_path / "s.pt")
    assert settings["selftrain"]["training_dtype"] == precision
    assert all(p.dtype == torch.float32 for p in model.parameters())


def test_ring_crops_run_on_into_the_right_hand_neighbour(tmp_path: Path) -> None:
    """Two scans of 4 horizontal faces (px py nx ny) and one of 3 (no complete ring): every
    crop reads consecutive columns of the ring (px's last column, then ny's first), and a
    face outside a ring is cropped within itself."""
    stores, labeled = [], []
    for k, n_faces in enumerate((4, 4, 3)):
        arrays = write_faces_store(tmp_path / f"f{k}.zarr", n_views=2, n_faces=n_faces, size=32)
        stores.append(tmp_path / f"f{k}.zarr")
        labeled.append(write_labeled(tmp_path / f"l{k}.laz", np.zeros(arrays["point_index"].size)))
    data = _load_faces(stores, labeled, ("rgb",), border_px=0)
    # per scan and view: px -> ny, py -> px, nx -> py, ny -> nx; the 3-face scan has none
    ring = [3, 0, 1, 2]
    want = [first + r for first in (0, 4, 8, 12) for r in ring] + [-1] * 6
    np.testing.assert_array_equal(data.right, want)
    n, s = data.index.shape[:2]
    # each pixel's colour names its face and column: red = face, green = column
    data.rgb[..., 0] = np.arange(n)[:, None, None]
    data.rgb[..., 1] = np.arange(s)[None, None, :]
    cfg = SelfTrainSettings(channels=("rgb",), batch_size=64, crop=32, color_jitter=False)
    x, _ = _batch(data, cfg, np.random.default_rng(0))
    mean = np.array([0.485, 0.456, 0.406])[:, None, None]
    std = np.array([0.229, 0.224, 0.225])[:, None, None]
    codes = np.rint((x.numpy() * std + mean) * 255).astype(int)[:, :, 0, :]  # (B, 3, cols)
    crossed = 0
    for face, col in zip(codes[:, 0], codes[:, 1], strict=True):
        if col[1] != (col[0] + 1) % s:  # mirrored: read it the other way
            face, col = face[::-1], col[::-1]
        for a in range(len(col) - 1):
            if col[a] == s - 1:  # the seam: the right-hand neighbour's first column
                assert data.right[face[a]] >= 0
                assert (face[a + 1], col[a + 1]) == (data.right[face[a]], 0)
                crossed += 1
            else:
                assert (face[a + 1], col[a + 1]) == (face[a], col[a] + 1)
    assert crossed > 10
    plain = _batch(data, replace(cfg, ring_crops=False), np.random.default_rng(0))[0].numpy()
    assert np.all(np.diff(np.rint((plain * std + mean) * 255)[:, 1, 0, :], axis=-1) ** 2 == 1)
