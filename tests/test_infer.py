"""Tests of cubeseg.segmentation.infer: prob stores from real faces Zarr stores and a real tiny U-Net."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from segmentation_helpers import train_tiny_model, write_faces_store

from cubeseg.errors import ConfigError, FormatError
from cubeseg.segmentation.infer import predict_faces, predict_images, predict_inputs
from cubeseg.segmentation.inputs import face_inputs, ring_neighbours
from cubeseg.segmentation.tone import match_tone
from cubeseg.segmentation.train import load_model


@pytest.fixture(scope="module")
def model_path(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return train_tiny_model(tmp_path_factory.mktemp("infer"), "dset.pt", photo_seed=2)


@pytest.mark.parametrize(("size", "face"), [("native", 64), ("native", 40), ("train", 48)])
def test_prob_shape_nan_mask_and_attributes(
    model_path: Path, tmp_path: Path, size: str, face: int
) -> None:
    faces = write_faces_store(tmp_path / "plot.zarr", n_views=2, n_faces=3, size=face)
    out = tmp_path / "pred" / "plot.zarr"
    info = predict_faces(model_path, tmp_path / "plot.zarr", out, size=size, batch_size=2)
    assert info["n_views"] == 2 and info["n_faces"] == 3 and info["face_size"] == face
    g = zarr.open_group(str(out), mode="r")
    prob = g["prob"][:]
    assert prob.shape == (2, 3, face, face) and prob.dtype == np.float32
    empty = faces["point_index"] == -1
    assert np.array_equal(np.isnan(prob), empty)
    assert np.all((prob[~empty] >= 0) & (prob[~empty] <= 1))
    attrs = dict(g.attrs)
    assert attrs["dataset"] == "dset" and attrs["model"] == str(model_path)
    assert attrs["encoder"] == "resnet18" and attrs["inference_size"] == size
    assert attrs["faces"] == ["px", "py", "nx"] and attrs["yaw_offsets_deg"] == [0.0, 45.0]
    assert attrs["face_size"] == face and attrs["scan"] == "plot"


def test_batches_do_not_change_probabilities(model_path: Path, tmp_path: Path) -> None:
    write_faces_store(tmp_path / "s.zarr", n_views=1, n_faces=3, size=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "a.zarr", batch_size=1)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "b.zarr", batch_size=3)
    a = zarr.open_group(str(tmp_path / "a.zarr"), mode="r")["prob"][:]
    b = zarr.open_group(str(tmp_path / "b.zarr"), mode="r")["prob"][:]
    np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("tone", ["none", "photo"])
def test_native_equals_direct_network_call(model_path: Path, tmp_path: Path, tone: str) -> None:
    """The network on the face as it is (tone none) or with the photos' tone (photo)."""
    faces = write_faces_store(tmp_path / "s.zarr", n_views=1, n_faces=1, size=64)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "p.zarr", tone=tone)
    prob = zarr.open_group(str(tmp_path / "p.zarr"), mode="r")["prob"][0, 0]
    model, settings = load_model(model_path)
    rgb = faces["rgb"][0, :1]
    if tone == "photo":
        assert len(settings["photo_tone"]) == 3
        rgb = match_tone(rgb, faces["point_index"][0, :1] < 0, settings["photo_tone"])
        assert not np.array_equal(rgb, faces["rgb"][0, :1])
    x = torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        direct = torch.sigmoid(model((x - mean) / std))[0, 0].numpy()
    ok = ~np.isnan(prob)
    np.testing.assert_allclose(prob[ok], direct[ok], atol=1e-5)


def test_unknown_size_lists_valid_ones(model_path: Path, tmp_path: Path) -> None:
    write_faces_store(tmp_path / "s.zarr", size=32)
    with pytest.raises(ConfigError, match=r"unknown value 'full'.*\['native', 'train'\]"):
        predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "p.zarr", size="full")
    with pytest.raises(ConfigError, match="native"):
        predict_images(torch.nn.Identity(), np.zeros((1, 32, 32, 3), np.uint8), size="x")
    with pytest.raises(ConfigError, match=r"inference.tone: unknown value 'auto'"):
        predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "p.zarr", tone="auto")
    assert not (tmp_path / "p.zarr").exists()


def test_faces_store_without_rgb_is_refused(model_path: Path, tmp_path: Path) -> None:
    g = zarr.open_group(str(tmp_path / "bad.zarr"), mode="w", zarr_format=3)
    g.create_array("point_index", data=np.zeros((1, 1, 8, 8), np.int64))
    with pytest.raises(
        FormatError,
        match=r"bad\.zarr: array\(s\) 'rgb' missing \(found point_index\); expected a faces store",
    ):
        predict_faces(model_path, tmp_path / "bad.zarr", tmp_path / "p.zarr")
    assert not (tmp_path / "p.zarr").exists()


def test_flip_is_the_mean_with_the_mirrored_face(model_path: Path, tmp_path: Path) -> None:
    """inference.flip: prob is the mean of the face's and its mirror image's prediction."""
    faces = write_faces_store(tmp_path / "s.zarr", n_views=1, n_faces=2, size=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "plain.zarr")
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "flip.zarr", flip=True)
    mirrored = tmp_path / "m.zarr"
    src = zarr.open_group(str(tmp_path / "s.zarr"), mode="r")
    g = zarr.open_group(str(mirrored), mode="w", zarr_format=3)
    for name in src.array_keys():
        a = src[name][...]
        if name in ("rgb", "point_index"):
            a = np.ascontiguousarray(a[:, :, :, ::-1])
        g.create_array(name, data=a)
    g.attrs.update(dict(src.attrs))
    predict_faces(model_path, mirrored, tmp_path / "mp.zarr")
    plain = zarr.open_group(str(tmp_path / "plain.zarr"), mode="r")["prob"][:]
    flip = zarr.open_group(str(tmp_path / "flip.zarr"), mode="r")["prob"][:]
    back = zarr.open_group(str(tmp_path / "mp.zarr"), mode="r")["prob"][:][:, :, :, ::-1]
    ok = faces["point_index"] >= 0
    np.testing.assert_allclose(flip[ok], 0.5 * (plain[ok] + back[ok]), atol=1e-5)
    assert not np.allclose(flip[ok], plain[ok])


def test_ring_neighbours_of_cube_faces_and_panorama_tiles() -> None:
    """px's right edge meets ny's left edge, and so on round the ring; no complete ring, no
    neighbours."""
    assert ring_neighbours(["px", "py", "nx", "ny"]) == [(1, 3), (2, 0), (3, 1), (0, 2)]
    assert ring_neighbours(["nx", "px", "ny", "py", "pz"])[:2] == [(2, 3), (3, 2)]
    assert ring_neighbours(["nx", "px", "ny", "py", "pz"])[4] is None
    assert ring_neighbours(["px", "py", "nx"]) == [None, None, None]
    assert ring_neighbours(["az0", "az90", "az180", "az270"])[0] == (1, 3)


def test_a_ring_face_is_predicted_with_its_neighbours_edges_beside_it(
    model_path: Path, tmp_path: Path
) -> None:
    """inference.context_px: each of the four horizontal faces is the middle of a strip of
    its left neighbour's last columns, itself and its right neighbour's first columns."""
    faces = write_faces_store(tmp_path / "s.zarr", n_views=1, n_faces=4, size=64)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "c.zarr", context_px=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "a.zarr", context_px=0)
    got = zarr.open_group(str(tmp_path / "c.zarr"), mode="r")["prob"][0]
    alone = zarr.open_group(str(tmp_path / "a.zarr"), mode="r")["prob"][0]
    model, settings = load_model(model_path)
    idx = faces["point_index"][0]
    x = face_inputs(match_tone(faces["rgb"][0], idx < 0, settings["photo_tone"]), idx)
    ok = idx >= 0
    for f, (left, right) in enumerate([(1, 3), (2, 0), (3, 1), (0, 2)]):  # px py nx ny
        strip = np.concatenate([x[left][..., 32:], x[f], x[right][..., :32]], axis=-1)
        want = predict_inputs(model, strip[None])[0][:, 32:96]
        np.testing.assert_allclose(got[f][ok[f]], want[ok[f]], atol=1e-5)
        plain = predict_inputs(model, x[f : f + 1])[0]
        np.testing.assert_allclose(alone[f][ok[f]], plain[ok[f]], atol=1e-5)
    assert not np.allclose(got[ok], alone[ok], atol=1e-3)  # the neighbours were seen


def test_faces_outside_a_complete_ring_are_predicted_alone(
    model_path: Path, tmp_path: Path
) -> None:
    write_faces_store(tmp_path / "s.zarr", n_views=1, n_faces=3, size=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "c.zarr", context_px=16)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "a.zarr", context_px=0)
    a = zarr.open_group(str(tmp_path / "c.zarr"), mode="r")["prob"][:]
    b = zarr.open_group(str(tmp_path / "a.zarr"), mode="r")["prob"][:]
    np.testing.assert_array_equal(a, b)


def test_context_wider_than_a_face_is_the_whole_neighbour(model_path: Path, tmp_path: Path) -> None:
    write_faces_store(tmp_path / "s.zarr", n_faces=4, size=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "a.zarr", context_px=32)
    predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "b.zarr", context_px=500)
    a = zarr.open_group(str(tmp_path / "a.zarr"), mode="r")["prob"][:]
    b = zarr.open_group(str(tmp_path / "b.zarr"), mode="r")["prob"][:]
    np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_a_bad_context_px_is_refused(model_path: Path, tmp_path: Path, bad: object) -> None:
    write_faces_store(tmp_path / "s.zarr", n_faces=4, size=64)
    with pytest.raises(ConfigError, match=r"inference.context_px: got .*integer >= 0"):
        predict_faces(model_path, tmp_path / "s.zarr", tmp_path / "p.zarr", context_px=bad)
    assert not (tmp_path / "p.zarr").exists()
